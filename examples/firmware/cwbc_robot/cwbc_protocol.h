// cwbc wire protocol v1 -- robot side (reference implementation).
//
// Platform independent: no heap, no exceptions, no Arduino headers.  The sketch
// (cwbc_robot.ino) feeds received bytes into Robot::feed(), calls Robot::poll()
// often, sends telemetry with Robot::send_state(), and drives its motors toward
// Robot::setpoint() unless Robot::holding().  The same code is compiled on the
// host with g++ and tested against the Python implementation (host_test.cpp,
// tests/test_hardware_firmware.py).  The protocol is specified in docs/protocol.md.
#pragma once

#include <stddef.h>
#include <stdint.h>

#ifndef CWBC_MAX_FRAME
// Longest accepted frame in bytes (newline and one trailing CR excluded).  A
// 9-actuator SET is about 110 bytes; small MCUs can keep this at 256.  The host
// test compiles with 2048, the value the Python side uses.
#define CWBC_MAX_FRAME 256
#endif

#ifndef CWBC_MAX_ACTUATORS
#define CWBC_MAX_ACTUATORS 15
#endif

namespace cwbc {

static const int kProtocolVersion = 1;

// CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor.
uint16_t crc16(const uint8_t* data, size_t n);

// Output sink: the sketch passes a function that writes to its serial port.
typedef void (*WriteFn)(const char* data, size_t n, void* ctx);

struct Counters {
  uint32_t frames;      // valid frames received
  uint32_t bad;         // dropped: bad CRC, shape, field, length or type
  uint32_t unexpected;  // valid robot-to-host frames received (ignored)
  uint32_t sets;        // SET frames (accepted or refused)
  uint32_t naks;        // NAKs sent
  uint32_t faults;      // FAULTs sent
};

class Robot {
 public:
  // q_min / q_max: n_actuators limits in metres (copied).  name: printable ASCII
  // without ',' or '*'.  watchdog_ms: fault when no valid frame for this long.
  Robot(uint8_t n_actuators, const double* q_min, const double* q_max, const char* name,
        WriteFn write, void* ctx, uint32_t watchdog_ms = 250);

  // One received byte; now_ms is the robot's millisecond clock.
  void feed(uint8_t byte, uint32_t now_ms);
  // Watchdog check; call at least every few milliseconds.
  void poll(uint32_t now_ms);
  // Send STATE,<seq>,<t_ms>,<q...> (seq counts up by itself).
  void send_state(uint32_t t_ms, const double* q_measured);
  // Send FAULT,<code>,<text> and hold (e.g. a motor driver error).
  void raise_fault(const char* code, const char* text, const double* q_measured);

  // Tell the robot where the actuators are, so STOP / FAULT hold there.
  void set_measured(const double* q_measured);

  const double* setpoint() const { return setpoint_; }
  bool holding() const { return estop_ || faulted_; }
  bool estop() const { return estop_; }
  bool faulted() const { return faulted_; }
  uint8_t n_actuators() const { return n_; }
  Counters counters;

 private:
  void handle_line(char* line, size_t n, uint32_t now_ms);
  void dispatch(char** f, int nf, uint32_t now_ms);
  void send_body(const char* body, size_t n);
  void reply_ack(const char* what);
  void reply_nak(const char* seq, const char* reason);
  void hold();

  uint8_t n_;
  double q_min_[CWBC_MAX_ACTUATORS];
  double q_max_[CWBC_MAX_ACTUATORS];
  double setpoint_[CWBC_MAX_ACTUATORS];
  double measured_[CWBC_MAX_ACTUATORS];
  const char* name_;
  WriteFn write_;
  void* ctx_;
  uint32_t watchdog_ms_;
  uint32_t last_rx_ms_;
  bool armed_;
  bool estop_;
  bool faulted_;
  uint32_t state_seq_;
  char buf_[CWBC_MAX_FRAME + 2];
  size_t len_;
  bool overlong_;
};

// Field checks shared with the host test (same rules as cwbc/hardware/protocol.py).
bool parse_u32(const char* s, uint32_t* out);
bool parse_value(const char* s, double* out);
bool is_text(const char* s);
// Fixed point, 6 decimals, no "-0.000000"; returns characters written (< 24).
size_t format_value(double v, char* out);

}  // namespace cwbc
