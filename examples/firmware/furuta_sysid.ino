// Reference firmware for sysid_jax's serial protocol, version 2 (docs/protocol.md), Arduino
// Uno/Nano class. tests/firmware_port.py ports its parser, schedule and watchdog to Python line
// by line, and tests them against the document's rules.
//
// - Quadrature decoding by interrupt: the arm encoder on pins 2/3 (INT0/INT1, both edges: x4),
//   the pendulum encoder on pins 4/5 by pin-change interrupt (PCINT20/21, x4).
// - Output: sign/magnitude PWM on pins 9 (PWM, 31 kHz) and 8 (direction) for an H-bridge
//   powered from SUPPLY_MV; the applied voltage is reported as what the PWM duty produces.
// - A fixed-rate loop (Timer2-free: micros() scheduling, RATE_HZ) that samples the counters,
//   applies the scheduled or latest command, and sends one TELEMETRY frame per tick.
// - Watchdog: no command for 250 ms while streaming -> 0 V, latched until START or STOP.
// Counts per revolution are x4 quadrature counts (a 512-line encoder gives 2048).

#include <Arduino.h>

static const uint16_t RATE_HZ = 1000;
static const uint16_t COUNTS1 = 2048, COUNTS2 = 2048;
static const int16_t LIMIT_MV = 10000;   // the device's own limit
static const int16_t SUPPLY_MV = 12000;  // H-bridge supply
static const uint16_t PWM_TOP = 255;     // analogWrite's duty steps: SUPPLY_MV / 255 = 47 mV
static const uint32_t WATCHDOG_US = 250000UL;
static const uint8_t PIN_PWM = 9, PIN_DIR = 8;

enum : uint8_t { T_TELEMETRY = 0x54, T_INFO = 0x49, T_SET = 0x56, T_SCHEDULE = 0x51,
                 T_START = 0x47, T_STOP = 0x53, T_GET_INFO = 0x3F };

volatile uint16_t enc1 = 0, enc2 = 0;
volatile uint8_t last1 = 0, last2 = 0;
// Quadrature transition table: index (old AB << 2 | new AB) -> -1, 0, +1.
static const int8_t QTAB[16] = {0, 1, -1, 0, -1, 0, 0, 1, 1, 0, 0, -1, 0, -1, 1, 0};

void isrArm() {
  uint8_t ab = (PIND >> 2) & 3;  // pins 2, 3
  enc1 += QTAB[(last1 << 2) | ab];
  last1 = ab;
}
ISR(PCINT2_vect) {
  uint8_t ab = (PIND >> 4) & 3;  // pins 4, 5
  enc2 += QTAB[(last2 << 2) | ab];
  last2 = ab;
}

uint16_t crc16(const uint8_t *p, uint8_t n) {  // CRC-16/CCITT-FALSE
  uint16_t c = 0xFFFF;
  while (n--) {
    c ^= (uint16_t)(*p++) << 8;
    for (uint8_t i = 0; i < 8; i++) c = (c & 0x8000) ? (c << 1) ^ 0x1021 : (c << 1);
  }
  return c;
}

void sendFrame(uint8_t type, const uint8_t *payload, uint8_t n) {
  uint8_t buf[24];
  buf[0] = 0xA5; buf[1] = 0x5A; buf[2] = type; buf[3] = n;
  memcpy(buf + 4, payload, n);
  uint16_t c = crc16(buf + 2, n + 2);
  buf[4 + n] = c & 0xFF; buf[5 + n] = c >> 8;
  Serial.write(buf, n + 6);
}

// ---- command parser (the same rules as the host's, docs/protocol.md "Parsing")
uint8_t rx[10]; uint8_t rxn = 0;  // the longest command frame: 6 + 4 bytes
bool streaming = false;
bool tripped = false;  // the watchdog latched: 0 V until START or STOP
int16_t cmd_mv = 0;
uint32_t last_cmd_us = 0;
uint16_t seq = 0;
int16_t qmv[256]; uint16_t qseq[256];  // SCHEDULE ring, by seq & 0xFF

uint8_t expectedLength(uint8_t type) {
  switch (type) {
    case T_SET: return 2;
    case T_SCHEDULE: return 4;
    case T_START: case T_STOP: case T_GET_INFO: return 0;
    default: return 0xFF;
  }
}

void clearSchedule() {
  for (int i = 0; i < 256; i++) qseq[i] = (uint16_t)(i + 1);  // no slot matches its tick
}

