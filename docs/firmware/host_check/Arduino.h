// Stand-in for the Teensyduino core, for host_main.cpp only: enough to build encoder_stream.ino with g++.
#pragma once
#include <stdint.h>
#include <stddef.h>
#include <stdio.h>
#define INPUT_PULLUP 2
#define CHANGE 1
#define RISING 3
#define A0 14
uint8_t digitalReadFast(uint8_t pin);
void pinMode(uint8_t pin, uint8_t mode);
int digitalPinToInterrupt(uint8_t pin);
void attachInterrupt(int irq, void (*fn)(void), int mode);
uint32_t micros(void);
int analogRead(uint8_t pin);
void noInterrupts(void);
void interrupts(void);
struct usb_serial_class {
  void begin(long);
  int available(void);
  int read(void);
  int availableForWrite(void);
  size_t write(const uint8_t *buf, size_t n);
};
extern usb_serial_class Serial;
class IntervalTimer {
 public:
  bool begin(void (*fn)(), unsigned long us);
  void priority(uint8_t n);
};
