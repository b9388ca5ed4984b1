/*
 * dop853.h: DOP853 over sample intervals with the input held, in plain C99.
 *
 * The integrator core of dmdl's simulated plant, with no Python in it (the CPython binding is
 * dmdl/plants/_native.c).  It integrates xdot = f(x, u; k) from t0 to t1 with u held, using the
 * error-controlled Dormand-Prince 8(5,3) pair (scipy's DOP853 tableau), lands exactly on t1 and
 * carries the step size into the next interval; one dop853_sample() call does a whole control
 * sample (saturate u, integrate, check the state).  It is a transcription of
 * dmdl/plants/integrate.py::SampleIntegrator: same starting step, acceptance test, error norm and
 * step-size factors.  The accepted steps of an interval can be kept (their 13 stages are what a
 * 7th-order dense output is built from).
 *
 * Use:
 *
 *     dop853 s;
 *     if (dop853_init(&s, n, m, f, k, NULL) != DOP853_OK) ...;   // defaults set, buffers allocated
 *     s.rtol = 1e-9; s.atol = 1e-11;                             // any setting, between calls too
 *     int st = dop853_advance(&s, t0, t1, y0, u, 0, y1);        // DOP853_OK or a status below
 *     dop853_free(&s);
 *
 * Nothing here is thread-safe across one dop853; distinct ones are independent.  Compile with
 * -ffp-contract=off so that the arithmetic is evaluated as written (no fused multiply-adds).
 */

#ifndef DMDL_DOP853_H
#define DMDL_DOP853_H

#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

/* the explicit stages of one step; a kept step also holds f at its new point (13 rows) */
#define DOP853_N_STAGES 12

/* the default settings dop853_init() gives */
#define DOP853_DEFAULT_RTOL 1e-9
#define DOP853_DEFAULT_ATOL 1e-11
#define DOP853_DEFAULT_MAX_STEPS 5000
/* step attempts between two polls of the stop callback */
#define DOP853_DEFAULT_STOP_EVERY 4096

/* Status codes.  The non-negative ones are faults of the integration that leave the integrator
 * usable (they are the STATUS_* codes of dmdl.plants._native, same numbers); the negative ones
 * abort a call (nothing is written to its output). */
enum {
    DOP853_OK = 0,
    DOP853_NONFINITE_ERROR = 1,  /* the local error estimate is not finite (fault_t: when) */
    DOP853_STEP_TOO_SMALL = 2,   /* a rejected step shrank below 1e-12 max(1, |t|) (fault_t: when) */
    DOP853_NONFINITE_STATE = 3,  /* dop853_sample(): the state at t1 is not finite */
    DOP853_DIVERGED = 4,         /* dop853_sample(): max |x_i| at t1 exceeds divergence */
    DOP853_STEP_BUDGET = 5,      /* more than max_steps step attempts in one interval (fault_t: when) */
    DOP853_ENOMEM = -1,          /* an allocation failed (or its size would overflow) */
    DOP853_INTERRUPTED = -2,     /* the stop callback asked to stop */
    DOP853_EINVAL = -3,          /* dop853_init(): n < 1, m < 0 or no vector field */
};

/* The vector field: dx = f(x, u; k), with k the model's constants, x the n states, u the m held
 * inputs.  x, u and dx never alias.  Catalogue models (_models.h) and user plants compiled on
 * first use (given to the binding by address) have exactly this signature. */
typedef void (*dop853_rhs)(const double *k, const double *x, const double *u, double *dx);

/* The "should I stop?" callback, polled every stop_every step attempts: nonzero stops the
 * integration with DOP853_INTERRUPTED (a step size that never grows, h set to 0 by hand, would
 * otherwise spin until the step budget). */
typedef int (*dop853_stop_fn)(void *ctx);

/* Where the buffers come from.  realloc_fn(ctx, NULL, size) allocates, realloc_fn(ctx, p, size)
 * resizes (NULL on failure, p then untouched), free_fn(ctx, p) frees (p may be NULL).  A NULL
 * allocator in dop853_init() means the C library's realloc and free. */
typedef struct {
    void *(*realloc_fn)(void *ctx, void *ptr, size_t size);
    void (*free_fn)(void *ctx, void *ptr);
    void *ctx;
} dop853_allocator;

/* The integrator.  The settings may be read and written directly, between calls; the rest is
 * state, to be read only (h and has_h may be set: an imposed step size is the next first step). */
