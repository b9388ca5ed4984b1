/* dmdl-rig: rig protocol v1 firmware for an Arduino Mega 2560 driving a rotary (Furuta)
 * pendulum: a stepper on the arm (STEP/DIR driver), a quadrature encoder on the link.
 * docs/hardware.md is its manual, docs/protocol.md the protocol it speaks.
 *
 * The main loop: bytes from the UART go into the protocol core (core/rig.c); a due sample
 * is turned into a SAMPLE (floats are fine here, not in interrupts); the switches and the
 * profile's checks become FAULTs; then the CPU sleeps (idle) until the next interrupt. */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/wdt.h>

#include "../config.h"
#include "../core/rig.h"
#include "../core/stepper.h"
#include "hw.h"
#include "uart.h"

static rig_t rig;

/* the AVR's own watchdog off at once after a reset it caused (else it resets again) */
void wdt_off_early(void) __attribute__((naked, used, section(".init3")));
void wdt_off_early(void)
{
    MCUSR = 0;
    wdt_disable();
}

static void send_cb(void *ctx, const uint8_t *wire, uint8_t n)
{
    rig_t *r = ctx;
    if (!uart_write(wire, n) && r->tx_dropped != 0xFFFF)
        r->tx_dropped++; /* the link is slower than the stream: a whole frame is dropped */
}

/* rad/s^2 to Q24 microsteps per tick^2, and Q24 microsteps per tick to rad/s: constants, so
   that each conversion is one float multiplication (stepper_accel_q computes the same) */
#define ACCEL_Q_PER_RAD_S2 (STEPS_PER_RAD / ((float)PROFILE_HZ * (float)PROFILE_HZ) * (float)STEPPER_ONE)
#define RAD_S_PER_RATE_Q ((float)PROFILE_HZ / (float)STEPPER_ONE / STEPS_PER_RAD)

static void motor_cb(void *ctx, uint8_t action, float u)
{
    (void)ctx;
    if (action == RIG_MOTOR_RUN) {
        float q = u * ACCEL_Q_PER_RAD_S2; /* |u| <= u_max: well inside int32 */
        hw_motor_run((int32_t)(q < 0.0f ? q - 0.5f : q + 0.5f));
    }
    else if (action == RIG_MOTOR_BRAKE)
        hw_motor_brake();
    else
        hw_motor_halt();
}

static void switch_faults(uint8_t ev)
{
    /* one FAULT per assertion: a bouncing contact that is already known asserted is quiet */
    if ((ev & HW_EV_ESTOP) && rig.inhibit_code != FAULT_ESTOP)
        rig_fault(&rig, FAULT_ESTOP, 0, RIG_MOTOR_HALT);
    if ((ev & HW_EV_LIMIT) && rig.inhibit_code != FAULT_LIMIT)
        rig_fault(&rig, FAULT_LIMIT, LIMIT_DETAIL_SWITCH, RIG_MOTOR_HALT);
    if (rig.armed) { /* the profile's checks apply while running */
        if (ev & (HW_EV_TRAVEL | HW_EV_OVERRUN))
            rig_fault(&rig, FAULT_LIMIT, LIMIT_DETAIL_TRAVEL, RIG_MOTOR_HALT);
        else if (ev & HW_EV_RATE)
            rig_fault(&rig, FAULT_LIMIT, LIMIT_DETAIL_RATE, RIG_MOTOR_BRAKE);
    }
}

int main(void)
{
    static const rig_config_t cfg = RIG_CONFIG_INIT;
    hw_init();
    uart_init();
    hw_set_brake_accel(stepper_accel_q(U_MAX * STEPS_PER_RAD, PROFILE_HZ));
    rig_init(&rig, &cfg, send_cb, motor_cb, &rig);
    set_sleep_mode(SLEEP_MODE_IDLE);
    sei();
    rig_boot(&rig);
    wdt_enable(WDTO_250MS);

    uint32_t last_ms = 0xFFFFFFFFUL;
    uint8_t last_sw = 0xFF;
    for (;;) {
        wdt_reset();
        uint32_t now = hw_millis();
        if (now != last_ms) { /* the deadlines are in milliseconds: once per millisecond */
            last_ms = now;
            if (rig.armed || rig.bad_pending) /* the only states with a deadline */
                rig_poll(&rig, now);
            uint8_t sw = hw_switches(); /* an input still asserted refuses ARM */
            if (sw != last_sw) {
                last_sw = sw;
                if (sw & HW_EV_ESTOP)
                    rig_inhibit(&rig, FAULT_ESTOP, 0);
                else if (sw & HW_EV_LIMIT)
                    rig_inhibit(&rig, FAULT_LIMIT, LIMIT_DETAIL_SWITCH);
                else
                    rig_inhibit(&rig, 0, 0);
            }
        }
        uint8_t buf[32], n;
        while ((n = uart_read_some(buf, sizeof buf)) != 0)
            rig_rx(&rig, buf, n, now);

        uint8_t ev = hw_take_events();
        if (ev)
            switch_faults(ev);

        hw_sample_t s;
        if (hw_take_sample(&s)) {
            uint16_t count = (uint16_t)(s.count & (ENCODER_CPR - 1));
            float angle = (float)s.steps * (1.0f / STEPS_PER_RAD);
            float velocity = (float)s.rate_q * RAD_S_PER_RATE_Q;
            rig_sample(&rig, s.t_us, angle, velocity, &count);
        }
        if (rig.bad_pending)
            rig_poll(&rig, now); /* a FAULT 3 for bad bytes just read goes out at once */

        /* sleep until an interrupt leaves work (hw_wake): the step and transmit interrupts
           wake the CPU too, and it goes straight back to sleep. The SEI before SLEEP takes
           effect after it, so no wake-up can slip in between the check and the sleep. */
        cli();
        while (!hw_wake) {
            sleep_enable();
            sei();
            sleep_cpu();
            sleep_disable();
            cli();
        }
        hw_wake = 0;
        sei();
    }
}
