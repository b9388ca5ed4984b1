/*
 * dop853.c: the DOP853 integrator core of dmdl's simulated plant, plain C99 (see dop853.h).
 *
 * A transcription of dmdl/plants/integrate.py::SampleIntegrator, operation for operation: the
 * same starting step, acceptance test and error norm, the same step-size factors 0.9/0.2/10, the
 * same exact landing on t1 and the same carry of the step size into the next interval.  Built with
 * -ffp-contract=off, its results do not depend on the target's instruction set.
 */

#include "dop853.h"

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* ---------------------------------------------------------------------------------------- */
/* the Dormand-Prince 8(5,3) tableau                                                        */
/* ---------------------------------------------------------------------------------------- */

/* scipy's DOP853 (scipy.integrate._ivp.dop853_coefficients, after Hairer's dop853.f): the rows
 * A[s, :s] of the 12 stages, the weights B, and the 5th- and 3rd-order error estimators E5, E3
 * (13 entries: the last multiplies f at the new point).  Every number is repr() of scipy's
 * float, so the tableau is bit-identical to the one the Python integrator uses. */
#define N_STAGES DOP853_N_STAGES
static const double DOP_A[N_STAGES][N_STAGES] = {
    /*  0 */ {0.0, 0.0, 0.0, 0.0,
              0.0, 0.0, 0.0, 0.0,
              0.0, 0.0, 0.0, 0.0},
    /*  1 */ {0.05260015195876773, 0.0, 0.0, 0.0,
              0.0, 0.0, 0.0, 0.0,
              0.0, 0.0, 0.0, 0.0},
    /*  2 */ {0.0197250569845379, 0.0591751709536137, 0.0, 0.0,
              0.0, 0.0, 0.0, 0.0,
              0.0, 0.0, 0.0, 0.0},
    /*  3 */ {0.02958758547680685, 0.0, 0.08876275643042054, 0.0,
              0.0, 0.0, 0.0, 0.0,
              0.0, 0.0, 0.0, 0.0},
    /*  4 */ {0.2413651341592667, 0.0, -0.8845494793282861, 0.924834003261792,
              0.0, 0.0, 0.0, 0.0,
              0.0, 0.0, 0.0, 0.0},
    /*  5 */ {0.037037037037037035, 0.0, 0.0, 0.17082860872947386,
              0.12546768756682242, 0.0, 0.0, 0.0,
              0.0, 0.0, 0.0, 0.0},
    /*  6 */ {0.037109375, 0.0, 0.0, 0.17025221101954405,
              0.06021653898045596, -0.017578125, 0.0, 0.0,
              0.0, 0.0, 0.0, 0.0},
    /*  7 */ {0.03709200011850479, 0.0, 0.0, 0.17038392571223998,
              0.10726203044637328, -0.015319437748624402, 0.008273789163814023, 0.0,
              0.0, 0.0, 0.0, 0.0},
    /*  8 */ {0.6241109587160757, 0.0, 0.0, -3.3608926294469414,
              -0.868219346841726, 27.59209969944671, 20.154067550477894, -43.48988418106996,
              0.0, 0.0, 0.0, 0.0},
    /*  9 */ {0.47766253643826434, 0.0, 0.0, -2.4881146199716677,
              -0.590290826836843, 21.230051448181193, 15.279233632882423, -33.28821096898486,
              -0.020331201708508627, 0.0, 0.0, 0.0},
    /* 10 */ {-0.9371424300859873, 0.0, 0.0, 5.186372428844064,
              1.0914373489967295, -8.149787010746927, -18.52006565999696, 22.739487099350505,
              2.4936055526796523, -3.0467644718982196, 0.0, 0.0},
    /* 11 */ {2.273310147516538, 0.0, 0.0, -10.53449546673725,
              -2.0008720582248625, -17.9589318631188, 27.94888452941996, -2.8589982771350235,
              -8.87285693353063, 12.360567175794303, 0.6433927460157636, 0.0},
};
static const double DOP_B[N_STAGES] = {
    0.054293734116568765, 0.0, 0.0, 0.0,
    0.0, 4.450312892752409, 1.8915178993145003, -5.801203960010585,
    0.3111643669578199, -0.1521609496625161, 0.20136540080403034, 0.04471061572777259};
