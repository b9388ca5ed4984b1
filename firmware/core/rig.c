/* The protocol state machine; see rig.h and docs/protocol.md (the emulator dmdl/io/
 * emu_device.py is the reference device, and this follows it rule by rule). */
#include "rig.h"

#include <string.h>

static void put16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}

static void put32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}

static void putf32(uint8_t *p, float f)
{
    uint32_t bits;
    memcpy(&bits, &f, 4); /* IEEE 754 binary32 on the AVR and on the hosts we test on */
    put32(p, bits);
}

static void bump(uint16_t *c)
{
    if (*c != 0xFFFF)
        (*c)++;
}

/* body = type, seq, payload (n bytes): numbered and sent */
static void send_msg(rig_t *r, uint8_t type, const uint8_t *payload, uint8_t n)
{
    uint8_t body[FRAME_MAX - 2], wire[FRAME_WIRE_MAX];
    body[0] = type;
    put16(body + 1, r->seq);
    r->seq++; /* wraps at 65536 */
    memcpy(body + 3, payload, n);
    uint8_t m = frame_encode(body, (uint8_t)(n + 3), wire);
    r->send(r->ctx, wire, m);
}

static void send_fault(rig_t *r, uint8_t code, uint8_t detail)
{
    uint8_t p[2] = {code, detail};
    send_msg(r, MSG_FAULT, p, 2);
}

static void send_ack(rig_t *r, uint8_t acked)
{
    send_msg(r, MSG_ACK, &acked, 1);
}

static void send_info(rig_t *r)
{
    uint8_t p[12 + 16];
    uint8_t n = 0;
    p[0] = 1; /* proto */
    p[1] = r->cfg.channels;
    p[2] = r->cfg.adc_bits;
    p[3] = 0; /* flags */
    put16(p + 4, r->cfg.rate_hz);
    put16(p + 6, r->cfg.watchdog_ms);
    putf32(p + 8, r->cfg.u_max);
    while (n < 16 && r->cfg.name[n]) {
        p[12 + n] = (uint8_t)(r->cfg.name[n] & 0x7F);
        n++;
    }
    send_msg(r, MSG_INFO, p, (uint8_t)(12 + n));
}

void rig_init(rig_t *r, const rig_config_t *cfg, rig_send_fn send, rig_motor_fn motor, void *ctx)
{
    memset(r, 0, sizeof *r);
    r->cfg = *cfg;
    if (r->cfg.watchdog_ms == 0)
        r->cfg.watchdog_ms = 100;
    if (r->cfg.channels > RIG_MAX_CHANNELS)
        r->cfg.channels = RIG_MAX_CHANNELS;
    memcpy(&r->u_max_bits, &r->cfg.u_max, 4);
    memcpy(&r->travel_bits, &r->cfg.travel_rad, 4);
    r->send = send;
    r->motor = motor;
    r->ctx = ctx;
    frame_rx_init(&r->rx);
}

void rig_boot(rig_t *r)
{
    static const uint8_t zero = 0x00;
    r->send(r->ctx, &zero, 1);
    r->motor(r->ctx, RIG_MOTOR_BRAKE, 0.0f); /* disarmed: at rest and held */
}

uint8_t rig_status(const rig_t *r)
{
    return (uint8_t)((r->armed ? STATUS_ARMED : 0) | (r->clamped ? STATUS_CLAMPED : 0) |
                     (r->wd_tripped ? STATUS_WATCHDOG : 0));
}

static void frame_error(rig_t *r)
{
    bump(&r->frames_bad);
    if (r->bad_pending != 0xFFFF)
        r->bad_pending++;
}

static void disarm(rig_t *r, uint8_t action)
{
    r->armed = 0;
    r->motor(r->ctx, action, 0.0f);
}

void rig_fault(rig_t *r, uint8_t code, uint8_t detail, uint8_t action)
{
    disarm(r, action);
    send_fault(r, code, detail);
}

void rig_inhibit(rig_t *r, uint8_t code, uint8_t detail)
{
    r->inhibit_code = code;
    r->inhibit_detail = detail;
}

void rig_poll(rig_t *r, uint32_t now_ms)
{
    if (r->armed && (uint32_t)(now_ms - r->last_cmd_ms) >= r->cfg.watchdog_ms) {
        /* armed and no valid COMMAND for watchdog_ms since the ARM or the last COMMAND */
        r->wd_tripped = 1;
        rig_fault(r, FAULT_WATCHDOG, 0, RIG_MOTOR_BRAKE);
    }
    if (r->bad_pending &&
        (!r->fault3_sent || (uint32_t)(now_ms - r->last_fault3_ms) >= FAULT3_INTERVAL_MS)) {
        uint8_t n = r->bad_pending > 255 ? 255 : (uint8_t)r->bad_pending;
        r->bad_pending = 0;
        r->fault3_sent = 1;
        r->last_fault3_ms = now_ms;
        send_fault(r, FAULT_FRAME_ERRORS, n);
    }
}

