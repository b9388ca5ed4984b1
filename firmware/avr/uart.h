/* UART0 (the Mega's USB serial): 8N1 at BAUD, U2X0, interrupt-driven ring buffers. */
#ifndef DMDL_UART_H
#define DMDL_UART_H

#include <stdint.h>

void uart_init(void);
/* Queue n bytes for sending, all or nothing: 0 when the ring lacks room (nothing queued). */
uint8_t uart_write(const uint8_t *p, uint8_t n);
/* Take up to max received bytes into p; returns how many. */
uint8_t uart_read_some(uint8_t *p, uint8_t max);

#endif
