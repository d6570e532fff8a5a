/* Host test driver for the C core, built with -fsanitize=address,undefined by
 * tests/firmware (see docs/firmware.md). Commands (argv[1]):
 *
 *   crypto        stdin: lines "KEYHEX MSGHEX" (an empty field is "-");
 *                 stdout: "SHA256(msg) HMAC(key, msg)" in hex, one line each
 *   vec           stdin: lines of
 *                   E KEY BINDING SEQ TS TYPE FIELDS...  -> "BODYHEX STREAMHEX"
 *                   D KEY BINDING STREAMHEX             -> "OK TYPE SEQ TS FIELDS..." | "REJECT n"
 *                 (KEY: 64 hex digits or "-"; FIELDS in wire units, in payload order)
 *   fuzz N SEED   N random frames, each preceded by a corrupted copy, through the stream
 *                 decoder; prints counts and exits 1 if a corrupted frame was accepted or an
 *                 intact one lost
 *   ring N        N bytes through fw_ring from a producer thread (the "ISR") to a consumer
 *                 thread (the main loop), in order, none lost, none duplicated; exits 1 if not
 */
#define _POSIX_C_SOURCE 200809L
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../frame.h"
#include "../ring.h"
#include "../sha256.h"

static int hexval(int c) {
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

static long unhex(const char *s, uint8_t *out, size_t cap) {
    size_t n = 0;
    if (strcmp(s, "-") == 0) return 0;
    while (s[0] && s[1]) {
        int a = hexval(s[0]), b = hexval(s[1]);
        if (a < 0 || b < 0 || n >= cap) return -1;
        out[n++] = (uint8_t)(a * 16 + b);
        s += 2;
    }
    return s[0] ? -1 : (long)n;
}

static void puthex(const uint8_t *p, size_t n) {
    size_t i;
    for (i = 0; i < n; i++) printf("%02x", p[i]);
}

static int cmd_crypto(void) {
    static char line[8192];
    static uint8_t key[2048], msg[2048];
    while (fgets(line, sizeof line, stdin)) {
        char *k = strtok(line, " \n"), *m = strtok(NULL, " \n");
        long nk, nm;
        uint8_t h[32], mac[32];
        if (!k || !m) return 2;
        nk = unhex(k, key, sizeof key);
        nm = unhex(m, msg, sizeof msg);
        if (nk < 0 || nm < 0) return 2;
        fw_sha256(msg, (size_t)nm, h);
        fw_hmac(key, (size_t)nk, msg, (size_t)nm, mac);
        puthex(h, 32);
        putchar(' ');
        puthex(mac, 32);
        putchar('\n');
    }
    return 0;
}

static void print_fields(const fw_msg *m) {
    unsigned i;
    switch (m->type) {
    case FW_HELLO:
        printf(" %u %u %lu", m->u.hello.protocol_version, m->u.hello.car_id,
               (unsigned long)m->u.hello.boot_id);
        break;
    case FW_ADC_BATCH:
        printf(" %lu %lu %u", (unsigned long)m->u.adc.t0_ms, (unsigned long)m->u.adc.period_us,
               m->u.adc.count);
        for (i = 0; i < m->u.adc.count; i++) printf(" %u", m->u.adc.samples[i]);
        break;
    case FW_COMMAND:
        printf(" %lu %lu %d %d", (unsigned long)m->u.command.session_id,
               (unsigned long)m->u.command.command_id, m->u.command.curvature,
               m->u.command.speed);
        break;
    case FW_STATUS: {
        const fw_status *s = &m->u.status;
        printf(" %u %u %u %lu %lu %lu %lu %u %lu %u", s->mode, s->flags, s->battery_mv,
               (unsigned long)s->frames_rx, (unsigned long)s->frames_rejected,
               (unsigned long)s->last_command_id, (unsigned long)s->uptime_ms, s->collisions,
               (unsigned long)s->session_id, s->commands_refused);
        break;
    }
    case FW_PING:
    case FW_PONG:
        printf(" %lu %lu", (unsigned long)m->u.echo.nonce, (unsigned long)m->u.echo.t_ms);
        break;
    case FW_ESTOP:
        printf(" %lu %u", (unsigned long)m->u.estop.session_id, m->u.estop.engage);
        break;
    default:
        break;
    }
}

static int parse_fields(fw_msg *m, char **tok, int n) {
    long long v[20];
    int i;
    if (n > 20) return 0;
    for (i = 0; i < n; i++) v[i] = strtoll(tok[i], NULL, 10);
    switch (m->type) {
    case FW_HELLO:
        if (n != 3) return 0;
        m->u.hello.protocol_version = (uint8_t)v[0];
        m->u.hello.car_id = (uint16_t)v[1];
        m->u.hello.boot_id = (uint32_t)v[2];
        return 1;
    case FW_ADC_BATCH:
        if (n < 4 || n != 3 + (int)v[2] || v[2] > (long long)FW_MAX_SAMPLES) return 0;
        m->u.adc.t0_ms = (uint32_t)v[0];
        m->u.adc.period_us = (uint32_t)v[1];
        m->u.adc.count = (uint8_t)v[2];
        for (i = 0; i < (int)v[2]; i++) m->u.adc.samples[i] = (uint16_t)v[3 + i];
        return 1;
    case FW_COMMAND:
        if (n != 4) return 0;
        m->u.command.session_id = (uint32_t)v[0];
        m->u.command.command_id = (uint32_t)v[1];
        m->u.command.curvature = (int16_t)v[2];
        m->u.command.speed = (int16_t)v[3];
        return 1;
    case FW_STATUS:
        if (n != 10) return 0;
        m->u.status.mode = (uint8_t)v[0];
        m->u.status.flags = (uint8_t)v[1];
        m->u.status.battery_mv = (uint16_t)v[2];
        m->u.status.frames_rx = (uint32_t)v[3];
        m->u.status.frames_rejected = (uint32_t)v[4];
        m->u.status.last_command_id = (uint32_t)v[5];
        m->u.status.uptime_ms = (uint32_t)v[6];
        m->u.status.collisions = (uint16_t)v[7];
        m->u.status.session_id = (uint32_t)v[8];
        m->u.status.commands_refused = (uint16_t)v[9];
        return 1;
    case FW_PING:
    case FW_PONG:
        if (n != 2) return 0;
        m->u.echo.nonce = (uint32_t)v[0];
        m->u.echo.t_ms = (uint32_t)v[1];
        return 1;
    case FW_ESTOP:
        if (n != 2) return 0;
        m->u.estop.session_id = (uint32_t)v[0];
        m->u.estop.engage = (uint8_t)v[1];
        return 1;
    default:
        return 0;
    }
}

static int cmd_vec(void) {
    static char line[8192];
    while (fgets(line, sizeof line, stdin)) {
        char *tok[40];
        int n = 0;
        uint8_t keyraw[64];
        fw_hmac_key key;
        const fw_hmac_key *kp = NULL;
        long nk;
        char *t = strtok(line, " \n");
        while (t && n < 40) {
            tok[n++] = t;
            t = strtok(NULL, " \n");
        }
        if (n < 4) return 2;
        nk = unhex(tok[1], keyraw, sizeof keyraw);
        if (nk != 0 && nk != 32) return 2;
        if (nk == 32) {
            fw_hmac_init(&key, keyraw, 32);
            kp = &key;
        }
        if (tok[0][0] == 'E') {
            fw_encoder e;
            fw_msg m;
            uint8_t body[300], frame[320];
            unsigned long long ts = strtoull(tok[4], NULL, 10);
            size_t nb, nf;
            if (n < 6) return 2;
            fw_encoder_init(&e, 0, (uint32_t)strtoul(tok[2], NULL, 10));
            e.seq = (uint16_t)strtoul(tok[3], NULL, 10);
            m.type = (uint8_t)strtoul(tok[5], NULL, 10);
            if (!parse_fields(&m, tok + 6, n - 6)) return 2;
            nb = fw_encode_body(&e, kp, &m, (uint32_t)ts, body);  /* ts_base 0: now = ts */
            if (ts > 0xFFFFFFFFull) {  /* timestamps beyond 32 bits: via the base */
                fw_encoder_init(&e, ts, (uint32_t)strtoul(tok[2], NULL, 10));
                e.seq = (uint16_t)strtoul(tok[3], NULL, 10);
                nb = fw_encode_body(&e, kp, &m, 0, body);
            }
            if (nb == 0) {
                printf("INVALID\n");
                continue;
            }
            nf = fw_stream_frame(body, nb, frame);
            puthex(body, nb);
            putchar(' ');
            puthex(frame, nf);
            putchar('\n');
        } else {
            fw_decoder d;
            fw_frame f;
            uint8_t raw[600];
            long nr = unhex(tok[3], raw, sizeof raw);
            long i;
            int got = 0;
            if (nr < 0) return 2;
            fw_decoder_init(&d, kp, (uint32_t)strtoul(tok[2], NULL, 10), 0);
            for (i = 0; i < nr; i++) {
                if (fw_decode_byte(&d, raw[i], 0, &f)) {
                    printf("OK %u %u %llu", f.msg.type, f.seq, (unsigned long long)f.timestamp);
                    print_fields(&f.msg);
                    putchar('\n');
                    got = 1;
                }
            }
            if (!got) printf("REJECT %u\n", d.stats.last_reject);
        }
    }
    return 0;
}

/* ------------------------------------------------------------------------------ fuzz */
static uint64_t rng_state = 88172645463325252ull;
static uint32_t rnd(void) {
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 7;
    rng_state ^= rng_state << 17;
    return (uint32_t)(rng_state >> 16);
}
static uint32_t below(uint32_t n) { return rnd() % n; }

static void random_msg(fw_msg *m) {
    unsigned i;
    memset(m, 0, sizeof *m);
    m->type = (uint8_t)(1 + below(7));
    switch (m->type) {
    case FW_HELLO:
        m->u.hello.protocol_version = (uint8_t)(1 + below(255));
        m->u.hello.car_id = (uint16_t)rnd();
        m->u.hello.boot_id = rnd() ^ (rnd() << 16);
        break;
    case FW_ADC_BATCH:
        m->u.adc.t0_ms = rnd() ^ (rnd() << 16);
        m->u.adc.period_us = 1 + below(FW_MAX_PERIOD_US);
        m->u.adc.count = (uint8_t)(1 + below(FW_MAX_SAMPLES));
        for (i = 0; i < m->u.adc.count; i++)
            m->u.adc.samples[i] = (uint16_t)(below(8) == 0 ? 0 : below(1024));
        break;
    case FW_COMMAND:
        m->u.command.session_id = 1 + below(0xFFFFFFFEu);
        m->u.command.command_id = below(8) == 0 ? 0 : rnd() ^ (rnd() << 16);
        m->u.command.curvature = (int16_t)((int32_t)below(60001) - 30000);
        m->u.command.speed = (int16_t)((int32_t)below(20001) - 10000);
        break;
    case FW_STATUS:
        m->u.status.mode = (uint8_t)below(4);
        m->u.status.flags = (uint8_t)below(32);
        m->u.status.battery_mv = (uint16_t)rnd();
        m->u.status.frames_rx = rnd();
        m->u.status.frames_rejected = below(4) == 0 ? 0 : rnd();
        m->u.status.last_command_id = rnd();
        m->u.status.uptime_ms = rnd();
        m->u.status.collisions = (uint16_t)below(3);
        m->u.status.session_id = below(3) == 0 ? 0 : rnd();
        m->u.status.commands_refused = (uint16_t)below(3);
        break;
    case FW_PING:
    case FW_PONG:
        m->u.echo.nonce = rnd() ^ (rnd() << 16);
        m->u.echo.t_ms = below(4) == 0 ? 0 : rnd();
        break;
    default:
        m->u.estop.session_id = 1 + below(0xFFFFFFFEu);
        m->u.estop.engage = (uint8_t)below(2);
        break;
    }
}

/* a corrupted copy of stream frame f (n bytes: 00 | COBS | 00) into out; its length. The
 * change always reaches the COBS bytes or a delimiter's value: deleting a delimiter alone
 * would leave an intact frame (the neighbour's 0x00 delimits it), which must be accepted. */
static size_t corrupt(const uint8_t *f, size_t n, uint8_t *out, size_t cap) {
    size_t m = n, i, k, inner = n - 2;           /* COBS bytes at 1..n-2 */
    memcpy(out, f, n);
    switch (below(6)) {
    case 0:   /* flip 1..3 bits anywhere (a delimiter included) */
        for (k = 1 + below(3); k > 0; k--) out[below((uint32_t)m)] ^= (uint8_t)(1u << below(8));
        break;
    case 1:   /* replace a byte anywhere */
        i = below((uint32_t)m);
        out[i] = (uint8_t)(out[i] + 1 + below(255));
        break;
    case 2:   /* insert a byte between two COBS bytes (a 0x00 next to a delimiter would
               * only add an empty run) */
        if (m + 1 > cap) break;
        i = 2 + below((uint32_t)inner - 1);
        memmove(out + i + 1, out + i, m - i);
        out[i] = (uint8_t)rnd();
        m++;
        break;
    case 3:   /* delete a COBS byte */
        i = 1 + below((uint32_t)inner);
        memmove(out + i, out + i + 1, m - i - 1);
        m--;
        break;
    case 4:   /* cut inside the COBS run (the rest never arrives) */
        m = 1 + below((uint32_t)inner);
        break;
    default:  /* a burst of 2..8 random bytes inside the COBS run */
        k = 2 + below(7);
        i = 1 + below((uint32_t)inner);
        for (; k > 0 && i < n - 1; k--, i++) out[i] = (uint8_t)rnd();
        break;
    }
    if (m == n && memcmp(out, f, n) == 0) out[1 + below((uint32_t)inner)] ^= 0x01;
    return m;
}

static int cmd_fuzz(unsigned long total, unsigned long seed) {
    static const uint8_t KEY[32] = {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15,
                                    16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29,
                                    30, 31};
    fw_hmac_key key;
    fw_encoder e;
    fw_decoder d;
    unsigned long i, lost = 0, accepted_bad = 0, wrong = 0, corrupted = 0, intact = 0;
    uint32_t now = 1000;
    bool sign = false;
    rng_state ^= (uint64_t)seed * 0x9E3779B97F4A7C15ull;
    fw_hmac_init(&key, KEY, sizeof KEY);
    for (i = 0; i < total; i++) {
        uint8_t body[FW_MAX_BODY + 8], frame[FW_MAX_BODY + 16], bad[FW_MAX_BODY + 16];
        uint8_t pa[FW_MAX_PAYLOAD + 8], pb[FW_MAX_PAYLOAD + 8];
        fw_msg m;
        fw_frame f;
        size_t nb, nf, nbad, j;
        int got = 0;
        if (i % 50000u == 0) {  /* alternate signed and unsigned links */
            sign = (i / 50000u) % 2u == 1u;
            fw_encoder_init(&e, 1700000000000ull, 0x1234abcdu);
            fw_decoder_init(&d, sign ? &key : NULL, 0x1234abcdu, 2000);
        }
        random_msg(&m);
        now += below(40);
        nb = fw_encode_body(&e, sign ? &key : NULL, &m, now, body);
        if (nb == 0) return 3;
        nf = fw_stream_frame(body, nb, frame);
        nbad = corrupt(frame, nf, bad, sizeof bad);
        corrupted++;
        for (j = 0; j < nbad; j++)
            if (fw_decode_byte(&d, bad[j], now, &f)) accepted_bad++;
        intact++;
        for (j = 0; j < nf; j++) {
            if (fw_decode_byte(&d, frame[j], now, &f)) {
                got++;
                if (fw_pack(&f.msg, pa) != fw_pack(&m, pb) || f.msg.type != m.type ||
                    memcmp(pa, pb, fw_pack(&m, pb)) != 0)
                    wrong++;
            }
        }
        if (got == 0) lost++;
        if (got > 1) accepted_bad += (unsigned long)(got - 1);
    }
    printf("frames %lu corrupted %lu intact %lu accepted_corrupted %lu lost %lu wrong %lu "
           "rejected %lu valid %lu\n",
           total, corrupted, intact, accepted_bad, lost, wrong,
           (unsigned long)fw_stats_rejected(&d.stats), (unsigned long)d.stats.frames);
    return accepted_bad == 0 && lost == 0 && wrong == 0 ? 0 : 1;
}

/* ------------------------------------------------------------------------------ ring */
static fw_ring ring;
static unsigned long ring_n;

static void *producer(void *arg) {
    unsigned long i;
    (void)arg;
    for (i = 0; i < ring_n;) {
        if (fw_ring_put(&ring, (uint8_t)(i * 7u + (i >> 8)))) i++;
    }
    return NULL;
}

static int cmd_ring(unsigned long n) {
    pthread_t t;
    unsigned long i = 0, bad = 0;
    uint8_t b;
    fw_ring_init(&ring);
    ring_n = n;
    if (fw_ring_free(&ring) != FW_RING_SIZE - 1u) return 1;
    if (pthread_create(&t, NULL, producer, NULL) != 0) return 2;
    while (i < n) {
        if (fw_ring_get(&ring, &b)) {
            if (b != (uint8_t)(i * 7u + (i >> 8))) bad++;
            i++;
        }
    }
    pthread_join(t, NULL);
    printf("ring bytes %lu out_of_order %lu left %u dropped %lu\n", i, bad,
           fw_ring_count(&ring), (unsigned long)ring.dropped);
    return bad == 0 && fw_ring_count(&ring) == 0 ? 0 : 1;
}

int main(int argc, char **argv) {
    if (argc >= 2 && strcmp(argv[1], "crypto") == 0) return cmd_crypto();
    if (argc >= 2 && strcmp(argv[1], "vec") == 0) return cmd_vec();
    if (argc >= 4 && strcmp(argv[1], "fuzz") == 0)
        return cmd_fuzz(strtoul(argv[2], NULL, 10), strtoul(argv[3], NULL, 10));
    if (argc >= 3 && strcmp(argv[1], "ring") == 0) return cmd_ring(strtoul(argv[2], NULL, 10));
    fprintf(stderr, "usage: fwtest crypto | vec | fuzz N SEED | ring N\n");
    return 2;
}
