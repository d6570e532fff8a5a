/* The firmware core, see fw.h. Python's firmware_sim/firmware.py is the executable
 * specification: tests/firmware/test_differential.py requires identical bytes and actuator
 * values on random sessions. */
#include "fw.h"

#include <string.h>

void fw_config_default(fw_config *c) {
    memset(c, 0, sizeof *c);
    c->car_id = 1;
    c->batch_size = 3;
    c->status_period_ms = 200;
    c->watchdog_ms = 500;
    c->hello_period_ms = 1000;
    c->lease_ms = FW_LEASE_MS;
    c->adc_rate_mhz = 30000;
    c->period_us = 33333;
    c->max_speed = 15.0;
    c->max_curvature = 1.0 / 15.0;
    c->datagram = false;
}

bool fw_init(fw_state *fw, const fw_config *cfg, const fw_hal *hal, uint32_t boot_id,
             uint32_t boot_ms) {
    uint8_t raw[FW_KEY_SIZE];
    uint8_t cnt[4] = {0, 0, 0, 0};
    uint32_t boots = 0;
    if (cfg->batch_size < 1u || cfg->batch_size > FW_MAX_BATCH) return false;
    if (cfg->status_period_ms < 1u || cfg->status_period_ms > 500u) return false;
    if (cfg->watchdog_ms < 1u || cfg->hello_period_ms < 1u || cfg->lease_ms < 1u) return false;
    if (cfg->adc_rate_mhz < 1u || cfg->adc_rate_mhz > 1000000uL) return false;
    if (cfg->period_us < 1u || cfg->period_us > FW_MAX_PERIOD_US) return false;
    memset(fw, 0, sizeof *fw);
    fw->cfg = *cfg;
    fw->hal = *hal;
    fw->boot_id = boot_id;
    fw->boot_ms = boot_ms;
    fw->signing = hal->storage_read(hal->ctx, FW_STORE_KEY, raw, sizeof raw);
    if (fw->signing) fw_hmac_init(&fw->key, raw, sizeof raw);
    memset(raw, 0, sizeof raw);
    if (hal->storage_read(hal->ctx, FW_STORE_BOOT_COUNTER, cnt, sizeof cnt))
        boots = cnt[0] | ((uint32_t)cnt[1] << 8) | ((uint32_t)cnt[2] << 16) |
                ((uint32_t)cnt[3] << 24);
    cnt[0] = (uint8_t)(boots + 1u);
    cnt[1] = (uint8_t)((boots + 1u) >> 8);
    cnt[2] = (uint8_t)((boots + 1u) >> 16);
    cnt[3] = (uint8_t)((boots + 1u) >> 24);
    hal->storage_write(hal->ctx, FW_STORE_BOOT_COUNTER, cnt, sizeof cnt);
    /* signing timestamps (boot_counter << 32) + ms since boot keep increasing across boots */
    fw_encoder_init(&fw->enc, (uint64_t)boots << 32, boot_id);
    fw_decoder_init(&fw->dec, fw->signing ? &fw->key : NULL, boot_id, FW_MAX_AGE_MS);
    fw->mode = FW_IDLE;
    return true;
}

/* ------------------------------------------------------------------------- helpers */
static bool lease_held(const fw_state *fw, uint32_t now);

static uint32_t uptime(const fw_state *fw, uint32_t now) { return now - fw->boot_ms; }

static bool due(uint32_t now, uint32_t t) { return (int32_t)(now - t) >= 0; }

static void trace(fw_state *fw, uint8_t kind, uint32_t t, uint32_t a, uint32_t b, uint32_t c,
                  uint32_t d) {
    if (fw->hal.trace != NULL) fw->hal.trace(fw->hal.ctx, kind, t, a, b, c, d);
}

static void send(fw_state *fw, const fw_msg *m, uint32_t now) {
    uint8_t body[FW_HEADER_SIZE + FW_MAX_PAYLOAD + FW_TRAILER_SIZE + FW_CRC_SIZE];
    uint8_t frame[sizeof body + 3u];
    size_t n = fw_encode_body(&fw->enc, fw->signing ? &fw->key : NULL, m, uptime(fw, now), body);
    if (n == 0) return;
    if (fw->cfg.datagram) {
        fw->hal.uart_write(fw->hal.ctx, body, n);
    } else {
        size_t k = fw_stream_frame(body, n, frame);
        fw->hal.uart_write(fw->hal.ctx, frame, k);
    }
}

