// qSPM encoder board: Arduino UNO reading four MEGATRON MAB18A absolute encoders (SSI,
// 12 bit = 4096 steps) and streaming one line per sample at 200 Hz over USB serial:
//
//     $QE,<seq>,<t_us>,<c1>,<c2>,<c3>,<c4>*<XX>\r\n
//
// c1..c4 = theta1A, theta1B, theta1C, theta2C counts (0..4095); XX = hex XOR of the bytes
// between '$' and '*' (docs/deployment.md, The encoder board). Signs and zero offsets are
// applied on the host, from the device config, so this sketch never needs recalibrating.
//
// Wiring: one shared SSI clock, one data line per encoder.

#include <Arduino.h>

static const uint8_t PIN_CLOCK = 2;
static const uint8_t PIN_DATA[4] = {3, 4, 5, 6};  // theta1A, theta1B, theta1C, theta2C
static const uint32_t BAUD = 115200;
static const uint32_t PERIOD_US = 5000;  // 200 Hz
static const uint8_t BITS = 12;

static uint32_t seq = 0;
static uint32_t next_us = 0;

// Clock all four encoders at once: each falling/rising pair shifts one bit out of every
// data line, MSB first. Returns the four 12-bit counts.
static void read_ssi(uint16_t counts[4]) {
  for (uint8_t k = 0; k < 4; ++k) counts[k] = 0;
  digitalWrite(PIN_CLOCK, LOW);
  delayMicroseconds(1);
  for (uint8_t b = 0; b < BITS; ++b) {
    digitalWrite(PIN_CLOCK, HIGH);
    delayMicroseconds(1);
    for (uint8_t k = 0; k < 4; ++k) counts[k] = (counts[k] << 1) | (digitalRead(PIN_DATA[k]) ? 1 : 0);
    digitalWrite(PIN_CLOCK, LOW);
    delayMicroseconds(1);
  }
  digitalWrite(PIN_CLOCK, HIGH);  // idle high: the encoder latches a new value (monoflop)
  for (uint8_t k = 0; k < 4; ++k) counts[k] &= 0x0FFF;
}

static uint8_t xor_checksum(const char *s, size_t n) {
  uint8_t x = 0;
  for (size_t i = 0; i < n; ++i) x ^= (uint8_t)s[i];
  return x;
}

void setup() {
  pinMode(PIN_CLOCK, OUTPUT);
  digitalWrite(PIN_CLOCK, HIGH);
  for (uint8_t k = 0; k < 4; ++k) pinMode(PIN_DATA[k], INPUT_PULLUP);
  Serial.begin(BAUD);
  next_us = micros();
}

void loop() {
  if ((int32_t)(micros() - next_us) < 0) return;
  next_us += PERIOD_US;
  uint16_t c[4];
  uint32_t t = micros();
  read_ssi(c);
  char payload[64];
  int n = snprintf(payload, sizeof(payload), "QE,%lu,%lu,%u,%u,%u,%u", (unsigned long)seq, (unsigned long)t, c[0], c[1], c[2], c[3]);
  if (n <= 0 || n >= (int)sizeof(payload)) return;
  char tail[8];
  snprintf(tail, sizeof(tail), "*%02X\r\n", xor_checksum(payload, (size_t)n));
  Serial.write('$');
  Serial.write((const uint8_t *)payload, (size_t)n);
  Serial.write((const uint8_t *)tail, strlen(tail));
  ++seq;
}
