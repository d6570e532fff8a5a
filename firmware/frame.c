/* The wire format, see frame.h and docs/protocol.md. */
#include "frame.h"

#include <string.h>

/* ----------------------------------------------------------------- schema bytes, CRC */
/* low byte of zlib.crc32(schema text); tests/firmware checks them against protocol/ */
static const uint8_t SCHEMA[FW_TYPE_MAX + 1u] = {
    0x00,  /* no type 0 */
    0x75,  /* Hello u8:protocol_version u16:car_id u32:boot_id */
    0xc6,  /* AdcBatch u32:t0_ms u32:period_us u8:count u16[count]:samples */
    0xf0,  /* Command u32:session_id u32:command_id i16:curvature_1e-5_per_cm i16:speed_0.01_cm_s */
    0x85,  /* Status ... u16:collisions u32:session_id u16:commands_refused */
    0xfe,  /* Ping u32:nonce u32:t_ms */
    0x7e,  /* Pong u32:nonce u32:t_ms */
    0xbf   /* Estop u32:session_id u8:engage */
};

uint8_t fw_schema_byte(uint8_t type) { return type <= FW_TYPE_MAX ? SCHEMA[type] : 0u; }

uint32_t fw_crc32_update(uint32_t crc, const uint8_t *p, size_t n) {
    crc = ~crc;
    while (n--) {
        unsigned k;
        crc ^= *p++;
        for (k = 0; k < 8u; k++) crc = (crc >> 1) ^ (0xEDB88320u & (0u - (crc & 1u)));
    }
    return ~crc;
}

/* ------------------------------------------------------------------ little-endian */
static void put16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static void put32(uint8_t *p, uint32_t v) {
    put16(p, (uint16_t)v);
    put16(p + 2, (uint16_t)(v >> 16));
}
static uint16_t get16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }
static uint32_t get32(const uint8_t *p) { return get16(p) | ((uint32_t)get16(p + 2) << 16); }
static int16_t geti16(const uint8_t *p) {
    uint16_t u = get16(p);
    return u >= 0x8000u ? (int16_t)(-(int32_t)(0x10000uL - u)) : (int16_t)u;
}

/* ---------------------------------------------------------------------- pack/unpack */
static bool wire_ok(int16_t k, int16_t v) {
    return k >= -FW_MAX_CURVATURE_WIRE && k <= FW_MAX_CURVATURE_WIRE &&
           v >= -FW_MAX_SPEED_WIRE && v <= FW_MAX_SPEED_WIRE;
}

size_t fw_pack(const fw_msg *m, uint8_t *o) {
    unsigned i;
    switch (m->type) {
    case FW_HELLO:
        if (m->u.hello.protocol_version == 0) return 0;
        o[0] = m->u.hello.protocol_version;
        put16(o + 1, m->u.hello.car_id);
        put32(o + 3, m->u.hello.boot_id);
        return 7;
    case FW_ADC_BATCH: {
        const fw_adc_batch *a = &m->u.adc;
        if (a->period_us < 1u || a->period_us > FW_MAX_PERIOD_US) return 0;
        if (a->count < 1u || a->count > FW_MAX_SAMPLES) return 0;
        put32(o, a->t0_ms);
        put32(o + 4, a->period_us);
        o[8] = a->count;
        for (i = 0; i < a->count; i++) {
            if (a->samples[i] > FW_MAX_ADC) return 0;
            put16(o + 9 + 2 * i, a->samples[i]);
        }
        return 9u + 2u * a->count;
    }
    case FW_COMMAND: {
        const fw_command *c = &m->u.command;
        if (c->session_id == 0 || !wire_ok(c->curvature, c->speed)) return 0;
        put32(o, c->session_id);
        put32(o + 4, c->command_id);
        put16(o + 8, (uint16_t)c->curvature);
        put16(o + 10, (uint16_t)c->speed);
        return 12;
    }
    case FW_STATUS: {
        const fw_status *s = &m->u.status;
        if (s->mode > FW_ESTOP_MODE || (s->flags & ~FW_FLAGS_MASK) != 0) return 0;
        o[0] = s->mode;
        o[1] = s->flags;
        put16(o + 2, s->battery_mv);
        put32(o + 4, s->frames_rx);
        put32(o + 8, s->frames_rejected);
        put32(o + 12, s->last_command_id);
        put32(o + 16, s->uptime_ms);
        put16(o + 20, s->collisions);
        put32(o + 22, s->session_id);
        put16(o + 26, s->commands_refused);
        return 28;
    }
    case FW_PING:
    case FW_PONG:
        put32(o, m->u.echo.nonce);
        put32(o + 4, m->u.echo.t_ms);
        return 8;
    case FW_ESTOP:
        if (m->u.estop.session_id == 0 || m->u.estop.engage > 1u) return 0;
        put32(o, m->u.estop.session_id);
        o[4] = m->u.estop.engage;
        return 5;
    default:
        return 0;
    }
}

