/*
 * simrig: the rig's real AVR firmware in the loop.
 *
 *     firmware/build/simrig [options] firmware/build/dmdl-rig.elf
 *
 * runs the firmware ELF on simavr's ATmega2560 in real time and wires it to a simulated rotary
 * pendulum rig (docs/hardware.md, "Firmware in the loop"):
 *
 *   - UART0 is bridged to a pseudo-terminal whose path is the first line on stdout, so that
 *     `dmdl run SCRIPT --device /dev/pts/N` talks to the firmware exactly as to a board on USB;
 *   - the STEP (PA0), DIR (PA1) and ENABLE (PA2, active low) pins drive a stepper that never
 *     misses a step: theta1 = steps / (steps per rad);
 *   - the link obeys the catalogue's rotary pendulum (dmdl/plants/rotary.py, thesis (3.16)
 *     corrected), whose vector field is the generated f_rotarypendulum of
 *     dmdl/plants/_models.h, integrated by RK4 on a fixed physics tick in AVR-cycle time and
 *     driven by the arm's acceleration as a rotor following the step train has it (see rk4());
 *   - the link's angle drives a 4x quadrature encoder on PD0 (A, INT0) and PD1 (B, INT1), and
 *     the limit switch (PD2) and e-stop (PD3) are held high (released) unless --limit-at or
 *     --estop-at asserts them (low).
 *
 * The host is real time, so the simulation is too: AVR cycles are throttled to the wall clock
 * (CLOCK_MONOTONIC), and falling behind it is reported on stderr and in the trace.  SIGINT and
 * SIGTERM end it cleanly (exit 0); SIGUSR1 cuts the board's TX line at the next frame boundary
 * (a stall: no more bytes to the host, the port stays open, the firmware keeps running and
 * receiving); SIGUSR2 closes the pty (a hang-up: the USB cable pulled, the board still powered).
 *
 * The trace (--trace FILE) is JSON lines, each with "t" (the AVR's clock, s), "wall" (the wall
 * clock since the same origin, s) and "event": start (the options, and "wall_t0", the
 * CLOCK_MONOTONIC origin), uart (the baud the firmware set up), rx (HELLO, ARM, DISARM from the
 * host, as their last byte reaches the AVR; COMMAND with --trace-frames), rx_bad, tx (INFO, ACK,
 * FAULT with the arm's state, as their delimiter leaves the AVR, "forwarded" false when the
 * host could not get it; SAMPLE with --trace-frames, with the cycles awake since the previous
 * one), tx_bad, steps_start / steps_stop (the step train starting, and its rate zero: no STEP
 * edge for 0.1 s, with the last one's time), enable, switch, dir_setup, uart_tx_overrun,
 * uart_rx_overrun, stalled, hangup, behind (the wall clock ahead of the AVR's by over 10 ms),
 * state (--trace-every), load and end (the totals).
 *
 * Exit codes: 0 stopped by a signal or --stop-at; 1 the firmware stopped or crashed (simavr's
 * cpu_Done / cpu_Crashed); 2 usage error or an unreadable ELF.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <getopt.h>
#include <inttypes.h>
#include <math.h>
#include <pty.h>
#include <signal.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "sim_avr.h"
#include "sim_elf.h"
#include "sim_io.h"
#include "sim_irq.h"
#include "sim_cycle_timers.h"
#include "avr_extint.h"
#include "avr_ioport.h"
#include "avr_uart.h"

DEFINE_FIFO(uint16_t, uart_fifo); /* the accessors of avr_uart_t's input FIFO (static inlines) */

/* The generated vector fields of the catalogue (dmdl/plants/codegen.py writes them for the
 * Python extension dmdl/plants/_native.c, which defines these two types first). */
typedef void (*rhs_fn)(const double *k, const double *x, const double *u, double *dx);
typedef struct {
    const char *key;
    rhs_fn f;
    int n;
    int m;
    int n_params;
    const char *constants;
} ModelSpec;
#include "../../dmdl/plants/_models.h"
#include "../core/frame.h"
#include "../core/rig.h" /* the message types and FAULT codes */

#define ROTARY_KEY "dmdl.plants.rotary:RotaryPendulum"

/* ---------------------------------------------------------------------------------------- */
/* options                                                                                   */
/* ---------------------------------------------------------------------------------------- */

static struct {
    /* the plant: rig_swingup.chor's `plant rotary_pendulum(L1 = 0.452, m2l2 = 0.109, I2 = 0.035)` */
    double l1, m2l2, i2, g;
    double theta2;      /* the link's angle at power-up, rad (0 up, pi hanging) */
    double theta2_dot;  /* and its rate, rad/s */
    int steps_per_rev;  /* microsteps per arm revolution (config.h: 200 x 16) */
    int encoder_cpr;    /* quadrature counts per link revolution (config.h: 4 x 1024) */
    uint32_t f_cpu;     /* Hz */
    double tick_us;     /* the physics tick, us */
    double rotor_hz;    /* the rotor's corner frequency (see rk4()) */
    const char *trace_path;
    int trace_frames;   /* trace every frame both ways (SAMPLEs and COMMANDs included) */
    double trace_every; /* s; 0: no periodic state lines */
    double limit_at, estop_at, stop_at; /* simulated s; < 0: never */
    int load;
    int verbose;
} opt = {
    .l1 = 0.452, .m2l2 = 0.109, .i2 = 0.035, .g = 9.81,
    .theta2 = M_PI, .theta2_dot = 0.0,
    .steps_per_rev = 3200, .encoder_cpr = 4096, .f_cpu = 16000000,
    .tick_us = 100.0,
    .rotor_hz = 100.0,
    .limit_at = -1, .estop_at = -1, .stop_at = -1,
};

/* ---------------------------------------------------------------------------------------- */
/* state                                                                                     */
/* ---------------------------------------------------------------------------------------- */

static avr_t *avr;
static avr_uart_t *uart0;
static FILE *trace;
static volatile sig_atomic_t g_quit, g_stall_req, g_hangup_req;
static int quit_reason_stop_at;

static uint64_t wall0_ns;           /* CLOCK_MONOTONIC at AVR cycle 0 */
static avr_cycle_count_t tick_cycles;

/* plant */
static rhs_fn plant_f;
static double plant_k[2];           /* w0sq = m2l2 g / I2, b = m2l2 L1 / I2 (rotary.py constants()) */
static double X[4];                 /* theta_r (the rotor), theta_r', theta2, theta2' */
static double steps_per_rad;

/* the stepper */
static int pin_step, pin_dir, pin_en = 0;   /* ENABLE reads low (energised) until driven */
static int64_t steps;                        /* signed microsteps since power-up */
static uint64_t steps_total, steps_ignored;  /* edges counted; edges while ENABLE was high */
static int have_step, last_dir;
static avr_cycle_count_t last_step_c;
static int moving;

/* the encoder and the switches on port D */
static int64_t enc_count, enc_target;
static avr_cycle_count_t enc_spacing;
static uint8_t portd_drive = 0x0C;           /* PD2 (limit) and PD3 (e-stop) high: released */
static int limit_on, estop_on;

