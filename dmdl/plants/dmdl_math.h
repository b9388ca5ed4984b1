/* dmdl's own sine and cosine for the compiled models: the same bits in the single run and in
 * the batch engine's 8 rows at a time, whether the compiler vectorises them or not.
 *
 * A libm's sin and cos are scalar calls (about a third of a DOP853 step of a pendulum), and a
 * vector libm (glibc's libmvec) returns different bits, so a batch sample would no longer be
 * the single run's.  These are written in the four IEEE operations, one comparison and integer
 * operations on a double's bits, with no branch on the argument, so a loop over lanes vectorises
 * and every lane gets exactly the bits of the scalar call (-ffp-contract=off: no fused
 * multiply-adds anywhere).
 *
 * The method is fdlibm's (Sun Microsystems, 1993; FreeBSD msun's e_rem_pio2.c, k_sin.c,
 * k_cos.c), the one glibc and musl descend from:
 *
 * - reduction x = n pi/2 + (y0 + y1) by Cody and Waite with pi/2 in three 33-bit pieces and
 *   their tails, all three rounds taken every time (fdlibm takes the second and third only
 *   after a cancellation; taking them always costs a few operations and needs no branch):
 *   exact for |x| < 2^20 pi/2 (about 1.6e6, above the integrator's divergence bound of 1e6);
 *   beyond, n pio2_1 is rounded, an error of at most half an ulp of x, the resolution the
 *   argument itself has;
 * - the minimax polynomials of __kernel_sin and __kernel_cos on [-pi/4, pi/4], error below
 *   an ulp.
 *
 * So for |x| < 2^20 pi/2 the result is within an ulp of the true value, and of glibc's
 * (tests/test_trig.py checks this on random arguments, on arguments next to multiples of pi/2
 * and on tiny ones, and checks the bits against a Python transcription of the algorithm).
 * From 2^50 on, where a double resolves no finer than a quarter radian, sin is 0 and cos 1, as bounded as
 * libm's are, so that an integration blowing up through such states is still caught by its
 * step control and divergence bound (a stiff plant's step budget, say), not by a NaN.  NaN and
 * the infinities give NaN, as libm's do. */

#ifndef DMDL_MATH_H
#define DMDL_MATH_H

#include <math.h>
#include <stdint.h>
#include <string.h>

#define DMDL_TRIG_LIMIT 0x1p50

/* The catalogue's fields are inlined into their 8-lane loops, large or not, so that the loops
 * vectorise (a call in a loop does not). */
#if defined(__GNUC__)
#define DMDL_INLINE __attribute__((always_inline)) inline
#else
#define DMDL_INLINE inline
#endif

static inline uint64_t
dmdl_bits_(double v)
{
    uint64_t b;
    memcpy(&b, &v, sizeof b);
    return b;
}

static inline double
dmdl_double_(uint64_t b)
{
    double v;
    memcpy(&v, &b, sizeof v);
    return v;
}

static inline double
dmdl_kernel_sin_(double x, double y)
{
    const double S1 = -1.66666666666666324348e-01, S2 = 8.33333333332248946124e-03,
                 S3 = -1.98412698298579493134e-04, S4 = 2.75573137070700676789e-06,
                 S5 = -2.50507602534068634195e-08, S6 = 1.58969099521155010221e-10;
    const double z = x * x, w = z * z;
    const double r = S2 + z * (S3 + z * S4) + z * w * (S5 + z * S6);
    const double v = z * x;
    return x - ((z * (0.5 * y - v * r) - y) - v * S1);
}

static inline double
dmdl_kernel_cos_(double x, double y)
{
    const double C1 = 4.16666666666666019037e-02, C2 = -1.38888888888741095749e-03,
                 C3 = 2.48015872894767294178e-05, C4 = -2.75573143513906633035e-07,
                 C5 = 2.08757232129817482790e-09, C6 = -1.13596475577881948265e-11;
    const double z = x * x, w = z * z;
    const double r = z * (C1 + z * (C2 + z * C3)) + w * w * (C4 + z * (C5 + z * C6));
    const double hz = 0.5 * z;
    const double c = 1.0 - hz;
    return c + (((1.0 - c) - hz) + (z * r - x * y));
}

/* sin x and cos x at once (the models use both of one angle). */
static inline void
dmdl_sincos(double x, double *s, double *c)
{
    const double invpio2 = 6.36619772367581382433e-01;
    const double pio2_1 = 1.57079632673412561417e+00; /* pio2_1t = 6.07710050650619224932e-11 */
    const double pio2_2 = 6.07710050630396597660e-11, pio2_2t = 2.02226624879595063154e-21;
    const double pio2_3 = 2.02226624871116645580e-21, pio2_3t = 8.47842766036889956997e-32;
    const double shift = 0x1.8p52; /* adding and subtracting it rounds to the nearest integer */
    /* false for NaN too; the arithmetic below runs on any x (no conversion to an integer
     * type, which is undefined out of range) and its result is replaced when false */
    const int ok = fabs(x) < DMDL_TRIG_LIMIT;
    const double none = x - x; /* 0 for a finite x, NaN for NaN and the infinities */
    const double nb = x * invpio2 + shift;
    const double fn = nb - shift;
    /* the quadrant, n mod 4: the low bits of n + shift's significand (a 64-bit integer, so a
     * vector of them has as many lanes as a vector of doubles) */
    const uint64_t q = dmdl_bits_(nb) & 3u;
    /* pio2_1t is pio2_2 + pio2_2t: the second round replaces the first's tail */
    double r = x - fn * pio2_1;
    double t = r;
    double w = fn * pio2_2;
    r = t - w;
    w = fn * pio2_2t - ((t - r) - w);
    t = r;
    w = fn * pio2_3;
    r = t - w;
    w = fn * pio2_3t - ((t - r) - w);
    const double y0 = r - w;
    const double y1 = (r - y0) - w;
    const double ks = dmdl_kernel_sin_(y0, y1), kc = dmdl_kernel_cos_(y0, y1);
    /* the quadrant's choices made on the bits, with no select on a condition (which GCC does
     * not vectorise for AVX2): sine and cosine swapped in odd quadrants, the sign bit flipped
     * (a negation) where the quadrant says, and the out-of-range values put in */
    const uint64_t odd = (uint64_t)0 - (q & 1u);     /* all ones in odd quadrants */
    const uint64_t keep = (uint64_t)0 - (uint64_t)ok; /* all ones for |x| < the limit */
    const uint64_t bs = dmdl_bits_(ks), bc = dmdl_bits_(kc);
    const uint64_t rs = ((bc & odd) | (bs & ~odd)) ^ ((q & 2u) << 62);
    const uint64_t rc = ((bs & odd) | (bc & ~odd)) ^ (((q + 1u) & 2u) << 62);
    *s = dmdl_double_((rs & keep) | (dmdl_bits_(none) & ~keep));
    *c = dmdl_double_((rc & keep) | (dmdl_bits_(1.0 + none) & ~keep));
}

static inline double
dmdl_sin(double x)
{
    double s, c;
    dmdl_sincos(x, &s, &c);
    return s;
}

static inline double
dmdl_cos(double x)
{
    double s, c;
    dmdl_sincos(x, &s, &c);
    return c;
}

#endif /* DMDL_MATH_H */
