/* dmdl-rig: the one configuration header of the reference firmware (docs/hardware.md).
 *
 * Every value is a #ifndef default, so the Makefile or -D on the command line can override it:
 *   make -C firmware RATE_HZ=200 BUILD=build/200
 *   make -C firmware CFLAGS_EXTRA='-DMICROSTEPS=8 -DENCODER_CPR=2048'
 *
 * CONTRACT NOTE (deviations from, and additions to, the firmware contract):
 *   - BAUD (default 115200, U2X0 = 1, UBRR0 = 16 as the contract says) can be overridden: a
 *     one-channel SAMPLE stream needs 10 x 22 x RATE_HZ bit/s (docs/protocol.md, "Link"), so
 *     rates above about 500 Hz need a faster UART, e.g. `make RATE_HZ=1000 BAUD=1000000`
 *     (16 MHz / 8 / 1e6 - 1 = UBRR0 1, exact). At 115200 baud and 1 kHz the transmit ring
 *     fills and whole SAMPLEs are dropped (never partial frames).
 *   - FAULT(2, 3) is the limit switch (FAULT 2 is "limit"; detail 1 soft travel limit,
 *     2 step rate at MAX_STEP_HZ), and FAULT(4, 0) is the e-stop, a code added to
 *     docs/protocol.md and dmdl/io/protocol.py. Both are also sent, instead of ACK, for an ARM
 *     while the input is still asserted.
 *   - The hardware watchdog (WDT, 250 ms) resets a board whose main loop hangs.
 *   - Idle is SLEEP_MODE_IDLE entered as sleep_enable(); sei(); sleep_cpu(); sleep_disable()
 *     with interrupts off around the check (what sleep_mode() does, without its race), and
 *     the step and UART-transmit interrupts send the CPU straight back to sleep.
 */
#ifndef DMDL_RIG_CONFIG_H
#define DMDL_RIG_CONFIG_H

/* ---- clock and link ------------------------------------------------------------------- */
#ifndef F_CPU
#define F_CPU 16000000UL /* the Mega 2560's crystal */
#endif
#ifndef BAUD
#define BAUD 115200UL /* 8N1, U2X0 = 1: UBRR0 = F_CPU / (8 BAUD) - 1, rounded (16 at 115200) */
#endif

/* ---- the protocol (INFO) -------------------------------------------------------------- */
#ifndef RATE_HZ
#define RATE_HZ 60 /* SAMPLEs per second, 50..1000 */
#endif
#ifndef WATCHDOG_MS
#define WATCHDOG_MS 100 /* the device watchdog: armed and no COMMAND for this long */
#endif
#ifndef U_MAX
#define U_MAX 20.0f /* rad/s^2, the clamp on |u| (INFO u_max); also the braking acceleration */
#endif
#ifndef DEVICE_NAME
#define DEVICE_NAME "dmdl-rig-mega" /* at most 16 ASCII bytes */
#endif

/* ---- the arm: stepper through a STEP/DIR driver --------------------------------------- */
#ifndef STEPS_PER_REV
#define STEPS_PER_REV 200 /* full steps per motor revolution (1.8 degree NEMA-17) */
#endif
#ifndef MICROSTEPS
#define MICROSTEPS 16 /* the driver's microstep setting (MS pins) */
#endif
#ifndef MAX_STEP_HZ
#define MAX_STEP_HZ 20000L /* microsteps per second: the rate is clamped here */
#endif
#ifndef ARM_TRAVEL_RAD
#define ARM_TRAVEL_RAD 12.566370614359172f /* 4 pi: |theta1| beyond it is FAULT(2, 1) */
#endif
#ifndef PROFILE_HZ
#define PROFILE_HZ 1000L /* the step profile's update rate; its tick is also the millisecond
                            clock of the watchdogs, so it stays 1000 */
#endif

/* ---- the link: quadrature encoder ----------------------------------------------------- */
#ifndef ENCODER_CPR
#define ENCODER_CPR 4096 /* counts per turn after 4x decoding (a 1024-line encoder); power of 2 */
#endif

/* ---- pins (AVR port names; the Arduino Mega's numbers in the comments) ---------------- *
 * The timers and interrupts are fixed: STEP/DIR/ENABLE may move within port A, the encoder
 * must be on INT0/INT1 (PD0/PD1) and the switches on INT2/INT3 (PD2/PD3).                 */
#ifndef STEP_BIT
#define STEP_BIT 0 /* PA0, D22: a rising edge per microstep */
#endif
#ifndef DIR_BIT
#define DIR_BIT 1 /* PA1, D23: high = positive arm direction (theta1 increasing) */
#endif
#ifndef ENABLE_BIT
#define ENABLE_BIT 2 /* PA2, D24: active low */
#endif
#define ENC_A_BIT 0  /* PD0, D21, INT0 */
#define ENC_B_BIT 1  /* PD1, D20, INT1 */
#define LIMIT_BIT 2  /* PD2, D19, INT2: limit switch, pull-up, asserted low */
#define ESTOP_BIT 3  /* PD3, D18, INT3: latching e-stop, pull-up, asserted low */

/* ---- derived ------------------------------------------------------------------------- */
#define MICROSTEPS_PER_REV ((long)STEPS_PER_REV * (long)MICROSTEPS)
#define STEPS_PER_RAD ((float)MICROSTEPS_PER_REV / 6.283185307179586f)
#define PROFILE_TICK_COUNTS ((unsigned)(F_CPU / PROFILE_HZ)) /* Timer1 counts (no prescaler) */

#if ENCODER_CPR == 256
#define ADC_BITS 8
#elif ENCODER_CPR == 512
#define ADC_BITS 9
#elif ENCODER_CPR == 1024
#define ADC_BITS 10
#elif ENCODER_CPR == 2048
#define ADC_BITS 11
#elif ENCODER_CPR == 4096
#define ADC_BITS 12
#elif ENCODER_CPR == 8192
#define ADC_BITS 13
#elif ENCODER_CPR == 16384
#define ADC_BITS 14
#elif ENCODER_CPR == 32768
#define ADC_BITS 15
#else
#error "ENCODER_CPR must be a power of two from 256 to 32768 (INFO's adc_bits)"
#endif

/* This build's rig_config_t (core/rig.h), as INFO reports it: the firmware's (avr/main.c) and the
 * host test's (test/host_test.c), one initialiser for both. */
#define RIG_CONFIG_INIT                                                                            \
    {                                                                                              \
        .rate_hz = RATE_HZ, .watchdog_ms = WATCHDOG_MS, .u_max = U_MAX, .travel_rad = ARM_TRAVEL_RAD, \
        .adc_bits = ADC_BITS, .channels = 1, .name = DEVICE_NAME,                                  \
    }

#if RATE_HZ < 50 || RATE_HZ > 1000
#error "RATE_HZ must be 50..1000"
#endif
#if PROFILE_HZ != 1000
#error "PROFILE_HZ must be 1000: the profile tick is the millisecond clock"
#endif
#if (MAX_STEP_HZ / PROFILE_HZ) > 100 || (F_CPU / PROFILE_HZ) * 5 / 4 > 32000
#error "at most 100 steps per profile tick, and a tick and a quarter within Timer1's half range"
#endif

#endif