/* the UART bridge */
static int pty_master = -1, pty_slave = -1;
static char pty_name[128];
static int xon = 1;
static int stalled, hung_up;
#define RXQ 8192
static uint8_t rxq[RXQ];                     /* host -> AVR, not yet on the AVR's RX line */
static size_t rxq_head, rxq_len;
static int rx_feeding;
#define TXQ 65536
static uint8_t txq[TXQ];                     /* AVR -> host, not yet taken by the pty */
static size_t txq_head, txq_len;
static uint64_t tx_lost_bytes, tx_overruns, rx_overruns;
static int baud_reported;

/* frames on the wire, decoded for the trace and the counters */
typedef struct {
    uint8_t buf[80];
    size_t len;
    int overflow;
} framer_t;
static framer_t dev_fr, host_fr;
static uint64_t n_hello, n_arm, n_disarm, n_command, n_host_bad;
static uint64_t n_info, n_sample, n_ack, n_fault, n_dev_bad, n_fault_wd, n_fault_limit;
static uint64_t n_frames_forwarded;
static int last_status = -1; /* the board's armed bit as its frames tell it (-1: not yet) */
static unsigned rate_hz;

/* CPU load */
static avr_cycle_count_t sleep_cycles;
static avr_cycle_count_t load_c0, load_awake0;  /* at the previous SAMPLE */
static int load_have;
typedef struct {
    uint64_t periods, awake, cycles, max_awake;
} load_acc_t;
static load_acc_t load_armed, load_disarmed;

/* real time */
static double max_lag_s;
static uint64_t behind_reports;
static double last_behind_report = -1e9;

static double next_state_trace;

/* ---------------------------------------------------------------------------------------- */
/* helpers                                                                                   */
/* ---------------------------------------------------------------------------------------- */

static uint64_t mono_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000000ull + (uint64_t)ts.tv_nsec;
}

static double cyc_s(avr_cycle_count_t c)
{
    return (double)c / (double)opt.f_cpu;
}

static double now_s(void)
{
    return cyc_s(avr->cycle);
}

static void die_usage(const char *fmt, ...)
{
    va_list ap;
    va_start(ap, fmt);
    fputs("simrig: error: ", stderr);
    vfprintf(stderr, fmt, ap);
    fputs(" (simrig --help for the options)\n", stderr);
    va_end(ap);
    exit(2);
}

/* One JSON line of the trace: {"t": ..., "event": ..., <fields>} */
static int ev_begin(const char *event)
{
    if (!trace)
        return 0;
    /* t: the AVR's clock; wall: the wall clock since the same origin (they differ by the lag) */
    double wall = wall0_ns ? (double)(mono_ns() - wall0_ns) * 1e-9 : 0.0;
    fprintf(trace, "{\"t\": %.7f, \"wall\": %.6f, \"event\": \"%s\"", now_s(), wall, event);
    return 1;
}

static void ev_end(void)
{
    fputs("}\n", trace);
    fflush(trace);
}

static void ev_simple(const char *event)
{
    if (ev_begin(event))
        ev_end();
}

/* ---------------------------------------------------------------------------------------- */
/* the plant                                                                                 */
/* ---------------------------------------------------------------------------------------- */

/*
 * The arm's acceleration, from the step train.
 *
 * The stepper never misses a step, so the arm's angle is the staircase steps / steps_per_rad
 * (theta1 in the trace and the reports).  The link, though, feels the arm's acceleration
 * (theta1ddot = u in (3.16)), and a staircase has none between its steps and an infinite one
 * at each.  A real rotor follows its commanded microstep through the stiffness of its
 * magnetic detent, a spring, damped by the driver's current loop and the load: a second-order
 * low-pass of the staircase.  simrig models exactly that, critically damped at --rotor-hz
 * (default 100 Hz, the order of a NEMA-17's resonance with a light arm):
 *
 *     theta_r'' = w^2 (steps / steps_per_rad - theta_r) - 2 w theta_r',    w = 2 pi rotor_hz,
 *
 * and drives the link with theta_r'' (and theta_r' in the centrifugal term).  Why this rather
 * than differencing the step times: a step train from a timer tick (a Bresenham or phase
 * accumulator generator) has intervals that jitter by a whole tick, 25 % at 2.5 kHz of steps
 * from a 10 kHz tick, and the velocity read off single intervals carries that jitter into the
 * link; the low-pass keeps what a rotor keeps.  What it costs: the rotor lags the staircase by
 * 2 / w in time (3.2 ms at 100 Hz: a fifth of a sample period at 60 Hz), with a position error
 * of 2 v / w (1.6 steps at 1 rad/s), and no error at all at rest; its integral follows the steps
 * exactly, so the impulse the link receives from a whole manoeuvre (the -b cos(theta2) dv of
 * (3.16)) is the step train's.  The timing of the steps is exact to the AVR cycle (62.5 ns);
 * they are sampled at each physics tick (100 us by default), 60 times faster than w.
 */
#define REST_S 0.1 /* no step for this long: the step rate is zero (under 0.02 rad/s at 3200 steps/rev) */

static double rotor_w; /* rad/s */

/* the rotor and the link together: x = (theta_r, theta_r', theta2, theta2'); the staircase
 * target is held over the tick */
static void rotor_link_f(const double *x, double target, double *dx)
{
    const double u[1] = {rotor_w * rotor_w * (target - x[0]) - 2.0 * rotor_w * x[1]};
    plant_f(plant_k, x, u, dx); /* dx[0] = theta_r', dx[1] = u: the model's theta1ddot = u */
}

static void rk4(double h, double target)
{
    double k1[4], k2[4], k3[4], k4[4], y[4];
    rotor_link_f(X, target, k1);
    for (int i = 0; i < 4; i++)
        y[i] = X[i] + 0.5 * h * k1[i];
    rotor_link_f(y, target, k2);
    for (int i = 0; i < 4; i++)
        y[i] = X[i] + 0.5 * h * k2[i];
    rotor_link_f(y, target, k3);
    for (int i = 0; i < 4; i++)
        y[i] = X[i] + h * k3[i];
    rotor_link_f(y, target, k4);
    for (int i = 0; i < 4; i++)
        X[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
}

/* ---------------------------------------------------------------------------------------- */
/* port D: the encoder and the switches                                                      */
/* ---------------------------------------------------------------------------------------- */

static void portd_set(int pin, int value)
{
    uint8_t mask = (uint8_t)(1u << pin);
    uint8_t was = portd_drive;
    portd_drive = value ? (portd_drive | mask) : (portd_drive & ~mask);
    /* the external state wins over the firmware's pull-up bits whenever it rewrites PORTD or
     * DDRD (avr_ioport_update_irqs), as a driven line does over a pull-up */
    avr_ioport_external_t ext = {.name = 'D', .mask = 0x0F, .value = portd_drive};
    avr_ioctl(avr, AVR_IOCTL_IOPORT_SET_EXTERNAL('D'), &ext);
    if ((was ^ portd_drive) & mask)
        avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), pin), value ? 1 : 0);
}

