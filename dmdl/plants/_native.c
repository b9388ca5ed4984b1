/*
 * dmdl.plants._native: the compiled core of the simulated plant.
 *
 * One call of Integrator.sample() does what SimBackend.step does around the integration of one
 * sample interval: saturate the held input, integrate xdot = f(x, u) from t0 to t1 with the
 * error-controlled Dormand-Prince 8(5,3) pair, and check that the result is finite and inside
 * the divergence bound.  It is a transcription of dmdl/plants/integrate.py::SampleIntegrator
 * (same starting step, same acceptance test and error norm, same step-size factors 0.9/0.2/10,
 * same exact landing on t1 and the same carry of the step size into the next interval).  The
 * vector fields are generated from the Python models' one definition into _models.h, operation
 * for operation, so that they return the bits of the scalar Python path (tests/test_codegen.py).
 * A model outside the catalogue (a user plant compiled on first use) is given as the address of
 * a function of the same signature.
 *
 * Plain CPython C API and the buffer protocol: no numpy headers, nothing needed at build time
 * beyond a C compiler.  States, inputs and outputs are C-contiguous float64 buffers.
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>

#include <math.h>
#include <stdint.h>
#include <string.h>

/* ---------------------------------------------------------------------------------------- */
/* the plant models                                                                         */
/* ---------------------------------------------------------------------------------------- */

#define MAX_PARAMS 64 /* constants of one model */
#define MAX_STATES 32 /* states of one model (rhs() works on the stack) */

/* dx = f(x, u; k).  x, u and dx never alias. */
typedef void (*rhs_fn)(const double *k, const double *x, const double *u, double *dx);

typedef struct {
    const char *key;       /* module:qualname of the class that defines the model's equations */
    rhs_fn f;
    int n;                 /* states */
    int m;                 /* inputs */
    int n_params;          /* length of the constant vector k */
    const char *constants; /* the constants' names, space-separated, in the order of k */
} ModelSpec;

/* The catalogue's vector fields, generated from the models' one definition (their `equations`)
 * by `python -m dmdl.plants.codegen`; defines MODELS[N_MODELS]. */
#include "_models.h"

/* ---------------------------------------------------------------------------------------- */
/* the Dormand-Prince 8(5,3) tableau                                                        */
/* ---------------------------------------------------------------------------------------- */

/* scipy's DOP853 (scipy.integrate._ivp.dop853_coefficients, after Hairer's dop853.f): the rows
 * A[s, :s] of the 12 stages, the weights B, and the 5th- and 3rd-order error estimators E5, E3
 * (13 entries: the last multiplies f at the new point).  Every number is repr() of scipy's
 * float, so the tableau is bit-identical to the one the Python integrator uses. */
#define N_STAGES 12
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
 * keeps the native path identical on non-finite values too. */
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

/* Status codes of advance() and sample(): mirrored by dmdl.plants.integrate. */
enum {
    STATUS_OK = 0,
    STATUS_ERROR_NOT_FINITE = 1, /* the local error estimate is not finite */
    STATUS_STEP_UNDERFLOW = 2,   /* the step size fell below 1e-12 max(1, |t|) */
    STATUS_STATE_NOT_FINITE = 3, /* sample(): the state at t1 is not finite */
    STATUS_DIVERGED = 4,         /* sample(): max |x_i| at t1 exceeds the divergence bound */
    STATUS_STEP_BUDGET = 5,      /* more than max_steps step attempts in one interval (stiff) */
};

/* how many step attempts between two checks for a pending KeyboardInterrupt */
#define SIGNAL_CHECK_EVERY 4096

/* ---------------------------------------------------------------------------------------- */
/* the Integrator type                                                                      */
/* ---------------------------------------------------------------------------------------- */

typedef struct {
    PyObject_HEAD
    int model;
    rhs_fn f;
    int n, m, n_params;
    double params[MAX_PARAMS];
    double rtol, atol, max_step;
    long long max_steps; /* step attempts allowed in one interval: a stiff plant faults, not stalls */
    double divergence; /* sample(): a state with max |x_i| beyond this is a fault */
    double h;          /* the step size carried across intervals (valid when has_h) */
    int has_h;
    long long n_evals;
    unsigned long long calls; /* advance()/sample() calls: lets Python cache kept steps */
    double fault_t;           /* the time of the last integration fault */
    /* workspace, one allocation sized at construction */
    double *mem;
    double *ya, *yb;  /* current and trial state (swapped on acceptance) */
    double *fa, *fb;  /* f at the current point (fb: scratch for the swap) */
    double *K;        /* stages, (N_STAGES + 1) x n, row-major */
    double *ys;       /* stage argument */
    double *scale;    /* error scale */
    double *res;      /* sample(): the integrated state before its checks */
    double *u_max;    /* m bounds (+inf: none) */
    double *u_work;   /* sample(): the saturated input */
    double *u_last;   /* sample(): the saturated input of the last successful sample */
    /* the accepted steps of the last interval (keep): records of REC(n) doubles,
     * (t_old, t, y_old[n], y[n], K[(N_STAGES + 1) n]) */
    double *kept;
    Py_ssize_t n_kept, cap_kept;
} Integrator;

