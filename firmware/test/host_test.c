/* The portable core on the host, driven line by line from stdin by tests/test_firmware_core.py.
 *
 * Commands (one per line; HEX is bytes as hex digits, T a time):
 *   config                    print the configuration the core was built with
 *   crc HEX                   CRC-16/CCITT-FALSE of the bytes
 *   cobs HEX / uncobs HEX     COBS encoding / decoding ("uncobs error" when invalid)
 *   frame HEX                 the wire bytes of a frame body (type, seq, payload)
 *   reset                     a fresh rig (power-up: the lone 0x00, the motor braked)
 *   rx T_MS HEX               bytes from the host arriving at T_MS (rig_rx, in chunks)
 *   rxb T_MS HEX              the same, one rig_rx_byte call a byte
 *   poll T_MS                 the timed duties at T_MS
 *   sample T_US ANGLE VEL C0  a sample (floats as text)
 *   fault CODE DETAIL ACTION  a board-side fault     inhibit CODE DETAIL  an asserted input
 *   stats                     the receiver's and the rig's counters
 *   profile U1 MS1 [U2 MS2 ...]  [brake MS]
 *       the step profile from rest: acceleration U (rad/s^2) for MS profile ticks each, then
 *       optionally BRAKE for MS ticks; the step interrupt of firmware/avr/hw.c is modelled
 *       with no latency. Prints "step T DIR" per step (T in timer counts, not wrapped) and
 *       "end STEPS RATE_Q" (the position and the profile's rate, Q24 per tick).
 * The rig's output: "tx HEX" for each wire frame sent, "motor ACTION U" for each motor call.
 */
#include <inttypes.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../config.h"
#include "frame.h"
#include "rig.h"
#include "stepper.h"

#define SEG_DELAY (PROFILE_TICK_COUNTS / 4u) /* as firmware/avr/hw.c */
#define STEP_MARGIN 48u

static rig_t rig;

static size_t parse_hex(const char *s, uint8_t *out, size_t max)
{
    size_t n = 0;
    while (s[0] && s[1] && n < max) {
        unsigned v;
        if (sscanf(s, "%2x", &v) != 1)
            break;
        out[n++] = (uint8_t)v;
        s += 2;
    }
    return n;
}

static void print_hex(const char *tag, const uint8_t *p, size_t n)
{
    printf("%s ", tag);
    for (size_t i = 0; i < n; i++)
        printf("%02x", p[i]);
    printf("\n");
}

static void send_cb(void *ctx, const uint8_t *wire, uint8_t n)
{
    (void)ctx;
    print_hex("tx", wire, n);
}

static void motor_cb(void *ctx, uint8_t action, float u)
{
    (void)ctx;
    printf("motor %u %.9g\n", action, (double)u);
}

static void reset(void)
{
    static const rig_config_t cfg = RIG_CONFIG_INIT;
    rig_init(&rig, &cfg, send_cb, motor_cb, NULL);
    rig_boot(&rig);
}

/* The step ISR of hw.c, on an unwrapped clock: segments queue up, each is stepped after
   the previous one, a first step already (nearly) due is aimed STEP_MARGIN from "now". */
#define QMAX 64
static step_seg_t q[QMAX];
static int64_t q_start[QMAX];
static int q_len;
static int64_t steps_out;

/* emit every step due before `until` (the time the next tick's arithmetic runs) */
static int64_t t_next;
static int cur_n, cur_dir, active;
static int64_t t_acc; /* counts x 256, as hw.c */
static uint32_t cur_interval;

static int64_t unwrap(uint16_t t, int64_t near)
{
    /* the absolute time congruent to t modulo 2^16 nearest to `near` */
    int64_t base = near - (int64_t)(uint16_t)near;
    int64_t c = base + t;
    if (c - near > 32768)
        c -= 65536;
    else if (near - c > 32768)
        c += 65536;
    return c;
}

