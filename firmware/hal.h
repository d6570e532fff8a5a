/* The hardware abstraction the firmware core reaches the car through (docs/firmware.md).
 *
 * A port fills one fw_hal with its functions and passes it to fw_init; ctx is handed back to
 * every call. All calls come from the main loop (fw_poll / fw_tick / fw_receive), never from
 * an interrupt. Times are the board's millisecond clock (u32, wraps after 49.7 days; the core
 * only ever subtracts two of them). */
#ifndef FW_HAL_H
#define FW_HAL_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

/* items of persistent storage (EEPROM, flash page, a file on the host) */
enum fw_store_item {
    FW_STORE_KEY = 1,           /* 32 bytes: the signing key; absent = signing off */
    FW_STORE_BOOT_COUNTER = 2   /* 4 bytes, u32 LE: boots so far (signing timestamps) */
};

/* trace events for the emulator's truth log (NULL on a car) */
enum fw_trace_kind {
    FW_TRACE_EXECUTED = 1,      /* a = command id, b = session, c, d = curvature, speed (wire,
                                 * as u16); the clamped setpoint is the one just set */
    FW_TRACE_MODE = 2,          /* a = new mode, b = enum fw_why, c = command id or session */
    FW_TRACE_REFUSED = 3        /* a = session, b = owner, c = command id, d = 1 a Command,
                                 * 0 an Estop release */
};
enum fw_why {
    FW_WHY_COMMAND = 1,         /* "command <id>" */
    FW_WHY_WATCHDOG = 2,        /* "watchdog" */
    FW_WHY_ESTOP = 4,           /* "estop engage (session 0x........)" */
    FW_WHY_RELEASE = 5          /* "estop release (session 0x........)" */
};

typedef struct fw_hal {
    void *ctx;
    /* the board's millisecond clock (used by fw_poll only; the emulator passes time in) */
    uint32_t (*millis)(void *ctx);
    /* one 10-bit ADC reading of the floor sensor for the sample due at t_ms; values outside
     * 0..1023 are clamped by the core */
    int32_t (*adc_read)(void *ctx, uint32_t t_ms);
    /* steering and throttle together (so they never disagree): speed in cm/s (+ forward),
     * curvature in 1/cm (+ left), both already within the car's limits */
    void (*set_drive)(void *ctx, double speed_cm_s, double curvature_per_cm);
    /* queue n bytes for the radio: one whole frame per call (stream: 0x00 | COBS | 0x00;
     * datagram links: one body); must not block for long (a TX ring drained by an ISR) */
    void (*uart_write)(void *ctx, const uint8_t *p, size_t n);
    /* take up to n received bytes (from the RX ring the UART ISR fills); returns how many */
    size_t (*uart_read)(void *ctx, uint8_t *p, size_t n);
    /* the collision switch: count since power-up, and pressed now */
    uint32_t (*collision_count)(void *ctx);
    bool (*in_contact)(void *ctx);
    /* battery voltage in mV (clamped to 0..65535 by the core) */
    int32_t (*battery_mv)(void *ctx);
    /* persistent storage: read n bytes of an item into p (false: never written), write them */
    bool (*storage_read)(void *ctx, uint8_t item, uint8_t *p, size_t n);
    void (*storage_write)(void *ctx, uint8_t item, const uint8_t *p, size_t n);
    /* optional (may be NULL): what the core did, for a truth log */
    void (*trace)(void *ctx, uint8_t kind, uint32_t t_ms, uint32_t a, uint32_t b, uint32_t c,
                  uint32_t d);
} fw_hal;

#endif
