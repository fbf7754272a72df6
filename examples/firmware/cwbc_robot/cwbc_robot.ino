// cwbc reference firmware sketch: a tendon-driven continuum robot speaking wire
// protocol v1 (docs/protocol.md) over the USB serial port.
//
// Hardware specifics are left as three stubs (read_actuators, drive_actuators,
// motors_ok): replace them with your encoder reading and motor control.  As
// shipped, the stubs emulate actuators with a first-order lag so the sketch can
// be tried on any board against `cwbc run-robot --port /dev/ttyACM0`.
//
// Limits below are the paper's robot (robots/default.toml): dL in [-0.03, 0.03] m,
// c1, c2 in [-0.015, 0.015] m, 3 segments.  They must match the host's robot
// description; the host refuses to start if the actuator count differs.
#include <Arduino.h>

#include "cwbc_protocol.h"

static const uint8_t N = 9;
static const double Q_MIN[N] = {-0.03, -0.015, -0.015, -0.03, -0.015, -0.015, -0.03, -0.015, -0.015};
static const double Q_MAX[N] = {0.03, 0.015, 0.015, 0.03, 0.015, 0.015, 0.03, 0.015, 0.015};
static const uint32_t TELEMETRY_PERIOD_MS = 5;  // 200 Hz STATE
static const uint32_t WATCHDOG_MS = 250;

static void serial_write(const char* data, size_t n, void*) { Serial.write((const uint8_t*)data, n); }

static cwbc::Robot robot(N, Q_MIN, Q_MAX, "cwbc-ref-fw-1.0", serial_write, 0, WATCHDOG_MS);
static double q_meas[N];

// ---- hardware stubs -------------------------------------------------------
static void read_actuators(double* q) {  // encoder positions, metres
  for (uint8_t i = 0; i < N; ++i) q[i] = q_meas[i];
}
static void drive_actuators(const double* target, double dt_s) {  // stub: 20 ms lag
  const double a = dt_s / (0.02 + dt_s);
  for (uint8_t i = 0; i < N; ++i) q_meas[i] += a * (target[i] - q_meas[i]);
}
static bool motors_ok() { return true; }  // e.g. driver fault pins, current limits
// ---------------------------------------------------------------------------

void setup() {
  Serial.begin(115200);
  for (uint8_t i = 0; i < N; ++i) q_meas[i] = 0.0;
}

void loop() {
  static uint32_t last_state = 0, last_drive = 0;
  const uint32_t now = millis();
  while (Serial.available() > 0) robot.feed((uint8_t)Serial.read(), now);
  robot.poll(now);

  double q[N];
  read_actuators(q);
  robot.set_measured(q);
  if (!motors_ok() && !robot.faulted()) robot.raise_fault("MOTOR", "motor driver fault", q);

  if (now != last_drive) {  // while stopped or faulted the setpoint is the held position
    drive_actuators(robot.setpoint(), (now - last_drive) * 1e-3);
    last_drive = now;
  }
  if ((uint32_t)(now - last_state) >= TELEMETRY_PERIOD_MS) {
    last_state = now;
    robot.send_state(now, q);
  }
}