static const double DOP_E3[N_STAGES + 1] = {
    -0.18980075407240762, 0.0, 0.0, 0.0,
    0.0, 4.450312892752409, 1.8915178993145003, -5.801203960010585,
    -0.4226823213237919, -0.1521609496625161, 0.20136540080403034, 0.02265179219836082,
    0.0};
static const double DOP_E5[N_STAGES + 1] = {
    0.01312004499419488, 0.0, 0.0, 0.0,
    0.0, -1.2251564463762044, -0.4957589496572502, 1.6643771824549864,
    -0.35032884874997366, 0.3341791187130175, 0.08192320648511571, -0.022355307863886294,
    0.0};

#define ERR_EXP (-1.0 / 8.0) /* -1 / (error_estimator_order + 1) */
#define SAFETY 0.9
#define MIN_FACTOR 0.2
#define MAX_FACTOR 10.0

/* Python's min(a, b) and max(a, b) (the first argument wins ties and NaN comparisons), and
 * numpy's maximum (NaN propagates): the Python integrator uses all three, and mirroring them
 * keeps the compiled path identical on non-finite values too. */
static inline double py_min(double a, double b) { return b < a ? b : a; }
static inline double py_max(double a, double b) { return b > a ? b : a; }
static inline double
np_maximum(double a, double b)
{
    if (isnan(a)) return a;
    if (isnan(b)) return b;
    return a >= b ? a : b;
}
static inline double
np_clip(double v, double lo, double hi)
{
    /* numpy.clip = minimum(maximum(v, lo), hi) */
    double r = np_maximum(v, lo);
    if (isnan(r)) return r;
    if (isnan(hi)) return hi;
    return r <= hi ? r : hi;
}

/* ---------------------------------------------------------------------------------------- */
/* memory                                                                                   */
/* ---------------------------------------------------------------------------------------- */

static void *
libc_realloc(void *ctx, void *ptr, size_t size)
{
    (void)ctx;
    return realloc(ptr, size);
}

static void
libc_free(void *ctx, void *ptr)
{
    (void)ctx;
    free(ptr);
}

int
dop853_init(dop853 *s, int n, int m, dop853_rhs f, const double *k, const dop853_allocator *alloc)
{
    memset(s, 0, sizeof *s);
    if (alloc != NULL && alloc->realloc_fn != NULL && alloc->free_fn != NULL)
        s->alloc = *alloc;
    else {
        s->alloc.realloc_fn = libc_realloc;
        s->alloc.free_fn = libc_free;
        s->alloc.ctx = NULL;
    }
    if (n < 1 || m < 0 || f == NULL) return DOP853_EINVAL;
    s->f = f;
    s->k = k;
    s->n = n;
    s->m = m;
    s->rtol = DOP853_DEFAULT_RTOL;
    s->atol = DOP853_DEFAULT_ATOL;
    s->max_step = INFINITY;
    s->max_steps = DOP853_DEFAULT_MAX_STEPS;
    s->divergence = INFINITY;
    s->stop = NULL;
    s->stop_ctx = NULL;
    s->stop_every = DOP853_DEFAULT_STOP_EVERY;
    s->h = 0.0;
    s->has_h = 0;
    s->n_evals = 0;
    s->calls = 0;
    s->fault_t = NAN;
    s->kept = NULL;
    s->n_kept = s->cap_kept = 0;
    /* ya yb fa fb ys scale res: 7 n; K: 13 n; u_max u_work u_last: 3 m (each count checked
     * separately so that the sum cannot wrap around, whatever the width of size_t) */
    const size_t most = SIZE_MAX / sizeof(double) / 64;
    if ((size_t)n > most || (size_t)m > most) return DOP853_ENOMEM;
    const size_t total = (size_t)(7 + N_STAGES + 1) * (size_t)n + 3 * (size_t)m;
    double *w = s->alloc.realloc_fn(s->alloc.ctx, NULL, total * sizeof(double));
    if (w == NULL) return DOP853_ENOMEM;
    memset(w, 0, total * sizeof(double));
    s->mem = w;
    s->ya = w; w += n;
    s->yb = w; w += n;
    s->fa = w; w += n;
    s->fb = w; w += n;
    s->ys = w; w += n;
    s->scale = w; w += n;
    s->res = w; w += n;
    s->K = w; w += (N_STAGES + 1) * (size_t)n;
    s->u_max = w; w += m;
    s->u_work = w; w += m;
    s->u_last = w;
    dop853_set_u_max(s, NULL);
    return DOP853_OK;
}

