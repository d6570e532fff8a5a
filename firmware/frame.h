/* The wire format of docs/protocol.md (version 2): messages, CRC-32 with schema bytes, COBS,
 * HMAC-SHA256/8 signing bound to the car's boot, the encoder and the byte-at-a-time decoder.
 * No allocation; every buffer belongs to a struct the caller owns. */
#ifndef FW_FRAME_H
#define FW_FRAME_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "sha256.h"

#define FW_PROTOCOL_VERSION 2u
#define FW_HEADER_SIZE 4u
#define FW_CRC_SIZE 4u
#define FW_TS_SIZE 6u
#define FW_SIG_SIZE 8u
#define FW_TRAILER_SIZE (FW_TS_SIZE + FW_SIG_SIZE)
#define FW_MIN_BODY (FW_HEADER_SIZE + FW_CRC_SIZE)
#define FW_MAX_BODY 254u            /* a longer body is rejected */
#define FW_MAX_ENCODED 256u         /* a longer run without 0x00 is discarded */
#define FW_SIGNED_BIT 0x80u
#define FW_KEY_SIZE 32u
#define FW_MAX_SAMPLES 8u
#define FW_MAX_ADC 1023u
#define FW_MAX_PERIOD_US 10000000u
#define FW_MAX_CURVATURE_WIRE 30000  /* 0.3 /cm in 1e-5 /cm */
#define FW_MAX_SPEED_WIRE 10000      /* 100 cm/s in 0.01 cm/s */
#define FW_MAX_PAYLOAD 28u           /* Status; an 8-sample AdcBatch is 25 */
/* largest body this firmware sends: a signed Status (28-byte payload) */
#define FW_TX_BODY_MAX (FW_HEADER_SIZE + 28u + FW_TRAILER_SIZE + FW_CRC_SIZE)
/* its stream frame: 0x00 | COBS (one code byte per 254 and one more) | 0x00 */
#define FW_TX_FRAME_MAX (FW_TX_BODY_MAX + 1u + 2u)

enum fw_type {
    FW_HELLO = 0x01,
    FW_ADC_BATCH = 0x02,
    FW_COMMAND = 0x03,
    FW_STATUS = 0x04,
    FW_PING = 0x05,
    FW_PONG = 0x06,
    FW_ESTOP = 0x07
};
#define FW_TYPE_MAX 0x07u

/* Status.mode and Status.flags */
enum fw_mode { FW_IDLE = 0, FW_DRIVING = 1, FW_FAILSAFE = 2, FW_ESTOP_MODE = 3 };
#define FW_FLAG_COLLISION 0x01u
#define FW_FLAG_SIGNING 0x02u
#define FW_FLAG_WATCHDOG 0x04u
#define FW_FLAG_LOW_BATTERY 0x08u
#define FW_FLAG_ESTOP 0x10u
#define FW_FLAGS_MASK 0x1Fu

/* rejection causes (docs/protocol.md section 5) */
enum fw_reject {
    FW_OK = 0,
    FW_R_MALFORMED,
    FW_R_CRC,
    FW_R_UNSIGNED,
    FW_R_BAD_SIGNATURE,
    FW_R_REPLAYED,
    FW_R_STALE
};

typedef struct { uint8_t protocol_version; uint16_t car_id; uint32_t boot_id; } fw_hello;
typedef struct {
    uint32_t t0_ms;
    uint32_t period_us;
    uint8_t count;
    uint16_t samples[FW_MAX_SAMPLES];
} fw_adc_batch;
typedef struct {
    uint32_t session_id;
    uint32_t command_id;
    int16_t curvature;   /* 1e-5 /cm, + = left */
    int16_t speed;       /* 0.01 cm/s, - = reverse */
} fw_command;
typedef struct {
    uint8_t mode;
    uint8_t flags;
    uint16_t battery_mv;
    uint32_t frames_rx;
    uint32_t frames_rejected;
    uint32_t last_command_id;
    uint32_t uptime_ms;
    uint16_t collisions;
    uint32_t session_id;
    uint16_t commands_refused;
} fw_status;
typedef struct { uint32_t nonce; uint32_t t_ms; } fw_echo;      /* Ping and Pong */
typedef struct { uint32_t session_id; uint8_t engage; } fw_estop;

typedef struct {
    uint8_t type;        /* enum fw_type */
    union {
        fw_hello hello;
        fw_adc_batch adc;
        fw_command command;
        fw_status status;
        fw_echo echo;
        fw_estop estop;
    } u;
} fw_msg;

