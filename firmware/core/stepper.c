/* The step profile's arithmetic; see stepper.h. Integer only: it runs in the profile tick's
 * interrupt on the AVR (32-bit adds and shifts, one 32/32 division per moving tick). */
#include "stepper.h"

void stepper_init(stepper_t *s, int32_t max_step_hz, int32_t profile_hz, uint16_t tick_counts)
{
    s->v = 0;
    s->a = 0;
    s->p = 0;
    s->frac = STEPPER_ONE / 2; /* P = 0: half-way between two step points */
    s->v_max = (int32_t)(((int64_t)max_step_hz << STEPPER_Q) / profile_hz); /* once, at init */
    s->a_brake = 1;
    s->tick_counts = tick_counts;
    s->mode = STEPPER_BRAKE;
    s->saturated = 0;
}

int32_t stepper_accel_q(float steps_per_s2, int32_t profile_hz)
{
    float q = steps_per_s2 / ((float)profile_hz * (float)profile_hz) * (float)STEPPER_ONE;
    if (q > 2.0e9f)
        q = 2.0e9f;
    if (q < -2.0e9f)
        q = -2.0e9f;
    return (int32_t)(q < 0 ? q - 0.5f : q + 0.5f);
}

void stepper_tick(stepper_t *s, uint16_t start, step_seg_t *seg)
{
    int32_t v = s->v, a;
    if (v == 0 && (s->mode != STEPPER_RUN || s->a == 0)) { /* at rest and staying there */
        seg->rate = 0;
        seg->n = 0;
        return;
    }
    if (s->mode == STEPPER_RUN) {
        a = s->a;
    } else if (v > s->a_brake) { /* BRAKE: towards rest at a_brake, landing on 0 exactly */
        a = -s->a_brake;
    } else if (v < -s->a_brake) {
        a = s->a_brake;
    } else {
        a = -v;
    }
    int32_t v_new = v + a;
    if (v_new > s->v_max) {
        v_new = s->v_max;
        s->saturated = 1;
    } else if (v_new < -s->v_max) {
        v_new = -s->v_max;
        s->saturated = 1;
    }
    /* the tick's distance, trapezoidal: exact for an acceleration constant over the tick;
       the halving rounds towards -inf on both signs alike (no drift with the direction) */
    int32_t d = (v >> 1) + (v_new >> 1) + (v & v_new & 1); /* floor((v + v_new) / 2), no overflow */
    s->v = v_new;

    int32_t frac0 = s->frac;
    int32_t f = frac0 + d; /* |d| < 2^31 - 2^24: no overflow */
    int32_t whole = f >> STEPPER_Q; /* floor (arithmetic shift) */
    s->frac = f & (STEPPER_ONE - 1);
    s->p += whole;

    seg->rate = d;
    if (whole == 0) {
        seg->n = 0;
        return;
    }
    uint32_t dist, to_go;
    if (whole > 0) {
        seg->dir = 1;
        seg->n = (uint8_t)whole;
        dist = (uint32_t)d;
        to_go = (uint32_t)(STEPPER_ONE - frac0); /* up to the next step point */
    } else {
        seg->dir = -1;
        seg->n = (uint8_t)(-whole);
        dist = (uint32_t)(-d);
        to_go = (uint32_t)frac0; /* down past the step point below */
    }
    /* times in timer counts: interval = tick / dist, first = to_go * tick / dist, with the
       distances in Q16 so that tick << 16 fits 32 bits (tick <= 30000 counts; the shifts are
       whole bytes, cheap on the AVR) */
    uint32_t dq = dist >> 8;
    if (dq == 0)
        dq = 1;
    uint32_t num = (uint32_t)s->tick_counts << 16;
    uint32_t per_step = num / dq;                       /* whole counts per step */
    uint32_t first = ((to_go >> 8) * per_step) >> 16;   /* to_go <= dist: no overflow */
    if (first >= s->tick_counts)
        first = s->tick_counts - 1u;
    seg->t_first = (uint16_t)(start + (uint16_t)first);
    /* n > 1: dist > 1 step, so per_step < tick and dq < 2^23 (v_max <= 100 steps a tick):
       8 more bits of the quotient from the remainder */
    if (seg->n > 1) {
        /* the fraction: the remainder's next 8 quotient bits, by 8 steps of long division
           (a quarter of the cost of a second 32-bit division on the AVR) */
        uint32_t rem = num - per_step * dq;
        uint8_t q8 = 0;
        for (uint8_t i = 0; i < 8; i++) {
            rem <<= 1; /* rem < dq < 2^23: no overflow */
            q8 = (uint8_t)(q8 << 1);
            if (rem >= dq) {
                rem -= dq;
                q8 |= 1;
            }
        }
        seg->interval_q8 = (per_step << 8) | q8;
    } else {
        seg->interval_q8 = 0;
    }
}

void stepper_halt(stepper_t *s, int32_t count)
{
    s->v = 0;
    s->a = 0;
    s->p = count;
    s->frac = STEPPER_ONE / 2;
    s->mode = STEPPER_BRAKE;
}