static void handle(rig_t *r, const uint8_t *body, uint8_t len, uint32_t now_ms)
{
    uint8_t type = body[0];
    uint8_t n = (uint8_t)(len - 3); /* payload bytes */
    if ((type == MSG_HELLO || type == MSG_ARM || type == MSG_DISARM) && n != 0) {
        frame_error(r);
        return;
    }
    switch (type) {
    case MSG_HELLO:
        send_info(r);
        r->streaming = 1;
        break;
    case MSG_ARM:
        if (r->inhibit_code) { /* an e-stop or limit switch still asserted: no ARM */
            rig_fault(r, r->inhibit_code, r->inhibit_detail, RIG_MOTOR_HALT);
            break;
        }
        r->armed = 1;
        r->clamped = 0;
        r->wd_tripped = 0;
        r->last_cmd_ms = now_ms;
        r->motor(r->ctx, RIG_MOTOR_RUN, 0.0f); /* acceleration 0 until the first COMMAND */
        send_ack(r, MSG_ARM);
        break;
    case MSG_DISARM:
        disarm(r, RIG_MOTOR_BRAKE);
        send_ack(r, MSG_DISARM);
        break;
    case MSG_COMMAND: {
        if (n != 4) {
            frame_error(r);
            return;
        }
        uint32_t bits = (uint32_t)body[3] | ((uint32_t)body[4] << 8) | ((uint32_t)body[5] << 16) |
                        ((uint32_t)body[6] << 24);
        if ((bits & 0x7F800000UL) == 0x7F800000UL) { /* NaN or infinity: a bad frame */
            frame_error(r);
            return;
        }
        bump(&r->commands);
        if (!r->armed) {
            bump(&r->commands_ignored);
            return;
        }
        float u;
        memcpy(&u, &bits, 4);
        /* |u| > u_max, on the bits: finite positive floats order as their integers */
        r->clamped = (bits & 0x7FFFFFFFUL) > r->u_max_bits;
        if (r->clamped)
            u = (bits & 0x80000000UL) ? -r->cfg.u_max : r->cfg.u_max;
        r->last_cmd_ms = now_ms;
        r->motor(r->ctx, RIG_MOTOR_RUN, u);
        break;
    }
    default: /* unknown, or a device-to-host type: not a host message */
        frame_error(r);
        break;
    }
}

/* a delimiter: the frame is complete (kept out of line: rig_rx's loop stays small) */
static void __attribute__((noinline)) frame_end(rig_t *r, uint32_t now_ms)
{
    int8_t got = frame_rx_end(&r->rx);
    if (got < 0) {
        frame_error(r);
    } else if (got > 0) {
        rig_poll(r, now_ms); /* a deadline that passed before this frame counts first */
        handle(r, r->rx.body, r->rx.body_len, now_ms);
    }
}

void rig_rx_byte(rig_t *r, uint8_t byte, uint32_t now_ms)
{
    if (byte != 0x00)
        frame_rx_put(&r->rx, byte);
    else
        frame_end(r, now_ms);
}

void rig_rx(rig_t *r, const uint8_t *p, uint8_t n, uint32_t now_ms)
{
    frame_rx_t *rx = &r->rx;
    const uint8_t *end = p + n;
    while (p != end) {
        /* the bytes inside a frame: frame_rx_put, with its state in registers */
        uint8_t n_enc = rx->n_enc, n_dec = rx->n_dec, rem = rx->remaining, last = rx->last_code;
        uint8_t b = 0;
        if (!rx->overflow) {
            while (p != end && (b = *p) != 0x00) {
                p++;
                if (n_enc == FRAME_ENCODED_MAX) {
                    rx->overflow = 1;
                    break;
                }
                n_enc++;
                if (rem == 0) { /* a code byte: the previous group's implied zero first */
                    if (n_enc > 1 && last != 0xFF && n_dec <= FRAME_MAX)
                        rx->body[n_dec++] = 0;
                    last = b;
                    rem = (uint8_t)(b - 1u);
                } else {
                    if (n_dec <= FRAME_MAX)
                        rx->body[n_dec++] = b;
                    rem--;
                }
            }
        }
        rx->n_enc = n_enc;
        rx->n_dec = n_dec;
        rx->remaining = rem;
        rx->last_code = last;
        if (rx->overflow) { /* discarding: skip to the delimiter */
            while (p != end && *p != 0x00)
                p++;
        }
        if (p != end) { /* *p is the delimiter */
            p++;
            frame_end(r, now_ms);
        }
    }
}

void rig_sample(rig_t *r, uint32_t t_us, float motor_angle, float motor_velocity, const uint16_t *counts)
{
    uint32_t bits;
    memcpy(&bits, &motor_angle, 4);
    if (r->armed && (bits & 0x7FFFFFFFUL) > r->travel_bits) /* |angle| > travel, or NaN */
        rig_fault(r, FAULT_LIMIT, LIMIT_DETAIL_TRAVEL, RIG_MOTOR_HALT);
    if (!r->streaming)
        return;
    uint8_t p[13 + 2 * RIG_MAX_CHANNELS];
    put32(p, t_us);
    p[4] = rig_status(r);
    putf32(p + 5, motor_angle);
    putf32(p + 9, motor_velocity);
    for (uint8_t i = 0; i < r->cfg.channels; i++)
        put16(p + 13 + 2 * i, counts[i]);
    send_msg(r, MSG_SAMPLE, p, (uint8_t)(13 + 2 * r->cfg.channels));
}