typedef struct {
    /* the problem (fixed by dop853_init) */
    dop853_rhs f;
    const double *k; /* the constants handed to f (caller-owned; must outlive the integrator) */
    int n, m;        /* states, inputs */

    /* settings (dop853_init sets the defaults in brackets) */
    double rtol, atol;    /* the error tolerances [DOP853_DEFAULT_RTOL, DOP853_DEFAULT_ATOL] */
    double max_step;      /* the largest step [inf] */
    long long max_steps;  /* step attempts allowed in one interval [DOP853_DEFAULT_MAX_STEPS] */
    double divergence;    /* dop853_sample(): max |x_i| beyond this is DOP853_DIVERGED [inf] */
    dop853_stop_fn stop;  /* polled every stop_every attempts, with stop_ctx [NULL: never] */
    void *stop_ctx;
    long long stop_every; /* [DOP853_DEFAULT_STOP_EVERY]; < 1: never poll */

    /* state */
    double h;                 /* the step size carried into the next interval (valid when has_h) */
    int has_h;                /* 0 until the first interval chooses a starting step */
    long long n_evals;        /* evaluations of f, counted as SampleIntegrator counts them */
    unsigned long long calls; /* dop853_advance()/dop853_sample() calls so far */
    double fault_t;           /* the time of the last integration fault [NaN] */
    double *u_max;            /* m input bounds of dop853_sample() [inf]; see dop853_set_u_max() */
    double *u_last;           /* m: the saturated input of the last successful dop853_sample() [0] */

    /* the accepted steps of the last interval integrated with keep: n_kept records of
     * DOP853_REC(n) doubles each, laid out (t_old, t, y_old[n], y[n], K[13][n]) with K row-major:
     * the 12 stages then f at the new point (see dop853_kept_step()) */
    double *kept;
    size_t n_kept, cap_kept;

    /* workspace: one allocation of 7 n + 13 n + 3 m doubles */
    double *mem;
    double *ya, *yb;  /* current and trial state (swapped on acceptance) */
    double *fa, *fb;  /* f at the current point (fb: scratch for the swap and dop853_eval) */
    double *K;        /* the stages, (DOP853_N_STAGES + 1) x n, row-major */
    double *ys;       /* the stage argument */
    double *scale;    /* the error scale of the starting step */
    double *res;      /* dop853_sample(): the integrated state before its checks */
    double *u_work;   /* dop853_sample(): the saturated input */
    dop853_allocator alloc;
} dop853;

/* doubles in one kept-step record */
#define DOP853_REC(n) (2 + 2 * (size_t)(n) + (DOP853_N_STAGES + 1) * (size_t)(n))

/* Set up s for a model of n >= 1 states and m >= 0 inputs with vector field f and constants k
 * (k is kept as a pointer, not copied; it may be NULL if f reads no constants).  alloc: where the
 * buffers come from (copied; NULL: the C library).  Sets every setting to its default and the
 * state to "no step size yet", and allocates the workspace (zeroed).  Returns DOP853_OK,
 * DOP853_EINVAL or DOP853_ENOMEM; on failure s holds no memory and dop853_free(s) is harmless. */
int dop853_init(dop853 *s, int n, int m, dop853_rhs f, const double *k, const dop853_allocator *alloc);

/* Free s's buffers (the workspace and the kept steps).  Safe to call twice, and on an s whose
 * dop853_init() failed. */
void dop853_free(dop853 *s);

/* Set the input bounds of dop853_sample(): u_max[0..m) (dop853_sample() clips u_i to
 * [-u_max_i, u_max_i]; inf: no bound), or none at all when u_max is NULL. */
void dop853_set_u_max(dop853 *s, const double *u_max);

/* Integrate from the state y0 at t0 to t1 with the input u (m values) held; the state at t1 goes
 * into out (n values; written on DOP853_OK only; may alias y0).  keep: record the accepted steps
 * (dop853_kept_step()); the records of the previous call are dropped either way.  An empty
 * interval (t1 <= t0) copies y0 to out and learns no step size.  The first interval picks the
 * starting step (Hairer-Norsett-Wanner, as scipy's select_initial_step) unless has_h is set;
 * each one carries its last natural step size into the next.
 * Returns DOP853_OK, DOP853_NONFINITE_ERROR, DOP853_STEP_TOO_SMALL, DOP853_STEP_BUDGET (those
 * three set fault_t), DOP853_ENOMEM (keeping a step failed) or DOP853_INTERRUPTED. */
