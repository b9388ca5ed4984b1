/*
 * simtest: a small ATmega2560 program that exercises simrig's wiring, for
 * tests/test_firmware_sim.py (the harness's own unit test, independent of the rig firmware).
 *
 * It uses the rig's pins and UART settings (firmware/config.h's contract): UART0 at 115200
 * baud (U2X0 = 1, UBRR0 = 16), interrupt driven both ways; STEP = PA0, DIR = PA1, ENABLE = PA2
 * (low); the encoder on PD0 (A, INT0) and PD1 (B, INT1) with 4x decoding on every edge; the
 * limit switch PD2 and e-stop PD3 as inputs with pull-ups; idle sleep whenever the main loop
 * has nothing to do.  Timer1 ticks at 10 kHz: the clock, and a step generator that integrates
 * a constant acceleration in fixed point (a phase accumulator of 2^-24 steps).
 *
 * Commands (one byte each; replies are lines of ASCII):
 *   C  "C <count> <tick>"    the quadrature count (ENCODER_CPR/2 = 2048 at power-up) and the
 *                            10 kHz tick at which it was read
 *   P  "P <tick>"            start a profile: +ACC for PROFILE_TICKS, -ACC for as long, then
 *   N  "N <tick>"            at rest (N: the same, negative); <tick> is its first tick
 *   S  "S <steps> <tick>"    steps emitted (signed)
 *   L  "L <pd2> <pd3>"       the limit switch and e-stop pins (1 released, 0 asserted)
 *   B  "B <on>"              toggle a busy phase of BUSY_CYCLES every 100 ticks (10 ms)
 *   any other byte is echoed back.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <stdint.h>
#include <stdio.h>
#include <util/delay_basic.h>

#define TICK_HZ 10000u
#define ACC_Q24 1709L          /* 2^-24 steps per tick^2: 1709 * 1e8 / 2^24 / (3200 / 2 pi) = 20.0 rad/s^2 */
#define PROFILE_TICKS 2500L    /* 0.25 s each way */
#define BUSY_LOOPS 4000u       /* _delay_loop_2: 4 cycles each, 16000 cycles = 1 ms */

static volatile uint8_t rxb[64], txb[128];
static volatile uint8_t rx_h, rx_t, tx_h, tx_t;
static volatile int32_t count = 2048;
static volatile uint8_t qstate;
static volatile uint32_t ticks;
static volatile int32_t vel_q24, acc_q24, phase_q24;
static volatile int32_t profile_left;
static volatile int32_t nsteps;
static volatile uint8_t busy, busy_due, busy_div;

ISR(USART0_RX_vect)
{
    uint8_t b = UDR0;
    uint8_t n = (uint8_t)((rx_h + 1) & 63);
    if (n != rx_t) {
        rxb[rx_h] = b;
        rx_h = n;
    }
}

ISR(USART0_UDRE_vect)
{
    if (tx_t == tx_h) {
        UCSR0B &= (uint8_t)~_BV(UDRIE0);
        return;
    }
    UDR0 = txb[tx_t];
    tx_t = (uint8_t)((tx_t + 1) & 127);
}

static void put(char c)
{
    uint8_t n = (uint8_t)((tx_h + 1) & 127);
    while (n == tx_t)
        ; /* the UDRE interrupt drains it */
    txb[tx_h] = (uint8_t)c;
    tx_h = n;
    UCSR0B |= _BV(UDRIE0);
}

static void puts_(const char *s)
{
    while (*s)
        put(*s++);
}

/* 4x quadrature: state = A | B << 1, positive rotation 0 -> 1 -> 3 -> 2 -> 0 (A leads B) */
static const int8_t QDEC[16] = {0, +1, -1, 0, -1, 0, 0, +1, +1, 0, 0, -1, 0, -1, +1, 0};

static inline void quad(void)
{
    uint8_t s = PIND & 3;
    count += QDEC[(qstate << 2) | s];
    qstate = s;
}

ISR(INT0_vect) { quad(); }
ISR(INT1_vect) { quad(); }