void
dop853_free(dop853 *s)
{
    if (s->alloc.free_fn != NULL) {
        s->alloc.free_fn(s->alloc.ctx, s->mem);
        s->alloc.free_fn(s->alloc.ctx, s->kept);
    }
    s->mem = s->kept = NULL;
    s->ya = s->yb = s->fa = s->fb = s->K = s->ys = s->scale = s->res = NULL;
    s->u_max = s->u_work = s->u_last = NULL;
    s->n_kept = s->cap_kept = 0;
}

void
dop853_set_u_max(dop853 *s, const double *u_max)
{
    if (u_max == NULL)
        for (int i = 0; i < s->m; i++) s->u_max[i] = INFINITY;
    else
        memcpy(s->u_max, u_max, (size_t)s->m * sizeof(double));
}

/* Append one accepted step (its stages are in s->K) to the kept steps; DOP853_ENOMEM when the
 * records cannot grow. */
static int
keep_step(dop853 *s, double t_old, double t_new, const double *y_old, const double *y_new)
{
    const int n = s->n;
    const size_t rec = DOP853_REC(n);
    if (s->n_kept == s->cap_kept) {
        const size_t cap = s->cap_kept ? 2 * s->cap_kept : 8;
        if (cap > SIZE_MAX / sizeof(double) / rec) return DOP853_ENOMEM;
        double *p = s->alloc.realloc_fn(s->alloc.ctx, s->kept, cap * rec * sizeof(double));
        if (p == NULL) return DOP853_ENOMEM;
        s->kept = p;
        s->cap_kept = cap;
    }
    double *r = s->kept + s->n_kept * rec;
    r[0] = t_old;
    r[1] = t_new;
    memcpy(r + 2, y_old, (size_t)n * sizeof(double));
    memcpy(r + 2 + n, y_new, (size_t)n * sizeof(double));
    memcpy(r + 2 + 2 * (size_t)n, s->K, (size_t)(N_STAGES + 1) * (size_t)n * sizeof(double));
    s->n_kept++;
    return DOP853_OK;
}

const double *
dop853_kept_step(const dop853 *s, size_t i)
{
    return s->kept + i * DOP853_REC(s->n);
}

/* ---------------------------------------------------------------------------------------- */
/* integration                                                                              */
/* ---------------------------------------------------------------------------------------- */

void
dop853_eval(dop853 *s, const double *x, const double *u, double *dx)
{
    s->f(s->k, x, u, s->fb); /* dx may alias x or u: go through scratch */
    memcpy(dx, s->fb, (size_t)s->n * sizeof(double));
}

/* SampleIntegrator._initial_step: Hairer-Norsett-Wanner's starting step (scipy's
 * select_initial_step).  Uses ys and K's second row as scratch. */
static double
initial_step(dop853 *s, const double *y, const double *f, const double *u, double span)
{
    const int n = s->n;
    double *scale = s->scale, *y1 = s->ys, *f1 = s->K + n;
    double s0 = 0.0, s1 = 0.0, s2 = 0.0;
    for (int i = 0; i < n; i++) {
        scale[i] = s->atol + fabs(y[i]) * s->rtol;
        const double a = y[i] / scale[i], b = f[i] / scale[i];
        s0 += a * a;
        s1 += b * b;
    }
    const double rn = sqrt((double)n);
    const double d0 = sqrt(s0) / rn, d1 = sqrt(s1) / rn;
    double h0 = (d0 < 1e-5 || d1 < 1e-5) ? 1e-6 : 0.01 * d0 / d1;
    h0 = py_min(h0, span);
    for (int i = 0; i < n; i++) y1[i] = y[i] + h0 * f[i];
    s->f(s->k, y1, u, f1);
    for (int i = 0; i < n; i++) {
        const double d = (f1[i] - f[i]) / scale[i];
        s2 += d * d;
    }
    const double d2 = sqrt(s2) / rn / h0;
    double h1;
    if (d1 <= 1e-15 && d2 <= 1e-15)
        h1 = py_max(1e-6, h0 * 1e-3);
    else
        h1 = pow(0.01 / py_max(d1, d2), 1.0 / 8);
    return py_min(py_min(100 * h0, h1), span);
}

