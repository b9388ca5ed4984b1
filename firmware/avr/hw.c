/* Timers, pins and interrupts of the ATmega2560 (docs/hardware.md has the wiring).
 *
 * Timer1 runs free at F_CPU (62.5 ns a count, a wrap every 4.1 ms):
 *   COMPB, every PROFILE_TICK_COUNTS (1 ms): the millisecond clock and one profile tick
 *     (core/stepper.c), whose segment of steps goes into a small queue. The tick re-enables
 *     interrupts for its arithmetic, so the step train and the UART are never held up by it.
 *   COMPA: one interrupt per step, at the times of the segment: raise STEP, count, set the
 *     next compare, lower STEP. Nothing else; it is the most frequent interrupt (up to
 *     MAX_STEP_HZ) and so most of the CPU budget at speed.
 * A segment describes the steps of one tick, starting SEG_DELAY counts after the tick's own
 * time, so that it is always ready before its first step.
 * Timer3 runs at F_CPU / 8 (2 MHz): COMPA at RATE_HZ, the sample instants, spaced with a
 * Bresenham remainder so that the long-run rate is exact from the crystal.
 */
#include "hw.h"

#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/atomic.h>
#include <util/delay.h>

#include "../config.h"
#include "../core/stepper.h"

#define SEG_DELAY (PROFILE_TICK_COUNTS / 4u) /* 250 us at 1 kHz */
#define STEP_MARGIN 48u                      /* 3 us: the least lead for a compare, and STEP low */
#define SEG_QUEUE 4u                         /* power of two */
#define TRAVEL_STEPS ((int32_t)(ARM_TRAVEL_RAD * STEPS_PER_RAD))

/* --- the step train (shared by the step ISR, the profile ISR and the main loop) --------- */
static stepper_t prof;                  /* the profile ISR's (main: only under ATOMIC_BLOCK) */
static step_seg_t queue[SEG_QUEUE];
static volatile uint8_t q_head, q_tail; /* written with interrupts off */
static volatile int32_t steps;          /* microsteps emitted: the arm's position */
static volatile uint8_t active;         /* the step compare is armed */
static uint32_t t_acc, cur_interval;   /* the step ISR's segment: times in counts x 256 */
static uint8_t cur_n;
static int8_t cur_dir;
static volatile uint8_t halt_req;       /* a halt happened: the next tick discards its segment */
static volatile uint8_t running;        /* RUN mode (armed): the travel and rate checks apply */
static volatile int32_t rate_pub;       /* the rate of the segment being stepped */
static int32_t rate_prev;

/* --- clocks, samples, events ----------------------------------------------------------- */
volatile uint8_t hw_wake;
static volatile uint32_t millis;
static volatile uint8_t sample_due;
static volatile hw_sample_t snap;
static uint32_t t_us_now;
static uint16_t us_rem, cnt_rem;
static volatile uint8_t events;

/* --- the encoder ------------------------------------------------------------------------ */
static volatile uint16_t enc_count = ENCODER_CPR / 2; /* the link hangs at power-up: pi */
static uint8_t enc_prev;
/* 4x quadrature: index (previous state << 2) | new state, state = A (PD0, bit 0) | B (PD1,
   bit 1) << 1. A leading B is the cycle 0 -> 1 -> 3 -> 2 -> 0 (A rises first): +1 each. */
static const int8_t enc_step[16] = {
    /* prev 0: */ 0, +1, -1, 0,
    /* prev 1: */ -1, 0, 0, +1,
    /* prev 2: */ +1, 0, 0, -1,
    /* prev 3: */ 0, -1, +1, 0,
};

static inline __attribute__((always_inline)) void set_dir(int8_t dir)
{
    if (dir > 0)
        PORTA |= _BV(DIR_BIT);
    else
        PORTA &= (uint8_t)~_BV(DIR_BIT);
}

/* Aim the step compare at t, or a margin from now if t is already (nearly) past: late
   steps are then emitted at once and the schedule t_acc catches up; none is dropped. */
static inline __attribute__((always_inline)) void aim(uint16_t t)
{
    uint16_t now = TCNT1;
    OCR1A = ((int16_t)(t - now) < (int16_t)STEP_MARGIN) ? (uint16_t)(now + STEP_MARGIN) : t;
}