/* Quadrature phase of a count: A leads B for positive rotation, 00 10 11 01. */
static void encoder_drive(void)
{
    int q = (int)(enc_count & 3);
    portd_set(0, q == 1 || q == 2);
    portd_set(1, q == 2 || q == 3);
}

static avr_cycle_count_t encoder_timer(avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)a;
    (void)param;
    if (enc_count == enc_target)
        return 0;
    enc_count += enc_target > enc_count ? 1 : -1; /* one edge at a time, as a real encoder */
    encoder_drive();
    return enc_count == enc_target ? 0 : when + enc_spacing;
}

/* The counts the link's angle is worth (cell edges half-way between counts, so the hanging
 * link sits mid-cell and reads ENCODER_CPR/2 without flicker); the count is incremental, from
 * ENCODER_CPR/2 at power-up whatever --theta2 says, as the firmware assumes. */
static int64_t encoder_position(void)
{
    double p = (X[2] - opt.theta2) * opt.encoder_cpr / (2.0 * M_PI) + opt.encoder_cpr / 2;
    return (int64_t)floor(p + 0.5);
}

static void encoder_update(void)
{
    enc_target = encoder_position();
    int64_t n = enc_target - enc_count;
    if (n < 0)
        n = -n;
    avr_cycle_timer_cancel(avr, encoder_timer, NULL);
    if (n == 0)
        return;
    /* spread the edges the tick's motion is worth over the next tick (at most 100 us late at
     * the default tick); no closer than 8 cycles (2 MHz of edges: no real encoder is faster) */
    enc_spacing = tick_cycles / (avr_cycle_count_t)n;
    if (enc_spacing < 8)
        enc_spacing = 8;
    avr_cycle_timer_register(avr, enc_spacing / 2 + 1, encoder_timer, NULL);
}

static void switch_set(int pin, const char *name, int asserted)
{
    portd_set(pin, !asserted);
    if (ev_begin("switch")) {
        fprintf(trace, ", \"pin\": \"%s\", \"asserted\": %s, \"steps\": %" PRId64, name,
                asserted ? "true" : "false", steps);
        ev_end();
    }
}

/* ---------------------------------------------------------------------------------------- */
/* port A: the stepper driver                                                                */
/* ---------------------------------------------------------------------------------------- */

static void steps_event(const char *what)
{
    if (ev_begin(what)) {
        fprintf(trace, ", \"last_step_t\": %.7f, \"steps\": %" PRId64 ", \"theta1\": %.6f",
                have_step ? cyc_s(last_step_c) : -1.0, steps, steps / steps_per_rad);
        if (!strcmp(what, "steps_start"))
            fprintf(trace, ", \"dir\": %d", last_dir);
        ev_end();
    }
}

static void pin_step_notify(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    int v = value & 1;
    if (v && !pin_step) { /* rising edge = one microstep */
        if (pin_en) {
            steps_ignored++; /* the driver is off (ENABLE high): the motor does not move */
        } else {
            int dir = pin_dir ? 1 : -1;
            avr_cycle_count_t c = avr->cycle;
            last_step_c = c;
            last_dir = dir;
            have_step = 1;
            steps += dir;
            steps_total++;
            if (!moving) {
                moving = 1;
                steps_event("steps_start");
            }
        }
    }
    pin_step = v;
}

static uint64_t dir_setup_violations;

static void pin_dir_notify(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    int v = value & 1;
    if (v != pin_dir && have_step && last_step_c == avr->cycle) {
        /* DIR changed by the very write that raised STEP (simavr notifies PA0 first, so the
         * step went the old way): a real driver needs DIR some 200 ns before the edge */
        dir_setup_violations++;
        if (ev_begin("dir_setup")) {
            fprintf(trace, ", \"steps\": %" PRId64, steps);
            ev_end();
        }
    }
    pin_dir = v;
}

static void pin_en_notify(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    int v = value & 1;
    if (v != pin_en && ev_begin("enable")) {
        fprintf(trace, ", \"energised\": %s", v ? "false" : "true");
        ev_end();
    }
    pin_en = v;
}

/* ---------------------------------------------------------------------------------------- */
/* frames on the wire (docs/protocol.md), decoded for the trace only                        */
/* ---------------------------------------------------------------------------------------- */

/* crc16() and cobs_decode() are the firmware's own (core/frame.c): the trace decodes the wire
 * with the code that wrote it, and there is one copy to keep right. */

static float f32_at(const uint8_t *p)
{
    float f;
    memcpy(&f, p, 4); /* little-endian on the wire and on x86 and arm64 hosts */
    return f;
}

static void hex_field(const framer_t *fr)
{
    fputs(", \"wire\": \"", trace);
    for (size_t i = 0; i < fr->len; i++)
        fprintf(trace, "%02x", fr->buf[i]);
    fputs("00\"", trace);
}

/* Decode one frame (its delimiter removed); returns its type, 0 if it is not a valid frame. */
static int frame_decode(const framer_t *fr, uint8_t *d, int *n)
{
    if (fr->overflow || fr->len == 0)
        return 0;
    *n = cobs_decode(fr->buf, fr->len, d, FRAME_MAX);
    if (*n < FRAME_MIN)
        return 0;
    uint16_t crc = (uint16_t)(d[*n - 2] | (d[*n - 1] << 8));
    if (crc16(d, (size_t)*n - 2) != crc)
        return 0;
    return d[0];
}

static uint64_t last_period_awake; /* awake cycles between the last two SAMPLEs (0: none yet) */

static void load_sample(int armed)
{
    avr_cycle_count_t c = avr->cycle, awake = c - sleep_cycles;
    last_period_awake = load_have ? awake - load_awake0 : 0;
    if (load_have) {
        uint64_t dc = c - load_c0, da = awake - load_awake0;
        if (armed) {
            load_armed.periods++;
            load_armed.cycles += dc;
            load_armed.awake += da;
            if (da > load_armed.max_awake)
                load_armed.max_awake = da;
        } else {
            load_disarmed.periods++;
            load_disarmed.cycles += dc;
            load_disarmed.awake += da;
            if (da > load_disarmed.max_awake)
                load_disarmed.max_awake = da;
        }
    }
    load_have = 1;
    load_c0 = c;
    load_awake0 = awake;
}