#define REC(n) (2 + 2 * (Py_ssize_t)(n) + (N_STAGES + 1) * (Py_ssize_t)(n))

/* A C-contiguous float64 buffer of exactly `count` values.  Every failure is a TypeError, so
 * that the Python side can fall back to converting its argument with numpy. */
static int
get_f64(PyObject *obj, Py_buffer *view, Py_ssize_t count, int writable, const char *what)
{
    int flags = PyBUF_FORMAT | PyBUF_C_CONTIGUOUS | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError, "%s: expected a %sC-contiguous float64 buffer, got %.100s", what,
                     writable ? "writable " : "", Py_TYPE(obj)->tp_name);
        return -1;
    }
    const char *fmt = view->format;
    int is_double = fmt != NULL && view->itemsize == 8
                    && (strcmp(fmt, "d") == 0 || strcmp(fmt, "@d") == 0 || strcmp(fmt, "=d") == 0
#if PY_LITTLE_ENDIAN
                        || strcmp(fmt, "<d") == 0
#else
                        || strcmp(fmt, ">d") == 0
#endif
                       );
    if (!is_double) {
        PyErr_Format(PyExc_TypeError, "%s: expected float64 values, got format '%s'", what, fmt ? fmt : "B");
        PyBuffer_Release(view);
        return -1;
    }
    if (view->len != count * (Py_ssize_t)sizeof(double)) {
        PyErr_Format(PyExc_TypeError, "%s: expected %zd float64 values, got %zd", what, count,
                     view->len / (Py_ssize_t)sizeof(double));
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

/* A float argument: the exact-float fast path, then anything with __float__ / __index__. */
static inline int
get_double(PyObject *obj, double *out)
{
    if (PyFloat_CheckExact(obj)) {
        *out = PyFloat_AS_DOUBLE(obj);
        return 0;
    }
    double v = PyFloat_AsDouble(obj);
    if (v == -1.0 && PyErr_Occurred()) return -1;
    *out = v;
    return 0;
}

/* Read a parameter vector (a sequence of at most MAX_PARAMS floats) into params; -1 on error.
 * expect >= 0: the number of parameters the model takes (the error names the model). */
static int
read_params(const char *name, int expect, PyObject *seq, double *params, int *count)
{
    PyObject *fast = PySequence_Fast(seq, "params: expected a sequence of floats");
    if (fast == NULL) return -1;
    Py_ssize_t k = PySequence_Fast_GET_SIZE(fast);
    if ((expect >= 0 && k != expect) || k > MAX_PARAMS) {
        if (expect >= 0)
            PyErr_Format(PyExc_ValueError, "native model %s takes %d parameters, got %zd", name, expect, k);
        else
            PyErr_Format(PyExc_ValueError, "a compiled model takes at most %d constants, got %zd", MAX_PARAMS, k);
        Py_DECREF(fast);
        return -1;
    }
    for (Py_ssize_t i = 0; i < k; i++) {
        if (get_double(PySequence_Fast_GET_ITEM(fast, i), &params[i]) < 0) {
            Py_DECREF(fast);
            return -1;
        }
    }
    Py_DECREF(fast);
    *count = (int)k;
    return 0;
}

/* The vector field of a catalogue model (id >= 0) or of a compiled user model (id -1, address:
 * the address of an rhs_fn); checks the sizes and reads the parameters.  -1 on error. */
static int
resolve_model(int model, unsigned long long address, int n, int m, PyObject *params, rhs_fn *f, double *pv,
              int *n_params)
{
    if (model == -1) {
        if (address == 0) {
            PyErr_SetString(PyExc_ValueError, "model id -1 needs the address of a compiled vector field");
            return -1;
        }
        if (n < 1 || n > MAX_STATES || m < 1 || m > MAX_STATES) {
            PyErr_Format(PyExc_ValueError, "a compiled model has 1 to %d states and inputs, got n = %d, m = %d",
                         MAX_STATES, n, m);
            return -1;
        }
        *f = (rhs_fn)(uintptr_t)address;
        return read_params("compiled", -1, params, pv, n_params);
    }
    if (model < 0 || model >= N_MODELS) {
        PyErr_Format(PyExc_ValueError, "unknown native model id (known: 0 to %d, or -1 with an address)",
                     N_MODELS - 1);
        return -1;
    }
    const ModelSpec *spec = &MODELS[model];
    if (n != spec->n || m != spec->m) {
        PyErr_Format(PyExc_ValueError, "native model %s has %d states and %d inputs, got n = %d, m = %d", spec->key,
                     spec->n, spec->m, n, m);
        return -1;
    }
    *f = spec->f;
    return read_params(spec->key, spec->n_params, params, pv, n_params);
}

/* SampleIntegrator._initial_step: Hairer-Norsett-Wanner's starting step (scipy's
 * select_initial_step).  Uses ys and K's second row as scratch. */
static double
initial_step(Integrator *self, const double *y, const double *f, const double *u, double span)
{
    const int n = self->n;
    double *scale = self->scale, *y1 = self->ys, *f1 = self->K + n;
    double s0 = 0.0, s1 = 0.0, s2 = 0.0;
    for (int i = 0; i < n; i++) {
        scale[i] = self->atol + fabs(y[i]) * self->rtol;
        const double a = y[i] / scale[i], b = f[i] / scale[i];
        s0 += a * a;
        s1 += b * b;
    }
    const double rn = sqrt((double)n);
    const double d0 = sqrt(s0) / rn, d1 = sqrt(s1) / rn;
    double h0 = (d0 < 1e-5 || d1 < 1e-5) ? 1e-6 : 0.01 * d0 / d1;
    h0 = py_min(h0, span);
    for (int i = 0; i < n; i++) y1[i] = y[i] + h0 * f[i];
    self->f(self->params, y1, u, f1);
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

/* Append one accepted step to the kept steps; -1 with MemoryError set on failure. */
static int
keep_step(Integrator *self, double t_old, double t_new, const double *y_old, const double *y_new)
{
    const int n = self->n;
    const Py_ssize_t rec = REC(n);
    if (self->n_kept == self->cap_kept) {
        Py_ssize_t cap = self->cap_kept ? 2 * self->cap_kept : 8;
        double *p = PyMem_Realloc(self->kept, (size_t)(cap * rec) * sizeof(double));
        if (p == NULL) {
            PyErr_NoMemory();
            return -1;
        }
        self->kept = p;
        self->cap_kept = cap;
    }
    double *r = self->kept + self->n_kept * rec;
    r[0] = t_old;
    r[1] = t_new;
    memcpy(r + 2, y_old, (size_t)n * sizeof(double));
    memcpy(r + 2 + n, y_new, (size_t)n * sizeof(double));
    memcpy(r + 2 + 2 * n, self->K, (size_t)((N_STAGES + 1) * n) * sizeof(double));
    self->n_kept++;
    return 0;
}

/* SampleIntegrator.advance: the state at t1 from y0 at t0 with u held, into out.
 * Returns a status (>= 0), or -1 with a Python exception set.  out is written on success only
 * and may alias y0. */
static int
integrate(Integrator *self, double t0, double t1, const double *y0, const double *u, int keep, double *out)
{
    const int n = self->n;
    const rhs_fn f = self->f;
    const double *p = self->params;
    const double rtol = self->rtol, atol = self->atol;
    double *y = self->ya, *y_new = self->yb, *fy = self->fa, *f_new = self->fb;
    double *K = self->K, *ys = self->ys;
    double t = t0;
    long attempts = 0;

    self->calls++;
    self->n_kept = 0;
    if (!(t1 > t0)) {
        /* an empty interval: nothing to integrate and no step size to learn (as in Python) */
        memmove(out, y0, (size_t)n * sizeof(double));
        return STATUS_OK;
    }
    memcpy(y, y0, (size_t)n * sizeof(double));
    f(p, y, u, fy);
    self->n_evals += 1;
    const double span = t1 - t;
    if (!self->has_h) {
        self->h = initial_step(self, y, fy, u, span);
        self->has_h = 1;
    }
    const double h_cap = span > 0 ? py_min(self->max_step, 4.0 * span) : self->max_step;
    double h_abs = py_min(self->h, h_cap);

    while (t < t1) {
        const int last = t + h_abs >= t1 - 1e-14 * py_max(1.0, fabs(t1));
        const double h = last ? (t1 - t) : h_abs;
        /* one Dormand-Prince 8(5,3) step: K[s] = f(y + h sum_j A[s][j] K[j]) */
        memcpy(K, fy, (size_t)n * sizeof(double));
        for (int s = 1; s < N_STAGES; s++) {
            const double *a = DOP_A[s];
            for (int i = 0; i < n; i++) {
                double acc = 0.0;
                for (int j = 0; j < s; j++) acc += a[j] * K[j * n + i];
                ys[i] = y[i] + h * acc;
            }
            f(p, ys, u, K + s * n);
        }
        for (int i = 0; i < n; i++) {
            double acc = 0.0;
            for (int j = 0; j < N_STAGES; j++) acc += DOP_B[j] * K[j * n + i];
            y_new[i] = y[i] + h * acc;
        }
        f(p, y_new, u, f_new);
        memcpy(K + N_STAGES * n, f_new, (size_t)n * sizeof(double));
        self->n_evals += N_STAGES;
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
            self->fault_t = t;
            return STATUS_ERROR_NOT_FINITE;
        }
        if (err <= 1.0) {
            if (keep && keep_step(self, t, t + h, y, y_new) < 0) return -1;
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
                self->fault_t = t;
                return STATUS_STEP_UNDERFLOW;
            }
        }
        if (++attempts > self->max_steps) {
            self->fault_t = t;
            return STATUS_STEP_BUDGET;
        }
        /* a step size that never grows (h set to 0 by hand) would spin forever: stay
         * interruptible, as the Python loop is */
        if (attempts % SIGNAL_CHECK_EVERY == 0 && PyErr_CheckSignals() < 0) return -1;
    }
    self->h = h_abs;
    memcpy(out, y, (size_t)n * sizeof(double));
    return STATUS_OK;
}

