// Runs encoder_stream.ino on a PC (g++): stub I/O; main() drives the encoder edges, the timer and a zero.
// Build: g++ -std=gnu++17 -D__IMXRT1062__ [-DWITH_TORQUE=1] -I. host_main.cpp -o host_check (tests/test_encoder.py).
#include "Arduino.h"
#include <string>
static void (*timer_fn)() = nullptr;
static void (*edge_fn)() = nullptr;
static uint8_t pins[32];
static uint32_t now_us = 1000;
static std::string rx;
uint8_t digitalReadFast(uint8_t pin) { return pins[pin]; }
void pinMode(uint8_t, uint8_t) {}
int digitalPinToInterrupt(uint8_t pin) { return pin; }
void attachInterrupt(int irq, void (*fn)(void), int) { if (irq == 2) edge_fn = fn; }
uint32_t micros(void) { return now_us; }
int analogRead(uint8_t) { return 512; }
void noInterrupts(void) {}
void interrupts(void) {}
void usb_serial_class::begin(long) {}
int usb_serial_class::available(void) { return (int)rx.size(); }
int usb_serial_class::read(void) { int c = (unsigned char)rx[0]; rx.erase(0, 1); return c; }
int usb_serial_class::availableForWrite(void) { return 64; }
size_t usb_serial_class::write(const uint8_t *b, size_t n) { fwrite(b, 1, n, stdout); return n; }
usb_serial_class Serial;
bool IntervalTimer::begin(void (*fn)(), unsigned long) { timer_fn = fn; return true; }
void IntervalTimer::priority(uint8_t) {}
#include "../encoder_stream/encoder_stream.ino"
static const uint8_t GRAY[4] = {0, 1, 3, 2};  // AB states forward
int main() {
  setup();
  int pos = 0;
  for (int k = 0; k < 6; k++) {
    for (int e = 0; e < 5; e++) {  // 5 edges forward per sample
      pos++;
      uint8_t ab = GRAY[pos & 3];
      pins[PIN_A] = ab >> 1; pins[PIN_B] = ab & 1; edge_fn();
    }
    now_us += 2000; timer_fn(); loop();
  }
  pins[PIN_A] ^= 1; pins[PIN_B] ^= 1; edge_fn();  // both at once: an impossible transition
  now_us += 2000; timer_fn(); loop();
  rx = "Z\n"; loop();
  now_us += 2000; timer_fn(); loop();
  now_us += 2000; timer_fn(); timer_fn(); loop();  // a sample overwritten before it was sent
  return 0;
}
