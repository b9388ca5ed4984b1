/* Framing of rig protocol v1 (docs/protocol.md, "Framing"): CRC-16/CCITT-FALSE, COBS, and a
 * byte-at-a-time receiver that drops bad frames and resynchronises at the next 0x00.
 * Portable C99: compiled for the AVR and, for the tests, for the host. */
#ifndef DMDL_FRAME_H
#define DMDL_FRAME_H

#include <stddef.h>
#include <stdint.h>

#define FRAME_MIN 5      /* type + seq + crc, no payload */
#define FRAME_MAX 64     /* decoded frame: 3 header + 0..59 payload + 2 crc */
#define FRAME_ENCODED_MAX 65 /* its COBS encoding, without the delimiter */
#define FRAME_WIRE_MAX 66    /* with the delimiter */

uint16_t crc16_update(uint16_t crc, uint8_t byte);
uint16_t crc16(const uint8_t *p, size_t n);
uint16_t crc16_bitwise(const uint8_t *p, size_t n); /* docs/protocol.md's loop */
size_t cobs_encode(const uint8_t *in, size_t n, uint8_t *out);
int cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t max);

/* The wire bytes of a frame with body (type, seq, payload) of n bytes (3..62): appends the
 * CRC, COBS-encodes, and writes the 0x00 delimiter. out has room for FRAME_WIRE_MAX bytes.
 * Returns the wire length, or 0 when n is out of range. */
uint8_t frame_encode(const uint8_t *body, uint8_t n, uint8_t *out);

/* The receiver: COBS is decoded as the bytes arrive, so a frame costs a few cycles a byte
 * and one CRC at its delimiter. frame_rx_feed returns 1 when byte completes a good frame: its
 * body (type, seq, payload; CRC removed) is then in rx->body, rx->body_len bytes, until the
 * next call. The rules, and the counts, are those of dmdl.io.framing.FrameDecoder. */
typedef struct {
    uint8_t body[FRAME_MAX + 1]; /* the decoded bytes (one spare: a too-long frame) */
    uint8_t n_enc;     /* encoded bytes since the last delimiter */
    uint8_t n_dec;     /* decoded bytes */
    uint8_t remaining; /* data bytes still due in the current COBS group (0: a code is next) */
    uint8_t last_code;
    uint8_t overflow;  /* more than FRAME_ENCODED_MAX bytes: discard to the next delimiter */
    uint8_t body_len;
    uint16_t cobs_errors, length_errors, crc_errors; /* saturating */
} frame_rx_t;

void frame_rx_init(frame_rx_t *rx);
/* 1: a good frame is in rx->body; 0: nothing yet (or an empty frame); -1: a bad frame was
 * dropped (counted in the rx's counters). */
int8_t frame_rx_feed(frame_rx_t *rx, uint8_t byte);
/* frame_rx_feed for the delimiter */
int8_t frame_rx_end(frame_rx_t *rx);

/* frame_rx_feed for a byte that is not the delimiter (always returns 0) */
static inline void frame_rx_put(frame_rx_t *rx, uint8_t byte)
{
    if (rx->overflow)
        return;
    if (rx->n_enc == FRAME_ENCODED_MAX) {
        rx->overflow = 1;
        return;
    }
    rx->n_enc++;
    if (rx->remaining == 0) { /* a code byte: the previous group's implied zero first */
        if (rx->n_enc > 1 && rx->last_code != 0xFF && rx->n_dec <= FRAME_MAX)
            rx->body[rx->n_dec++] = 0;
        rx->last_code = byte;
        rx->remaining = (uint8_t)(byte - 1u);
    } else {
        if (rx->n_dec <= FRAME_MAX)
            rx->body[rx->n_dec++] = byte;
        rx->remaining--;
    }
}

#endif