static void
Integrator_dealloc(Integrator *self)
{
    PyMem_Free(self->mem);
    PyMem_Free(self->kept);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int
set_u_max(Integrator *self, PyObject *value)
{
    if (value == NULL || value == Py_None) {
        for (int i = 0; i < self->m; i++) self->u_max[i] = INFINITY;
        return 0;
    }
    PyObject *fast = PySequence_Fast(value, "u_max: expected None or a sequence of floats");
    if (fast == NULL) return -1;
    if (PySequence_Fast_GET_SIZE(fast) != self->m) {
        PyErr_Format(PyExc_ValueError, "u_max: expected %d bounds, got %zd", self->m, PySequence_Fast_GET_SIZE(fast));
        Py_DECREF(fast);
        return -1;
    }
    double b[MAX_PARAMS];
    for (int i = 0; i < self->m; i++) {
        if (get_double(PySequence_Fast_GET_ITEM(fast, i), &b[i]) < 0) {
            Py_DECREF(fast);
            return -1;
        }
    }
    Py_DECREF(fast);
    memcpy(self->u_max, b, (size_t)self->m * sizeof(double));
    return 0;
}

static PyObject *
Integrator_new(PyTypeObject *type, PyObject *args, PyObject *kwds)
{
    static char *kwlist[] = {"model_id", "params", "n", "m", "rtol", "atol", "max_step", "u_max", "divergence",
                             "max_steps", "address", NULL};
    int model, n, m;
    PyObject *params, *u_max = Py_None;
    double rtol = 1e-9, atol = 1e-11, max_step = INFINITY, divergence = INFINITY;
    long long max_steps = 5000;
    unsigned long long address = 0;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "iOii|dddOdLK:Integrator", kwlist, &model, &params, &n, &m, &rtol,
                                     &atol, &max_step, &u_max, &divergence, &max_steps, &address))
        return NULL;
    if (max_steps < 1) {
        PyErr_Format(PyExc_ValueError, "max_steps: expected a positive number of steps, got %lld", max_steps);
        return NULL;
    }
    double pv[MAX_PARAMS];
    rhs_fn f;
    int n_params;
    if (resolve_model(model, address, n, m, params, &f, pv, &n_params) < 0) return NULL;
    Integrator *self = (Integrator *)type->tp_alloc(type, 0);
    if (self == NULL) return NULL;
    self->model = model;
    self->f = f;
    self->n = n;
    self->m = m;
    self->n_params = n_params;
    memcpy(self->params, pv, sizeof pv);
    self->rtol = rtol;
    self->atol = atol;
    self->max_step = max_step;
    self->max_steps = max_steps;
    self->divergence = divergence;
    self->has_h = 0;
    self->h = 0.0;
    self->n_evals = 0;
    self->calls = 0;
    self->fault_t = NAN;
    self->kept = NULL;
    self->n_kept = self->cap_kept = 0;
    /* ya yb fa fb ys scale res: 7 n; K: 13 n; u_max u_work u_last: 3 m */
    const size_t total = (size_t)(7 * n + (N_STAGES + 1) * n + 3 * m);
    self->mem = PyMem_Calloc(total, sizeof(double));
    if (self->mem == NULL) {
        Py_DECREF(self);
        return PyErr_NoMemory();
    }
    double *w = self->mem;
    self->ya = w; w += n;
    self->yb = w; w += n;
    self->fa = w; w += n;
    self->fb = w; w += n;
    self->ys = w; w += n;
    self->scale = w; w += n;
    self->res = w; w += n;
    self->K = w; w += (N_STAGES + 1) * n;
    self->u_max = w; w += m;
    self->u_work = w; w += m;
    self->u_last = w;
    if (set_u_max(self, u_max) < 0) {
        Py_DECREF(self);
        return NULL;
    }
    return (PyObject *)self;
}

