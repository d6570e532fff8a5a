/* A byte ring buffer safe between one interrupt handler and the main loop (single producer,
 * single consumer, no locks): the producer writes only `head`, the consumer only `tail`, each
 * index is one byte wide (one atomic load/store on every target, AVR included) and a byte is
 * stored before the index that publishes it. Capacity FW_RING_SIZE - 1 bytes (256 slots by
 * default; a board short of RAM defines FW_RING_SIZE as 128 or 64 before including it).
 *
 * Use: the UART RX ISR calls fw_ring_put, the main loop fw_ring_get; the other way round for
 * TX. Header-only, C99. */
#ifndef FW_RING_H
#define FW_RING_H

#include <stdbool.h>
#include <stdint.h>

#ifndef FW_RING_SIZE
#define FW_RING_SIZE 256u   /* slots: a power of two, 2..256 (define it before including) */
#endif
#define FW_RING_MASK ((uint8_t)(FW_RING_SIZE - 1u))
#if (FW_RING_SIZE & (FW_RING_SIZE - 1u)) != 0 || FW_RING_SIZE > 256u || FW_RING_SIZE < 2u
#error "FW_RING_SIZE must be a power of two in 2..256"
#endif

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
    uint8_t next = (uint8_t)((h + 1u) & FW_RING_MASK);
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
    r->tail = (uint8_t)((t + 1u) & FW_RING_MASK);
    return true;
}

static inline uint16_t fw_ring_count(const fw_ring *r) {
    return (uint16_t)((uint8_t)(r->head - r->tail) & FW_RING_MASK);
}

static inline uint16_t fw_ring_free(const fw_ring *r) {
    return (uint16_t)(FW_RING_SIZE - 1u - fw_ring_count(r));
}

#endif
