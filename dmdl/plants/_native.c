/*
 * dmdl.plants._native: the CPython binding of the simulated plant's compiled integrator.
 *
 * One call of Integrator.sample() does what SimBackend.step does around the integration of one
 * sample interval: saturate the held input, integrate xdot = f(x, u) from t0 to t1 with the
 * error-controlled Dormand-Prince 8(5,3) pair, and check that the result is finite and inside
 * the divergence bound.  The integrator itself is plain C with no Python in it (dop853.c, see
 * dop853.h: a transcription of dmdl/plants/integrate.py::SampleIntegrator); this file only
 * parses arguments, holds a dop853 in the Integrator type, turns its status codes into return
 * values and exceptions, and lists the model table.  The vector fields are generated from the
 * Python models' one definition into _models.h, operation for operation, so that they return
 * the bits of the scalar Python path (tests/test_codegen.py).  A model outside the catalogue (a
 * user plant compiled on first use) is given as the address of a function of the same signature.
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

#include "dop853.h"

/* ---------------------------------------------------------------------------------------- */
/* the plant models                                                                         */
/* ---------------------------------------------------------------------------------------- */

#define MAX_PARAMS 64 /* constants of one model */
#define MAX_STATES 32 /* states of one model (rhs() works on the stack) */

/* dx = f(x, u; k).  x, u and dx never alias.  The integrator core's vector-field type. */
typedef dop853_rhs rhs_fn;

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

/* The return codes of advance() and sample() (mirrored by dmdl.plants.integrate) are the core's
 * non-negative statuses; its negative ones become exceptions (see status_result). */
enum {
    STATUS_OK = DOP853_OK,
    STATUS_ERROR_NOT_FINITE = DOP853_NONFINITE_ERROR, /* the local error estimate is not finite */
    STATUS_STEP_UNDERFLOW = DOP853_STEP_TOO_SMALL,     /* the step size fell below 1e-12 max(1, |t|) */
    STATUS_STATE_NOT_FINITE = DOP853_NONFINITE_STATE, /* sample(): the state at t1 is not finite */
    STATUS_DIVERGED = DOP853_DIVERGED,   /* sample(): max |x_i| at t1 exceeds the divergence bound */
    STATUS_STEP_BUDGET = DOP853_STEP_BUDGET, /* more than max_steps step attempts in one interval */
};

/* ---------------------------------------------------------------------------------------- */
/* the Integrator type                                                                      */
/* ---------------------------------------------------------------------------------------- */

typedef struct {
    PyObject_HEAD
    int model;
    int lanes;                 /* sample_batch(): DOP853_LANES rows at a time where it can (1) */
    int n_params;
    double params[MAX_PARAMS]; /* the model's constants (core.k points here) */
    dop853 core;               /* the integrator: settings, counters, buffers */
} Integrator;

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

/* The core's "should I stop?" callback: a pending KeyboardInterrupt (or any signal handler that
 * raised) stops the integration with its exception set, as the Python loop would be stopped. */
static int
signal_pending(void *Py_UNUSED(ctx))
{
    return PyErr_CheckSignals() < 0;
}

/* A status of dop853_advance()/dop853_sample() as the Python result: a fault code (>= 0) as an
 * int, an aborted call as its exception. */
static PyObject *
status_result(int st)
{
    if (st >= 0) return PyLong_FromLong(st);
    if (st == DOP853_ENOMEM) return PyErr_NoMemory();
    if (st == DOP853_INTERRUPTED) {
        if (!PyErr_Occurred()) PyErr_SetNone(PyExc_KeyboardInterrupt); /* signal_pending set it */
        return NULL;
    }
    PyErr_Format(PyExc_SystemError, "dop853: unexpected status %d", st);
    return NULL;
}