/* the five leading arguments of advance() and sample(): t0, t1, y, u, out */
typedef struct {
    double t0, t1;
    Py_buffer y, u, out;
} CallArgs;

static int
parse_call(Integrator *self, PyObject *const *args, CallArgs *a)
{
    if (get_double(args[0], &a->t0) < 0 || get_double(args[1], &a->t1) < 0) return -1;
    if (get_f64(args[2], &a->y, self->n, 0, "y") < 0) return -1;
    if (get_f64(args[3], &a->u, self->m, 0, "u") < 0) {
        PyBuffer_Release(&a->y);
        return -1;
    }
    if (get_f64(args[4], &a->out, self->n, 1, "out") < 0) {
        PyBuffer_Release(&a->y);
        PyBuffer_Release(&a->u);
        return -1;
    }
    return 0;
}

static void
release_call(CallArgs *a)
{
    PyBuffer_Release(&a->y);
    PyBuffer_Release(&a->u);
    PyBuffer_Release(&a->out);
}

PyDoc_STRVAR(advance_doc,
"advance(t0, t1, y, u, out, keep) -> int\n\n"
"Integrate from state y at t0 to t1 with the input u held; the state at t1 goes into out\n"
"(written on success only).  y, u, out: C-contiguous float64 buffers of n, m, n values.\n"
"keep: store the accepted steps (see kept()).  Returns 0, STATUS_ERROR_NOT_FINITE or\n"
"STATUS_STEP_UNDERFLOW (the time is then fault_t).");

