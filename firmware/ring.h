/* A byte ring buffer safe between one interrupt handler and the main loop (single producer,
 * single consumer, no locks): the producer writes only `head`, the consumer only `tail`, each
 * index is one byte wide (one atomic load/store on every target, AVR included) and a byte is
 * stored before the index that publishes it. Capacity FW_RING_SIZE - 1 bytes.
 *
 * Use: the UART RX ISR calls fw_ring_put, the main loop fw_ring_get; the other way round for
 * TX. Header-only, C99. */
#ifndef FW_RING_H
#define FW_RING_H

#include <stdbool.h>
#include <stdint.h>

#define FW_RING_SIZE 256u   /* indices are uint8_t: exactly 256 slots */

typedef struct {
    volatile uint8_t head;          /* next slot to write (producer only) */
    volatile uint8_t tail;          /* next slot to read (consumer only) */
    volatile uint32_t dropped;      /* bytes the producer found no room for */
    uint8_t data[FW_RING_SIZE];
} fw_ring;

#if defined(__GNUC__)
#define FW_BARRIER() __asm__ __volatile__("" ::: "memory")
#else
#define FW_BARRIER() ((void)0)
#endif

static inline void fw_ring_init(fw_ring *r) {
    r->head = 0;
    r->tail = 0;
    r->dropped = 0;
}

/* producer side (e.g. an ISR); false if full (the byte is counted in `dropped`) */
static inline bool fw_ring_put(fw_ring *r, uint8_t b) {
    uint8_t h = r->head;
    uint8_t next = (uint8_t)(h + 1u);
    if (next == r->tail) {
        r->dropped++;
        return false;
    }
    r->data[h] = b;
    FW_BARRIER();                   /* the byte before the index that publishes it */
    r->head = next;
    return true;
}

/* consumer side; false if empty */
static inline bool fw_ring_get(fw_ring *r, uint8_t *b) {
    uint8_t t = r->tail;
    if (t == r->head) return false;
    FW_BARRIER();                   /* read the byte only after seeing the index */
    *b = r->data[t];
    FW_BARRIER();
    r->tail = (uint8_t)(t + 1u);
    return true;
}

static inline uint8_t fw_ring_count(const fw_ring *r) {
    return (uint8_t)(r->head - r->tail);
}

static inline uint8_t fw_ring_free(const fw_ring *r) {
    return (uint8_t)(FW_RING_SIZE - 1u - fw_ring_count(r));
}

#endif