/* A frame from the AVR, at its delimiter (before the delimiter goes to the pty). */
static void device_frame(const framer_t *fr, int forwarded)
{
    uint8_t d[FRAME_MAX];
    int n = 0;
    int type = frame_decode(fr, d, &n);
    if (fr->len == 0)
        return; /* a lone 0x00 (allowed: it ends a partial frame at the host) */
    if (!type) {
        n_dev_bad++;
        if (ev_begin("tx_bad")) {
            fprintf(trace, ", \"forwarded\": %s", forwarded ? "true" : "false");
            hex_field(fr);
            ev_end();
        }
        return;
    }
    if (forwarded)
        n_frames_forwarded++;
    unsigned seq = (unsigned)(d[1] | (d[2] << 8));
    const uint8_t *p = d + 3;
    int plen = n - 5;
    const char *fwd = forwarded ? "true" : "false";
    if (type == MSG_SAMPLE && plen >= 13) {
        n_sample++;
        int status = p[4];
        last_status = status;
        load_sample(status & 1);
        if (opt.trace_frames && ev_begin("tx")) {
            uint32_t us = (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
            fprintf(trace, ", \"type\": \"SAMPLE\", \"seq\": %u, \"device_time_us\": %" PRIu32
                    ", \"status\": %d, \"motor_angle\": %.6g, \"motor_velocity\": %.6g, \"counts\": [",
                    seq, us, status, f32_at(p + 5), f32_at(p + 9));
            for (int i = 0; 13 + 2 * i + 1 < plen; i++)
                fprintf(trace, "%s%u", i ? ", " : "", (unsigned)(p[13 + 2 * i] | (p[14 + 2 * i] << 8)));
            fprintf(trace, "], \"awake_cycles\": %" PRIu64 ", \"forwarded\": %s", last_period_awake, fwd);
            hex_field(fr);
            ev_end();
        }
        return;
    }
    if (!ev_begin("tx"))
        goto count;
    if (type == MSG_INFO && plen >= 12) {
        fprintf(trace, ", \"type\": \"INFO\", \"seq\": %u, \"proto\": %u, \"channels\": %u, \"adc_bits\": %u, "
                "\"flags\": %u, \"sample_rate_hz\": %u, \"watchdog_ms\": %u, \"u_max\": %.6g, \"name\": \"",
                seq, p[0], p[1], p[2], p[3], (unsigned)(p[4] | (p[5] << 8)), (unsigned)(p[6] | (p[7] << 8)),
                f32_at(p + 8));
        for (int i = 12; i < plen; i++)
            fputc(p[i] >= 0x20 && p[i] < 0x7f && p[i] != '"' && p[i] != '\\' ? p[i] : '?', trace);
        fputc('"', trace);
    } else if (type == MSG_ACK && plen == 1) {
        fprintf(trace, ", \"type\": \"ACK\", \"seq\": %u, \"acked\": %u", seq, p[0]);
    } else if (type == MSG_FAULT && plen == 2) {
        fprintf(trace, ", \"type\": \"FAULT\", \"seq\": %u, \"code\": %u, \"detail\": %u, \"steps\": %" PRId64
                ", \"theta1\": %.6f, \"theta1_dot\": %.6f, \"theta2\": %.6f",
                seq, p[0], p[1], steps, steps / steps_per_rad, X[1], X[2]);
    } else {
        fprintf(trace, ", \"type\": \"0x%02x\", \"seq\": %u, \"payload_len\": %d", type, seq, plen);
    }
    fprintf(trace, ", \"forwarded\": %s", fwd);
    if (opt.trace_frames)
        hex_field(fr);
    ev_end();
count:
    if (type == MSG_INFO && plen >= 12) {
        n_info++;
        rate_hz = (unsigned)(p[4] | (p[5] << 8));
    } else if (type == MSG_ACK) {
        n_ack++;
        if (plen == 1 && (p[0] == MSG_ARM || p[0] == MSG_DISARM))
            last_status = p[0] == MSG_ARM ? 1 : 0;
    } else if (type == MSG_FAULT) {
        n_fault++;
        if (plen == 2 && p[0] == FAULT_WATCHDOG)
            n_fault_wd++;
        if (plen == 2 && p[0] == FAULT_LIMIT)
            n_fault_limit++;
        if (plen == 2 && p[0] != FAULT_FRAME_ERRORS)
            last_status = 0; /* every FAULT but the frame-error report disarms (the e-stop too) */
    }
}

/* A frame from the host, at its delimiter (as its last byte enters the AVR's RX line). */
static void host_frame(const framer_t *fr)
{
    uint8_t d[FRAME_MAX];
    int n = 0;
    if (fr->len == 0)
        return;
    int type = frame_decode(fr, d, &n);
    const char *name = type == MSG_HELLO ? "HELLO" : type == MSG_ARM ? "ARM" : type == MSG_DISARM ? "DISARM"
                     : type == MSG_COMMAND ? "COMMAND" : NULL;
    if (!type || !name) {
        n_host_bad++;
        if (ev_begin("rx_bad")) {
            hex_field(fr);
            ev_end();
        }
        return;
    }
    unsigned seq = (unsigned)(d[1] | (d[2] << 8));
    switch (type) {
    case MSG_HELLO: n_hello++; break;
    case MSG_ARM: n_arm++; break;
    case MSG_DISARM: n_disarm++; break;
    default: n_command++; break;
    }
    if (type == MSG_COMMAND && !opt.trace_frames)
        return;
    if (ev_begin("rx")) {
        fprintf(trace, ", \"type\": \"%s\", \"seq\": %u", name, seq);
        if (type == MSG_COMMAND && n == 9)
            fprintf(trace, ", \"u\": %.7g", f32_at(d + 3));
        if (opt.trace_frames)
            hex_field(fr);
        ev_end();
    }
}

static int framer_push(framer_t *fr, uint8_t b)
{
    if (b == 0)
        return 1;
    if (fr->len < sizeof fr->buf)
        fr->buf[fr->len++] = b;
    else
        fr->overflow = 1;
    return 0;
}

static void framer_reset(framer_t *fr)
{
    fr->len = 0;
    fr->overflow = 0;
}

/* ---------------------------------------------------------------------------------------- */
/* the UART bridge                                                                           */
/* ---------------------------------------------------------------------------------------- */

static void pty_flush(void)
{
    while (txq_len && pty_master >= 0) {
        size_t chunk = txq_len;
        if (txq_head + chunk > TXQ)
            chunk = TXQ - txq_head;
        ssize_t w = write(pty_master, txq + txq_head, chunk);
        if (w <= 0)
            break; /* EAGAIN: the host is not reading; keep the bytes for later */
        txq_head = (txq_head + (size_t)w) % TXQ;
        txq_len -= (size_t)w;
    }
}

static void check_baud(void)
{
    /* the contract: 115200 baud 8N1 with U2X0 = 1, UBRR0 = 16 (117 647 baud, +2.1 %) */
    unsigned ubrr = avr->data[0xC4] | ((avr->data[0xC5] & 0x0F) << 8);
    int u2x = (avr->data[0xC0] >> 1) & 1;
    double baud = (double)opt.f_cpu / ((u2x ? 8.0 : 16.0) * (ubrr + 1));
    baud_reported = 1;
    if (ev_begin("uart")) {
        fprintf(trace, ", \"ubrr\": %u, \"u2x\": %d, \"baud\": %.0f", ubrr, u2x, baud);
        ev_end();
    }
    if (fabs(baud / 115200.0 - 1.0) > 0.035)
        fprintf(stderr, "simrig: warning: UART0 runs at %.0f baud (UBRR0 = %u, U2X0 = %d), not 115200: "
                "a host at 115200 would not read a real board\n", baud, ubrr, u2x);
}

/* UART_IRQ_OUTPUT: a byte the firmware wrote to UDR0 */
static void uart_out_hook(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    uint8_t b = (uint8_t)value;
    if (!baud_reported)
        check_baud();
    /* simavr counts the byte before it is raised here: tx_cnt is the bytes still being sent.
     * A real USART holds one in UDR and one in the shift register and ignores a write when
     * both are full (UDRE clear); simavr would send it anyway, so drop it here and say so. */
    if (uart0 && uart0->tx_cnt >= 2) {
        tx_overruns++;
        if (ev_begin("uart_tx_overrun")) {
            fprintf(trace, ", \"byte\": %u, \"pending\": %u", b, uart0->tx_cnt);
            ev_end();
        }
        return;
    }
    if (g_stall_req && dev_fr.len == 0 && !stalled) {
        stalled = 1; /* cut the TX line at a frame boundary */
        ev_simple("stalled");
    }
    int forwarded = !stalled && !hung_up;
    if (framer_push(&dev_fr, b)) {
        device_frame(&dev_fr, forwarded);
        framer_reset(&dev_fr);
    }
    if (!forwarded)
        return;
    if (txq_len == TXQ) {
        tx_lost_bytes++;
        return;
    }
    txq[(txq_head + txq_len) % TXQ] = b;
    txq_len++;
    pty_flush();
}

static void uart_xon_hook(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    (void)value;
    xon = 1;
}

static void uart_xoff_hook(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    if (value)
        xon = 0;
}

/* Host bytes enter the AVR's RX line one byte time apart, as on a real wire; simavr's 64-byte
 * input FIFO would otherwise hide a firmware that reads UDR0 too slowly, so a byte that
 * arrives while the two-byte receive buffer of a real USART is still full is an overrun: it
 * is dropped and reported. */
static avr_cycle_count_t rx_feed_timer(avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)a;
    (void)param;
    if (!rxq_len || hung_up) {
        rx_feeding = 0;
        return 0;
    }
    if (xon) {
        uint8_t b = rxq[rxq_head];
        rxq_head = (rxq_head + 1) % RXQ;
        rxq_len--;
        if (uart0 && uart_fifo_get_read_size(&uart0->input) >= 2) {
            rx_overruns++;
            if (ev_begin("uart_rx_overrun")) {
                fprintf(trace, ", \"byte\": %u, \"unread\": %u", b, (unsigned)uart_fifo_get_read_size(&uart0->input));
                ev_end();
            }
        } else {
            avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT), b);
        }
        if (framer_push(&host_fr, b)) {
            host_frame(&host_fr);
            framer_reset(&host_fr);
        }
    }
    avr_cycle_count_t cpb = uart0 && uart0->cycles_per_byte ? uart0->cycles_per_byte : 1600;
    return when + cpb;
}