static PyObject *
Integrator_advance(Integrator *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 6) {
        PyErr_Format(PyExc_TypeError, "advance() takes 6 arguments (t0, t1, y, u, out, keep), got %zd", nargs);
        return NULL;
    }
    int keep = PyObject_IsTrue(args[5]);
    if (keep < 0) return NULL;
    CallArgs a;
    if (parse_call(self, args, &a) < 0) return NULL;
    int st = integrate(self, a.t0, a.t1, (const double *)a.y.buf, (const double *)a.u.buf, keep,
                       (double *)a.out.buf);
    release_call(&a);
    if (st < 0) return NULL;
    return PyLong_FromLong(st);
}

PyDoc_STRVAR(sample_doc,
"sample(t0, t1, y, u, out) -> int\n\n"
"One sample of the simulated backend: clip u to [-u_max, u_max], integrate from y at t0 to\n"
"t1 keeping the steps, and check that the state at t1 is finite and that max |x_i| does not\n"
"exceed divergence.  The state goes into out and the clipped input becomes last_u, both on\n"
"success only.  Returns 0 or one of the STATUS_* codes.");

static PyObject *
Integrator_sample(Integrator *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 5) {
        PyErr_Format(PyExc_TypeError, "sample() takes 5 arguments (t0, t1, y, u, out), got %zd", nargs);
        return NULL;
    }
    CallArgs a;
    if (parse_call(self, args, &a) < 0) return NULL;
    const int n = self->n, m = self->m;
    const double *u = (const double *)a.u.buf;
    for (int i = 0; i < m; i++) self->u_work[i] = np_clip(u[i], -self->u_max[i], self->u_max[i]);
    int st = integrate(self, a.t0, a.t1, (const double *)a.y.buf, self->u_work, 1, self->res);
    if (st == STATUS_OK) {
        const double *x = self->res;
        double big = 0.0;
        for (int i = 0; i < n; i++) {
            if (!isfinite(x[i])) {
                st = STATUS_STATE_NOT_FINITE;
                break;
            }
            if (fabs(x[i]) > big) big = fabs(x[i]);
        }
        if (st == STATUS_OK && big > self->divergence) st = STATUS_DIVERGED;
        if (st == STATUS_OK) {
            memcpy(a.out.buf, x, (size_t)n * sizeof(double));
            memcpy(self->u_last, self->u_work, (size_t)m * sizeof(double));
        }
    }
    release_call(&a);
    if (st < 0) return NULL;
    return PyLong_FromLong(st);
}