/* schema byte (CRC seed) of a type, 0 for an unknown type (no schema byte is 0) */
uint8_t fw_schema_byte(uint8_t type);
/* payload of m into out (>= FW_MAX_PAYLOAD bytes); its length, or 0 if a field is out of range */
size_t fw_pack(const fw_msg *m, uint8_t *out);
/* payload p[0..n) of type -> m; FW_OK or FW_R_MALFORMED (wrong length or field out of range) */
int fw_unpack(uint8_t type, const uint8_t *p, size_t n, fw_msg *m);

uint32_t fw_crc32_update(uint32_t crc, const uint8_t *p, size_t n);   /* zlib.crc32 */

/* COBS: encode n bytes into out (>= n + n / 254 + 1 bytes), returns the encoded length;
 * decode in place, returns the decoded length or (size_t)-1 if it is not valid COBS */
size_t fw_cobs_encode(const uint8_t *in, size_t n, uint8_t *out);
size_t fw_cobs_decode_in_place(uint8_t *p, size_t n);
#define FW_COBS_INVALID ((size_t)-1)

/* ------------------------------------------------------------------------- encoder */
typedef struct {
    uint16_t seq;          /* next sequence number */
    bool have_ts;
    uint64_t ts_base;      /* added to now_ms: boot_counter << 32 on the car */
    uint64_t ts_last;
    uint32_t binding;      /* boot id bound into signatures (Hello: always 0) */
} fw_encoder;

void fw_encoder_init(fw_encoder *e, uint64_t ts_base, uint32_t binding);
/* the body of m into out (>= FW_TX_BODY_MAX, or more for long AdcBatches: 4 + 25 + 14 + 4);
 * signed when key != NULL; returns its length, 0 if m cannot be encoded */
size_t fw_encode_body(fw_encoder *e, const fw_hmac_key *key, const fw_msg *m, uint32_t now_ms,
                      uint8_t *out);
/* the stream frame 0x00 | COBS(body) | 0x00 */
size_t fw_stream_frame(const uint8_t *body, size_t n, uint8_t *out);

/* ------------------------------------------------------------------------- decoder */
typedef struct {
    uint32_t frames;         /* valid frames */
    uint32_t crc_errors;
    uint32_t malformed;
    uint32_t unsigned_frames;
    uint32_t bad_signature;
    uint32_t replayed;
    uint32_t stale;
    uint32_t lost;
    uint32_t duplicated;
    uint32_t reordered;
    uint32_t restarts;
    uint16_t last_seq;
    bool have_seq;
    uint8_t last_reject;     /* enum fw_reject of the last rejected frame */
} fw_link_stats;

uint32_t fw_stats_rejected(const fw_link_stats *s);

typedef struct {
    fw_msg msg;
    uint16_t seq;
    bool is_signed;
    uint64_t timestamp;      /* signed frames only */
} fw_frame;

typedef struct {
    const fw_hmac_key *key;  /* NULL: accept signed frames without verifying them */
    uint32_t binding;        /* boot id the peer binds its signatures to */
    uint32_t max_age_ms;     /* stale limit; 0 = off */
    bool follow_hello;       /* rebind to each accepted Hello's new boot_id (ground side) */
    bool have_ts;
    uint64_t last_ts;
    int64_t offset;          /* smallest now - ts seen on accepted frames */
    bool have_boot;
    uint32_t peer_boot;
    bool discarding;         /* inside an overlong run: drop until the next 0x00 */
    uint16_t n;
    uint8_t buf[FW_MAX_ENCODED];
    fw_link_stats stats;
} fw_decoder;

void fw_decoder_init(fw_decoder *d, const fw_hmac_key *key, uint32_t binding,
                     uint32_t max_age_ms);
/* a new binding (the peer rebooted): also forgets the replay state */
void fw_decoder_rebind(fw_decoder *d, uint32_t binding);
/* one byte of a stream; returns true (and fills out) when it completed a valid frame */
bool fw_decode_byte(fw_decoder *d, uint8_t b, uint32_t now_ms, fw_frame *out);
/* one datagram (a frame body without COBS); true if it is a valid frame */
bool fw_decode_datagram(fw_decoder *d, const uint8_t *p, size_t n, uint32_t now_ms,
                        fw_frame *out);
/* check one frame body (modified in place by nothing); FW_OK and out filled, or the cause */
int fw_decode_body(fw_decoder *d, const uint8_t *body, size_t n, uint32_t now_ms,
                   fw_frame *out);

#endif
