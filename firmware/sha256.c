/* SHA-256 and HMAC-SHA256, see sha256.h. */
#include "sha256.h"

#include <string.h>

static const uint32_t K[64] = {
    0x428a2f98u, 0x71374491u, 0xb5c0fbcfu, 0xe9b5dba5u, 0x3956c25bu, 0x59f111f1u, 0x923f82a4u,
    0xab1c5ed5u, 0xd807aa98u, 0x12835b01u, 0x243185beu, 0x550c7dc3u, 0x72be5d74u, 0x80deb1feu,
    0x9bdc06a7u, 0xc19bf174u, 0xe49b69c1u, 0xefbe4786u, 0x0fc19dc6u, 0x240ca1ccu, 0x2de92c6fu,
    0x4a7484aau, 0x5cb0a9dcu, 0x76f988dau, 0x983e5152u, 0xa831c66du, 0xb00327c8u, 0xbf597fc7u,
    0xc6e00bf3u, 0xd5a79147u, 0x06ca6351u, 0x14292967u, 0x27b70a85u, 0x2e1b2138u, 0x4d2c6dfcu,
    0x53380d13u, 0x650a7354u, 0x766a0abbu, 0x81c2c92eu, 0x92722c85u, 0xa2bfe8a1u, 0xa81a664bu,
    0xc24b8b70u, 0xc76c51a3u, 0xd192e819u, 0xd6990624u, 0xf40e3585u, 0x106aa070u, 0x19a4c116u,
    0x1e376c08u, 0x2748774cu, 0x34b0bcb5u, 0x391c0cb3u, 0x4ed8aa4au, 0x5b9cca4fu, 0x682e6ff3u,
    0x748f82eeu, 0x78a5636fu, 0x84c87814u, 0x8cc70208u, 0x90befffau, 0xa4506cebu, 0xbef9a3f7u,
    0xc67178f2u};

static uint32_t rotr(uint32_t x, unsigned n) { return (x >> n) | (x << (32u - n)); }

static void compress(uint32_t h[8], const uint8_t *p) {
    uint32_t w[16];
    uint32_t a = h[0], b = h[1], c = h[2], d = h[3], e = h[4], f = h[5], g = h[6], k = h[7];
    unsigned i;
    for (i = 0; i < 64u; i++) {
        uint32_t t1, t2;
        if (i < 16u) {
            w[i] = ((uint32_t)p[4 * i] << 24) | ((uint32_t)p[4 * i + 1] << 16) |
                   ((uint32_t)p[4 * i + 2] << 8) | (uint32_t)p[4 * i + 3];
        } else {   /* message schedule in a 16-word window */
            uint32_t w15 = w[(i - 15u) & 15u], w2 = w[(i - 2u) & 15u];
            uint32_t s0 = rotr(w15, 7) ^ rotr(w15, 18) ^ (w15 >> 3);
            uint32_t s1 = rotr(w2, 17) ^ rotr(w2, 19) ^ (w2 >> 10);
            w[i & 15u] += s0 + w[(i - 7u) & 15u] + s1;
        }
        t1 = k + (rotr(e, 6) ^ rotr(e, 11) ^ rotr(e, 25)) + ((e & f) ^ (~e & g)) + K[i] +
             w[i & 15u];
        t2 = (rotr(a, 2) ^ rotr(a, 13) ^ rotr(a, 22)) + ((a & b) ^ (a & c) ^ (b & c));
        k = g; g = f; f = e; e = d + t1;
        d = c; c = b; b = a; a = t1 + t2;
    }
    h[0] += a; h[1] += b; h[2] += c; h[3] += d;
    h[4] += e; h[5] += f; h[6] += g; h[7] += k;
}

void fw_sha256_init(fw_sha256_ctx *s) {
    static const uint32_t H0[8] = {0x6a09e667u, 0xbb67ae85u, 0x3c6ef372u, 0xa54ff53au,
                                   0x510e527fu, 0x9b05688cu, 0x1f83d9abu, 0x5be0cd19u};
    memcpy(s->h, H0, sizeof H0);
    s->nblocks = 0;
    s->nbuf = 0;
}

void fw_sha256_update(fw_sha256_ctx *s, const uint8_t *p, size_t n) {
    while (n > 0) {
        size_t take = FW_SHA256_BLOCK - s->nbuf;
        if (take > n) take = n;
        memcpy(s->buf + s->nbuf, p, take);
        s->nbuf = (uint8_t)(s->nbuf + take);
        p += take;
        n -= take;
        if (s->nbuf == FW_SHA256_BLOCK) {
            compress(s->h, s->buf);
            s->nblocks++;
            s->nbuf = 0;
        }
    }
}

