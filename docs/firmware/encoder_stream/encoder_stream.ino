// encoder_stream.ino - fesmpc encoder line protocol, version 1 (see docs/encoder-protocol.md).
//
// Reads a quadrature encoder (X4: every edge of A and B) in pin-change interrupts, takes a sample every
// 2 ms (500 Hz) in a hardware timer interrupt, and sends one line per sample:
//
//     $ENC,<seq>,<t_us>,<count>,<flags>[,<torque_raw>]*<CC>\r\n
//
// CC is the CRC-8/SMBUS (polynomial 0x07, init 0) of the characters between '$' and '*', each given odd
// parity in bit 7 first, as two upper-case hex digits. The host may send "Z\n": the count becomes 0, the latched error flags are cleared, and the next
// line carries FLAG_ZERO_ACK.
//
// Target: Teensy 4.0 / 4.1 (Teensyduino; native USB, the baud rate is ignored). It also builds for an
// ATmega328P board (Arduino Uno, Nano: A and B on pins 2 and 3, Timer1 as the sample clock, 500000 baud,
// no index input). Not tested on hardware: the Teensy branch was only syntax-checked with g++ against stub
// headers (see docs/encoder-protocol.md, "Testing"); compile it with Teensyduino or arduino-cli before use.
//
// Wiring: A -> pin 2, B -> pin 3, index (Teensy only, optional) -> pin 4, torque amplifier output (optional)
// -> A0. Use the encoder's 5 V outputs only through a level shifter on a Teensy 4 (3.3 V, not 5 V tolerant).

#include <Arduino.h>

// ---------------------------------------------------------------------------------------- configuration
#define PIN_A 2
#define PIN_B 3
#define PIN_INDEX 4          // Teensy only; -1: no index input
#ifndef WITH_TORQUE
#define WITH_TORQUE 0        // 1: append the torque field (analogRead of PIN_TORQUE)
#endif
#define PIN_TORQUE A0
#define SAMPLE_PERIOD_US 2000UL  // 500 Hz
#define BAUD 500000UL

// ---------------------------------------------------------------------------------------- protocol
#define FLAG_INDEX 0x01
#define FLAG_OVERFLOW 0x02
#define FLAG_QUAD_ERROR 0x04
#define FLAG_TX_DROPPED 0x08
#define FLAG_TORQUE_ERROR 0x10
#define FLAG_ZERO_ACK 0x20
#define FLAG_ZEROED 0x40

// ---------------------------------------------------------------------------------------- state
static volatile int32_t g_count = 0;
static volatile uint8_t g_ab = 0;        // last (A << 1) | B
static volatile uint8_t g_latched = 0;   // FLAG_INDEX | FLAG_OVERFLOW | FLAG_QUAD_ERROR, until a zero
static volatile uint8_t g_sticky = 0;    // FLAG_ZEROED, until a reset

// the sample the timer took, for loop() to send
static volatile uint32_t g_seq = 0;        // the next sample number
static volatile bool g_ready = false;
static volatile bool g_overwritten = false;  // a sample was taken before the previous one was sent
static volatile uint32_t s_seq, s_t_us;
static volatile int32_t s_count;
static volatile uint8_t s_flags;

static volatile bool g_zero_ack = false;  // set by a zero; every sample taken from then on carries the ack until one is sent
static bool g_dropped = false;      // loop() only

// Quadrature decoding: index (previous AB << 2) | new AB -> step; 2 marks an impossible transition
// (both channels changed: an edge was missed, the count is no longer exact).
static const int8_t QDEC[16] = {0, +1, -1, 2, -1, 0, 2, +1, +1, 2, 0, -1, 2, -1, +1, 0};

#if defined(__IMXRT1062__)  // Teensy 4.x
static inline uint8_t read_ab() { return (digitalReadFast(PIN_A) << 1) | digitalReadFast(PIN_B); }
#elif defined(__AVR_ATmega328P__)
static inline uint8_t read_ab() {  // A = PD2 (pin 2), B = PD3 (pin 3)
  uint8_t p = PIND;
  return (uint8_t)((((p >> 2) & 1) << 1) | ((p >> 3) & 1));
}
#else
#error "encoder_stream targets a Teensy 4.x or an ATmega328P board (Uno, Nano)"
#endif

static void on_edge() {
  uint8_t ab = read_ab();
  int8_t step = QDEC[(g_ab << 2) | ab];
  g_ab = ab;
  if (step == 2) {
    g_latched |= FLAG_QUAD_ERROR;
  } else if (step != 0) {
    if ((step > 0 && g_count == INT32_MAX) || (step < 0 && g_count == INT32_MIN)) {
      g_latched |= FLAG_OVERFLOW;
    } else {
      g_count += step;
    }
  }
}

#if defined(__IMXRT1062__) && PIN_INDEX >= 0
static void on_index() { g_latched |= FLAG_INDEX; }
#endif