void fw_status_now(fw_state *fw, uint32_t now, fw_status *st) {
    int32_t mv = fw->hal.battery_mv(fw->hal.ctx);
    uint32_t coll = fw->hal.collision_count(fw->hal.ctx);
    uint8_t flags = 0;
    if (fw->hal.in_contact(fw->hal.ctx)) flags |= FW_FLAG_COLLISION;
    if (fw->signing) flags |= FW_FLAG_SIGNING;
    if (fw->tripped) flags |= FW_FLAG_WATCHDOG;
    if (mv < 0) mv = 0;
    if (mv > 0xFFFF) mv = 0xFFFF;
    if (mv < FW_LOW_BATTERY_MV) flags |= FW_FLAG_LOW_BATTERY;
    if (fw->estop) flags |= FW_FLAG_ESTOP;
    st->mode = fw->mode;
    st->flags = flags;
    st->battery_mv = (uint16_t)mv;
    st->frames_rx = fw->dec.stats.frames;
    st->frames_rejected = fw_stats_rejected(&fw->dec.stats);
    st->last_command_id = fw->last_command_id;
    st->uptime_ms = uptime(fw, now);
    st->collisions = (uint16_t)(coll > 0xFFFFu ? 0xFFFFu : coll);
    st->session_id = lease_held(fw, now) ? fw->owner : 0;
    st->commands_refused = fw->refused;
}

static void send_status(fw_state *fw, uint32_t now) {
    fw_msg m;
    m.type = FW_STATUS;
    fw_status_now(fw, now, &m.u.status);
    send(fw, &m, now);
    fw->next_status = now + fw->cfg.status_period_ms;
}

static void send_hello(fw_state *fw, uint32_t now) {
    fw_msg m;
    m.type = FW_HELLO;
    m.u.hello.protocol_version = FW_PROTOCOL_VERSION;
    m.u.hello.car_id = fw->cfg.car_id;
    m.u.hello.boot_id = fw->boot_id;
    send(fw, &m, now);
}

static void set_mode(fw_state *fw, uint8_t mode, uint32_t now, uint8_t why, uint32_t id) {
    if (mode != fw->mode) {
        fw->mode = mode;
        trace(fw, FW_TRACE_MODE, now, mode, why, id, 0);
        send_status(fw, now);
    }
}

static void drive(fw_state *fw, double speed, double curvature) {
    fw->speed = speed;
    fw->curvature = curvature;
    fw->hal.set_drive(fw->hal.ctx, speed, curvature);
}

static void boot(fw_state *fw, uint32_t now) {
    if (fw->booted) return;
    fw->booted = true;
    drive(fw, 0.0, 0.0);
    send_hello(fw, now);
    fw->next_hello = now + fw->cfg.hello_period_ms;
    send_status(fw, now);
}

static uint32_t sample_ms(const fw_state *fw) {
    return fw->boot_ms + fw->k_q + (fw->k_r != 0 ? 1u : 0u);
}

/* ------------------------------------------------------------------------ commands */
static bool newer(uint32_t a, uint32_t b) { return (int32_t)(a - b) > 0; }

static bool lease_held(const fw_state *fw, uint32_t now) {
    return fw->owner != 0 && now - fw->owner_ms < fw->cfg.lease_ms;
}

enum { REFUSED = 0, OWNER = 1, NEW_OWNER = 2 };

/* the lease check of a Command (is_command) or an Estop release. The owner's own session
 * stays the owner after its lease expired (its ids still follow the fresh-id rule). */
static int claim(fw_state *fw, uint32_t session, bool is_command, uint32_t id, uint32_t now) {
    if (session == fw->owner) return OWNER;
    if (lease_held(fw, now)) {
        if (fw->refused < 0xFFFFu) fw->refused++;
        trace(fw, FW_TRACE_REFUSED, now, session, fw->owner, id, is_command ? 1u : 0u);
        send_status(fw, now);
        return REFUSED;
    }
    fw->owner = session;
    return NEW_OWNER;
}

static void execute(fw_state *fw, const fw_command *c, uint32_t now) {
    double kmax = fw->cfg.max_curvature, vmax = fw->cfg.max_speed;
    double speed = (double)c->speed / 100.0;
    double curv = (double)c->curvature / 100000.0;
    speed = speed > vmax ? vmax : (speed < -vmax ? -vmax : speed);
    curv = curv > kmax ? kmax : (curv < -kmax ? -kmax : curv);
    fw->last_command_id = c->command_id;
    fw->last_cmd_ms = now;
    fw->tripped = false;
    drive(fw, speed, curv);
    trace(fw, FW_TRACE_EXECUTED, now, c->command_id, c->session_id, (uint16_t)c->curvature,
          (uint16_t)c->speed);
    set_mode(fw, speed == 0.0 ? FW_IDLE : FW_DRIVING, now, FW_WHY_COMMAND, c->command_id);
}

static void on_command(fw_state *fw, const fw_command *c, uint32_t now) {
    int cl = claim(fw, c->session_id, true, c->command_id, now);
    bool fresh;
    if (cl == REFUSED) return;
    fresh = cl == NEW_OWNER || fw->fresh_next;
    if (fw->estop) {                     /* latched: refresh the lease, nothing else */
        fw->owner_ms = now;
        if (cl == NEW_OWNER) fw->fresh_next = true;
        return;
    }
    if (fresh || newer(c->command_id, fw->last_command_id)) {
        fw->owner_ms = now;
        fw->fresh_next = false;
        execute(fw, c, now);
    } else if (c->command_id == fw->last_command_id) {
        fw->owner_ms = now;              /* keep-alive; in FAILSAFE it keeps the car stopped */
        if (fw->mode == FW_DRIVING) fw->last_cmd_ms = now;
    }
    /* else: an older id (delayed, reordered): ignored, feeds nothing */
}