static inline __attribute__((always_inline)) void load(const step_seg_t *s)
{
    t_acc = (uint32_t)s->t_first << 8;
    cur_interval = s->interval_q8;
    cur_n = s->n;
    cur_dir = s->dir;
    set_dir(s->dir); /* the first step is at least STEP_MARGIN later: DIR setup time */
}

ISR(TIMER1_COMPA_vect)
{
    PORTA |= _BV(STEP_BIT); /* the step: a rising edge */
    steps += cur_dir;
    if (--cur_n) {
        t_acc += cur_interval;
    } else if (q_tail != q_head) {
        load(&queue[q_tail]);
        q_tail = (uint8_t)((q_tail + 1u) & (SEG_QUEUE - 1u));
    } else {
        TIMSK1 &= (uint8_t)~_BV(OCIE1A);
        active = 0;
        PORTA &= (uint8_t)~_BV(STEP_BIT);
        return;
    }
    aim((uint16_t)(t_acc >> 8));
    PORTA &= (uint8_t)~_BV(STEP_BIT); /* about 2 us high: the drivers need 1 to 1.9 */
}

/* Stop the step train now (interrupts off). */
static void halt_now(void)
{
    TIMSK1 &= (uint8_t)~_BV(OCIE1A);
    active = 0;
    q_tail = q_head;
    halt_req = 1;
    running = 0;
    rate_pub = rate_prev = 0; /* at rest from the next sample on */
}

ISR(TIMER1_COMPB_vect)
{
    uint16_t t0 = OCR1B;
    OCR1B = (uint16_t)(t0 + PROFILE_TICK_COUNTS);
    millis++;
    hw_wake = 1; /* the watchdog and FAULT 3 deadlines are checked each millisecond */
    if (halt_req) { /* the profile restarts from rest at the emitted position */
        halt_req = 0;
        stepper_halt(&prof, steps);
    }
    sei(); /* the arithmetic below may be interrupted by the step train and the UART */
    step_seg_t seg;
    stepper_tick(&prof, (uint16_t)(t0 + SEG_DELAY), &seg);
    cli();
    if (halt_req)
        return; /* halted meanwhile: this segment is void (the next tick resets the profile), and
                   halt_now left both rates at rest: a SAMPLE must not report this one */
    rate_pub = rate_prev; /* the segment stepped from now on is the previous tick's */
    rate_prev = seg.rate;
    if (running) {
        int32_t p = steps;
        if (p > TRAVEL_STEPS || p < -TRAVEL_STEPS) {
            halt_now();
            events |= HW_EV_TRAVEL;
            return;
        }
        if (prof.saturated)
            events |= HW_EV_RATE;
    }
    prof.saturated = 0;
    if (seg.n == 0)
        return;
    if (!active) {
        load(&seg);
        aim((uint16_t)(t_acc >> 8));
        TIFR1 = _BV(OCF1A); /* no stale match */
        TIMSK1 |= _BV(OCIE1A);
        active = 1;
    } else {
        uint8_t next = (uint8_t)((q_head + 1u) & (SEG_QUEUE - 1u));
        if (next == q_tail) { /* cannot happen while the ticks keep time; never lose steps */
            halt_now();
            events |= HW_EV_OVERRUN;
            return;
        }
        queue[q_head] = seg;
        q_head = next;
    }
}

ISR(TIMER3_COMPA_vect)
{
    /* the next instant: 2 MHz / RATE_HZ counts, the remainder spread Bresenham-wise */
    uint16_t period = (uint16_t)(F_CPU / 8UL / RATE_HZ);
    cnt_rem += (uint16_t)((F_CPU / 8UL) % RATE_HZ);
    if (cnt_rem >= RATE_HZ) {
        cnt_rem -= RATE_HZ;
        period++;
    }
    OCR3A += period;
    /* device time: k periods of 10^6 / RATE_HZ us */
    t_us_now += 1000000UL / RATE_HZ;
    us_rem += (uint16_t)(1000000UL % RATE_HZ);
    if (us_rem >= RATE_HZ) {
        us_rem -= RATE_HZ;
        t_us_now++;
    }
    snap.t_us = t_us_now;
    snap.steps = steps;
    snap.rate_q = rate_pub;
    snap.count = enc_count;
    sample_due = 1; /* an unread sample is overwritten: a late loop skips, never sends late */
    hw_wake = 1;
}