PyDoc_STRVAR(kept_doc,
"kept() -> tuple\n\n"
"The accepted steps of the last interval (when it was integrated with keep), each as\n"
"(t_old, t, y_old, y, K): floats, then bytes of n, n and 13 x n float64 (K row-major,\n"
"the 12 stages and f at the new point).");

static PyObject *
Integrator_kept(Integrator *self, PyObject *Py_UNUSED(ignored))
{
    const int n = self->n;
    const Py_ssize_t rec = REC(n);
    PyObject *out = PyTuple_New(self->n_kept);
    if (out == NULL) return NULL;
    for (Py_ssize_t k = 0; k < self->n_kept; k++) {
        const double *r = self->kept + k * rec;
        PyObject *item = Py_BuildValue("(ddy#y#y#)", r[0], r[1], (const char *)(r + 2),
                                       (Py_ssize_t)(n * sizeof(double)), (const char *)(r + 2 + n),
                                       (Py_ssize_t)(n * sizeof(double)), (const char *)(r + 2 + 2 * n),
                                       (Py_ssize_t)((N_STAGES + 1) * n * sizeof(double)));
        if (item == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        PyTuple_SET_ITEM(out, k, item);
    }
    return out;
}

static PyObject *
doubles_tuple(const double *v, int k)
{
    PyObject *t = PyTuple_New(k);
    if (t == NULL) return NULL;
    for (int i = 0; i < k; i++) {
        PyObject *x = PyFloat_FromDouble(v[i]);
        if (x == NULL) {
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, i, x);
    }
    return t;
}

static PyObject *
Integrator_get_h(Integrator *self, void *Py_UNUSED(closure))
{
    if (!self->has_h) Py_RETURN_NONE;
    return PyFloat_FromDouble(self->h);
}

static int
Integrator_set_h(Integrator *self, PyObject *value, void *Py_UNUSED(closure))
{
    if (value == NULL || value == Py_None) {
        self->has_h = 0;
        return 0;
    }
    double h;
    if (get_double(value, &h) < 0) return -1;
    self->h = h;
    self->has_h = 1;
    return 0;
}

static PyObject *
Integrator_get_n_evals(Integrator *self, void *Py_UNUSED(closure))
{
    return PyLong_FromLongLong(self->n_evals);
}

static int
Integrator_set_n_evals(Integrator *self, PyObject *value, void *Py_UNUSED(closure))
{
    if (value == NULL) {
        PyErr_SetString(PyExc_AttributeError, "n_evals cannot be deleted");
        return -1;
    }
    long long v = PyLong_AsLongLong(value);
    if (v == -1 && PyErr_Occurred()) return -1;
    self->n_evals = v;
    return 0;
}

static PyObject *
Integrator_get_calls(Integrator *self, void *Py_UNUSED(closure))
{
    return PyLong_FromUnsignedLongLong(self->calls);
}

static PyObject *
Integrator_get_fault_t(Integrator *self, void *Py_UNUSED(closure))
{
    return PyFloat_FromDouble(self->fault_t);
}

static PyObject *
Integrator_get_last_u(Integrator *self, void *Py_UNUSED(closure))
{
    return doubles_tuple(self->u_last, self->m);
}

static PyObject *
Integrator_get_u_max(Integrator *self, void *Py_UNUSED(closure))
{
    return doubles_tuple(self->u_max, self->m);
}

static int
Integrator_set_u_max(Integrator *self, PyObject *value, void *Py_UNUSED(closure))
{
    return set_u_max(self, value);
}

static PyObject *
Integrator_get_params(Integrator *self, void *Py_UNUSED(closure))
{
    return doubles_tuple(self->params, self->n_params);
}

static PyGetSetDef Integrator_getset[] = {
    {"h", (getter)Integrator_get_h, (setter)Integrator_set_h,
     "the step size carried into the next interval (None before the first call)", NULL},
    {"n_evals", (getter)Integrator_get_n_evals, (setter)Integrator_set_n_evals,
     "evaluations of f, counted as SampleIntegrator counts them", NULL},
    {"calls", (getter)Integrator_get_calls, NULL, "number of advance()/sample() calls so far", NULL},
    {"fault_t", (getter)Integrator_get_fault_t, NULL, "the time of the last integration fault", NULL},
    {"last_u", (getter)Integrator_get_last_u, NULL, "the clipped input of the last successful sample()", NULL},
    {"u_max", (getter)Integrator_get_u_max, (setter)Integrator_set_u_max,
     "the input bounds of sample() (inf: none; set None to remove)", NULL},
    {"params", (getter)Integrator_get_params, NULL, "the model's parameter vector", NULL},
    {NULL},
};

static PyMemberDef Integrator_members[] = {
    {"model_id", T_INT, offsetof(Integrator, model), READONLY, "the native model id"},
    {"n", T_INT, offsetof(Integrator, n), READONLY, "number of states"},
    {"m", T_INT, offsetof(Integrator, m), READONLY, "number of inputs"},
    {"rtol", T_DOUBLE, offsetof(Integrator, rtol), 0, "relative tolerance"},
    {"atol", T_DOUBLE, offsetof(Integrator, atol), 0, "absolute tolerance"},
    {"max_step", T_DOUBLE, offsetof(Integrator, max_step), 0, "largest internal step (s)"},
    {"max_steps", T_LONGLONG, offsetof(Integrator, max_steps), 0,
     "step attempts allowed in one interval (then STATUS_STEP_BUDGET)"},
    {"divergence", T_DOUBLE, offsetof(Integrator, divergence), 0,
     "sample(): max |x_i| beyond this is STATUS_DIVERGED"},
    {NULL},
};

PyDoc_STRVAR(Integrator_rhs_doc,
"rhs(x, u, out) -> None\n\n"
"Evaluate this integrator's vector field f(x, u) into out (float64 buffers of n, m, n).");

static PyObject *
Integrator_rhs(Integrator *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 3) {
        PyErr_Format(PyExc_TypeError, "rhs() takes 3 arguments (x, u, out), got %zd", nargs);
        return NULL;
    }
    Py_buffer x, u, out;
    if (get_f64(args[0], &x, self->n, 0, "x") < 0) return NULL;
    if (get_f64(args[1], &u, self->m, 0, "u") < 0) {
        PyBuffer_Release(&x);
        return NULL;
    }
    if (get_f64(args[2], &out, self->n, 1, "out") < 0) {
        PyBuffer_Release(&x);
        PyBuffer_Release(&u);
        return NULL;
    }
    self->f(self->params, (const double *)x.buf, (const double *)u.buf, self->fb); /* out may alias x */
    memcpy(out.buf, self->fb, (size_t)self->n * sizeof(double));
    PyBuffer_Release(&x);
    PyBuffer_Release(&u);
    PyBuffer_Release(&out);
    Py_RETURN_NONE;
}

