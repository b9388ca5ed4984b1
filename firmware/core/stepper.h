/* The arm's step profile (portable arithmetic; the timers are firmware/avr/hw.c).
 *
 * The commanded acceleration a is integrated, once per profile tick (1 ms by default), into
 * the step rate v and the target position P, in fixed point (Q24, whole microsteps and
 * 2^-24 of one, per tick and per tick^2):
 *
 *     v' = clamp(v + a, -v_max, v_max),   P' = P + (v + v') / 2      (exact for constant a)
 *
 * The step count follows P rounded to the nearest microstep (P starts at 0 and the steps
 * happen at the half-way points, the same way in both directions): during the tick, P is
 * interpolated linearly from P to P', and each half-way point it crosses becomes a step at
 * the time of that crossing. So a tick is one *segment*: n steps in one direction, the first
 * `t_first`, the others `interval_q8` / 256 timer counts apart (a fraction kept, so the
 * rounding does not add up over a segment). The step interrupt only adds the interval and
 * raises the STEP pin; a segment takes one 32-bit division (and 8 bits more of long division)
 * to prepare. Because the count is round(P) exactly, no step is ever lost: the arm angle is
 * steps / steps-per-radian of the double integral of the clamped u, to within half a
 * microstep.
 */
#ifndef DMDL_STEPPER_H
#define DMDL_STEPPER_H

#include <stdint.h>

#define STEPPER_Q 24
#define STEPPER_ONE ((int32_t)1 << STEPPER_Q)

enum { STEPPER_RUN = 0, STEPPER_BRAKE = 1 };

typedef struct {
    int32_t v;       /* step rate, microsteps per tick, Q24 */
    int32_t a;       /* commanded acceleration, microsteps per tick^2, Q24 (RUN) */
    int32_t p;       /* the step count: P rounded to whole microsteps */
    int32_t frac;    /* P - p + 1/2, Q24, in [0, 2^24) */
    int32_t v_max;   /* |v| bound (MAX_STEP_HZ), Q24 */
    int32_t a_brake; /* deceleration in BRAKE, Q24 (> 0) */
    uint16_t tick_counts; /* timer counts per tick */
    uint8_t mode;    /* STEPPER_RUN or STEPPER_BRAKE */
    uint8_t saturated; /* set when v was clamped at v_max (cleared by the reader) */
} stepper_t;

typedef struct {
    uint16_t t_first;     /* timer time of the first step (start + offset, modulo 2^16) */
    uint32_t interval_q8; /* timer counts between steps, times 256 (0 when n == 1) */
    int32_t rate;      /* the tick's distance: its mean step rate, Q24 microsteps per tick */
    uint8_t n;         /* steps in this segment, 0 to v_max per tick + 1 */
    int8_t dir;        /* +1 or -1 */
} step_seg_t;

/* max_step_hz, profile_hz, tick_counts (timer counts per tick): the configuration. */
void stepper_init(stepper_t *s, int32_t max_step_hz, int32_t profile_hz, uint16_t tick_counts);

/* Accelerations in microsteps/s^2 to Q24 microsteps/tick^2 (float; not for interrupts). */
int32_t stepper_accel_q(float steps_per_s2, int32_t profile_hz);

/* One tick: integrate, and describe the tick's steps in seg (times from `start`). */
void stepper_tick(stepper_t *s, uint16_t start, step_seg_t *seg);

/* Stop at once (e-stop, limit): zero rate, the target at `count`, the emitted step count. */
void stepper_halt(stepper_t *s, int32_t count);

#endif