static void run_steps(int64_t until)
{
    while (active && t_next < until) {
        int64_t now = t_next; /* the ISR runs at its compare, no latency */
        printf("step %" PRId64 " %d\n", now, cur_dir);
        steps_out += cur_dir;
        if (--cur_n) {
            t_acc += cur_interval;
            t_next = t_acc >> 8;
        } else if (q_len) {
            step_seg_t s = q[0];
            int64_t near = q_start[0];
            memmove(q, q + 1, sizeof q[0] * (size_t)(q_len - 1));
            memmove(q_start, q_start + 1, sizeof q_start[0] * (size_t)(q_len - 1));
            q_len--;
            t_next = unwrap(s.t_first, near);
            t_acc = t_next << 8;
            cur_n = s.n;
            cur_interval = s.interval_q8;
            cur_dir = s.dir;
        } else {
            active = 0;
            break;
        }
        if (t_next - now < (int64_t)STEP_MARGIN)
            t_next = now + STEP_MARGIN; /* aim(): the late step goes a margin after this one
                                           (t_acc, the schedule, is kept) */
    }
}

static void profile(int argc, char **argv)
{
    stepper_t s;
    stepper_init(&s, MAX_STEP_HZ, PROFILE_HZ, PROFILE_TICK_COUNTS);
    s.a_brake = stepper_accel_q(U_MAX * STEPS_PER_RAD, PROFILE_HZ);
    q_len = 0;
    steps_out = 0;
    active = 0;
    int64_t tick = 0; /* tick k's interrupt at k * PROFILE_TICK_COUNTS */
    for (int i = 0; i + 1 < argc; i += 2) {
        long ticks = atol(argv[i + 1]);
        if (strcmp(argv[i], "brake") == 0) {
            s.mode = STEPPER_BRAKE;
        } else {
            s.mode = STEPPER_RUN;
            s.a = stepper_accel_q((float)atof(argv[i]) * STEPS_PER_RAD, PROFILE_HZ);
        }
        for (long k = 0; k < ticks; k++, tick++) {
            int64_t t0 = tick * (int64_t)PROFILE_TICK_COUNTS;
            run_steps(t0);
            step_seg_t seg;
            stepper_tick(&s, (uint16_t)(t0 + SEG_DELAY), &seg);
            if (seg.n == 0)
                continue;
            int64_t start = t0 + SEG_DELAY;
            if (!active) {
                t_next = unwrap(seg.t_first, start);
                t_acc = t_next << 8;
                if (t_next - t0 < (int64_t)STEP_MARGIN)
                    t_next = t0 + STEP_MARGIN;
                cur_n = seg.n;
                cur_interval = seg.interval_q8;
                cur_dir = seg.dir;
                active = 1;
            } else if (q_len < QMAX) {
                q[q_len] = seg;
                q_start[q_len++] = start;
            } else {
                printf("overrun\n");
                return;
            }
        }
    }
    run_steps(INT64_MAX);
    printf("end %" PRId64 " %" PRId32 " %" PRId32 "\n", steps_out, s.p, s.v);
}