static void pty_poll(void)
{
    if (pty_master < 0)
        return;
    while (rxq_len < RXQ) {
        size_t room = RXQ - rxq_len, at = (rxq_head + rxq_len) % RXQ;
        if (at + room > RXQ)
            room = RXQ - at;
        ssize_t r = read(pty_master, rxq + at, room);
        if (r <= 0)
            break; /* EAGAIN, or EIO while no host has the pty open */
        rxq_len += (size_t)r;
    }
    if (rxq_len && !rx_feeding) {
        rx_feeding = 1;
        avr_cycle_timer_register(avr, 1, rx_feed_timer, NULL);
    }
    pty_flush();
}

static void hang_up(void)
{
    if (hung_up)
        return;
    hung_up = 1;
    close(pty_master);
    close(pty_slave);
    pty_master = pty_slave = -1;
    rxq_len = 0;
    txq_len = 0;
    ev_simple("hangup");
}

/* ---------------------------------------------------------------------------------------- */
/* the physics tick: plant, encoder, switches, pty, real time                                */
/* ---------------------------------------------------------------------------------------- */

static void state_event(void)
{
    if (ev_begin("state")) {
        fprintf(trace, ", \"theta1\": %.7f, \"theta1_dot\": %.7f, \"theta2\": %.7f, \"theta2_dot\": %.7f, "
                "\"steps\": %" PRId64 ", \"count\": %" PRId64, steps / steps_per_rad, X[1], X[2], X[3], steps,
                enc_count);
        ev_end();
    }
}

static void throttle(avr_cycle_count_t when)
{
    uint64_t avr_ns = (uint64_t)((double)when * 1e9 / opt.f_cpu);
    uint64_t wall_ns = mono_ns() - wall0_ns;
    if (avr_ns > wall_ns + 150000) {
        /* ahead of the wall clock: wait for it (to the absolute instant, so that the
         * scheduler's overshoot does not accumulate) */
        uint64_t target = wall0_ns + avr_ns;
        struct timespec ts = {.tv_sec = (time_t)(target / 1000000000ull), .tv_nsec = (long)(target % 1000000000ull)};
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR && !g_quit)
            ;
    } else if (wall_ns > avr_ns && cyc_s(when) < 0.05) {
        wall0_ns += wall_ns - avr_ns; /* the simulator's own start-up (page faults, lazy binding) */
    } else if (wall_ns > avr_ns) {
        double lag = (double)(wall_ns - avr_ns) * 1e-9;
        if (lag > max_lag_s)
            max_lag_s = lag;
        double t = cyc_s(when);
        if (lag > 0.010 && t - last_behind_report > 1.0) {
            last_behind_report = t;
            behind_reports++;
            fprintf(stderr, "simrig: behind real time by %.1f ms at t = %.3f s (the host checks the board's "
                    "clock against its own)\n", lag * 1e3, t);
            if (ev_begin("behind")) {
                fprintf(trace, ", \"lag_ms\": %.3f", lag * 1e3);
                ev_end();
            }
        }
    }
}

static const char *elf_path;
static int start_traced;

/* a JSON string of a path (quotes, backslashes and control bytes escaped) */
static void json_str(const char *key, const char *v)
{
    fprintf(trace, ", \"%s\": \"", key);
    for (const unsigned char *p = (const unsigned char *)v; *p; p++) {
        if (*p == '"' || *p == '\\')
            fprintf(trace, "\\%c", *p);
        else if (*p < 0x20)
            fprintf(trace, "\\u%04x", *p);
        else
            fputc(*p, trace);
    }
    fputc('"', trace);
}

static void start_event(void)
{
    if (ev_begin("start")) {
        json_str("pty", pty_name);
        json_str("elf", elf_path);
        fprintf(trace, ", \"wall_t0\": %.9f, \"f_cpu\": %" PRIu32
                ", \"tick_us\": %g, \"rotor_hz\": %g, \"l1\": %g, \"m2l2\": %g, \"i2\": %g, \"g\": %g, \"theta2\": %.9g, "
                "\"steps_per_rev\": %d, \"encoder_cpr\": %d, \"limit_at\": %g, \"estop_at\": %g",
                wall0_ns * 1e-9, opt.f_cpu, opt.tick_us, opt.rotor_hz, opt.l1, opt.m2l2, opt.i2, opt.g,
                opt.theta2, opt.steps_per_rev, opt.encoder_cpr, opt.limit_at, opt.estop_at);
        ev_end();
    }
}