void fw_sha256_final(fw_sha256_ctx *s, uint8_t out[FW_SHA256_SIZE]) {
    /* message length in bits: 64 bits, the high part from the block count */
    uint32_t lo = (s->nblocks << 9) + ((uint32_t)s->nbuf << 3);
    uint32_t hi = s->nblocks >> 23;
    unsigned i;
    if (lo < (s->nblocks << 9)) hi++;
    s->buf[s->nbuf++] = 0x80;
    if (s->nbuf > 56u) {
        memset(s->buf + s->nbuf, 0, FW_SHA256_BLOCK - s->nbuf);
        compress(s->h, s->buf);
        s->nbuf = 0;
    }
    memset(s->buf + s->nbuf, 0, 56u - s->nbuf);
    for (i = 0; i < 4u; i++) {
        s->buf[56 + i] = (uint8_t)(hi >> (24 - 8 * i));
        s->buf[60 + i] = (uint8_t)(lo >> (24 - 8 * i));
    }
    compress(s->h, s->buf);
    for (i = 0; i < 8u; i++) {
        out[4 * i] = (uint8_t)(s->h[i] >> 24);
        out[4 * i + 1] = (uint8_t)(s->h[i] >> 16);
        out[4 * i + 2] = (uint8_t)(s->h[i] >> 8);
        out[4 * i + 3] = (uint8_t)s->h[i];
    }
}

void fw_sha256(const uint8_t *p, size_t n, uint8_t out[FW_SHA256_SIZE]) {
    fw_sha256_ctx s;
    fw_sha256_init(&s);
    fw_sha256_update(&s, p, n);
    fw_sha256_final(&s, out);
}

void fw_hmac_init(fw_hmac_key *k, const uint8_t *key, size_t key_len) {
    fw_sha256_ctx s;
    uint8_t pad[FW_SHA256_BLOCK];
    uint8_t kh[FW_SHA256_SIZE];
    unsigned i;
    if (key_len > FW_SHA256_BLOCK) {   /* a long key is hashed first (RFC 2104) */
        fw_sha256(key, key_len, kh);
        key = kh;
        key_len = FW_SHA256_SIZE;
    }
    memset(pad, 0, sizeof pad);
    if (key_len > 0) memcpy(pad, key, key_len);
    for (i = 0; i < FW_SHA256_BLOCK; i++) pad[i] ^= 0x36u;
    fw_sha256_init(&s);
    fw_sha256_update(&s, pad, FW_SHA256_BLOCK);
    memcpy(k->inner, s.h, sizeof k->inner);
    for (i = 0; i < FW_SHA256_BLOCK; i++) pad[i] ^= (uint8_t)(0x36u ^ 0x5cu);
    fw_sha256_init(&s);
    fw_sha256_update(&s, pad, FW_SHA256_BLOCK);
    memcpy(k->outer, s.h, sizeof k->outer);
    memset(pad, 0, sizeof pad);
    memset(&s, 0, sizeof s);
    memset(kh, 0, sizeof kh);
}

/* a context that has compressed one block and holds `h` as its chaining state */
static void resume(fw_sha256_ctx *s, const uint32_t h[8]) {
    memcpy(s->h, h, sizeof s->h);
    s->nblocks = 1;
    s->nbuf = 0;
}

void fw_hmac_start(const fw_hmac_key *k, fw_sha256_ctx *s) { resume(s, k->inner); }

void fw_hmac_final(const fw_hmac_key *k, fw_sha256_ctx *s, uint8_t out[FW_SHA256_SIZE]) {
    uint8_t ih[FW_SHA256_SIZE];
    fw_sha256_final(s, ih);
    resume(s, k->outer);
    fw_sha256_update(s, ih, FW_SHA256_SIZE);
    fw_sha256_final(s, out);
}

void fw_hmac(const uint8_t *key, size_t key_len, const uint8_t *p, size_t n,
             uint8_t out[FW_SHA256_SIZE]) {
    fw_hmac_key k;
    fw_sha256_ctx s;
    fw_hmac_init(&k, key, key_len);
    fw_hmac_start(&k, &s);
    fw_sha256_update(&s, p, n);
    fw_hmac_final(&k, &s, out);
}