ISR(TIMER1_COMPA_vect)
{
    ticks++;
    if (profile_left > 0) {
        if (--profile_left == PROFILE_TICKS)
            acc_q24 = -acc_q24;
        if (profile_left == 0) {
            acc_q24 = 0;
            vel_q24 = 0;
        }
    }
    vel_q24 += acc_q24;
    phase_q24 += vel_q24;
    if (phase_q24 >= (1L << 24)) {
        phase_q24 -= 1L << 24;
        PORTA |= _BV(PA1);
        PORTA |= _BV(PA0);
        __asm__ __volatile__("nop\n nop\n nop\n nop\n nop\n nop\n nop\n nop");
        PORTA &= (uint8_t)~_BV(PA0);
        nsteps++;
    } else if (phase_q24 <= -(1L << 24)) {
        phase_q24 += 1L << 24;
        PORTA &= (uint8_t)~_BV(PA1);
        PORTA |= _BV(PA0);
        __asm__ __volatile__("nop\n nop\n nop\n nop\n nop\n nop\n nop\n nop");
        PORTA &= (uint8_t)~_BV(PA0);
        nsteps--;
    }
    if (busy && ++busy_div == 100) { /* a byte counter: no division in the interrupt */
        busy_div = 0;
        busy_due = 1;
    }
}

static uint32_t read_ticks(void)
{
    cli();
    uint32_t t = ticks;
    sei();
    return t;
}

int main(void)
{
    DDRA = _BV(PA0) | _BV(PA1) | _BV(PA2);
    PORTA = 0; /* ENABLE low: energised */
    DDRD &= (uint8_t)~0x0F;
    PORTD |= 0x0F; /* pull-ups */
    qstate = PIND & 3;

    UBRR0 = 16;
    UCSR0A = _BV(U2X0);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);

    EICRA = _BV(ISC00) | _BV(ISC10); /* any edge */
    EIMSK = _BV(INT0) | _BV(INT1);

    OCR1A = (uint16_t)(F_CPU / TICK_HZ - 1);
    TCCR1B = _BV(WGM12) | _BV(CS10);
    TIMSK1 = _BV(OCIE1A);

    set_sleep_mode(SLEEP_MODE_IDLE);
    sei();
    char line[40];
    for (;;) {
        if (busy_due) {
            busy_due = 0;
            _delay_loop_2(BUSY_LOOPS);
        }
        if (rx_t != rx_h) {
            uint8_t c = rxb[rx_t];
            rx_t = (uint8_t)((rx_t + 1) & 63);
            switch (c) {
            case 'C': {
                cli();
                int32_t n = count;
                uint32_t t = ticks;
                sei();
                snprintf(line, sizeof line, "C %ld %lu\n", (long)n, (unsigned long)t);
                puts_(line);
                break;
            }
            case 'P':
            case 'N': {
                cli();
                acc_q24 = c == 'P' ? ACC_Q24 : -ACC_Q24;
                vel_q24 = 0;
                profile_left = 2 * PROFILE_TICKS;
                uint32_t t = ticks + 1; /* the first tick that integrates it */
                sei();
                snprintf(line, sizeof line, "%c %lu\n", c, (unsigned long)t);
                puts_(line);
                break;
            }
            case 'S': {
                cli();
                int32_t n = nsteps;
                sei();
                snprintf(line, sizeof line, "S %ld %lu\n", (long)n, (unsigned long)read_ticks());
                puts_(line);
                break;
            }
            case 'L':
                snprintf(line, sizeof line, "L %d %d\n", (PIND >> 2) & 1, (PIND >> 3) & 1);
                puts_(line);
                break;
            case 'B':
                busy = !busy;
                snprintf(line, sizeof line, "B %d\n", busy);
                puts_(line);
                break;
            default:
                put((char)c);
            }
            continue;
        }
        cli();
        if (rx_t == rx_h && !busy_due) {
            sleep_enable();
            sei();
            sleep_cpu();
            sleep_disable();
        }
        sei();
    }
}