static avr_cycle_count_t physics_tick(avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)a;
    (void)param;
    if (!wall0_ns) {
        /* the real-time origin: here, not before the first instruction, so that loading and
         * the first page faults of the simulator do not count as lag (nor, for 50 ms, what
         * follows: see throttle()) */
        wall0_ns = mono_ns() - (uint64_t)((double)when * 1e9 / opt.f_cpu);
    }
    if (!start_traced && cyc_s(when) >= 0.05) {
        start_traced = 1;
        start_event(); /* wall_t0 is final now */
    }
    double h = cyc_s(tick_cycles);
    rk4(h, steps / steps_per_rad);
    encoder_update();

    double t = cyc_s(when);
    if (moving && cyc_s(when - last_step_c) > REST_S) {
        moving = 0;
        steps_event("steps_stop"); /* the step rate is zero (since last_step_t) */
    }
    if (opt.limit_at >= 0 && !limit_on && t >= opt.limit_at) {
        limit_on = 1;
        switch_set(2, "limit", 1);
    }
    if (opt.estop_at >= 0 && !estop_on && t >= opt.estop_at) {
        estop_on = 1;
        switch_set(3, "estop", 1);
    }
    if (opt.trace_every > 0 && t >= next_state_trace) {
        next_state_trace += opt.trace_every;
        state_event();
    }
    if (g_hangup_req)
        hang_up();
    if (g_stall_req && !stalled && dev_fr.len == 0) {
        stalled = 1;
        ev_simple("stalled");
    }
    pty_poll();
    throttle(when);
    if (opt.stop_at >= 0 && t >= opt.stop_at) {
        quit_reason_stop_at = 1;
        g_quit = 1;
    }
    return when + tick_cycles;
}

/* simavr calls this instead of sleeping when the core sleeps until its next timer: count the
 * cycles (the CPU load is the share not asleep); the physics tick does the real-time wait. */
static void avr_sleep_hook(avr_t *a, avr_cycle_count_t how_long)
{
    (void)a;
    sleep_cycles += how_long + 1; /* avr_callback_run_raw adds 1 + how_long to the cycle count */
}

/* ---------------------------------------------------------------------------------------- */
/* the report                                                                                */
/* ---------------------------------------------------------------------------------------- */

static void load_fields(FILE *f, const char *name, const load_acc_t *l)
{
    double per = l->periods ? (double)l->awake / (double)l->periods : 0.0;
    double frac = l->cycles ? (double)l->awake / (double)l->cycles : 0.0;
    fprintf(f, ", \"%s\": {\"periods\": %" PRIu64 ", \"cycles\": %" PRIu64 ", \"awake_cycles\": %" PRIu64
            ", \"awake_cycles_per_period\": %.1f, \"max_awake_cycles\": %" PRIu64 ", \"load\": %.5f}", name,
            l->periods, l->cycles, l->awake, per, l->max_awake, frac);
}

static void report_load(void)
{
    avr_cycle_count_t c = avr->cycle;
    double total = c ? (double)(c - sleep_cycles) / (double)c : 0.0;
    double period = rate_hz ? (double)opt.f_cpu / rate_hz : 0.0;
    if (ev_begin("load")) {
        fprintf(trace, ", \"rate_hz\": %u, \"cycles_per_period\": %.1f, \"cycles\": %" PRIu64
                ", \"awake_cycles\": %" PRIu64 ", \"overall_load\": %.5f", rate_hz, period, (uint64_t)c,
                (uint64_t)(c - sleep_cycles), total);
        load_fields(trace, "armed", &load_armed);
        load_fields(trace, "disarmed", &load_disarmed);
        ev_end();
    }
    if (opt.load) {
        printf("simrig: CPU load over %.3f s: %.2f %% awake", cyc_s(c), 100.0 * total);
        if (rate_hz)
            printf(" (%u Hz: %.0f cycles per sample period)", rate_hz, period);
        printf("\n");
        const load_acc_t *ls[2] = {&load_armed, &load_disarmed};
        const char *names[2] = {"armed", "disarmed"};
        for (int i = 0; i < 2; i++) {
            if (!ls[i]->periods)
                continue;
            printf("simrig:   %-8s %" PRIu64 " periods, %.0f awake cycles per period (%.2f %%), max %" PRIu64 "\n",
                   names[i], ls[i]->periods, (double)ls[i]->awake / ls[i]->periods,
                   100.0 * ls[i]->awake / (double)ls[i]->cycles, ls[i]->max_awake);
        }
        fflush(stdout);
    }
}

static void report_end(const char *reason)
{
    if (!ev_begin("end"))
        return;
    fprintf(trace, ", \"reason\": \"%s\", \"steps\": %" PRId64 ", \"steps_total\": %" PRIu64
            ", \"steps_ignored\": %" PRIu64 ", \"last_step_t\": %.7f, \"theta1\": %.6f, \"theta2\": %.6f"
            ", \"hello\": %" PRIu64 ", \"arm\": %" PRIu64 ", \"disarm\": %" PRIu64 ", \"commands\": %" PRIu64
            ", \"host_bad\": %" PRIu64 ", \"info\": %" PRIu64 ", \"samples\": %" PRIu64 ", \"acks\": %" PRIu64
            ", \"faults\": %" PRIu64 ", \"device_bad\": %" PRIu64 ", \"frames_forwarded\": %" PRIu64
            ", \"tx_overruns\": %" PRIu64 ", \"rx_overruns\": %" PRIu64 ", \"tx_lost_bytes\": %" PRIu64
            ", \"watchdog_faults\": %" PRIu64 ", \"limit_faults\": %" PRIu64 ", \"armed\": %s"
            ", \"dir_setup_violations\": %" PRIu64
            ", \"max_lag_ms\": %.3f, \"behind_reports\": %" PRIu64,
            reason, steps, steps_total, steps_ignored, have_step ? cyc_s(last_step_c) : -1.0,
            steps / steps_per_rad, X[2], n_hello, n_arm, n_disarm, n_command, n_host_bad, n_info, n_sample,
            n_ack, n_fault, n_dev_bad, n_frames_forwarded, tx_overruns, rx_overruns, tx_lost_bytes,
            n_fault_wd, n_fault_limit, last_status == 1 ? "true" : "false", dir_setup_violations, max_lag_s * 1e3, behind_reports);
    ev_end();
}

/* ---------------------------------------------------------------------------------------- */
/* main                                                                                      */
/* ---------------------------------------------------------------------------------------- */

/* simavr's messages go to stderr (stdout is the pty path and the report), and its ELF
 * loader's chatter (logged with no core, at LOG_DEBUG) only with --verbose. */
static void logger(avr_t *a, const int level, const char *format, va_list ap)
{
    int limit = a ? a->log : (opt.verbose ? LOG_DEBUG : LOG_ERROR);
    if (level <= limit)
        vfprintf(stderr, format, ap);
}

static void on_signal(int sig)
{
    if (sig == SIGUSR1)
        g_stall_req = 1;
    else if (sig == SIGUSR2)
        g_hangup_req = 1;
    else
        g_quit = 1;
}