int dop853_advance(dop853 *s, double t0, double t1, const double *y0, const double *u, int keep, double *out);

/* One sample of the simulated backend: clip u (m values) to [-u_max, u_max] (as numpy.clip:
 * NaN propagates), integrate from y0 at t0 to t1 keeping the steps, and check that the state at
 * t1 is finite and that max |x_i| does not exceed divergence.  The state goes into out (may alias
 * y0) and the clipped input into u_last, both on DOP853_OK only.  Returns what dop853_advance()
 * returns, or DOP853_NONFINITE_STATE or DOP853_DIVERGED. */
int dop853_sample(dop853 *s, double t0, double t1, const double *y0, const double *u, double *out);

/* dop853_sample() with the choice of keeping the steps (keep = 0: no dense output of the
 * interval, for callers that do not locate guards, such as the batch engine; the same
 * arithmetic otherwise). */
int dop853_sample_keep(dop853 *s, double t0, double t1, const double *y0, const double *u, int keep,
                       double *out);

/* ---- many rows at once (the batch engine) ------------------------------------------------ */

/* Rows integrated side by side by dop853_sample_rows(), and the largest state and input sizes
 * it takes (larger models go row by row through dop853_sample_keep()). */
#define DOP853_LANES 8
#define DOP853_LANES_MAX_N 8
#define DOP853_LANES_MAX_M 4

/* The 8-row code, compiled also for AVX-512 and AVX2 and chosen when the module loads (GCC's
 * target_clones, an ELF ifunc), so it is vectorised on the machine that runs it and still runs
 * on any x86-64.  The bits do not depend on the clone: no fused multiply-adds
 * (-ffp-contract=off), and vector adds, multiplies, divides and square roots round as scalar
 * ones do. */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__ELF__) && \
    !defined(DOP853_NO_CLONES)
#define DOP853_CLONES __attribute__((target_clones("avx512f", "avx2", "default")))
#else
#define DOP853_CLONES
#endif

/* The vector field of DOP853_LANES rows at once, in columns: lane l's state is
 * x[i * DOP853_LANES + l] (i < n), its input u[j * DOP853_LANES + l] (j < m), its constants
 * k + l * kstride; dx is laid out as x and overlaps neither x nor u.  Every lane is evaluated,
 * used or not.  Each lane must give the bits f gives for it alone (the generated block of a
 * catalogue model inlines f). */
typedef void (*dop853_rhs_lanes)(const double *k, size_t kstride, const double *x, const double *u, double *dx);

/* dop853_sample_keep(s, t0, t1, Y[i], U[i], 0, OUT[i]) for rows i < rows, each its own
 * integrator: with the constants P + i * np (P NULL: s's own), the carried step size H[i] (NaN:
 * none yet; updated as the row loop of the binding updates it), its status in ST[i] and the
 * fault time s->fault_t holds after it in FT[i].  The same bits as that row loop, row for row:
 * DOP853_LANES rows go through each step together (lanes that finished their interval wait),
 * with the arithmetic of dop853_advance() in each lane and fl for the vector field (f, the
 * scalar field, for a starting step).  Y, OUT: rows x n; U: rows x m; row-major.  Needs
 * t1 > t0, n <= DOP853_LANES_MAX_N and m <= DOP853_LANES_MAX_M (else DOP853_EINVAL, nothing
 * done).  s->k, s->h and s->has_h are left as they were; n_evals, calls, fault_t and u_last
 * advance as the row loop advances them.  Returns DOP853_OK or DOP853_INTERRUPTED (the stop
 * callback; the rows' results are then incomplete). */
int dop853_sample_rows(dop853 *s, dop853_rhs_lanes fl, double t0, double t1, size_t rows, const double *Y,
                       const double *U, const double *P, size_t np, double *OUT, double *H, long long *ST,
                       double *FT);

/* The vector field at one point: dx = f(x, u; k) (n, m, n values).  dx may alias x or u.  Not
 * counted in n_evals. */
void dop853_eval(dop853 *s, const double *x, const double *u, double *dx);

/* The i-th kept step of the last interval (0 <= i < n_kept): its DOP853_REC(n) doubles, laid out
 * as described at the field kept. */
const double *dop853_kept_step(const dop853 *s, size_t i);

#ifdef __cplusplus
}
#endif

#endif /* DMDL_DOP853_H */
