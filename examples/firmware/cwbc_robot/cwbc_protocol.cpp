// cwbc wire protocol v1 -- robot side.  See cwbc_protocol.h and docs/protocol.md.
#include "cwbc_protocol.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

namespace cwbc {

uint16_t crc16(const uint8_t* data, size_t n) {
  uint16_t crc = 0xFFFF;
  for (size_t i = 0; i < n; ++i) {
    crc ^= (uint16_t)data[i] << 8;
    for (int b = 0; b < 8; ++b) crc = (crc & 0x8000) ? (uint16_t)((crc << 1) ^ 0x1021) : (uint16_t)(crc << 1);
  }
  return crc;
}

bool parse_u32(const char* s, uint32_t* out) {
  size_t n = strlen(s);
  if (n == 0 || n > 10) return false;
  uint64_t v = 0;
  for (size_t i = 0; i < n; ++i) {
    if (s[i] < '0' || s[i] > '9') return false;
    v = v * 10 + (uint64_t)(s[i] - '0');
  }
  if (v > 0xFFFFFFFFull) return false;
  *out = (uint32_t)v;
  return true;
}

bool parse_value(const char* s, double* out) {
  if (*s == '\0') return false;
  for (const char* p = s; *p; ++p) {
    if (!strchr("0123456789+-.eE", *p)) return false;
  }
  char* end = 0;
  double v = strtod(s, &end);
  if (end == s || *end != '\0' || !isfinite(v)) return false;
  *out = v;
  return true;
}

bool is_text(const char* s) {
  for (const char* p = s; *p; ++p) {
    if (*p < 32 || *p > 126) return false;
  }
  return true;
}

size_t format_value(double v, char* out) {
  // round to micrometres in integer arithmetic (no printf("%f"): not on every MCU libc)
  double scaled = v * 1e6;
  long long m = (long long)(scaled < 0 ? scaled - 0.5 : scaled + 0.5);
  size_t k = 0;
  if (m < 0) {
    out[k++] = '-';
    m = -m;
  }
  long long ip = m / 1000000, fp = m % 1000000;
  char tmp[24];
  int t = 0;
  do {
    tmp[t++] = (char)('0' + ip % 10);
    ip /= 10;
  } while (ip > 0);
  while (t > 0) out[k++] = tmp[--t];
  out[k++] = '.';
  for (long long d = 100000; d > 0; d /= 10) out[k++] = (char)('0' + (fp / d) % 10);
  out[k] = '\0';
  return k;
}

static size_t u32_to_str(uint32_t v, char* out) {
  char tmp[12];
  int t = 0;
  do {
    tmp[t++] = (char)('0' + v % 10);
    v /= 10;
  } while (v > 0);
  size_t k = 0;
  while (t > 0) out[k++] = tmp[--t];
  out[k] = '\0';
  return k;
}

Robot::Robot(uint8_t n_actuators, const double* q_min, const double* q_max, const char* name, WriteFn write,
             void* ctx, uint32_t watchdog_ms)
    : n_(n_actuators > CWBC_MAX_ACTUATORS ? CWBC_MAX_ACTUATORS : n_actuators),
      name_(name),
      write_(write),
      ctx_(ctx),
      watchdog_ms_(watchdog_ms),
      last_rx_ms_(0),
      armed_(false),
      estop_(false),
      faulted_(false),
      state_seq_(0),
      len_(0),
      overlong_(false) {
  memset(&counters, 0, sizeof(counters));
  for (uint8_t i = 0; i < n_; ++i) {
    q_min_[i] = q_min[i];
    q_max_[i] = q_max[i];
    setpoint_[i] = 0.0;
    measured_[i] = 0.0;
  }
}

void Robot::set_measured(const double* q) {
  for (uint8_t i = 0; i < n_; ++i) measured_[i] = q[i];
}

void Robot::hold() {
  for (uint8_t i = 0; i < n_; ++i) setpoint_[i] = measured_[i];
}

void Robot::send_body(const char* body, size_t n) {
  static const char hex[] = "0123456789ABCDEF";
  uint16_t c = crc16((const uint8_t*)body, n);
  char tail[7] = {'*', hex[(c >> 12) & 15], hex[(c >> 8) & 15], hex[(c >> 4) & 15], hex[c & 15], '\n', '\0'};
  write_(body, n, ctx_);
  write_(tail, 6, ctx_);
}

void Robot::reply_ack(const char* what) {
  char body[24] = "ACK,";
  strncat(body, what, sizeof(body) - 5);
  send_body(body, strlen(body));
}

void Robot::reply_nak(const char* seq, const char* reason) {
  char body[32] = "NAK,";
  strncat(body, seq, 11);
  strcat(body, ",");
  strcat(body, reason);
  counters.naks++;
  send_body(body, strlen(body));
}

void Robot::send_state(uint32_t t_ms, const double* q) {
  set_measured(q);
  char body[32 + CWBC_MAX_ACTUATORS * 24];
  size_t k = 0;
  memcpy(body, "STATE,", 6);
  k = 6;
  k += u32_to_str(state_seq_++, body + k);
  body[k++] = ',';
  k += u32_to_str(t_ms, body + k);
  for (uint8_t i = 0; i < n_; ++i) {
    body[k++] = ',';
    k += format_value(q[i], body + k);
  }
  send_body(body, k);
}

void Robot::raise_fault(const char* code, const char* text, const double* q) {
  if (q) set_measured(q);
  faulted_ = true;
  hold();
  counters.faults++;
  char body[96] = "FAULT,";
  strncat(body, code, 24);
  strcat(body, ",");
  strncat(body, text, sizeof(body) - strlen(body) - 1);
  send_body(body, strlen(body));
}

void Robot::poll(uint32_t now_ms) {
  if (armed_ && !faulted_ && (uint32_t)(now_ms - last_rx_ms_) > watchdog_ms_) {
    raise_fault("WATCHDOG", "no valid frame within the watchdog period", 0);
  }
}

void Robot::feed(uint8_t c, uint32_t now_ms) {
  if (c == '\n') {
    if (overlong_) {
      counters.bad++;
    } else {
      size_t n = len_;
      if (n > 0 && buf_[n - 1] == '\r') --n;
      if (n > CWBC_MAX_FRAME) {
        counters.bad++;
      } else if (n > 0) {
        buf_[n] = '\0';
        handle_line(buf_, n, now_ms);
      }
    }
    len_ = 0;
    overlong_ = false;
    return;
  }
  if (overlong_) return;
  if (len_ < CWBC_MAX_FRAME + 1) {
    buf_[len_++] = (char)c;
  } else {
    overlong_ = true;  // counted once, when its newline arrives
  }
}

static bool is_hex_upper(char c) { return (c >= '0' && c <= '9') || (c >= 'A' && c <= 'F'); }

void Robot::handle_line(char* line, size_t n, uint32_t now_ms) {
  // BODY*CRC with CRC exactly 4 upper-case hex digits after the last '*'
  char* star = 0;
  for (size_t i = 0; i < n; ++i)
    if (line[i] == '*') star = line + i;
  if (!star || (size_t)(line + n - star - 1) != 4) {
    counters.bad++;
    return;
  }
  uint16_t given = 0;
  for (int i = 1; i <= 4; ++i) {
    char h = star[i];
    if (!is_hex_upper(h)) {
      counters.bad++;
      return;
    }
    given = (uint16_t)(given * 16 + (h <= '9' ? h - '0' : h - 'A' + 10));
  }
  size_t body_len = (size_t)(star - line);
  if (crc16((const uint8_t*)line, body_len) != given) {
    counters.bad++;
    return;
  }
  for (size_t i = 0; i < body_len; ++i) {
    if ((uint8_t)line[i] >= 0x80) {  // not ASCII
      counters.bad++;
      return;
    }
  }
  if (body_len == 0) {
    counters.bad++;
    return;
  }
  *star = '\0';
  // split into fields in place
  static char* f[CWBC_MAX_FRAME / 2 + 2];
  int nf = 0;
  f[nf++] = line;
  for (char* p = line; *p; ++p) {
    if (*p == ',') {
      *p = '\0';
      f[nf++] = p + 1;
    }
  }
  dispatch(f, nf, now_ms);
}

void Robot::dispatch(char** f, int nf, uint32_t now_ms) {
  const char* k = f[0];
  uint32_t u;
  double v;
  bool valid = false, host_msg = false;
  // --- validate the frame's shape and fields (same grammar as the Python decoder)
  if (!strcmp(k, "HELLO")) {
    if (nf == 1) valid = host_msg = true;
    else valid = nf == 4 && parse_u32(f[1], &u) && parse_u32(f[2], &u) && is_text(f[3]);
  } else if (!strcmp(k, "SET")) {
    valid = nf >= 3 && parse_u32(f[1], &u);
    for (int i = 2; valid && i < nf; ++i) valid = parse_value(f[i], &v);
    host_msg = valid;
  } else if (!strcmp(k, "PING")) {
    valid = host_msg = nf == 2 && parse_u32(f[1], &u);
  } else if (!strcmp(k, "STOP") || !strcmp(k, "RESET")) {
    valid = host_msg = nf == 1;
  } else if (!strcmp(k, "ACK")) {
    valid = nf == 2 && (!strcmp(f[1], "STOP") || !strcmp(f[1], "RESET") || parse_u32(f[1], &u));
  } else if (!strcmp(k, "NAK")) {
    valid = nf == 3 && parse_u32(f[1], &u) &&
            (!strcmp(f[2], "RANGE") || !strcmp(f[2], "ESTOP") || !strcmp(f[2], "FORMAT"));
  } else if (!strcmp(k, "STATE")) {
    valid = nf >= 4 && parse_u32(f[1], &u) && parse_u32(f[2], &u);
    for (int i = 3; valid && i < nf; ++i) valid = parse_value(f[i], &v);
  } else if (!strcmp(k, "SHAPE")) {
    valid = nf >= 5 && (nf - 2) % 3 == 0 && parse_u32(f[1], &u);
    for (int i = 2; valid && i < nf; ++i) valid = parse_value(f[i], &v);
  } else if (!strcmp(k, "FAULT")) {
    valid = nf == 3 && f[1][0] != '\0' && is_text(f[1]) && is_text(f[2]);
  }
  if (!valid) {
    counters.bad++;
    return;
  }
  counters.frames++;
  armed_ = true;  // any valid frame feeds the watchdog
  last_rx_ms_ = now_ms;
  if (!host_msg) {
    counters.unexpected++;
    return;
  }
  // --- act on host messages
  if (!strcmp(k, "HELLO")) {
    char body[64] = "HELLO,1,";
    char num[12];
    u32_to_str(n_, num);
    strcat(body, num);
    strcat(body, ",");
    strncat(body, name_, sizeof(body) - strlen(body) - 1);
    send_body(body, strlen(body));
  } else if (!strcmp(k, "SET")) {
    counters.sets++;
    if (nf - 2 != n_) {
      reply_nak(f[1], "FORMAT");
      return;
    }
    if (holding()) {
      reply_nak(f[1], "ESTOP");
      return;
    }
    double q[CWBC_MAX_ACTUATORS];
    for (int i = 0; i < n_; ++i) {
      parse_value(f[2 + i], &q[i]);
      if (!(q[i] >= q_min_[i] && q[i] <= q_max_[i])) {
        reply_nak(f[1], "RANGE");
        return;
      }
    }
    for (int i = 0; i < n_; ++i) setpoint_[i] = q[i];
    reply_ack(f[1]);
  } else if (!strcmp(k, "PING")) {
    reply_ack(f[1]);
  } else if (!strcmp(k, "STOP")) {
    estop_ = true;
    hold();
    reply_ack("STOP");
  } else if (!strcmp(k, "RESET")) {
    estop_ = false;
    faulted_ = false;
    hold();
    reply_ack("RESET");
  }
}

}  // namespace cwbc