// The fixed-rate sample: called from the timer interrupt every SAMPLE_PERIOD_US.
static void take_sample() {
  if (g_ready) g_overwritten = true;  // loop() did not send the previous sample: its number is skipped
  s_seq = g_seq;
  s_t_us = micros();
  s_count = g_count;
  s_flags = g_latched | g_sticky | (g_zero_ack ? FLAG_ZERO_ACK : 0);
  g_seq = g_seq + 1;  // uint32: wraps at 2^32
  g_ready = true;
}

#if defined(__IMXRT1062__)
static IntervalTimer g_timer;
static void start_timer() { g_timer.begin(take_sample, SAMPLE_PERIOD_US); g_timer.priority(64); }
#else
ISR(TIMER1_COMPA_vect) { take_sample(); }
static void start_timer() {
  noInterrupts();
  TCCR1A = 0;
  TCCR1B = _BV(WGM12) | _BV(CS11);  // CTC, clock / 8 = 2 MHz
  OCR1A = (uint16_t)(SAMPLE_PERIOD_US * 2UL - 1UL);
  TIMSK1 = _BV(OCIE1A);
  interrupts();
}
#endif

// CRC-8/SMBUS (polynomial 0x07, init 0) of the characters, each given odd parity in bit 7 first.
static uint8_t crc8(const char *p, size_t n) {
  uint8_t crc = 0;
  while (n--) {
    uint8_t c = (uint8_t)*p++;
    uint8_t par = c ^ (c >> 4);
    par ^= par >> 2;
    par ^= par >> 1;
    if (!(par & 1)) c ^= 0x80;  // even number of ones: flip bit 7 to make it odd
    crc ^= c;
    for (uint8_t i = 0; i < 8; i++) crc = (crc & 0x80) ? (uint8_t)((crc << 1) ^ 0x07) : (uint8_t)(crc << 1);
  }
  return crc;
}

static void handle_host() {
  static char cmd = 0;
  while (Serial.available() > 0) {
    int c = Serial.read();
    if (c == '\n') {
      if (cmd == 'Z') {
        noInterrupts();
        g_count = 0;
        g_latched = 0;
        g_sticky |= FLAG_ZEROED;
        g_zero_ack = true;  // set with the zero, so no sample taken before it carries the ack
        interrupts();
      }
      cmd = 0;
    } else {
      cmd = (cmd == 0) ? (char)c : (char)1;  // anything but exactly "Z\n" is ignored
    }
  }
}

void setup() {
  Serial.begin(BAUD);
  pinMode(PIN_A, INPUT_PULLUP);
  pinMode(PIN_B, INPUT_PULLUP);
  g_ab = read_ab();
  attachInterrupt(digitalPinToInterrupt(PIN_A), on_edge, CHANGE);
  attachInterrupt(digitalPinToInterrupt(PIN_B), on_edge, CHANGE);
#if defined(__IMXRT1062__) && PIN_INDEX >= 0
  pinMode(PIN_INDEX, INPUT_PULLUP);
  attachInterrupt(digitalPinToInterrupt(PIN_INDEX), on_index, RISING);
#endif
  start_timer();
}

void loop() {
  handle_host();
  if (!g_ready) return;
  noInterrupts();
  uint32_t seq = s_seq, t_us = s_t_us;
  int32_t count = s_count;
  uint8_t flags = s_flags;
  bool overwritten = g_overwritten;
  g_ready = false;
  g_overwritten = false;
  interrupts();

  if (g_dropped || overwritten) flags |= FLAG_TX_DROPPED;

  char line[72];
  int n;
#if WITH_TORQUE
  int raw = analogRead(PIN_TORQUE);
  if (raw <= 0 || raw >= 1023) flags |= FLAG_TORQUE_ERROR;  // saturated (10-bit ADC)
  n = snprintf(line, sizeof line, "$ENC,%lu,%lu,%ld,%u,%d", (unsigned long)seq, (unsigned long)t_us,
               (long)count, (unsigned)flags, raw);
#else
  n = snprintf(line, sizeof line, "$ENC,%lu,%lu,%ld,%u", (unsigned long)seq, (unsigned long)t_us, (long)count,
               (unsigned)flags);
#endif
  uint8_t crc = crc8(line + 1, (size_t)(n - 1));
  static const char HEX_DIGITS[] = "0123456789ABCDEF";
  line[n++] = '*';
  line[n++] = HEX_DIGITS[crc >> 4];
  line[n++] = HEX_DIGITS[crc & 0x0F];
  line[n++] = '\r';
  line[n++] = '\n';

  // Never block on a full buffer: drop the line (its sample number is then missing: the host sees a gap)
  // and say so in the next one.
  if (Serial.availableForWrite() >= n) {
    Serial.write((const uint8_t *)line, (size_t)n);
    g_dropped = false;
    if (flags & FLAG_ZERO_ACK) g_zero_ack = false;
  } else {
    g_dropped = true;
  }
}