static PyMethodDef Integrator_methods[] = {
    {"rhs", (PyCFunction)(void (*)(void))Integrator_rhs, METH_FASTCALL, Integrator_rhs_doc},
    {"advance", (PyCFunction)(void (*)(void))Integrator_advance, METH_FASTCALL, advance_doc},
    {"sample", (PyCFunction)(void (*)(void))Integrator_sample, METH_FASTCALL, sample_doc},
    {"kept", (PyCFunction)Integrator_kept, METH_NOARGS, kept_doc},
    {NULL},
};

PyDoc_STRVAR(Integrator_doc,
"Integrator(model_id, params, n, m, rtol=1e-9, atol=1e-11, max_step=inf, u_max=None, divergence=inf,\n"
"           max_steps=5000, address=0)\n\n"
"DOP853 over sample intervals with the input held, for one native plant model: the compiled\n"
"twin of dmdl.plants.integrate.SampleIntegrator.  model_id -1 with address: a compiled vector\n"
"field outside the catalogue (the address of a C function f(k, x, u, dx); params are its k).");

static PyTypeObject IntegratorType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "dmdl.plants._native.Integrator",
    .tp_basicsize = sizeof(Integrator),
    .tp_dealloc = (destructor)Integrator_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = Integrator_doc,
    .tp_methods = Integrator_methods,
    .tp_members = Integrator_members,
    .tp_getset = Integrator_getset,
    .tp_new = Integrator_new,
};

/* ---------------------------------------------------------------------------------------- */
/* module                                                                                   */
/* ---------------------------------------------------------------------------------------- */