int
dop853_advance(dop853 *s, double t0, double t1, const double *y0, const double *u, int keep, double *out)
{
    const int n = s->n;
    const dop853_rhs f = s->f;
    const double *p = s->k;
    const double rtol = s->rtol, atol = s->atol;
    double *y = s->ya, *y_new = s->yb, *fy = s->fa, *f_new = s->fb;
    double *K = s->K, *ys = s->ys;
    double t = t0;
    long long attempts = 0;

    s->calls++;
    s->n_kept = 0;
    if (!(t1 > t0)) {
        /* an empty interval: nothing to integrate and no step size to learn (as in Python) */
        memmove(out, y0, (size_t)n * sizeof(double));
        return DOP853_OK;
    }
    memcpy(y, y0, (size_t)n * sizeof(double));
    f(p, y, u, fy);
    s->n_evals += 1;
    const double span = t1 - t;
    if (!s->has_h) {
        s->h = initial_step(s, y, fy, u, span);
        s->has_h = 1;
    }
    const double h_cap = span > 0 ? py_min(s->max_step, 4.0 * span) : s->max_step;
    double h_abs = py_min(s->h, h_cap);

    while (t < t1) {
        const int last = t + h_abs >= t1 - 1e-14 * py_max(1.0, fabs(t1));
        const double h = last ? (t1 - t) : h_abs;
        /* one Dormand-Prince 8(5,3) step: K[s] = f(y + h sum_j A[s][j] K[j]) */
        memcpy(K, fy, (size_t)n * sizeof(double));
        for (int st = 1; st < N_STAGES; st++) {
            const double *a = DOP_A[st];
            for (int i = 0; i < n; i++) {
                double acc = 0.0;
                for (int j = 0; j < st; j++) acc += a[j] * K[j * n + i];
                ys[i] = y[i] + h * acc;
            }
            f(p, ys, u, K + st * n);
        }
        for (int i = 0; i < n; i++) {
            double acc = 0.0;
            for (int j = 0; j < N_STAGES; j++) acc += DOP_B[j] * K[j * n + i];
            y_new[i] = y[i] + h * acc;
        }
        f(p, y_new, u, f_new);
        memcpy(K + N_STAGES * n, f_new, (size_t)n * sizeof(double));
        s->n_evals += N_STAGES;
        /* the error norm of scipy's DOP853: |h| e5 / sqrt((e5 + 0.01 e3) n) */
        double e5 = 0.0, e3 = 0.0;
        for (int i = 0; i < n; i++) {
            const double sc = atol + np_maximum(fabs(y[i]), fabs(y_new[i])) * rtol;
            double a5 = 0.0, a3 = 0.0;
            for (int j = 0; j <= N_STAGES; j++) {
                a5 += DOP_E5[j] * K[j * n + i];
                a3 += DOP_E3[j] * K[j * n + i];
            }
            a5 /= sc;
            a3 /= sc;
            e5 += a5 * a5;
            e3 += a3 * a3;
        }
        /* as scipy: a denominator that underflows to 0 (a state decaying to rest makes every
           error term subnormal) is taken as 1, never 0/0 */
        double denom = (e5 + 0.01 * e3) * n;
        double err = fabs(h) * e5 / sqrt(denom > 0.0 ? denom : 1.0);
        if (!isfinite(err)) {
            s->fault_t = t;
            return DOP853_NONFINITE_ERROR;
        }
        if (err <= 1.0) {
            if (keep && keep_step(s, t, t + h, y, y_new) != DOP853_OK) return DOP853_ENOMEM;
            const double factor = err == 0 ? MAX_FACTOR : py_min(MAX_FACTOR, SAFETY * pow(err, ERR_EXP));
            if (!last)
                h_abs = py_min(h_abs * factor, h_cap);
            else if (err > 0)
                /* carry the natural step into the next interval, not the clipped one */
                h_abs = py_min(py_max(h_abs, h) * factor, h_cap);
            t = last ? t1 : t + h;
            double *tmp = y;
            y = y_new;
            y_new = tmp;
            tmp = fy;
            fy = f_new;
            f_new = tmp;
        }
        else {
            h_abs *= py_max(MIN_FACTOR, SAFETY * pow(err, ERR_EXP));
            if (h_abs < 1e-12 * py_max(1.0, fabs(t))) {
                s->fault_t = t;
                return DOP853_STEP_TOO_SMALL;
            }
        }
        if (++attempts > s->max_steps) {
            s->fault_t = t;
            return DOP853_STEP_BUDGET;
        }
        /* a step size that never grows (h set to 0 by hand) would spin until the budget: let
         * the caller stop it (the binding turns a pending KeyboardInterrupt into a stop) */
        if (s->stop != NULL && s->stop_every > 0 && attempts % s->stop_every == 0 && s->stop(s->stop_ctx))
            return DOP853_INTERRUPTED;
    }
    s->h = h_abs;
    memcpy(out, y, (size_t)n * sizeof(double));
    return DOP853_OK;
}

