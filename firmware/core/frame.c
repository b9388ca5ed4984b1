/* CRC, COBS and the frame receiver (docs/protocol.md, "Framing" and "CRC-16/CCITT-FALSE"). */
#include "frame.h"


/* CRC-16/CCITT-FALSE (poly 0x1021, no reflection), a byte at a time from a table of the
 * CRCs of the 256 bytes (512 bytes of RAM on the AVR; about 12 cycles a byte). The table is
 * crc16_bitwise below applied to each byte; the host tests check both against dmdl's. */
static const uint16_t crc_table[256] = {
    0x0000, 0x1021, 0x2042, 0x3063, 0x4084, 0x50a5, 0x60c6, 0x70e7,
    0x8108, 0x9129, 0xa14a, 0xb16b, 0xc18c, 0xd1ad, 0xe1ce, 0xf1ef,
    0x1231, 0x0210, 0x3273, 0x2252, 0x52b5, 0x4294, 0x72f7, 0x62d6,
    0x9339, 0x8318, 0xb37b, 0xa35a, 0xd3bd, 0xc39c, 0xf3ff, 0xe3de,
    0x2462, 0x3443, 0x0420, 0x1401, 0x64e6, 0x74c7, 0x44a4, 0x5485,
    0xa56a, 0xb54b, 0x8528, 0x9509, 0xe5ee, 0xf5cf, 0xc5ac, 0xd58d,
    0x3653, 0x2672, 0x1611, 0x0630, 0x76d7, 0x66f6, 0x5695, 0x46b4,
    0xb75b, 0xa77a, 0x9719, 0x8738, 0xf7df, 0xe7fe, 0xd79d, 0xc7bc,
    0x48c4, 0x58e5, 0x6886, 0x78a7, 0x0840, 0x1861, 0x2802, 0x3823,
    0xc9cc, 0xd9ed, 0xe98e, 0xf9af, 0x8948, 0x9969, 0xa90a, 0xb92b,
    0x5af5, 0x4ad4, 0x7ab7, 0x6a96, 0x1a71, 0x0a50, 0x3a33, 0x2a12,
    0xdbfd, 0xcbdc, 0xfbbf, 0xeb9e, 0x9b79, 0x8b58, 0xbb3b, 0xab1a,
    0x6ca6, 0x7c87, 0x4ce4, 0x5cc5, 0x2c22, 0x3c03, 0x0c60, 0x1c41,
    0xedae, 0xfd8f, 0xcdec, 0xddcd, 0xad2a, 0xbd0b, 0x8d68, 0x9d49,
    0x7e97, 0x6eb6, 0x5ed5, 0x4ef4, 0x3e13, 0x2e32, 0x1e51, 0x0e70,
    0xff9f, 0xefbe, 0xdfdd, 0xcffc, 0xbf1b, 0xaf3a, 0x9f59, 0x8f78,
    0x9188, 0x81a9, 0xb1ca, 0xa1eb, 0xd10c, 0xc12d, 0xf14e, 0xe16f,
    0x1080, 0x00a1, 0x30c2, 0x20e3, 0x5004, 0x4025, 0x7046, 0x6067,
    0x83b9, 0x9398, 0xa3fb, 0xb3da, 0xc33d, 0xd31c, 0xe37f, 0xf35e,
    0x02b1, 0x1290, 0x22f3, 0x32d2, 0x4235, 0x5214, 0x6277, 0x7256,
    0xb5ea, 0xa5cb, 0x95a8, 0x8589, 0xf56e, 0xe54f, 0xd52c, 0xc50d,
    0x34e2, 0x24c3, 0x14a0, 0x0481, 0x7466, 0x6447, 0x5424, 0x4405,
    0xa7db, 0xb7fa, 0x8799, 0x97b8, 0xe75f, 0xf77e, 0xc71d, 0xd73c,
    0x26d3, 0x36f2, 0x0691, 0x16b0, 0x6657, 0x7676, 0x4615, 0x5634,
    0xd94c, 0xc96d, 0xf90e, 0xe92f, 0x99c8, 0x89e9, 0xb98a, 0xa9ab,
    0x5844, 0x4865, 0x7806, 0x6827, 0x18c0, 0x08e1, 0x3882, 0x28a3,
    0xcb7d, 0xdb5c, 0xeb3f, 0xfb1e, 0x8bf9, 0x9bd8, 0xabbb, 0xbb9a,
    0x4a75, 0x5a54, 0x6a37, 0x7a16, 0x0af1, 0x1ad0, 0x2ab3, 0x3a92,
    0xfd2e, 0xed0f, 0xdd6c, 0xcd4d, 0xbdaa, 0xad8b, 0x9de8, 0x8dc9,
    0x7c26, 0x6c07, 0x5c64, 0x4c45, 0x3ca2, 0x2c83, 0x1ce0, 0x0cc1,
    0xef1f, 0xff3e, 0xcf5d, 0xdf7c, 0xaf9b, 0xbfba, 0x8fd9, 0x9ff8,
    0x6e17, 0x7e36, 0x4e55, 0x5e74, 0x2e93, 0x3eb2, 0x0ed1, 0x1ef0,
};