static const char USAGE[] =
    "usage: simrig [options] FIRMWARE.elf\n"
    "\n"
    "Run the rig firmware on simavr's ATmega2560 in real time, its UART0 bridged to a pty (the\n"
    "path is the first line on stdout), on a simulated rotary pendulum.\n"
    "\n"
    "plant (the catalogue's rotary_pendulum; defaults: scripts/rig_swingup.chor's plant line):\n"
    "  --l1 M            arm length L1 (0.452)\n"
    "  --m2l2 KGM        link mass x centre-of-mass distance (0.109)\n"
    "  --i2 KGM2         link inertia about its joint (0.035)\n"
    "  --g N/KG          gravity (9.81)\n"
    "  --theta2 RAD      link angle at power-up, 0 up, pi hanging (pi)\n"
    "  --theta2-dot R/S  link rate at power-up (0)\n"
    "board (firmware/config.h's defaults):\n"
    "  --steps-per-rev N microsteps per arm revolution (3200)\n"
    "  --encoder-cpr N   quadrature counts per link revolution (4096)\n"
    "  --f-cpu HZ        clock (16000000)\n"
    "simulation:\n"
    "  --tick-us US      physics tick, at most 1000 (100)\n"
    "  --rotor-hz HZ     the rotor follows the microsteps as a critically damped 2nd-order\n"
    "                    low-pass at this frequency, 5 to 1000 (100)\n"
    "  --limit-at S      assert the limit switch (PD2 low) at simulated time S\n"
    "  --estop-at S      assert the e-stop (PD3 low) at simulated time S\n"
    "  --stop-at S       exit 0 at simulated time S\n"
    "  --trace FILE      JSON lines of events (frames, faults, steps starting and stopping, switches)\n"
    "  --trace-frames    trace every frame both ways, SAMPLEs and COMMANDs too, with its wire bytes\n"
    "  --trace-every S   trace the plant's state every S simulated seconds\n"
    "  --load            print the CPU load (cycles awake per sample period) on exit\n"
    "  --verbose         simavr's own trace messages on stderr\n"
    "\n"
    "Signals: SIGINT, SIGTERM stop it (exit 0); SIGUSR1 cuts the board's TX line at the next frame\n"
    "(a stall); SIGUSR2 closes the pty (a hang-up; the board keeps running).\n";

static double num_arg(const char *name, const char *s, double lo, double hi)
{
    char *end;
    errno = 0;
    double v = strtod(s, &end);
    if (errno || end == s || *end || !isfinite(v))
        die_usage("--%s: expected a number, got '%s'", name, s);
    if (v < lo || v > hi)
        die_usage("--%s: %s is outside [%g, %g]", name, s, lo, hi);
    return v;
}