/* dop853_sample()'s check of the state at t1 (its n values x[i * stride]): DOP853_OK,
 * DOP853_NONFINITE_STATE (the first test) or DOP853_DIVERGED (max |x_i| > divergence). */
static int
check_state(const dop853 *s, const double *x, size_t stride)
{
    double big = 0.0;
    for (int i = 0; i < s->n; i++) {
        const double v = x[(size_t)i * stride];
        if (!isfinite(v)) return DOP853_NONFINITE_STATE;
        if (fabs(v) > big) big = fabs(v);
    }
    return big > s->divergence ? DOP853_DIVERGED : DOP853_OK;
}

int
dop853_sample(dop853 *s, double t0, double t1, const double *y0, const double *u, double *out)
{
    return dop853_sample_keep(s, t0, t1, y0, u, 1, out);
}

int
dop853_sample_keep(dop853 *s, double t0, double t1, const double *y0, const double *u, int keep, double *out)
{
    const int n = s->n, m = s->m;
    for (int i = 0; i < m; i++) s->u_work[i] = np_clip(u[i], -s->u_max[i], s->u_max[i]);
    int st = dop853_advance(s, t0, t1, y0, s->u_work, keep, s->res);
    if (st != DOP853_OK) return st;
    const double *x = s->res;
    st = check_state(s, x, 1);
    if (st != DOP853_OK) return st;
    memcpy(out, x, (size_t)n * sizeof(double));
    memcpy(s->u_last, s->u_work, (size_t)m * sizeof(double));
    return DOP853_OK;
}

/* ---------------------------------------------------------------------------------------- */
/* many rows at once                                                                        */
/* ---------------------------------------------------------------------------------------- */

#define LN DOP853_LANES
#define MAXN DOP853_LANES_MAX_N
#define MAXM DOP853_LANES_MAX_M
#define MAXK 16 /* constants per row copied into the lanes' own buffer */

/* LN doubles as one value (a GCC and clang vector extension; the build's flags are theirs):
 * + - * / on it are the IEEE operations lane by lane, compiled to whatever vectors the target
 * has.  may_alias and an 8-byte alignment: it overlays the double arrays below in place. */
typedef double lanes_v __attribute__((vector_size(LN * sizeof(double)), may_alias, aligned(8)));

/* One Dormand-Prince 8(5,3) step in every lane, dop853_advance()'s arithmetic: the new states
 * yn and their field fn, the stages K, and each lane's two error sums e5 and e3.  Each operation
 * on a lanes_v is that operation in every lane, and each lane's sums add their terms in
 * dop853_advance()'s order (the coordinates' sums are interleaved, which changes no sum: a
 * chain of dependent additions per coordinate would wait on each addition's latency). */
static inline __attribute__((always_inline)) void
lanes_step(const int n, dop853_rhs_lanes fl, const double *kb, size_t ks, const double *uw, const double *hh,
           double atol, double rtol, const double *y, const double *fy, double *yn, double *fn, double *ys,
           double *K, double *e5, double *e3)
{
    const size_t col = (size_t)n * LN;
    lanes_v hv;
    memcpy(&hv, hh, sizeof hv);
    const lanes_v *Kv = (const lanes_v *)K, *yv = (const lanes_v *)y;
    lanes_v *ysv = (lanes_v *)ys, *ynv = (lanes_v *)yn;
    lanes_v acc[MAXN];
    memcpy(K, fy, col * sizeof(double));
    for (int sg = 1; sg < N_STAGES; sg++) {
        const double *a = DOP_A[sg];
        for (int i = 0; i < n; i++) acc[i] = (lanes_v){0.0};
        for (int j = 0; j < sg; j++)
            for (int i = 0; i < n; i++) acc[i] += a[j] * Kv[j * n + i];
        for (int i = 0; i < n; i++) ysv[i] = yv[i] + hv * acc[i];
        fl(kb, ks, ys, uw, K + (size_t)sg * col);
    }
    for (int i = 0; i < n; i++) acc[i] = (lanes_v){0.0};
    for (int j = 0; j < N_STAGES; j++)
        for (int i = 0; i < n; i++) acc[i] += DOP_B[j] * Kv[j * n + i];
    for (int i = 0; i < n; i++) ynv[i] = yv[i] + hv * acc[i];
    fl(kb, ks, yn, uw, fn);
    memcpy(K + (size_t)N_STAGES * col, fn, col * sizeof(double));
    lanes_v a5[MAXN], a3[MAXN];
    for (int i = 0; i < n; i++) a5[i] = a3[i] = (lanes_v){0.0};
    for (int j = 0; j <= N_STAGES; j++)
        for (int i = 0; i < n; i++) {
            a5[i] += DOP_E5[j] * Kv[j * n + i];
            a3[i] += DOP_E3[j] * Kv[j * n + i];
        }
    lanes_v e5v = {0.0}, e3v = {0.0};
    for (int i = 0; i < n; i++) {
        lanes_v sc;
        for (size_t l = 0; l < LN; l++) sc[l] = atol + np_maximum(fabs(y[i * LN + l]), fabs(yn[i * LN + l])) * rtol;
        const lanes_v q5 = a5[i] / sc, q3 = a3[i] / sc;
        e5v += q5 * q5;
        e3v += q3 * q3;
    }
    memcpy(e5, &e5v, sizeof e5v);
    memcpy(e3, &e3v, sizeof e3v);
}

