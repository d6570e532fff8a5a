/* SHA-256 (FIPS 180-4) and HMAC-SHA256 (RFC 2104): small, portable, no allocation.
 * Checked against Python's hashlib/hmac by tests/firmware/test_c_crypto.py. */
#ifndef FW_SHA256_H
#define FW_SHA256_H

#include <stddef.h>
#include <stdint.h>

#define FW_SHA256_SIZE 32u
#define FW_SHA256_BLOCK 64u

typedef struct {
    uint32_t h[8];
    uint32_t nblocks;      /* whole 64-byte blocks compressed so far */
    uint8_t buf[FW_SHA256_BLOCK];
    uint8_t nbuf;          /* bytes waiting in buf */
} fw_sha256_ctx;

void fw_sha256_init(fw_sha256_ctx *s);
void fw_sha256_update(fw_sha256_ctx *s, const uint8_t *p, size_t n);
void fw_sha256_final(fw_sha256_ctx *s, uint8_t out[FW_SHA256_SIZE]);
void fw_sha256(const uint8_t *p, size_t n, uint8_t out[FW_SHA256_SIZE]);

/* HMAC with the key's inner and outer states precomputed once (two compressions saved per
 * message, and the raw key need not stay in RAM). */
typedef struct {
    uint32_t inner[8];         /* chaining state after compressing key ^ ipad */
    uint32_t outer[8];         /* chaining state after compressing key ^ opad */
} fw_hmac_key;

void fw_hmac_init(fw_hmac_key *k, const uint8_t *key, size_t key_len);
/* start an HMAC: copy the inner state; feed it with fw_sha256_update; finish with fw_hmac_final */
void fw_hmac_start(const fw_hmac_key *k, fw_sha256_ctx *s);
void fw_hmac_final(const fw_hmac_key *k, fw_sha256_ctx *s, uint8_t out[FW_SHA256_SIZE]);
void fw_hmac(const uint8_t *key, size_t key_len, const uint8_t *p, size_t n,
             uint8_t out[FW_SHA256_SIZE]);

#endif