int main(int argc, char **argv)
{
    enum { O_L1 = 256, O_M2L2, O_I2, O_G, O_TH2, O_TH2D, O_SPR, O_CPR, O_FCPU, O_TICK, O_ROTOR, O_LIMIT, O_ESTOP,
           O_STOP, O_TRACE, O_TRACE_FRAMES, O_TRACE_EVERY, O_LOAD, O_VERBOSE, O_HELP };
    static const struct option longopts[] = {
        {"l1", required_argument, 0, O_L1}, {"m2l2", required_argument, 0, O_M2L2},
        {"i2", required_argument, 0, O_I2}, {"g", required_argument, 0, O_G},
        {"theta2", required_argument, 0, O_TH2}, {"theta2-dot", required_argument, 0, O_TH2D},
        {"steps-per-rev", required_argument, 0, O_SPR}, {"encoder-cpr", required_argument, 0, O_CPR},
        {"f-cpu", required_argument, 0, O_FCPU}, {"tick-us", required_argument, 0, O_TICK},
        {"rotor-hz", required_argument, 0, O_ROTOR},
        {"limit-at", required_argument, 0, O_LIMIT}, {"estop-at", required_argument, 0, O_ESTOP},
        {"stop-at", required_argument, 0, O_STOP}, {"trace", required_argument, 0, O_TRACE},
        {"trace-frames", no_argument, 0, O_TRACE_FRAMES}, {"trace-every", required_argument, 0, O_TRACE_EVERY},
        {"load", no_argument, 0, O_LOAD}, {"verbose", no_argument, 0, O_VERBOSE},
        {"help", no_argument, 0, O_HELP}, {0, 0, 0, 0},
    };
    int c;
    opterr = 0;
    while ((c = getopt_long(argc, argv, ":h", longopts, NULL)) != -1) {
        switch (c) {
        case O_L1: opt.l1 = num_arg("l1", optarg, 1e-6, 1e3); break;
        case O_M2L2: opt.m2l2 = num_arg("m2l2", optarg, -1e3, 1e3); break;
        case O_I2: opt.i2 = num_arg("i2", optarg, 1e-9, 1e3); break;
        case O_G: opt.g = num_arg("g", optarg, 1e-6, 1e3); break;
        case O_TH2: opt.theta2 = num_arg("theta2", optarg, -1e3, 1e3); break;
        case O_TH2D: opt.theta2_dot = num_arg("theta2-dot", optarg, -1e3, 1e3); break;
        case O_SPR: opt.steps_per_rev = (int)num_arg("steps-per-rev", optarg, 1, 1e6); break;
        case O_CPR: opt.encoder_cpr = (int)num_arg("encoder-cpr", optarg, 4, 1 << 20); break;
        case O_FCPU: opt.f_cpu = (uint32_t)num_arg("f-cpu", optarg, 1e5, 1e8); break;
        case O_TICK: opt.tick_us = num_arg("tick-us", optarg, 1, 1000); break;
        case O_ROTOR: opt.rotor_hz = num_arg("rotor-hz", optarg, 5, 1000); break;
        case O_LIMIT: opt.limit_at = num_arg("limit-at", optarg, 0, 1e7); break;
        case O_ESTOP: opt.estop_at = num_arg("estop-at", optarg, 0, 1e7); break;
        case O_STOP: opt.stop_at = num_arg("stop-at", optarg, 0, 1e7); break;
        case O_TRACE: opt.trace_path = optarg; break;
        case O_TRACE_FRAMES: opt.trace_frames = 1; break;
        case O_TRACE_EVERY: opt.trace_every = num_arg("trace-every", optarg, 1e-4, 1e6); break;
        case O_LOAD: opt.load = 1; break;
        case O_VERBOSE: opt.verbose = 1; break;
        case 'h':
        case O_HELP: fputs(USAGE, stdout); return 0;
        case ':': die_usage("%s needs a value", argv[optind - 1]); break;
        default: die_usage("unknown option '%s'", argv[optind - 1]); break;
        }
    }
    if (optind != argc - 1)
        die_usage(optind < argc ? "one firmware ELF expected, got %d arguments" : "the firmware ELF is missing%.0d",
                  argc - optind);
    if (2.0 * M_PI * opt.rotor_hz * opt.tick_us * 1e-6 > 1.0)
        die_usage("--rotor-hz %g with --tick-us %g: the tick must be at most 1 / (2 pi rotor_hz) for the RK4 "
                  "of the rotor to be accurate", opt.rotor_hz, opt.tick_us);
    const char *elf = argv[optind];
    elf_path = elf;

    /* the model: the generated vector field and its constants, as rotary.py's constants() */
    for (int i = 0; i < N_MODELS; i++)
        if (!strcmp(MODELS[i].key, ROTARY_KEY))
            plant_f = MODELS[i].f;
    if (!plant_f) {
        fprintf(stderr, "simrig: error: %s is not in dmdl/plants/_models.h\n", ROTARY_KEY);
        return 2;
    }
    plant_k[0] = opt.m2l2 * opt.g / opt.i2; /* w0sq */
    plant_k[1] = opt.m2l2 * opt.l1 / opt.i2; /* b */
    X[0] = 0.0;
    X[1] = 0.0;
    X[2] = opt.theta2;
    X[3] = opt.theta2_dot;
    steps_per_rad = opt.steps_per_rev / (2.0 * M_PI);
    rotor_w = 2.0 * M_PI * opt.rotor_hz;

    avr_global_logger_set(logger);
    static elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (access(elf, R_OK) != 0) {
        fprintf(stderr, "simrig: error: cannot read %s: %s\n", elf, strerror(errno));
        return 2;
    }
    if (elf_read_firmware(elf, &fw) != 0 || fw.flashsize == 0) {
        fprintf(stderr, "simrig: error: %s is not an AVR firmware ELF simavr can load\n", elf);
        return 2;
    }
    if (fw.mmcu[0] && strcmp(fw.mmcu, "atmega2560"))
        fprintf(stderr, "simrig: warning: %s says it is for %s; running it on an atmega2560\n", elf, fw.mmcu);
    avr = avr_make_mcu_by_name("atmega2560");
    if (!avr) {
        fprintf(stderr, "simrig: error: this simavr has no atmega2560\n");
        return 2;
    }
    avr_init(avr);
    avr_load_firmware(avr, &fw);
    if (fw.frequency && fw.frequency != opt.f_cpu)
        fprintf(stderr, "simrig: warning: %s declares %" PRIu32 " Hz; running at --f-cpu %" PRIu32 " Hz\n", elf,
                fw.frequency, opt.f_cpu);
    avr->frequency = opt.f_cpu;
    avr->log = opt.verbose ? LOG_TRACE : LOG_ERROR;
    avr->sleep = avr_sleep_hook;
    tick_cycles = (avr_cycle_count_t)llround(opt.tick_us * 1e-6 * opt.f_cpu);
    if (tick_cycles < 16)
        tick_cycles = 16;

    /* UART0: no console echo of its bytes (they are binary frames), no usleep on polls */
    for (avr_io_t *io = avr->io_port; io; io = io->next)
        if (io->kind && !strcmp(io->kind, "uart") && ((avr_uart_t *)io)->name == '0')
            uart0 = (avr_uart_t *)io;
    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_out_hook, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), uart_xon_hook, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), uart_xoff_hook, NULL);

    /* port A: STEP, DIR, ENABLE */
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('A'), 0), pin_step_notify, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('A'), 1), pin_dir_notify, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('A'), 2), pin_en_notify, NULL);

    /* simavr 1.6 polls a pin of INTn every cycle for as long as it is low if it was low while
     * INTn was (still, at reset) in low-level mode, whatever the mode becomes later, and so
     * raises INTn again and again and steps the core one cycle at a time: a simulation far
     * slower than real time and an interrupt storm no real ATmega2560 has.  Turn that off: a
     * low-level INTn then behaves as falling-edge (the firmware contract uses edges: any-edge
     * on INT0/INT1, and the switches' edges on INT2/INT3). */
    for (int n = 0; n < 4; n++)
        avr_extint_set_strict_lvl_trig(avr, (uint8_t)n, 0);

    /* port D: the encoder at its power-up phase, the switches released (high) */
    enc_count = enc_target = opt.encoder_cpr / 2;
    {
        int q = (int)(enc_count & 3);
        portd_drive = (uint8_t)(0x0C | ((q == 1 || q == 2) ? 1 : 0) | ((q == 2 || q == 3) ? 2 : 0));
        avr_ioport_external_t ext = {.name = 'D', .mask = 0x0F, .value = portd_drive};
        avr_ioctl(avr, AVR_IOCTL_IOPORT_SET_EXTERNAL('D'), &ext);
        for (int pin = 0; pin < 4; pin++)
            avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), pin), (portd_drive >> pin) & 1);
    }

    /* the pty: raw, non-blocking; the slave stays open here too, so that a host closing it
     * does not hang the master up (one simrig serves one run after another) */
    struct termios tio;
    if (openpty(&pty_master, &pty_slave, pty_name, NULL, NULL) < 0) {
        fprintf(stderr, "simrig: error: cannot create a pty: %s\n", strerror(errno));
        return 2;
    }
    tcgetattr(pty_slave, &tio);
    cfmakeraw(&tio);
    tcsetattr(pty_slave, TCSANOW, &tio);
    fcntl(pty_master, F_SETFL, fcntl(pty_master, F_GETFL) | O_NONBLOCK);

    if (opt.trace_path) {
        trace = fopen(opt.trace_path, "w");
        if (!trace) {
            fprintf(stderr, "simrig: error: cannot write the trace %s: %s\n", opt.trace_path, strerror(errno));
            return 2;
        }
    }

    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigemptyset(&sa.sa_mask);
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);
    sigaction(SIGUSR1, &sa, NULL);
    sigaction(SIGUSR2, &sa, NULL);
    signal(SIGPIPE, SIG_IGN);

    printf("%s\n", pty_name);
    printf("simrig: %s on atmega2560 at %.0f MHz, rotary_pendulum L1 = %g, m2l2 = %g, I2 = %g, g = %g, theta2 = %g; "
           "%d steps/rev, %d counts/rev; Ctrl-C to stop\n", elf, opt.f_cpu / 1e6, opt.l1, opt.m2l2, opt.i2, opt.g,
           opt.theta2, opt.steps_per_rev, opt.encoder_cpr);
    fflush(stdout);

    avr_cycle_timer_register(avr, tick_cycles, physics_tick, NULL);
    next_state_trace = 0.0;

    int state = cpu_Running, rc = 0;
    const char *reason = "signal";
    while (!g_quit) {
        state = avr_run(avr);
        if (state == cpu_Done || state == cpu_Crashed) {
            reason = state == cpu_Done ? "firmware stopped (sleep with interrupts off)" : "firmware crashed";
            fprintf(stderr, "simrig: %s at t = %.6f s, pc = 0x%05" PRIx32 "\n", reason, now_s(), avr->pc);
            rc = 1;
            break;
        }
    }
    if (quit_reason_stop_at)
        reason = "stop-at";
    pty_flush();
    report_load();
    report_end(reason);
    if (trace)
        fclose(trace);
    if (!hung_up) {
        close(pty_master);
        close(pty_slave);
    }
    avr_terminate(avr);
    return rc;
}
