/* A stub board for the cross-compiles (make firmware-cross): the whole core with signing, a
 * HAL whose functions touch nothing but RAM, and the ISR-side ring buffers. It shows the
 * shape of a port (see examples/arduino for a real one) and gives `size` the firmware's
 * flash and RAM. */
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include "../fw.h"
#define FW_RING_SIZE 128u     /* 127 bytes each way: a signed Status is 53 */
#include "../ring.h"

static fw_state fw;            /* all of the firmware's state */
static fw_ring rx, tx;         /* UART rings: ISR <-> main loop */
static volatile uint32_t ms;   /* advanced by the timer ISR */
static volatile uint16_t adc_last;
static uint8_t eeprom[40];     /* key (32) + boot counter (4) + marker */
static volatile double drive_speed, drive_curv;

/* interrupt handlers of a real board: no floating point, no core calls, ring buffers only */
void stub_timer_isr(void) { ms++; }
void stub_adc_isr(uint16_t v) { adc_last = v; }
void stub_uart_rx_isr(uint8_t b) { (void)fw_ring_put(&rx, b); }
bool stub_uart_tx_isr(uint8_t *b) { return fw_ring_get(&tx, b); }

static uint32_t h_millis(void *ctx) { (void)ctx; return ms; }
static int32_t h_adc(void *ctx, uint32_t t) { (void)ctx; (void)t; return adc_last; }
static void h_drive(void *ctx, double speed, double curv) {
    (void)ctx;
    drive_speed = speed;
    drive_curv = curv;
}
static void h_write(void *ctx, const uint8_t *p, size_t n) {
    size_t i;
    (void)ctx;
    for (i = 0; i < n; i++) (void)fw_ring_put(&tx, p[i]);
}
static size_t h_read(void *ctx, uint8_t *p, size_t n) {
    size_t i = 0;
    (void)ctx;
    while (i < n && fw_ring_get(&rx, &p[i])) i++;
    return i;
}
static uint32_t h_coll(void *ctx) { (void)ctx; return 0; }
static bool h_contact(void *ctx) { (void)ctx; return false; }
static int32_t h_batt(void *ctx) { (void)ctx; return 3900; }
static bool h_sread(void *ctx, uint8_t item, uint8_t *p, size_t n) {
    (void)ctx;
    if (eeprom[39] != 0xA5u) return false;
    if (item == FW_STORE_KEY && n == 32u) memcpy(p, eeprom, 32);
    else if (item == FW_STORE_BOOT_COUNTER && n == 4u) memcpy(p, eeprom + 32, 4);
    else return false;
    return true;
}
static void h_swrite(void *ctx, uint8_t item, const uint8_t *p, size_t n) {
    (void)ctx;
    if (item == FW_STORE_BOOT_COUNTER && n == 4u) memcpy(eeprom + 32, p, 4);
}

int main(void) {
    static const fw_hal hal = {NULL, h_millis, h_adc, h_drive, h_write, h_read, h_coll,
                               h_contact, h_batt, h_sread, h_swrite, NULL};
    fw_config cfg;
    fw_config_default(&cfg);
    fw_ring_init(&rx);
    fw_ring_init(&tx);
    eeprom[39] = 0xA5u;
    if (!fw_init(&fw, &cfg, &hal, 0x1234abcdu ^ adc_last, ms)) return 1;
    for (;;) fw_poll(&fw);
}