uint16_t crc16_update(uint16_t crc, uint8_t byte)
{
    return (uint16_t)((crc << 8) ^ crc_table[(uint8_t)(crc >> 8) ^ byte]);
}

/* docs/protocol.md's bit-by-bit loop, for the table's test */
uint16_t crc16_bitwise(const uint8_t *p, size_t n)
{
    uint16_t crc = 0xFFFF;
    while (n--) {
        crc ^= (uint16_t)(*p++ << 8);
        for (int i = 0; i < 8; i++)
            crc = (crc & 0x8000) ? (uint16_t)((crc << 1) ^ 0x1021) : (uint16_t)(crc << 1);
    }
    return crc;
}

uint16_t crc16(const uint8_t *p, size_t n)
{
    uint16_t crc = 0xFFFF;
    while (n--)
        crc = crc16_update(crc, *p++);
    return crc;
}

/* COBS, as docs/protocol.md gives it: out needs n + 1 + n / 254 bytes; no delimiter. */
size_t cobs_encode(const uint8_t *in, size_t n, uint8_t *out)
{
    size_t code_at = 0, o = 1;
    uint8_t code = 1;
    for (size_t i = 0; i < n; i++) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
        } else {
            out[o++] = in[i];
            if (++code == 0xFF && i + 1 < n) {
                out[code_at] = code;
                code_at = o++;
                code = 1;
            }
        }
    }
    out[code_at] = code;
    return o;
}

int cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t max)
{
    size_t i = 0, o = 0;
    while (i < n) {
        uint8_t code = in[i++];
        if (code == 0 || i + code - 1 > n)
            return -1;
        for (uint8_t k = 1; k < code; k++) {
            if (in[i] == 0 || o == max)
                return -1;
            out[o++] = in[i++];
        }
        if (code != 0xFF && i < n) {
            if (o == max)
                return -1;
            out[o++] = 0;
        }
    }
    return (int)o;
}

/* The CRC and the COBS encoding in one pass, without a copy (the same rule as cobs_encode;
   a frame is shorter than 254 bytes, so there is no 0xFF block). */
uint8_t frame_encode(const uint8_t *body, uint8_t n, uint8_t *out)
{
    if (n < 3 || n > FRAME_MAX - 2)
        return 0;
    uint8_t *code_at = out, *o = out + 1, code = 1;
    uint16_t crc = 0xFFFF;
    const uint8_t *end = body + n;
    while (body != end) {
        uint8_t b = *body++;
        crc = (uint16_t)((crc << 8) ^ crc_table[(uint8_t)(crc >> 8) ^ b]);
        if (b == 0) {
            *code_at = code;
            code_at = o++;
            code = 1;
        } else {
            *o++ = b;
            code++;
        }
    }
    for (uint8_t k = 0; k < 2; k++) { /* the CRC, little-endian */
        uint8_t b = (uint8_t)crc;
        crc >>= 8;
        if (b == 0) {
            *code_at = code;
            code_at = o++;
            code = 1;
        } else {
            *o++ = b;
            code++;
        }
    }
    *code_at = code;
    *o++ = 0x00;
    return (uint8_t)(o - out);
}

void frame_rx_init(frame_rx_t *rx)
{
    rx->n_enc = rx->n_dec = rx->remaining = rx->last_code = 0;
    rx->overflow = 0;
    rx->body_len = 0;
    rx->cobs_errors = rx->length_errors = rx->crc_errors = 0;
}

static void bump(uint16_t *c)
{
    if (*c != 0xFFFF)
        (*c)++;
}

int8_t frame_rx_end(frame_rx_t *rx)
{
    uint8_t n_enc = rx->n_enc, n_dec = rx->n_dec, overflow = rx->overflow, open = rx->remaining;
    rx->n_enc = rx->n_dec = rx->remaining = 0;
    rx->overflow = 0;
    if (overflow) {
        bump(&rx->length_errors);
        return -1;
    }
    if (n_enc == 0)
        return 0; /* an empty frame: idle delimiter, not an error */
    if (open) { /* the last code byte points past the end */
        bump(&rx->cobs_errors);
        return -1;
    }
    if (n_dec < FRAME_MIN || n_dec > FRAME_MAX) {
        bump(&rx->length_errors);
        return -1;
    }
    uint16_t crc = crc16(rx->body, (size_t)n_dec - 2);
    if ((uint16_t)(rx->body[n_dec - 2] | (rx->body[n_dec - 1] << 8)) != crc) {
        bump(&rx->crc_errors);
        return -1;
    }
    rx->body_len = (uint8_t)(n_dec - 2);
    return 1;
}

int8_t frame_rx_feed(frame_rx_t *rx, uint8_t byte)
{
    if (byte == 0x00)
        return frame_rx_end(rx);
    frame_rx_put(rx, byte);
    return 0;
}