/* the payload lengths a type allows (checked before any field) */
static bool size_ok(uint8_t type, size_t n) {
    switch (type) {
    case FW_HELLO: return n == 7u;
    case FW_ADC_BATCH: return n >= 11u && n <= 9u + 2u * FW_MAX_SAMPLES && (n - 9u) % 2u == 0u;
    case FW_COMMAND: return n == 12u;
    case FW_STATUS: return n == 28u;
    case FW_PING:
    case FW_PONG: return n == 8u;
    case FW_ESTOP: return n == 5u;
    default: return false;
    }
}

int fw_unpack(uint8_t type, const uint8_t *p, size_t n, fw_msg *m) {
    unsigned i;
    if (!size_ok(type, n)) return FW_R_MALFORMED;
    m->type = type;
    switch (type) {
    case FW_HELLO:
        m->u.hello.protocol_version = p[0];
        m->u.hello.car_id = get16(p + 1);
        m->u.hello.boot_id = get32(p + 3);
        return p[0] == 0 ? FW_R_MALFORMED : FW_OK;
    case FW_ADC_BATCH: {
        fw_adc_batch *a = &m->u.adc;
        a->t0_ms = get32(p);
        a->period_us = get32(p + 4);
        a->count = p[8];
        if (n != 9u + 2u * (size_t)a->count) return FW_R_MALFORMED;
        if (a->period_us < 1u || a->period_us > FW_MAX_PERIOD_US) return FW_R_MALFORMED;
        if (a->count < 1u || a->count > FW_MAX_SAMPLES) return FW_R_MALFORMED;
        for (i = 0; i < a->count; i++) {
            a->samples[i] = get16(p + 9 + 2 * i);
            if (a->samples[i] > FW_MAX_ADC) return FW_R_MALFORMED;
        }
        return FW_OK;
    }
    case FW_COMMAND: {
        fw_command *c = &m->u.command;
        c->session_id = get32(p);
        c->command_id = get32(p + 4);
        c->curvature = geti16(p + 8);
        c->speed = geti16(p + 10);
        return c->session_id != 0 && wire_ok(c->curvature, c->speed) ? FW_OK : FW_R_MALFORMED;
    }
    case FW_STATUS: {
        fw_status *s = &m->u.status;
        s->mode = p[0];
        s->flags = p[1];
        s->battery_mv = get16(p + 2);
        s->frames_rx = get32(p + 4);
        s->frames_rejected = get32(p + 8);
        s->last_command_id = get32(p + 12);
        s->uptime_ms = get32(p + 16);
        s->collisions = get16(p + 20);
        s->session_id = get32(p + 22);
        s->commands_refused = get16(p + 26);
        return s->mode <= FW_ESTOP_MODE && (s->flags & ~FW_FLAGS_MASK) == 0 ? FW_OK
                                                                              : FW_R_MALFORMED;
    }
    case FW_PING:
    case FW_PONG:
        m->u.echo.nonce = get32(p);
        m->u.echo.t_ms = get32(p + 4);
        return FW_OK;
    case FW_ESTOP:
        m->u.estop.session_id = get32(p);
        m->u.estop.engage = p[4];
        return m->u.estop.session_id != 0 && p[4] <= 1u ? FW_OK : FW_R_MALFORMED;
    default:
        return FW_R_MALFORMED;
    }
}

/* ----------------------------------------------------------------------------- COBS */
size_t fw_cobs_encode(const uint8_t *in, size_t n, uint8_t *out) {
    size_t o = 1, code_at = 0, i;
    uint8_t code = 1;
    for (i = 0; i < n; i++) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
        } else {
            out[o++] = in[i];
            if (++code == 0xFFu) {        /* a full block of 254 bytes, implies no zero */
                out[code_at] = code;
                code_at = o++;
                code = 1;
            }
        }
    }
    out[code_at] = code;
    return o;
}

size_t fw_cobs_decode_in_place(uint8_t *p, size_t n) {
    size_t i = 0, o = 0;
    while (i < n) {
        uint8_t c = p[i];
        size_t k;
        if (c == 0 || (size_t)c > n - i) return FW_COBS_INVALID;
        for (k = 1; k < c; k++) p[o++] = p[i + k];
        i += c;
        if (c != 0xFFu && i < n) p[o++] = 0x00;
    }
    return o;
}

