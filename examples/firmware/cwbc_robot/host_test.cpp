// Host harness for the firmware's protocol core (compiled with g++ by
// tests/test_hardware_firmware.py).  Reads stdin line by line:
//
//   @<ms>        set the robot clock to <ms> and call poll() (watchdog)
//   !state       send one STATE with the current (emulated) positions
//   anything     fed byte by byte to Robot::feed(), followed by '\n'
//
// After every input line it prints "#<bad> <frames> <unexpected>" (the counters)
// so the test can attribute output frames to input lines.  Frames the robot sends
// go to stdout unchanged.  Lines are read raw (any bytes except '\n').
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "cwbc_protocol.h"

static void write_stdout(const char* data, size_t n, void*) { fwrite(data, 1, n, stdout); }

int main() {
  const double qmin[9] = {-0.03, -0.015, -0.015, -0.03, -0.015, -0.015, -0.03, -0.015, -0.015};
  const double qmax[9] = {0.03, 0.015, 0.015, 0.03, 0.015, 0.015, 0.03, 0.015, 0.015};
  cwbc::Robot robot(9, qmin, qmax, "cwbc-host-test", write_stdout, 0, 250);
  uint32_t now = 0;
  static char line[1 << 16];
  size_t n = 0;
  int c;
  while ((c = getchar()) != EOF) {
    if (c != '\n') {
      if (n < sizeof(line) - 1) line[n++] = (char)c;
      continue;
    }
    line[n] = '\0';
    if (n > 0 && line[0] == '@') {
      now = (uint32_t)strtoul(line + 1, 0, 10);
      robot.poll(now);
    } else if (n == 6 && !strcmp(line, "!state")) {
      robot.send_state(now, robot.setpoint());  // actuators that follow the setpoint exactly
    } else {
      for (size_t i = 0; i < n; ++i) robot.feed((uint8_t)line[i], now);
      robot.feed('\n', now);
    }
    printf("#%u %u %u\n", (unsigned)robot.counters.bad, (unsigned)robot.counters.frames,
           (unsigned)robot.counters.unexpected);
    fflush(stdout);
    n = 0;
  }
  return 0;
}
