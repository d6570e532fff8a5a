// The car's firmware on an Arduino Uno / Nano (ATmega328P, 16 MHz): the HAL of firmware/hal.h
// for the testbed car, around the portable core (fw.c, frame.c, sha256.c). See
// docs/firmware.md for wiring, provisioning, building and flashing.
//
// Pins
//   A0        floor sensor (phototransistor + resistor divider), 10-bit ADC, sampled at 30 Hz
//   A1        battery through a 1:2 divider (mV = counts * 10000 / 1023)
//   D0 / D1   radio (HC-12, XBee, ...) on the USART at 115200 8N1, own RX/TX interrupts
//   D2 (INT0) bumper switch to GND (internal pull-up), counted in its interrupt
//   D5 (PWM)  motor driver PWM (TB6612FNG PWMA)
//   D6        motor driver standby (TB6612FNG STBY): LOW = motor shorted/cut
//   D7, D8    motor direction (AIN1, AIN2)
//   D9 (OC1A) steering servo, 50 Hz from Timer 1 (1000..2000 us, 1500 straight)
//
// Interrupts touch only fw_ring buffers and volatile counters (no floating point, no core
// calls); everything else runs in loop() through fw_poll().

#include <Arduino.h>
#include <EEPROM.h>

extern "C" {
#include "fw.h"
#include "ring.h"
}

// --- calibration of this car (cm/s per PWM count, microseconds per 1/cm of curvature) ---
static const double SPEED_PER_PWM = 15.0 / 255.0;   // 255 PWM = 15 cm/s (measure yours)
static const double SERVO_US_PER_CURV = 7500.0;      // 1/15 cm^-1 -> 500 us off centre
static const int SERVO_CENTRE_US = 1500;

// --- EEPROM layout: key (32 bytes), boot counter (u32 LE), marker 0xA5 when provisioned ---
static const int EE_KEY = 0, EE_BOOTS = 32, EE_MARK = 36;

// #define PROVISION_KEY {0x00, 0x01, ...}   // flash once with the key, then without it

static fw_state fw;
static fw_ring rx, tx;
static volatile uint32_t bumps;

static void servo_us(int us) {                       // Timer 1: 0.5 us ticks, 20 ms period
    if (us < 1000) us = 1000;
    if (us > 2000) us = 2000;
    OCR1A = (uint16_t)(us * 2);
}

ISR(USART_RX_vect) { (void)fw_ring_put(&rx, UDR0); }
ISR(USART_UDRE_vect) {
    uint8_t b;
    if (fw_ring_get(&tx, &b)) UDR0 = b;
    else UCSR0B &= (uint8_t)~_BV(UDRIE0);         // nothing left: stop the TX interrupt
}
static void on_bump() { bumps++; }

static uint32_t h_millis(void *) { return millis(); }
static int32_t h_adc(void *, uint32_t) { return analogRead(A0); }
static void h_drive(void *, double speed, double curv) {
    double pwm = speed / SPEED_PER_PWM;
    if (pwm > 255.0) pwm = 255.0;
    if (pwm < -255.0) pwm = -255.0;
    digitalWrite(6, speed == 0.0 ? LOW : HIGH);    // the drive cut: acts at once
    digitalWrite(7, pwm >= 0.0 ? HIGH : LOW);
    digitalWrite(8, pwm >= 0.0 ? LOW : HIGH);
    analogWrite(5, (int)(pwm >= 0.0 ? pwm : -pwm));
    servo_us(SERVO_CENTRE_US + (int)(curv * SERVO_US_PER_CURV));
}
static void h_write(void *, const uint8_t *p, size_t n) {
    for (size_t i = 0; i < n; i++) {
        while (!fw_ring_put(&tx, p[i])) {            // full: let the ISR drain it
            UCSR0B |= _BV(UDRIE0);
        }
    }
    UCSR0B |= _BV(UDRIE0);
}
static size_t h_read(void *, uint8_t *p, size_t n) {
    size_t i = 0;
    while (i < n && fw_ring_get(&rx, &p[i])) i++;
    return i;
}
static uint32_t h_coll(void *) {
    noInterrupts();
    uint32_t n = bumps;                              // 32 bits: read with interrupts off
    interrupts();
    return n;
}
static bool h_contact(void *) { return digitalRead(2) == LOW; }
static int32_t h_batt(void *) { return (int32_t)analogRead(A1) * 10000L / 1023L; }
static bool h_sread(void *, uint8_t item, uint8_t *p, size_t n) {
    if (EEPROM.read(EE_MARK) != 0xA5) return false;
    int at = item == FW_STORE_KEY ? EE_KEY : EE_BOOTS;
    if ((item == FW_STORE_KEY && n != 32) || (item == FW_STORE_BOOT_COUNTER && n != 4))
        return false;
    for (size_t i = 0; i < n; i++) p[i] = EEPROM.read(at + (int)i);
    return true;
}
static void h_swrite(void *, uint8_t item, const uint8_t *p, size_t n) {
    if (item != FW_STORE_BOOT_COUNTER || n != 4) return;
    for (size_t i = 0; i < n; i++) EEPROM.update(EE_BOOTS + (int)i, p[i]);
}

static uint32_t random_boot_id() {        // ADC noise, timing and the boot counter, hashed
    uint8_t noise[64], h[32];
    for (int i = 0; i < 64; i++) noise[i] = (uint8_t)(analogRead(A0) ^ micros());
    fw_sha256(noise, sizeof noise, h);
    return (uint32_t)h[0] | ((uint32_t)h[1] << 8) | ((uint32_t)h[2] << 16) |
           ((uint32_t)h[3] << 24);
}

void setup() {
    static const fw_hal hal = {NULL, h_millis, h_adc, h_drive, h_write, h_read, h_coll,
                               h_contact, h_batt, h_sread, h_swrite, NULL};
    pinMode(5, OUTPUT);
    pinMode(6, OUTPUT);
    digitalWrite(6, LOW);                            // motor cut until the core says otherwise
    pinMode(7, OUTPUT);
    pinMode(8, OUTPUT);
    pinMode(2, INPUT_PULLUP);
    attachInterrupt(digitalPinToInterrupt(2), on_bump, FALLING);
    pinMode(9, OUTPUT);                              // fast PWM, TOP = ICR1, /8 prescaler
    TCCR1A = _BV(COM1A1) | _BV(WGM11);
    TCCR1B = _BV(WGM13) | _BV(WGM12) | _BV(CS11);
    ICR1 = 40000u;
    servo_us(SERVO_CENTRE_US);
#ifdef PROVISION_KEY
    static const uint8_t key[32] = PROVISION_KEY;
    for (int i = 0; i < 32; i++) EEPROM.update(EE_KEY + i, key[i]);
    for (int i = 0; i < 4; i++) EEPROM.update(EE_BOOTS + i, 0);
    EEPROM.update(EE_MARK, 0xA5);
#endif
    fw_ring_init(&rx);
    fw_ring_init(&tx);
    UBRR0 = 8;                                       // 115200 baud at 16 MHz (U2X0 = 0: 8)
    UCSR0A = 0;
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);              // 8N1
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
    fw_config cfg;
    fw_config_default(&cfg);                         // 30 Hz, 3 per batch, 0.5 s watchdog
    cfg.car_id = 1;
    cfg.max_speed = 15.0;                            // config/testbed.toml [car]
    cfg.max_curvature = 1.0 / 15.0;
    if (!fw_init(&fw, &cfg, &hal, random_boot_id(), millis())) {
        for (;;) {}                                  // bad configuration: never drive
    }
}

void loop() { fw_poll(&fw); }
