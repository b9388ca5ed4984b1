/* UART0 ring buffers. Single producer, single consumer, 8-bit indices: an index is written
 * by one side only and read atomically by the other, so no lock is needed. */
#include "uart.h"

#include <avr/interrupt.h>
#include <avr/io.h>

#include "../config.h"
#include "hw.h"

#define RX_SIZE 128u /* powers of two */
#define TX_SIZE 256u

static uint8_t rx_buf[RX_SIZE];
static volatile uint8_t rx_head, rx_tail; /* head: the ISR's; tail: the main loop's */
static uint8_t tx_buf[TX_SIZE];
static volatile uint8_t tx_head, tx_tail; /* head: the main loop's; tail: the ISR's */

void uart_init(void)
{
    UBRR0 = (uint16_t)((F_CPU + 4UL * BAUD) / (8UL * BAUD) - 1UL); /* 16 at 115200 */
    UCSR0A = _BV(U2X0);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00); /* 8N1 */
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
}

ISR(USART0_RX_vect)
{
    uint8_t b = UDR0;
    uint8_t h = rx_head, next = (uint8_t)((h + 1u) & (RX_SIZE - 1u));
    if (next == rx_tail) /* full: the byte is lost, the frame it was in fails its CRC */
        return;
    rx_buf[h] = b;
    rx_head = next;
    /* the main loop needs a frame's bytes only once its delimiter is in (it also wakes every
       millisecond, so a ring filling with garbage is drained) */
    if (b == 0x00)
        hw_wake = 1;
}

ISR(USART0_UDRE_vect)
{
    uint8_t t = tx_tail;
    if (t == tx_head) {
        UCSR0B &= (uint8_t)~_BV(UDRIE0);
        return;
    }
    UDR0 = tx_buf[t];
    tx_tail = (uint8_t)(t + 1u); /* wraps at 256 = TX_SIZE */
}

uint8_t uart_write(const uint8_t *p, uint8_t n)
{
    uint8_t h = tx_head;
    uint8_t used = (uint8_t)(h - tx_tail);
    if ((uint16_t)used + n > TX_SIZE - 1u)
        return 0;
    for (uint8_t i = 0; i < n; i++)
        tx_buf[(uint8_t)(h + i)] = p[i];
    tx_head = (uint8_t)(h + n);
    uint8_t s = SREG; /* UCSR0B is not bit-addressable: its read-modify-write must not be cut */
    cli();
    UCSR0B |= _BV(UDRIE0);
    SREG = s;
    return 1;
}

uint8_t uart_read_some(uint8_t *p, uint8_t max)
{
    uint8_t t = rx_tail, h = rx_head, n = 0;
    while (t != h && n < max) {
        p[n++] = rx_buf[t];
        t = (uint8_t)((t + 1u) & (RX_SIZE - 1u));
    }
    rx_tail = t;
    return n;
}