ISR(INT0_vect)
{
    uint8_t s = PIND & 0x03;
    enc_count += (uint16_t)(int16_t)enc_step[(uint8_t)(enc_prev << 2) | s];
    enc_prev = s;
}

ISR(INT1_vect, ISR_ALIASOF(INT0_vect));

ISR(INT2_vect) /* limit switch closed */
{
    halt_now();
    events |= HW_EV_LIMIT;
    hw_wake = 1;
}

ISR(INT3_vect) /* e-stop pressed */
{
    halt_now();
    events |= HW_EV_ESTOP;
    hw_wake = 1;
}

void hw_init(void)
{
    /* STEP, DIR, ENABLE outputs; ENABLE low: the driver holds the arm from power-up */
    PORTA &= (uint8_t)~(_BV(STEP_BIT) | _BV(DIR_BIT) | _BV(ENABLE_BIT));
    DDRA |= _BV(STEP_BIT) | _BV(DIR_BIT) | _BV(ENABLE_BIT);
    /* PD0..PD3 inputs; pull-ups on the two switches (asserted low) */
    DDRD &= (uint8_t)~0x0F;
    PORTD = (uint8_t)((PORTD & ~0x0F) | _BV(LIMIT_BIT) | _BV(ESTOP_BIT));
    _delay_us(10); /* let the pull-ups settle before the first level is read */
    enc_prev = PIND & 0x03;
    /* INT0, INT1 any edge; INT2, INT3 falling edge */
    EICRA = _BV(ISC00) | _BV(ISC10) | _BV(ISC21) | _BV(ISC31);
    EIFR = 0x0F;
    EIMSK = _BV(INT0) | _BV(INT1) | _BV(INT2) | _BV(INT3);

    stepper_init(&prof, MAX_STEP_HZ, PROFILE_HZ, PROFILE_TICK_COUNTS);
    /* Timer1: normal mode, no prescaler; the profile tick on COMPB */
    TCCR1A = 0;
    TCCR1B = _BV(CS10);
    OCR1B = (uint16_t)(TCNT1 + PROFILE_TICK_COUNTS);
    TIFR1 = _BV(OCF1A) | _BV(OCF1B);
    TIMSK1 = _BV(OCIE1B);
    /* Timer3: normal mode, F_CPU / 8; the sample clock on COMPA */
    TCCR3A = 0;
    TCCR3B = _BV(CS31);
    OCR3A = (uint16_t)(TCNT3 + F_CPU / 8UL / RATE_HZ);
    TIFR3 = _BV(OCF3A);
    TIMSK3 = _BV(OCIE3A);
}

uint32_t hw_millis(void)
{
    uint32_t m;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { m = millis; }
    return m;
}

uint8_t hw_take_sample(hw_sample_t *s)
{
    uint8_t due;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        due = sample_due;
        if (due) {
            s->t_us = snap.t_us;
            s->steps = snap.steps;
            s->rate_q = snap.rate_q;
            s->count = snap.count;
            sample_due = 0;
        }
    }
    return due;
}

uint8_t hw_take_events(void)
{
    uint8_t e;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        e = events;
        events = 0;
    }
    return e;
}

uint8_t hw_switches(void)
{
    uint8_t pins = PIND, s = 0;
    if (!(pins & _BV(LIMIT_BIT)))
        s |= HW_EV_LIMIT;
    if (!(pins & _BV(ESTOP_BIT)))
        s |= HW_EV_ESTOP;
    return s;
}

void hw_motor_run(int32_t a_q)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        if (halt_req) { /* restart from rest where a halt left the arm (main never preempts
                           the profile tick, so prof is not mid-update here) */
            halt_req = 0;
            stepper_halt(&prof, steps);
        }
        prof.a = a_q;
        prof.mode = STEPPER_RUN;
        running = 1;
    }
}

void hw_motor_brake(void)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        prof.mode = STEPPER_BRAKE;
        running = 0;
    }
}

void hw_motor_halt(void)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { halt_now(); }
}

void hw_set_brake_accel(int32_t a_q)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { prof.a_brake = a_q > 0 ? a_q : 1; }
}