int main(void)
{
    static char line[1 << 16];
    reset();
    setvbuf(stdout, NULL, _IOLBF, 0);
    while (fgets(line, sizeof line, stdin)) {
        char *argv[64];
        int argc = 0;
        for (char *tok = strtok(line, " \t\r\n"); tok && argc < 64; tok = strtok(NULL, " \t\r\n"))
            argv[argc++] = tok;
        if (argc == 0)
            continue;
        const char *cmd = argv[0];
        static uint8_t buf[1 << 15], out[(1 << 15) + 200];
        size_t n = argc > 1 ? parse_hex(argv[argc - 1], buf, sizeof buf) : 0;
        if (!strcmp(cmd, "config")) {
            printf("config F_CPU=%lu PROFILE_HZ=%ld TICK=%u SEG_DELAY=%u STEPS_PER_REV=%d "
                   "MICROSTEPS=%d MAX_STEP_HZ=%ld U_MAX=%.9g RATE_HZ=%d WATCHDOG_MS=%d "
                   "ADC_BITS=%d ARM_TRAVEL_RAD=%.9g NAME=%s\n",
                   (unsigned long)F_CPU, (long)PROFILE_HZ, PROFILE_TICK_COUNTS, SEG_DELAY,
                   STEPS_PER_REV, MICROSTEPS, (long)MAX_STEP_HZ, (double)U_MAX, RATE_HZ,
                   WATCHDOG_MS, ADC_BITS, (double)ARM_TRAVEL_RAD, DEVICE_NAME);
        } else if (!strcmp(cmd, "crc")) {
            printf("crc %04x %04x\n", crc16(buf, n), crc16_bitwise(buf, n));
        } else if (!strcmp(cmd, "cobs")) {
            print_hex("cobs", out, cobs_encode(buf, n, out));
        } else if (!strcmp(cmd, "uncobs")) {
            int d = cobs_decode(buf, n, out, sizeof out);
            if (d < 0)
                printf("uncobs error\n");
            else
                print_hex("uncobs", out, (size_t)d);
        } else if (!strcmp(cmd, "frame")) {
            uint8_t m = frame_encode(buf, (uint8_t)(n > 255 ? 255 : n), out);
            print_hex("wire", out, m);
        } else if (!strcmp(cmd, "reset")) {
            reset();
        } else if (!strcmp(cmd, "rx") && argc == 3) {
            /* in chunks of 1 to 13 bytes, as the AVR's main loop takes them from its ring */
            uint32_t t = (uint32_t)strtoul(argv[1], NULL, 10);
            static unsigned chunk;
            for (size_t i = 0; i < n;) {
                size_t k = 1 + (chunk++ % 13);
                if (k > n - i)
                    k = n - i;
                rig_rx(&rig, buf + i, (uint8_t)k, t);
                i += k;
            }
        } else if (!strcmp(cmd, "rxb") && argc == 3) {
            uint32_t t = (uint32_t)strtoul(argv[1], NULL, 10);
            for (size_t i = 0; i < n; i++)
                rig_rx_byte(&rig, buf[i], t);
        } else if (!strcmp(cmd, "rx") && argc == 2) {
            /* "rx T" with no bytes: nothing */
        } else if (!strcmp(cmd, "poll") && argc == 2) {
            rig_poll(&rig, (uint32_t)strtoul(argv[1], NULL, 10));
        } else if (!strcmp(cmd, "sample") && argc == 5) {
            uint16_t c = (uint16_t)strtoul(argv[4], NULL, 10);
            rig_sample(&rig, (uint32_t)strtoul(argv[1], NULL, 10), strtof(argv[2], NULL),
                       strtof(argv[3], NULL), &c);
        } else if (!strcmp(cmd, "fault") && argc == 4) {
            rig_fault(&rig, (uint8_t)atoi(argv[1]), (uint8_t)atoi(argv[2]), (uint8_t)atoi(argv[3]));
        } else if (!strcmp(cmd, "inhibit") && argc == 3) {
            rig_inhibit(&rig, (uint8_t)atoi(argv[1]), (uint8_t)atoi(argv[2]));
        } else if (!strcmp(cmd, "stats")) {
            printf("stats cobs_errors=%u length_errors=%u crc_errors=%u frames_bad=%u commands=%u "
                   "commands_ignored=%u armed=%u status=%u\n",
                   rig.rx.cobs_errors, rig.rx.length_errors, rig.rx.crc_errors, rig.frames_bad,
                   rig.commands, rig.commands_ignored, rig.armed, rig_status(&rig));
        } else if (!strcmp(cmd, "profile")) {
            profile(argc - 1, argv + 1);
        } else {
            printf("error unknown command %s\n", cmd);
        }
    }
    return 0;
}