void handle(uint8_t type, const uint8_t *p) {
  last_cmd_us = micros();  // every valid command restarts the watchdog
  if (type == T_SET) {
    cmd_mv = (int16_t)(p[0] | (p[1] << 8));
    clearSchedule();  // no scheduled slot overrides it
  } else if (type == T_SCHEDULE) {
    uint16_t s = p[2] | (p[3] << 8);
    qmv[s & 0xFF] = (int16_t)(p[0] | (p[1] << 8));
    qseq[s & 0xFF] = s;
  } else if (type == T_START) {
    seq = 0; cmd_mv = 0; tripped = false;
    clearSchedule();
    streaming = true;
  } else if (type == T_STOP) {
    streaming = false; cmd_mv = 0; tripped = false;
    clearSchedule();
  } else if (type == T_GET_INFO) {
    uint8_t info[13] = {2, RATE_HZ & 0xFF, RATE_HZ >> 8, COUNTS1 & 0xFF, COUNTS1 >> 8,
                        COUNTS2 & 0xFF, COUNTS2 >> 8, LIMIT_MV & 0xFF, LIMIT_MV >> 8,
                        SUPPLY_MV & 0xFF, SUPPLY_MV >> 8, PWM_TOP & 0xFF, PWM_TOP >> 8};
    sendFrame(T_INFO, info, 13);
  }
}

void drop(uint8_t k) {  // forget the first k bytes of rx
  memmove(rx, rx + k, rxn - k);
  rxn -= k;
}

void parse() {  // handle every complete frame at the start of rx; drop what cannot be one
  for (;;) {
    if (rxn < 1) return;
    if (rx[0] != 0xA5) { drop(1); continue; }
    if (rxn < 2) return;
    if (rx[1] != 0x5A) { drop(1); continue; }
    if (rxn < 4) return;
    uint8_t n = expectedLength(rx[2]);
    if (n == 0xFF || n != rx[3]) { drop(1); continue; }  // resync one byte later
    if (rxn < 6 + n) return;
    uint16_t c = rx[4 + n] | (rx[5 + n] << 8);
    if (c != crc16(rx + 2, n + 2)) { drop(1); continue; }  // resync one byte later
    handle(rx[2], rx + 4);
    drop(6 + n);
  }
}

void pollSerial() {
  while (Serial.available()) {
    rx[rxn++] = Serial.read();  // parse() leaves at most 9 bytes: never overflows
    parse();
  }
}

int16_t applyVoltage(int16_t mv, uint8_t *flags) {
  if (mv > LIMIT_MV) { mv = LIMIT_MV; *flags |= 1; }
  if (mv < -LIMIT_MV) { mv = -LIMIT_MV; *flags |= 1; }
  uint8_t duty = (uint8_t)((uint32_t)abs(mv) * PWM_TOP / SUPPLY_MV);
  digitalWrite(PIN_DIR, mv < 0);
  analogWrite(PIN_PWM, duty);
  int32_t applied = (int32_t)duty * SUPPLY_MV / PWM_TOP;  // what the bridge really applies
  return (int16_t)(mv < 0 ? -applied : applied);
}

void setup() {
  Serial.begin(1000000);
  pinMode(2, INPUT_PULLUP); pinMode(3, INPUT_PULLUP);
  pinMode(4, INPUT_PULLUP); pinMode(5, INPUT_PULLUP);
  pinMode(PIN_PWM, OUTPUT); pinMode(PIN_DIR, OUTPUT);
  TCCR1B = (TCCR1B & 0xF8) | 0x01;  // pin 9 PWM at 31 kHz: inaudible, no current ripple
  last1 = (PIND >> 2) & 3; last2 = (PIND >> 4) & 3;
  attachInterrupt(digitalPinToInterrupt(2), isrArm, CHANGE);
  attachInterrupt(digitalPinToInterrupt(3), isrArm, CHANGE);
  PCICR |= _BV(PCIE2); PCMSK2 |= _BV(PCINT20) | _BV(PCINT21);
  clearSchedule();
  uint8_t none = 0;
  applyVoltage(0, &none);
}

void loop() {
  static uint32_t next_us = micros();
  pollSerial();
  if ((int32_t)(micros() - next_us) < 0) return;
  next_us += 1000000UL / RATE_HZ;  // fixed rate: schedule from the previous deadline, no drift
  uint32_t now = micros();
  noInterrupts();
  uint16_t e1 = enc1, e2 = enc2;  // sample both counters at the same instant
  interrupts();
  uint8_t flags = 0;
  if (qseq[seq & 0xFF] == seq) cmd_mv = qmv[seq & 0xFF];
  int16_t mv = cmd_mv;
  if (streaming && now - last_cmd_us > WATCHDOG_US) tripped = true;  // latches
  if (tripped) { mv = 0; flags |= 2; }
  if (!streaming) mv = 0;
  int16_t applied = applyVoltage(mv, &flags);
  if (!streaming) return;
  uint8_t p[13];
  p[0] = seq & 0xFF; p[1] = seq >> 8;
  memcpy(p + 2, &now, 4);  // AVR is little-endian, as the protocol
  p[6] = e1 & 0xFF; p[7] = e1 >> 8; p[8] = e2 & 0xFF; p[9] = e2 >> 8;
  p[10] = applied & 0xFF; p[11] = (uint16_t)applied >> 8; p[12] = flags;
  sendFrame(T_TELEMETRY, p, 13);
  seq++;
}