static void on_estop(fw_state *fw, const fw_estop *e, uint32_t now) {
    int cl;
    if (e->engage) {                     /* from any session, owner or not */
        drive(fw, 0.0, 0.0);
        fw->estop = true;
        if (fw->mode != FW_ESTOP_MODE)
            set_mode(fw, FW_ESTOP_MODE, now, FW_WHY_ESTOP, e->session_id);
        else
            send_status(fw, now);
        return;
    }
    cl = claim(fw, e->session_id, false, 0, now);
    if (cl == REFUSED) return;
    fw->owner_ms = now;
    if (cl == NEW_OWNER) fw->fresh_next = true;
    if (fw->estop) {
        fw->estop = false;
        set_mode(fw, FW_IDLE, now, FW_WHY_RELEASE, e->session_id);
    } else {
        send_status(fw, now);            /* not latched: nothing to release, say so */
    }
}

/* ------------------------------------------------------------------------- events */
static void on_frame(fw_state *fw, const fw_frame *f, uint32_t now) {
    fw_msg m;
    fw->contact = true;
    switch (f->msg.type) {
    case FW_COMMAND:
        on_command(fw, &f->msg.u.command, now);
        break;
    case FW_ESTOP:
        on_estop(fw, &f->msg.u.estop, now);
        break;
    case FW_PING:
        m.type = FW_PONG;
        m.u.echo = f->msg.u.echo;
        send(fw, &m, now);
        break;
    case FW_HELLO:                       /* the ground (re)connected: introduce ourselves */
        send_hello(fw, now);
        break;
    default:
        break;
    }
}

void fw_receive(fw_state *fw, const uint8_t *p, size_t n, uint32_t now) {
    fw_frame f;
    size_t i;
    boot(fw, now);
    if (fw->cfg.datagram) {
        if (fw_decode_datagram(&fw->dec, p, n, uptime(fw, now), &f)) on_frame(fw, &f, now);
        return;
    }
    for (i = 0; i < n; i++)
        if (fw_decode_byte(&fw->dec, p[i], uptime(fw, now), &f)) on_frame(fw, &f, now);
}

void fw_tick(fw_state *fw, uint32_t now) {
    const fw_config *c = &fw->cfg;
    uint32_t n;
    boot(fw, now);
    if (!fw->contact && due(now, fw->next_hello)) {
        send_hello(fw, now);
        fw->next_hello = now + c->hello_period_ms;
    }
    if (fw->mode == FW_DRIVING && now - fw->last_cmd_ms >= c->watchdog_ms) {
        drive(fw, 0.0, 0.0);             /* the motor driver is cut in this very tick */
        fw->tripped = true;
        set_mode(fw, FW_FAILSAFE, now, FW_WHY_WATCHDOG, 0);
    }
    while (due(now, sample_ms(fw))) {
        uint32_t t = sample_ms(fw);
        int32_t v;
        if (fw->nbatch == 0) fw->batch_t0 = uptime(fw, t);
        v = fw->hal.adc_read(fw->hal.ctx, t);
        fw->batch[fw->nbatch++] = (uint16_t)(v < 0 ? 0 : (v > 1023 ? 1023 : v));
        fw->k++;
        fw->k_r += 1000000uL;
        fw->k_q += fw->k_r / c->adc_rate_mhz;
        fw->k_r %= c->adc_rate_mhz;
        if (fw->nbatch >= c->batch_size) {
            fw_msg m;
            unsigned i;
            m.type = FW_ADC_BATCH;
            m.u.adc.t0_ms = fw->batch_t0;
            m.u.adc.period_us = c->period_us;
            m.u.adc.count = fw->nbatch;
            for (i = 0; i < fw->nbatch; i++) m.u.adc.samples[i] = fw->batch[i];
            send(fw, &m, now);
            fw->nbatch = 0;
        }
    }
    n = fw->hal.collision_count(fw->hal.ctx);
    if (n != fw->collisions_seen) {
        fw->collisions_seen = n;
        send_status(fw, now);
    }
    if (due(now, fw->next_status)) send_status(fw, now);
}

uint32_t fw_next_deadline(const fw_state *fw) {
    uint32_t d, s;
    if (!fw->booted) return fw->boot_ms;
    d = fw->next_status;
    s = sample_ms(fw);
    if (s < d) d = s;
    if (!fw->contact && fw->next_hello < d) d = fw->next_hello;
    if (fw->mode == FW_DRIVING && fw->last_cmd_ms + fw->cfg.watchdog_ms < d)
        d = fw->last_cmd_ms + fw->cfg.watchdog_ms;
    return d;
}

void fw_poll(fw_state *fw) {
    uint8_t chunk[32];
    uint32_t now = fw->hal.millis(fw->hal.ctx);
    size_t n;
    while ((n = fw->hal.uart_read(fw->hal.ctx, chunk, sizeof chunk)) > 0)
        fw_receive(fw, chunk, n, now);
    fw_tick(fw, now);
}
