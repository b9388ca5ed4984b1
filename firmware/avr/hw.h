/* The hardware layer: the stepper's step train (Timer1), the sample clock (Timer3), the
 * encoder (INT0/INT1), the limit switch and e-stop (INT2/INT3). The arithmetic is the
 * portable core's (core/stepper.c); this file owns only timers, pins and interrupts. */
#ifndef DMDL_HW_H
#define DMDL_HW_H

#include <stdint.h>

/* what one sample interrupt captured, at the sample instant */
typedef struct {
    uint32_t t_us;   /* device time of the sample instant */
    int32_t steps;   /* arm position, microsteps from power-up */
    int32_t rate_q;  /* step rate of the segment being stepped, Q24 microsteps per tick */
    uint16_t count;  /* encoder count (wraps at 2^16; ENCODER_CPR divides it) */
} hw_sample_t;

/* events for the main loop (hw_take_events) */
#define HW_EV_LIMIT 0x01    /* the limit switch closed (the motor was halted at once) */
#define HW_EV_ESTOP 0x02    /* the e-stop was pressed (halted at once) */
#define HW_EV_TRAVEL 0x04   /* |arm| passed the soft travel limit while running (halted) */
#define HW_EV_RATE 0x08     /* the profile clamped the step rate at MAX_STEP_HZ while running */
#define HW_EV_OVERRUN 0x10  /* the segment queue overflowed (halted): a firmware fault */

/* Set by every interrupt that leaves work for the main loop (the millisecond tick, a sample,
   a switch, a received byte), cleared by the main loop: the step and transmit interrupts do
   not set it, so they wake the CPU only for the few cycles of the check. */
extern volatile uint8_t hw_wake;

void hw_init(void);
uint32_t hw_millis(void);
/* 1 and the snapshot when a sample is due (the latest one: missed ticks are skipped). */
uint8_t hw_take_sample(hw_sample_t *s);
uint8_t hw_take_events(void);
/* The inputs' levels now: HW_EV_LIMIT / HW_EV_ESTOP bits when asserted (low). */
uint8_t hw_switches(void);
/* The motor: follow acceleration a (Q24 microsteps per tick^2); brake to rest; halt now. */
void hw_motor_run(int32_t a_q);
void hw_motor_brake(void);
void hw_motor_halt(void);
void hw_set_brake_accel(int32_t a_q);

#endif