DOP853_CLONES int
dop853_sample_rows(dop853 *s, dop853_rhs_lanes fl, double t0, double t1, size_t rows, const double *Y,
                   const double *U, const double *P, size_t np, double *OUT, double *H, long long *ST,
                   double *FT)
{
    const int n = s->n, m = s->m;
    if (!(t1 > t0) || n > MAXN || m > MAXM || fl == NULL || (P != NULL && np > MAXK)) return DOP853_EINVAL;
    const double rtol = s->rtol, atol = s->atol;
    const double *k_own = s->k;
    const double h_own = s->h;
    const int has_own = s->has_h;
    const double span = t1 - t0;
    const double h_cap = span > 0 ? py_min(s->max_step, 4.0 * span) : s->max_step;
    const double t_end = t1 - 1e-14 * py_max(1.0, fabs(t1));
    const size_t ks = P != NULL ? np : 0;
    double cur_ft = s->fault_t;
    int ret = DOP853_OK;

    /* the lanes' vectors, in columns (lane l of coordinate i at i * LN + l) */
    double y[MAXN * LN], yn[MAXN * LN], fy[MAXN * LN], fn[MAXN * LN], ys[MAXN * LN];
    double K[(N_STAGES + 1) * MAXN * LN], uw[(MAXM > 0 ? MAXM : 1) * LN], kbuf[MAXK * LN];
    double t[LN], habs[LN], hentry[LN], hh[LN], lft[LN], e5[LN], e3[LN];
    long long att[LN];
    int act[LN], last[LN], st[LN];

    for (size_t r0 = 0; r0 < rows && ret == DOP853_OK; r0 += LN) {
        const size_t w = rows - r0 < LN ? rows - r0 : LN;
        /* load the block; the lanes past its end repeat its last row (computed, never used) */
        for (size_t l = 0; l < LN; l++) {
            const size_t src = r0 + (l < w ? l : w - 1);
            for (int i = 0; i < n; i++) y[i * LN + l] = Y[src * (size_t)n + i];
            for (int j = 0; j < m; j++) uw[j * LN + l] = np_clip(U[src * (size_t)m + j], -s->u_max[j], s->u_max[j]);
            if (P != NULL)
                for (size_t c = 0; c < np; c++) kbuf[l * np + c] = P[src * np + c];
        }
        const double *kb = P != NULL ? kbuf : k_own;
        s->calls += w;
        fl(kb, ks, y, uw, fy);
        s->n_evals += (long long)w;
        for (size_t l = 0; l < LN; l++) {
            act[l] = l < w;
            st[l] = DOP853_OK;
            t[l] = t0;
            hh[l] = 0.0;
            last[l] = 0;
            att[l] = 0;
            if (!act[l]) {
                habs[l] = hentry[l] = 0.0;
                continue;
            }
            double hl = H[r0 + l];
            if (isnan(hl)) {
                /* the starting step, with the scalar field (as dop853_advance) */
                double yl[MAXN], fl0[MAXN], ul[MAXM > 0 ? MAXM : 1];
                for (int i = 0; i < n; i++) {
                    yl[i] = y[i * LN + l];
                    fl0[i] = fy[i * LN + l];
                }
                for (int j = 0; j < m; j++) ul[j] = uw[j * LN + l];
                s->k = P != NULL ? kbuf + l * np : k_own;
                hl = initial_step(s, yl, fl0, ul, span);
                s->k = k_own;
            }
            hentry[l] = hl;
            habs[l] = py_min(hl, h_cap);
        }
        int any = w > 0;
        while (any) {
            for (size_t l = 0; l < LN; l++) {
                if (act[l]) {
                    last[l] = t[l] + habs[l] >= t_end;
                    hh[l] = last[l] ? (t1 - t[l]) : habs[l];
                }
                else
                    hh[l] = 0.0; /* a lane that waits: its numbers are computed and dropped */
            }
            switch (n) { /* the step with n a constant: its sums unrolled, held in registers */
#define LANES_STEP(N)                                                                              \
    case N:                                                                                        \
        lanes_step(N, fl, kb, ks, uw, hh, atol, rtol, y, fy, yn, fn, ys, K, e5, e3);               \
        break;
                LANES_STEP(1) LANES_STEP(2) LANES_STEP(3) LANES_STEP(4)
                LANES_STEP(5) LANES_STEP(6) LANES_STEP(7) LANES_STEP(8)
#undef LANES_STEP
            }
            /* each lane's acceptance and step size, as dop853_advance() decides them */
            any = 0;
            for (size_t l = 0; l < w; l++) {
                if (!act[l]) continue;
                s->n_evals += N_STAGES;
                const double h = hh[l];
                const double denom = (e5[l] + 0.01 * e3[l]) * n;
                const double err = fabs(h) * e5[l] / sqrt(denom > 0.0 ? denom : 1.0);
                if (!isfinite(err)) {
                    lft[l] = t[l];
                    st[l] = DOP853_NONFINITE_ERROR;
                    act[l] = 0;
                    continue;
                }
                if (err <= 1.0) {
                    const double factor = err == 0 ? MAX_FACTOR : py_min(MAX_FACTOR, SAFETY * pow(err, ERR_EXP));
                    if (!last[l])
                        habs[l] = py_min(habs[l] * factor, h_cap);
                    else if (err > 0)
                        habs[l] = py_min(py_max(habs[l], h) * factor, h_cap);
                    t[l] = last[l] ? t1 : t[l] + h;
                    for (int i = 0; i < n; i++) {
                        y[i * LN + l] = yn[i * LN + l];
                        fy[i * LN + l] = fn[i * LN + l];
                    }
                }
                else {
                    habs[l] *= py_max(MIN_FACTOR, SAFETY * pow(err, ERR_EXP));
                    if (habs[l] < 1e-12 * py_max(1.0, fabs(t[l]))) {
                        lft[l] = t[l];
                        st[l] = DOP853_STEP_TOO_SMALL;
                        act[l] = 0;
                        continue;
                    }
                }
                if (++att[l] > s->max_steps) {
                    lft[l] = t[l];
                    st[l] = DOP853_STEP_BUDGET;
                    act[l] = 0;
                    continue;
                }
                if (s->stop != NULL && s->stop_every > 0 && att[l] % s->stop_every == 0 && s->stop(s->stop_ctx)) {
                    ret = DOP853_INTERRUPTED;
                    break;
                }
                act[l] = t[l] < t1;
                any |= act[l];
            }
            if (ret != DOP853_OK) break;
        }
        if (ret != DOP853_OK) break;
        /* the rows' results, in order, as dop853_sample_keep() and the row loop give them */
        for (size_t l = 0; l < w; l++) {
            const size_t row = r0 + l;
            if (st[l] != DOP853_OK) {
                H[row] = hentry[l];
                cur_ft = lft[l];
                ST[row] = st[l];
                FT[row] = cur_ft;
                continue;
            }
            H[row] = habs[l];
            const int status = check_state(s, y + l, LN);
            if (status == DOP853_OK) {
                for (int i = 0; i < n; i++) OUT[row * (size_t)n + i] = y[i * LN + l];
                for (int j = 0; j < m; j++) s->u_last[j] = uw[j * LN + l];
            }
            ST[row] = status;
            FT[row] = cur_ft;
        }
    }
    s->fault_t = cur_ft;
    s->k = k_own;
    s->h = h_own;
    s->has_h = has_own;
    return ret;
}