/* ---------------------------------------------------------------------------- signing */
static void signature(const fw_hmac_key *key, uint32_t binding, const uint8_t *p, size_t n,
                      uint8_t out[FW_SHA256_SIZE]) {
    fw_sha256_ctx s;
    uint8_t b[4];
    put32(b, binding);
    fw_hmac_start(key, &s);
    fw_sha256_update(&s, b, 4);
    fw_sha256_update(&s, p, n);
    fw_hmac_final(key, &s, out);
}

/* ---------------------------------------------------------------------------- encoder */
void fw_encoder_init(fw_encoder *e, uint64_t ts_base, uint32_t binding) {
    memset(e, 0, sizeof *e);
    e->ts_base = ts_base;
    e->binding = binding;
}

#define FW_TS_MAX ((((uint64_t)1) << 48) - 1u)

size_t fw_encode_body(fw_encoder *e, const fw_hmac_key *key, const fw_msg *m, uint32_t now_ms,
                      uint8_t *out) {
    size_t n = fw_pack(m, out + FW_HEADER_SIZE);
    uint32_t crc;
    uint8_t seed;
    if (n == 0) return 0;
    out[0] = FW_PROTOCOL_VERSION;
    out[1] = (uint8_t)(m->type | (key != NULL ? FW_SIGNED_BIT : 0u));
    put16(out + 2, e->seq);
    n += FW_HEADER_SIZE;
    if (key != NULL) {
        uint8_t mac[FW_SHA256_SIZE];
        uint64_t ts = e->ts_base + now_ms;
        unsigned i;
        if (e->have_ts && ts <= e->ts_last) ts = e->ts_last + 1u;
        if (ts > FW_TS_MAX) return 0;
        for (i = 0; i < FW_TS_SIZE; i++) out[n + i] = (uint8_t)(ts >> (8 * i));
        n += FW_TS_SIZE;
        signature(key, m->type == FW_HELLO ? 0u : e->binding, out, n, mac);
        memcpy(out + n, mac, FW_SIG_SIZE);
        n += FW_SIG_SIZE;
        e->have_ts = true;
        e->ts_last = ts;
    }
    seed = fw_schema_byte(m->type);
    crc = fw_crc32_update(fw_crc32_update(0, out, n), &seed, 1);
    put32(out + n, crc);
    e->seq = (uint16_t)(e->seq + 1u);
    return n + FW_CRC_SIZE;
}

size_t fw_stream_frame(const uint8_t *body, size_t n, uint8_t *out) {
    size_t k = fw_cobs_encode(body, n, out + 1);
    out[0] = 0x00;
    out[k + 1] = 0x00;
    return k + 2;
}

/* ---------------------------------------------------------------------------- decoder */
uint32_t fw_stats_rejected(const fw_link_stats *s) {
    return s->crc_errors + s->malformed + s->unsigned_frames + s->bad_signature + s->replayed +
           s->stale;
}

void fw_decoder_init(fw_decoder *d, const fw_hmac_key *key, uint32_t binding,
                     uint32_t max_age_ms) {
    memset(d, 0, sizeof *d);
    d->key = key;
    d->binding = binding;
    d->max_age_ms = max_age_ms;
}

void fw_decoder_rebind(fw_decoder *d, uint32_t binding) {
    d->binding = binding;
    d->have_ts = false;
    d->last_ts = 0;
    d->offset = 0;
}

static int reject(fw_decoder *d, int why) {
    fw_link_stats *s = &d->stats;
    switch (why) {
    case FW_R_CRC: s->crc_errors++; break;
    case FW_R_UNSIGNED: s->unsigned_frames++; break;
    case FW_R_BAD_SIGNATURE: s->bad_signature++; break;
    case FW_R_REPLAYED: s->replayed++; break;
    case FW_R_STALE: s->stale++; break;
    default: s->malformed++; why = FW_R_MALFORMED; break;
    }
    s->last_reject = (uint8_t)why;
    return why;
}

/* constant-time comparison of the signature */
static bool same8(const uint8_t *a, const uint8_t *b) {
    uint8_t diff = 0;
    unsigned i;
    for (i = 0; i < FW_SIG_SIZE; i++) diff |= (uint8_t)(a[i] ^ b[i]);
    return diff == 0;
}