static void
Integrator_dealloc(Integrator *self)
{
    dop853_free(&self->core);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int
set_u_max(Integrator *self, PyObject *value)
{
    const int m = self->core.m;
    if (value == NULL || value == Py_None) {
        dop853_set_u_max(&self->core, NULL);
        return 0;
    }
    PyObject *fast = PySequence_Fast(value, "u_max: expected None or a sequence of floats");
    if (fast == NULL) return -1;
    if (PySequence_Fast_GET_SIZE(fast) != m) {
        PyErr_Format(PyExc_ValueError, "u_max: expected %d bounds, got %zd", m, PySequence_Fast_GET_SIZE(fast));
        Py_DECREF(fast);
        return -1;
    }
    double b[MAX_PARAMS];
    for (int i = 0; i < m; i++) {
        if (get_double(PySequence_Fast_GET_ITEM(fast, i), &b[i]) < 0) {
            Py_DECREF(fast);
            return -1;
        }
    }
    Py_DECREF(fast);
    dop853_set_u_max(&self->core, b);
    return 0;
}

static PyObject *
Integrator_new(PyTypeObject *type, PyObject *args, PyObject *kwds)
{
    static char *kwlist[] = {"model_id", "params", "n", "m", "rtol", "atol", "max_step", "u_max", "divergence",
                             "max_steps", "address", NULL};
    int model, n, m;
    PyObject *params, *u_max = Py_None;
    double rtol = DOP853_DEFAULT_RTOL, atol = DOP853_DEFAULT_ATOL, max_step = INFINITY, divergence = INFINITY;
    long long max_steps = DOP853_DEFAULT_MAX_STEPS;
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
    Integrator *self = (Integrator *)type->tp_alloc(type, 0); /* zeroed: dealloc is safe from here */
    if (self == NULL) return NULL;
    self->model = model;
    self->lanes = 1;
    self->n_params = n_params;
    memcpy(self->params, pv, sizeof pv);
    int st = dop853_init(&self->core, n, m, f, self->params, NULL);
    if (st != DOP853_OK) {
        Py_DECREF(self);
        return st == DOP853_ENOMEM ? PyErr_NoMemory() : status_result(st);
    }
    dop853 *c = &self->core;
    c->rtol = rtol;
    c->atol = atol;
    c->max_step = max_step;
    c->max_steps = max_steps;
    c->divergence = divergence;
    c->stop = signal_pending;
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
    if (get_f64(args[2], &a->y, self->core.n, 0, "y") < 0) return -1;
    if (get_f64(args[3], &a->u, self->core.m, 0, "u") < 0) {
        PyBuffer_Release(&a->y);
        return -1;
    }
    if (get_f64(args[4], &a->out, self->core.n, 1, "out") < 0) {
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
    int st = dop853_advance(&self->core, a.t0, a.t1, (const double *)a.y.buf, (const double *)a.u.buf, keep,
                            (double *)a.out.buf);
    release_call(&a);
    return status_result(st);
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
    int st = dop853_sample(&self->core, a.t0, a.t1, (const double *)a.y.buf, (const double *)a.u.buf,
                           (double *)a.out.buf);
    release_call(&a);
    return status_result(st);
}

/* A C-contiguous int64 buffer of exactly `count` values (sample_batch's statuses). */
static int
get_i64(PyObject *obj, Py_buffer *view, Py_ssize_t count, const char *what)
{
    if (PyObject_GetBuffer(obj, view, PyBUF_FORMAT | PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError, "%s: expected a writable C-contiguous int64 buffer, got %.100s", what,
                     Py_TYPE(obj)->tp_name);
        return -1;
    }
    const char *fmt = view->format;
    int ok = fmt != NULL && view->itemsize == 8 && (fmt[0] == 'q' || fmt[0] == 'l' || strcmp(fmt, "<q") == 0
                                                    || strcmp(fmt, "=q") == 0 || strcmp(fmt, "<l") == 0);
    if (!ok || view->len != count * 8) {
        PyErr_Format(PyExc_TypeError, "%s: expected %zd int64 values", what, count);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

PyDoc_STRVAR(sample_batch_doc,
"sample_batch(t0, t1, Y, U, OUT, H, STATUS, FAULT_T, PARAMS) -> None\n\n"
"sample() for k trajectories at once (the batch engine, dmdl verify): row i integrates from\n"
"Y[i] at t0 to t1 with U[i] held, as its own integrator whose carried step size is H[i] (NaN:\n"
"none yet; updated), with the constants PARAMS[i] (a (k, n_params) float64 array) or, with\n"
"PARAMS None, this integrator's.  OUT[i] gets the state (on success), STATUS[i] the sample's\n"
"status (int64), FAULT_T[i] the fault's time.  Y, U, OUT, H, FAULT_T: C-contiguous float64.\n"
"No steps are kept (no dense output); this integrator's own step size and constants are left\n"
"as they were.");

static PyObject *
Integrator_sample_batch(Integrator *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 9) {
        PyErr_Format(PyExc_TypeError, "sample_batch() takes 9 arguments (t0, t1, Y, U, OUT, H, STATUS, FAULT_T, "
                     "PARAMS), got %zd", nargs);
        return NULL;
    }
    double t0, t1;
    if (get_double(args[0], &t0) < 0 || get_double(args[1], &t1) < 0) return NULL;
    dop853 *s = &self->core;
    const int n = s->n, m = s->m;
    /* the row count is H's length: read it first, then check every buffer against it */
    Py_buffer hv;
    if (PyObject_GetBuffer(args[5], &hv, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) {
        PyErr_Clear();
        PyErr_SetString(PyExc_TypeError, "H: expected a writable C-contiguous float64 buffer");
        return NULL;
    }
    const Py_ssize_t k = hv.len / (Py_ssize_t)sizeof(double);
    PyBuffer_Release(&hv);
    Py_buffer y, u, out, h, st, ft, pv;
    int have_p = args[8] != Py_None;
    if (get_f64(args[2], &y, k * n, 0, "Y") < 0) return NULL;
    if (get_f64(args[3], &u, k * m, 0, "U") < 0) goto fail_y;
    if (get_f64(args[4], &out, k * n, 1, "OUT") < 0) goto fail_u;
    if (get_f64(args[5], &h, k, 1, "H") < 0) goto fail_out;
    if (get_i64(args[6], &st, k, "STATUS") < 0) goto fail_h;
    if (get_f64(args[7], &ft, k, 1, "FAULT_T") < 0) goto fail_st;
    if (have_p && get_f64(args[8], &pv, k * self->n_params, 0, "PARAMS") < 0) goto fail_ft;
    {
        const double *Y = (const double *)y.buf, *U = (const double *)u.buf, *P = have_p ? (const double *)pv.buf : NULL;
        double *O = (double *)out.buf, *H = (double *)h.buf, *FT = (double *)ft.buf;
        long long *ST = (long long *)st.buf;
        const double *k_own = s->k;
        const double h_own = s->h;
        const int has_own = s->has_h;
        int abort_st = 0;
        /* a catalogue model's rows DOP853_LANES at a time (the same bits as the row loop below) */
        const dop853_rhs_lanes fl = self->lanes && self->model >= 0 && self->model < N_MODELS ? MODEL_LANES[self->model]
                                                                                               : NULL;
        Py_ssize_t i0 = 0;
        if (fl != NULL && k > 0) { /* EINVAL (an empty interval, a model too large): the row loop */
            int r = dop853_sample_rows(s, fl, t0, t1, (size_t)k, Y, U, P, (size_t)self->n_params, O, H, ST, FT);
            if (r == DOP853_OK)
                i0 = k;
            else if (r != DOP853_EINVAL)
                abort_st = r;
        }
        for (Py_ssize_t i = i0; i < k && abort_st == 0; i++) {
            s->k = P ? P + i * self->n_params : k_own;
            s->has_h = !isnan(H[i]);
            s->h = s->has_h ? H[i] : 0.0;
            int r = dop853_sample_keep(s, t0, t1, Y + i * n, U + i * m, 0, O + i * n); /* no dense output */
            if (r < 0) {
                abort_st = r;
                break;
            }
            ST[i] = r;
            FT[i] = s->fault_t;
            H[i] = s->has_h ? s->h : NAN;
        }
        s->k = k_own;
        s->h = h_own;
        s->has_h = has_own;
        if (have_p) PyBuffer_Release(&pv);
        PyBuffer_Release(&ft);
        PyBuffer_Release(&st);
        PyBuffer_Release(&h);
        PyBuffer_Release(&out);
        PyBuffer_Release(&u);
        PyBuffer_Release(&y);
        if (abort_st < 0) return status_result(abort_st);
        Py_RETURN_NONE;
    }
fail_ft:
    PyBuffer_Release(&ft);
fail_st:
    PyBuffer_Release(&st);
fail_h:
    PyBuffer_Release(&h);
fail_out:
    PyBuffer_Release(&out);
fail_u:
    PyBuffer_Release(&u);
fail_y:
    PyBuffer_Release(&y);
    return NULL;
}

PyDoc_STRVAR(kept_doc,
"kept() -> tuple\n\n"
"The accepted steps of the last interval (when it was integrated with keep), each as\n"
"(t_old, t, y_old, y, K): floats, then bytes of n, n and 13 x n float64 (K row-major,\n"
"the 12 stages and f at the new point).");

static PyObject *
Integrator_kept(Integrator *self, PyObject *Py_UNUSED(ignored))
{
    const dop853 *c = &self->core;
    const int n = c->n;
    PyObject *out = PyTuple_New((Py_ssize_t)c->n_kept);
    if (out == NULL) return NULL;
    for (size_t k = 0; k < c->n_kept; k++) {
        const double *r = dop853_kept_step(c, k);
        PyObject *item = Py_BuildValue("(ddy#y#y#)", r[0], r[1], (const char *)(r + 2),
                                       (Py_ssize_t)(n * sizeof(double)), (const char *)(r + 2 + n),
                                       (Py_ssize_t)(n * sizeof(double)), (const char *)(r + 2 + 2 * n),
                                       (Py_ssize_t)((DOP853_N_STAGES + 1) * n * sizeof(double)));
        if (item == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        PyTuple_SET_ITEM(out, (Py_ssize_t)k, item);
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
    if (!self->core.has_h) Py_RETURN_NONE;
    return PyFloat_FromDouble(self->core.h);
}

static int
Integrator_set_h(Integrator *self, PyObject *value, void *Py_UNUSED(closure))
{
    if (value == NULL || value == Py_None) {
        self->core.has_h = 0;
        return 0;
    }
    double h;
    if (get_double(value, &h) < 0) return -1;
    self->core.h = h;
    self->core.has_h = 1;
    return 0;
}

static PyObject *
Integrator_get_n_evals(Integrator *self, void *Py_UNUSED(closure))
{
    return PyLong_FromLongLong(self->core.n_evals);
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
    self->core.n_evals = v;
    return 0;
}

static PyObject *
Integrator_get_calls(Integrator *self, void *Py_UNUSED(closure))
{
    return PyLong_FromUnsignedLongLong(self->core.calls);
}

static PyObject *
Integrator_get_fault_t(Integrator *self, void *Py_UNUSED(closure))
{
    return PyFloat_FromDouble(self->core.fault_t);
}

static PyObject *
Integrator_get_last_u(Integrator *self, void *Py_UNUSED(closure))
{
    return doubles_tuple(self->core.u_last, self->core.m);
}

static PyObject *
Integrator_get_u_max(Integrator *self, void *Py_UNUSED(closure))
{
    return doubles_tuple(self->core.u_max, self->core.m);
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
    {"lanes", T_INT, offsetof(Integrator, lanes), 0,
     "sample_batch(): integrate a catalogue model's rows DOP853_LANES at a time (1, the default) or "
     "one by one (0); the same bits either way"},
    {"n", T_INT, offsetof(Integrator, core.n), READONLY, "number of states"},
    {"m", T_INT, offsetof(Integrator, core.m), READONLY, "number of inputs"},
    {"rtol", T_DOUBLE, offsetof(Integrator, core.rtol), 0, "relative tolerance"},
    {"atol", T_DOUBLE, offsetof(Integrator, core.atol), 0, "absolute tolerance"},
    {"max_step", T_DOUBLE, offsetof(Integrator, core.max_step), 0, "largest internal step (s)"},
    {"max_steps", T_LONGLONG, offsetof(Integrator, core.max_steps), 0,
     "step attempts allowed in one interval (then STATUS_STEP_BUDGET)"},
    {"divergence", T_DOUBLE, offsetof(Integrator, core.divergence), 0,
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
    if (get_f64(args[0], &x, self->core.n, 0, "x") < 0) return NULL;
    if (get_f64(args[1], &u, self->core.m, 0, "u") < 0) {
        PyBuffer_Release(&x);
        return NULL;
    }
    if (get_f64(args[2], &out, self->core.n, 1, "out") < 0) {
        PyBuffer_Release(&x);
        PyBuffer_Release(&u);
        return NULL;
    }
    dop853_eval(&self->core, (const double *)x.buf, (const double *)u.buf, (double *)out.buf); /* may alias */
    PyBuffer_Release(&x);
    PyBuffer_Release(&u);
    PyBuffer_Release(&out);
    Py_RETURN_NONE;
}

static PyMethodDef Integrator_methods[] = {
    {"rhs", (PyCFunction)(void (*)(void))Integrator_rhs, METH_FASTCALL, Integrator_rhs_doc},
    {"advance", (PyCFunction)(void (*)(void))Integrator_advance, METH_FASTCALL, advance_doc},
    {"sample", (PyCFunction)(void (*)(void))Integrator_sample, METH_FASTCALL, sample_doc},
    {"sample_batch", (PyCFunction)(void (*)(void))Integrator_sample_batch, METH_FASTCALL, sample_batch_doc},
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

/* How many doubles a C-contiguous buffer holds (its size is then checked, and its format, by
 * get_f64), or -1 with a TypeError. */
static Py_ssize_t
f64_count(PyObject *obj, const char *what)
{
    Py_buffer v;
    if (PyObject_GetBuffer(obj, &v, PyBUF_C_CONTIGUOUS) < 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError, "%s: expected a C-contiguous float64 buffer, got %.100s", what,
                     Py_TYPE(obj)->tp_name);
        return -1;
    }
    const Py_ssize_t n = v.len / (Py_ssize_t)sizeof(double);
    PyBuffer_Release(&v);
    return n;
}

PyDoc_STRVAR(sincos_doc,
"sincos(x, s, c)\n\n"
"s[i], c[i] = sin x[i], cos x[i] as the compiled catalogue models compute them (dmdl_math.h:\n"
"fdlibm's reduction and kernels, within an ulp; 0 and 1 for |x| >= 2**50, NaN for NaN and the\n"
"infinities).  x, s and c: C-contiguous float64 buffers of one length; s and c writable.");

static PyObject *
native_sincos(PyObject *Py_UNUSED(module), PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 3) {
        PyErr_Format(PyExc_TypeError, "sincos() takes 3 arguments (x, s, c), got %zd", nargs);
        return NULL;
    }
    const Py_ssize_t count = f64_count(args[0], "x");
    if (count < 0) return NULL;
    Py_buffer x, sv, cv;
    if (get_f64(args[0], &x, count, 0, "x") < 0) return NULL;
    if (get_f64(args[1], &sv, count, 1, "s") < 0) {
        PyBuffer_Release(&x);
        return NULL;
    }
    if (get_f64(args[2], &cv, count, 1, "c") < 0) {
        PyBuffer_Release(&x);
        PyBuffer_Release(&sv);
        return NULL;
    }
    const double *xs = (const double *)x.buf;
    double *ss = (double *)sv.buf, *cs = (double *)cv.buf;
    for (Py_ssize_t i = 0; i < count; i++) {
        double si, ci;
        dmdl_sincos(xs[i], &si, &ci); /* x may alias s or c: read before either is written */
        ss[i] = si;
        cs[i] = ci;
    }
    PyBuffer_Release(&x);
    PyBuffer_Release(&sv);
    PyBuffer_Release(&cv);
    Py_RETURN_NONE;
}

PyDoc_STRVAR(quadratic_doc,
"quadratic(X, c, M, angles, q, dx)\n\n"
"The region guards' quadratic form for k rows at once: dx[r] = X[r] - c with the coordinates in\n"
"angles (a sequence of indices) wrapped to [-pi, pi) as Python's (d + pi) % (2 pi) - pi wraps\n"
"them, and q[r] = sum_j (sum_i M[j][i] dx[r][i]) dx[r][j], both sums in index order.  X, dx:\n"
"k x n; c: n; M: n x n (row-major); q: k; all C-contiguous float64, q and dx writable.");

/* Python's float (v + pi) % (2 pi) - pi: C's fmod (exact) plus the divisor when the signs
 * differ, and +0 for a zero remainder (CPython's float_rem).  For w in [-2 pi, 4 pi) that is
 * w, w - 2 pi (exact, Sterbenz) or the rounded w + 2 pi: no fmod on the common path. */
static double
wrap_pi(double d)
{
    const double pi = 3.141592653589793, tau = 6.283185307179586;
    const double w = d + pi;
    double mod;
    if (w >= 0.0 && w < tau)
        mod = w;
    else if (w >= tau && w < 2.0 * tau)
        mod = w - tau;
    else if (w < 0.0 && w >= -tau)
        mod = w + tau;
    else {
        mod = fmod(w, tau);
        if (mod != 0.0) {
            if (mod < 0.0) mod += tau;
        }
        else
            mod = copysign(0.0, tau);
    }
    return mod - pi;
}

static inline __attribute__((always_inline)) void
quad_rows(const int n, Py_ssize_t k, const double *xs, const double *cs, const double *ms, const int *ang,
          double *qs, double *ds)
{
    for (Py_ssize_t r = 0; r < k; r++) {
        double d[MAX_STATES];
        for (int i = 0; i < n; i++) {
            d[i] = xs[r * n + i] - cs[i];
            if (ang[i]) d[i] = wrap_pi(d[i]);
        }
        double acc = 0.0;
        for (int j = 0; j < n; j++) {
            double pj = ms[j * n] * d[0];
            for (int i = 1; i < n; i++) pj += ms[j * n + i] * d[i];
            acc = j == 0 ? pj * d[0] : acc + pj * d[j];
        }
        qs[r] = acc;
        for (int i = 0; i < n; i++) ds[r * n + i] = d[i]; /* after reading X: dx may alias it */
    }
}

static PyObject *
native_quadratic(PyObject *Py_UNUSED(module), PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 6) {
        PyErr_Format(PyExc_TypeError, "quadratic() takes 6 arguments (X, c, M, angles, q, dx), got %zd", nargs);
        return NULL;
    }
    const Py_ssize_t n = f64_count(args[1], "c");
    if (n < 0) return NULL;
    if (n < 1 || n > MAX_STATES) {
        PyErr_Format(PyExc_ValueError, "c: expected 1 to %d coordinates, got %zd", MAX_STATES, n);
        return NULL;
    }
    const Py_ssize_t k = f64_count(args[4], "q");
    if (k < 0) return NULL;
    int ang[MAX_STATES] = {0};
    PyObject *seq = PySequence_Fast(args[3], "angles: expected a sequence of coordinate indices");
    if (seq == NULL) return NULL;
    for (Py_ssize_t j = 0; j < PySequence_Fast_GET_SIZE(seq); j++) {
        const long i = PyLong_AsLong(PySequence_Fast_GET_ITEM(seq, j));
        if (i == -1 && PyErr_Occurred()) {
            Py_DECREF(seq);
            return NULL;
        }
        if (i < 0 || i >= n) {
            Py_DECREF(seq);
            PyErr_Format(PyExc_ValueError, "angles: index %ld is not a coordinate (0 to %zd)", i, n - 1);
            return NULL;
        }
        ang[i] = 1;
    }
    Py_DECREF(seq);
    Py_buffer X, c, M, q, dx;
    if (get_f64(args[0], &X, k * n, 0, "X") < 0) return NULL;
    if (get_f64(args[1], &c, n, 0, "c") < 0) goto fail_x;
    if (get_f64(args[2], &M, n * n, 0, "M") < 0) goto fail_c;
    if (get_f64(args[4], &q, k, 1, "q") < 0) goto fail_m;
    if (get_f64(args[5], &dx, k * n, 1, "dx") < 0) goto fail_q;
    const double *xs = (const double *)X.buf, *cs = (const double *)c.buf, *ms = (const double *)M.buf;
    double *qs = (double *)q.buf, *ds = (double *)dx.buf;
    switch (n) { /* n a constant in the common sizes: the loops unrolled */
#define QUAD_ROWS(N)                                                                               \
    case N:                                                                                        \
        quad_rows(N, k, xs, cs, ms, ang, qs, ds);                                                  \
        break;
        QUAD_ROWS(1) QUAD_ROWS(2) QUAD_ROWS(3) QUAD_ROWS(4) QUAD_ROWS(5) QUAD_ROWS(6) QUAD_ROWS(8)
#undef QUAD_ROWS
    default:
        quad_rows((int)n, k, xs, cs, ms, ang, qs, ds);
    }
    PyBuffer_Release(&dx);
    PyBuffer_Release(&q);
    PyBuffer_Release(&M);
    PyBuffer_Release(&c);
    PyBuffer_Release(&X);
    Py_RETURN_NONE;
fail_q:
    PyBuffer_Release(&q);
fail_m:
    PyBuffer_Release(&M);
fail_c:
    PyBuffer_Release(&c);
fail_x:
    PyBuffer_Release(&X);
    return NULL;
}

static PyMethodDef native_methods[] = {
    {"quadratic", (PyCFunction)(void (*)(void))native_quadratic, METH_FASTCALL, quadratic_doc},
    {"rhs", (PyCFunction)(void (*)(void))native_rhs, METH_FASTCALL, rhs_doc},
    {"sincos", (PyCFunction)(void (*)(void))native_sincos, METH_FASTCALL, sincos_doc},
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