PyDoc_STRVAR(rhs_doc,
"rhs(model_id, params, x, u, out) -> None\n\n"
"Evaluate the native model's vector field f(x, u) into out (float64 buffers of n, m, n).");

static PyObject *
native_rhs(PyObject *Py_UNUSED(module), PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 5) {
        PyErr_Format(PyExc_TypeError, "rhs() takes 5 arguments (model_id, params, x, u, out), got %zd", nargs);
        return NULL;
    }
    long id = PyLong_AsLong(args[0]);
    if (id == -1 && PyErr_Occurred()) return NULL;
    if (id < 0 || id >= N_MODELS) {
        PyErr_Format(PyExc_ValueError, "unknown native model id (known: 0 to %d)", N_MODELS - 1);
        return NULL;
    }
    const ModelSpec *spec = &MODELS[id];
    double p[MAX_PARAMS];
    int n_params;
    if (read_params(spec->key, spec->n_params, args[1], p, &n_params) < 0) return NULL;
    Py_buffer x, u, out;
    if (get_f64(args[2], &x, spec->n, 0, "x") < 0) return NULL;
    if (get_f64(args[3], &u, spec->m, 0, "u") < 0) {
        PyBuffer_Release(&x);
        return NULL;
    }
    if (get_f64(args[4], &out, spec->n, 1, "out") < 0) {
        PyBuffer_Release(&x);
        PyBuffer_Release(&u);
        return NULL;
    }
    double dx[MAX_STATES];
    spec->f(p, (const double *)x.buf, (const double *)u.buf, dx); /* out may alias x */
    memcpy(out.buf, dx, (size_t)spec->n * sizeof(double));
    PyBuffer_Release(&x);
    PyBuffer_Release(&u);
    PyBuffer_Release(&out);
    Py_RETURN_NONE;
}

static PyMethodDef native_methods[] = {
    {"rhs", (PyCFunction)(void (*)(void))native_rhs, METH_FASTCALL, rhs_doc},
    {NULL},
};

PyDoc_STRVAR(module_doc,
"The compiled core of the simulated plant: DOP853 with the plant models' vector fields in C.\n\n"
"MODELS maps a model key (module:qualname) to (model_id, n, m, n_params, constants); the STATUS_*\n"
"constants are the return codes of Integrator.advance() and Integrator.sample().");

static struct PyModuleDef native_module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "dmdl.plants._native",
    .m_doc = module_doc,
    .m_size = -1,
    .m_methods = native_methods,
};

PyMODINIT_FUNC
PyInit__native(void)
{
    if (PyType_Ready(&IntegratorType) < 0) return NULL;
    PyObject *mod = PyModule_Create(&native_module);
    if (mod == NULL) return NULL;
    Py_INCREF(&IntegratorType);
    if (PyModule_AddObject(mod, "Integrator", (PyObject *)&IntegratorType) < 0) {
        Py_DECREF(&IntegratorType);
        goto fail;
    }
    PyObject *models = PyDict_New();
    if (models == NULL) goto fail;
    for (int k = 0; k < N_MODELS; k++) {
        PyObject *v = Py_BuildValue("(iiiis)", k, MODELS[k].n, MODELS[k].m, MODELS[k].n_params, MODELS[k].constants);
        if (v == NULL || PyDict_SetItemString(models, MODELS[k].key, v) < 0) {
            Py_XDECREF(v);
            Py_DECREF(models);
            goto fail;
        }
        Py_DECREF(v);
    }
    if (PyModule_AddObject(mod, "MODELS", models) < 0) {
        Py_DECREF(models);
        goto fail;
    }
    if (PyModule_AddIntConstant(mod, "STATUS_OK", STATUS_OK) < 0
        || PyModule_AddIntConstant(mod, "STATUS_ERROR_NOT_FINITE", STATUS_ERROR_NOT_FINITE) < 0
        || PyModule_AddIntConstant(mod, "STATUS_STEP_UNDERFLOW", STATUS_STEP_UNDERFLOW) < 0
        || PyModule_AddIntConstant(mod, "STATUS_STATE_NOT_FINITE", STATUS_STATE_NOT_FINITE) < 0
        || PyModule_AddIntConstant(mod, "STATUS_DIVERGED", STATUS_DIVERGED) < 0
        || PyModule_AddIntConstant(mod, "STATUS_STEP_BUDGET", STATUS_STEP_BUDGET) < 0)
        goto fail;
    return mod;
fail:
    Py_DECREF(mod);
    return NULL;
}
