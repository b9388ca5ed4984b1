/* The board's side of rig protocol v1 (docs/protocol.md) as a state machine, apart from any
 * hardware: bytes from the host and the millisecond clock go in; wire frames for the host
 * and motor actions come out through two callbacks. The AVR main loop (firmware/avr/main.c)
 * and the host test program (firmware/test/host_test.c) both drive it. */
#ifndef DMDL_RIG_H
#define DMDL_RIG_H

#include <stdint.h>

#include "frame.h"

/* message types, status bits, FAULT codes (docs/protocol.md, "Messages") */
#define MSG_HELLO 0x01
#define MSG_ARM 0x02
#define MSG_DISARM 0x03
#define MSG_COMMAND 0x04
#define MSG_INFO 0x81
#define MSG_SAMPLE 0x82
#define MSG_ACK 0x83
#define MSG_FAULT 0x84
#define STATUS_ARMED 0x01
#define STATUS_CLAMPED 0x02
#define STATUS_WATCHDOG 0x04
#define FAULT_WATCHDOG 1
#define FAULT_LIMIT 2
#define FAULT_FRAME_ERRORS 3
#define FAULT_ESTOP 4
#define LIMIT_DETAIL_TRAVEL 1 /* |theta1| beyond the soft travel limit */
#define LIMIT_DETAIL_RATE 2   /* the step rate reached MAX_STEP_HZ while armed */
#define LIMIT_DETAIL_SWITCH 3 /* the limit switch input */
#define RIG_MAX_CHANNELS 4
#define FAULT3_INTERVAL_MS 1000u

/* what the core asks of the motor */
enum { RIG_MOTOR_RUN = 0, RIG_MOTOR_BRAKE = 1, RIG_MOTOR_HALT = 2 };

typedef void (*rig_send_fn)(void *ctx, const uint8_t *wire, uint8_t n);
/* RUN: follow acceleration u (rad/s^2, already clamped); BRAKE: decelerate to rest and
   hold; HALT: stop at once. */
typedef void (*rig_motor_fn)(void *ctx, uint8_t action, float u);

typedef struct {
    uint16_t rate_hz;
    uint16_t watchdog_ms; /* announced in INFO and enforced (0 would mean 100: never 0 here) */
    float u_max;
    float travel_rad;     /* soft travel limit on |theta1| while armed: FAULT(2, 1) */
    uint8_t adc_bits;
    uint8_t channels;     /* 1 for rotary_pendulum */
    const char *name;     /* at most 16 ASCII bytes */
} rig_config_t;

typedef struct {
    rig_config_t cfg;
    rig_send_fn send;
    rig_motor_fn motor;
    void *ctx;
    frame_rx_t rx;
    uint16_t seq;          /* the device's sequence number, +1 per frame sent */
    uint8_t streaming;     /* SAMPLEs flow (from the first HELLO on) */
    uint8_t armed;
    uint8_t clamped;       /* status bit 1 */
    uint8_t wd_tripped;    /* status bit 2 */
    uint8_t inhibit_code;  /* an asserted e-stop / limit switch: ARM is refused with this FAULT */
    uint8_t inhibit_detail;
    uint8_t fault3_sent;   /* a FAULT 3 has gone out, at last_fault3_ms */
    uint32_t last_cmd_ms;  /* the ARM or the last valid COMMAND */
    uint32_t last_fault3_ms;
    uint16_t bad_pending;  /* bad host frames since the last FAULT 3 */
    uint32_t u_max_bits, travel_bits; /* the IEEE bits of u_max and travel_rad (> 0) */
    /* counters, for tests and debugging (saturating at 65535) */
    uint16_t frames_bad, commands, commands_ignored, tx_dropped;
} rig_t;

void rig_init(rig_t *r, const rig_config_t *cfg, rig_send_fn send, rig_motor_fn motor, void *ctx);
/* After reset: a lone 0x00 ends whatever partial frame the host's receiver holds. */
void rig_boot(rig_t *r);
/* One byte from the host, received at now_ms. */
void rig_rx_byte(rig_t *r, uint8_t byte, uint32_t now_ms);
/* n bytes from the host (the same as n calls of rig_rx_byte, with a fast path for the bytes
   inside a frame). */
void rig_rx(rig_t *r, const uint8_t *p, uint8_t n, uint32_t now_ms);
/* The timed duties: the device watchdog and the FAULT 3 report. Call often (every wake-up). */
void rig_poll(rig_t *r, uint32_t now_ms);
/* A sample taken at t_us: checks the soft travel limit (armed), then sends SAMPLE. */
void rig_sample(rig_t *r, uint32_t t_us, float motor_angle, float motor_velocity, const uint16_t *counts);
/* A board-side fault (limit switch, e-stop, step rate): disarm with `action`, send FAULT. */
void rig_fault(rig_t *r, uint8_t code, uint8_t detail, uint8_t action);
/* Whether an input that refuses ARM is asserted (code 0: none). */
void rig_inhibit(rig_t *r, uint8_t code, uint8_t detail);
/* The SAMPLE status byte. */
uint8_t rig_status(const rig_t *r);

#endif
