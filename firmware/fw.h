/* The car's firmware core (docs/firmware.md): events in (radio bytes, the ms timer), frames out
 * through the HAL. All state lives in one fw_state the caller owns; no allocation, no libc
 * beyond <string.h>, no floating point outside the command clamp in the main loop. */
#ifndef FW_FW_H
#define FW_FW_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "frame.h"
#include "hal.h"

#define FW_LEASE_MS 2000u
#define FW_LOW_BATTERY_MV 3500
#define FW_MAX_BATCH 3u
#define FW_MAX_AGE_MS 2000u

typedef struct {
    uint16_t car_id;
    uint8_t batch_size;          /* ADC samples per AdcBatch, 1..3 */
    uint16_t status_period_ms;   /* 1..500 (Status at >= 2 Hz) */
    uint16_t watchdog_ms;        /* > 0 */
    uint16_t hello_period_ms;    /* > 0 */
    uint16_t lease_ms;           /* session lease, > 0 (2000) */
    uint32_t adc_rate_mhz;       /* sample rate in mHz (30000 = 30 Hz), 1..1000000 */
    uint32_t period_us;          /* AdcBatch.period_us, round(1e6 / rate) */
    double max_speed;            /* cm/s */
    double max_curvature;        /* 1/cm = 1 / minimum turning radius */
    bool datagram;               /* one frame per datagram (Zenoh) instead of a COBS stream */
} fw_config;

typedef struct {
    fw_config cfg;
    fw_hal hal;
    uint32_t boot_id;
    uint32_t boot_ms;            /* HAL time at boot; car time = now - boot_ms */
    bool signing;
    fw_hmac_key key;
    fw_encoder enc;
    fw_decoder dec;
    bool booted;
    bool contact;                /* a valid frame from the ground arrived */
    uint8_t mode;                /* enum fw_mode */
    bool estop;                  /* the emergency stop latch */
    bool tripped;                /* the watchdog tripped (WATCHDOG flag until a new setpoint) */
    bool fresh_next;             /* the owner's next command is fresh whatever its id */
    uint32_t last_command_id;
    uint32_t last_cmd_ms;        /* last accepted command (watchdog) */
    uint32_t owner;              /* session that owns the car, 0 = none */
    uint32_t owner_ms;           /* the owner's last accepted command (lease) */
    uint16_t refused;            /* commands refused (another session owned the car) */
    uint32_t next_hello;
    uint32_t next_status;
    uint32_t collisions_seen;
    /* the ADC sampler: sample k at boot_ms + ceil(k * 1e6 / rate_mhz) */
    uint32_t k;
    uint32_t k_q;                /* floor(k * 1e6 / rate_mhz) */
    uint32_t k_r;                /* k * 1e6 mod rate_mhz */
    uint8_t nbatch;
    uint32_t batch_t0;
    uint16_t batch[FW_MAX_BATCH];
    double speed;                /* drive setpoint now, cm/s */
    double curvature;            /* 1/cm */
} fw_state;

/* the defaults of docs/emulator.md (30 Hz, 3 samples per batch, Status at 5 Hz, 0.5 s
 * watchdog, Hello every second until contact, 15 cm/s, 15 cm minimum turning radius) */
void fw_config_default(fw_config *c);
/* false if cfg is out of range. Reads the key and the boot counter from storage (and writes
 * the counter + 1). The core boots (Hello, Status, drive 0) at its first fw_tick/fw_receive. */
bool fw_init(fw_state *fw, const fw_config *cfg, const fw_hal *hal, uint32_t boot_id,
             uint32_t boot_ms);
/* radio bytes that arrived at now_ms: a chunk of the stream, or one datagram */
void fw_receive(fw_state *fw, const uint8_t *p, size_t n, uint32_t now_ms);
/* the timer: everything due at now_ms (call it at least at fw_next_deadline) */
void fw_tick(fw_state *fw, uint32_t now_ms);
/* the next ms at which fw_tick has something to do (absent new radio bytes) */
uint32_t fw_next_deadline(const fw_state *fw);
/* the main loop of a car: now = hal.millis(), drain hal.uart_read, fw_tick */
void fw_poll(fw_state *fw);
/* the Status the car would send now */
void fw_status_now(fw_state *fw, uint32_t now_ms, fw_status *st);

#endif