int fw_decode_body(fw_decoder *d, const uint8_t *body, size_t n, uint32_t now_ms,
                   fw_frame *out) {
    fw_link_stats *s = &d->stats;
    uint8_t t, seed;
    size_t end;
    uint64_t ts = 0;
    bool is_signed, rebind;
    uint16_t seq;
    int r;
    /* order: length, type, CRC, version, signature, payload length, fields, replay/stale */
    if (n < FW_MIN_BODY || n > FW_MAX_BODY) return reject(d, FW_R_MALFORMED);
    t = (uint8_t)(body[1] & 0x7Fu);
    seed = fw_schema_byte(t);
    if (seed == 0) return reject(d, FW_R_MALFORMED);
    end = n - FW_CRC_SIZE;
    if (fw_crc32_update(fw_crc32_update(0, body, end), &seed, 1) != get32(body + end))
        return reject(d, FW_R_CRC);
    if (body[0] != FW_PROTOCOL_VERSION) return reject(d, FW_R_MALFORMED);
    is_signed = (body[1] & FW_SIGNED_BIT) != 0;
    if (is_signed) {
        unsigned i;
        if (end < FW_HEADER_SIZE + FW_TRAILER_SIZE) return reject(d, FW_R_MALFORMED);
        end -= FW_TRAILER_SIZE;
        for (i = FW_TS_SIZE; i-- > 0;) ts = (ts << 8) | body[end + i];
        if (d->key != NULL) {
            uint8_t mac[FW_SHA256_SIZE];
            signature(d->key, t == FW_HELLO ? 0u : d->binding, body, end + FW_TS_SIZE, mac);
            if (!same8(mac, body + end + FW_TS_SIZE)) return reject(d, FW_R_BAD_SIGNATURE);
        }
    } else if (d->key != NULL) {
        return reject(d, FW_R_UNSIGNED);
    }
    r = fw_unpack(t, body + FW_HEADER_SIZE, end - FW_HEADER_SIZE, &out->msg);
    if (r != FW_OK) return reject(d, r);
    rebind = t == FW_HELLO && d->follow_hello && out->msg.u.hello.boot_id != d->binding;
    if (is_signed && d->key != NULL) {
        int64_t age = (int64_t)now_ms - (int64_t)ts;
        if (d->have_ts && ts <= d->last_ts) return reject(d, FW_R_REPLAYED);
        if (!rebind && d->max_age_ms != 0 && d->have_ts &&
            age - d->offset > (int64_t)d->max_age_ms)
            return reject(d, FW_R_STALE);
        if (rebind) d->have_ts = false;
        if (!d->have_ts || age < d->offset) d->offset = age;
        d->have_ts = true;
        d->last_ts = ts;
    }
    seq = get16(body + 2);
    if (t == FW_HELLO) {
        if (d->have_boot && out->msg.u.hello.boot_id != d->peer_boot) {
            s->restarts++;
            s->have_seq = false;
        }
        d->have_boot = true;
        d->peer_boot = out->msg.u.hello.boot_id;
        if (rebind) d->binding = out->msg.u.hello.boot_id;
    }
    s->frames++;
    if (!s->have_seq) {
        s->have_seq = true;
        s->last_seq = seq;
    } else {
        uint16_t dd = (uint16_t)(seq - s->last_seq);
        if (dd == 0) {
            s->duplicated++;
        } else if (dd < 0x8000u) {
            s->lost += dd - 1u;
            s->last_seq = seq;
        } else {
            s->reordered++;
            if (s->lost > 0) s->lost--;
        }
    }
    out->seq = seq;
    out->is_signed = is_signed;
    out->timestamp = ts;
    return FW_OK;
}

bool fw_decode_byte(fw_decoder *d, uint8_t b, uint32_t now_ms, fw_frame *out) {
    size_t len;
    uint16_t n;
    if (b != 0x00) {
        if (d->discarding) return false;
        if (d->n < FW_MAX_ENCODED) {
            d->buf[d->n++] = b;
        } else {               /* more than 256 bytes without 0x00: not a frame */
            reject(d, FW_R_MALFORMED);
            d->discarding = true;
            d->n = 0;
        }
        return false;
    }
    n = d->n;
    d->n = 0;
    if (d->discarding) {       /* the tail of an overlong run */
        d->discarding = false;
        return false;
    }
    if (n == 0) return false;  /* 00 00: between frames */
    len = fw_cobs_decode_in_place(d->buf, n);
    if (len == FW_COBS_INVALID) {
        reject(d, FW_R_MALFORMED);
        return false;
    }
    return fw_decode_body(d, d->buf, len, now_ms, out) == FW_OK;
}

bool fw_decode_datagram(fw_decoder *d, const uint8_t *p, size_t n, uint32_t now_ms,
                        fw_frame *out) {
    return fw_decode_body(d, p, n, now_ms, out) == FW_OK;
}
