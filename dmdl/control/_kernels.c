/*
 * dmdl.control._kernels: the two small computations a hold makes at every control sample.
 *
 *   quad(x, c, mask, M)          -> dx' M dx
 *   affine(x, c, mask, k, bias)  -> bias - k dx          (one input: k has n entries)
 *
 * where dx = x - c with the coordinates flagged in mask (uint8, one per state) wrapped to
 * [-pi, pi), exactly as dmdl.control.base.wrapped_error does in Python.  The region guard of a
 * hold (Region.guard_margin, the hyper-cylinder/ellipsoid margin of Thm 4.1.2) and the affine
 * law (4.7) are then a couple of microseconds of Python around one call instead of a dozen
 * numpy dispatches.  The Python versions remain the reference and the fallback; the tests
 * check the two agree.
 *
 * Plain CPython C API and the buffer protocol: nothing is needed at build time beyond a C
 * compiler.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

static const double PI_ = 3.14159265358979323846;
static const double TAU_ = 6.28318530717958647692;

/* Python's float modulo (the sign of the divisor), which is what numpy's % computes too. */
static double py_mod(double a, double b)
{
    double m = fmod(a, b);
    if (m != 0.0) {
        if ((b < 0) != (m < 0)) m += b;
    } else {
        m = copysign(0.0, b);
    }
    return m;
}

typedef struct {
    Py_buffer view;
    int held;
} Buf;

static int get_buf(PyObject *obj, Buf *b, Py_ssize_t itemsize, const char *what)
{
    if (PyObject_GetBuffer(obj, &b->view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        return -1;
    }
    b->held = 1;
    if (b->view.itemsize != itemsize) {
        PyErr_Format(PyExc_TypeError, "%s: expected a contiguous buffer of %zd-byte items", what, itemsize);
        return -1;
    }
    return 0;
}

static void release(Buf *b)
{
    if (b->held) {
        PyBuffer_Release(&b->view);
        b->held = 0;
    }
}

/* dx = x - c with wrapped angles; returns n, or -1 with an exception set. */
static Py_ssize_t deviation(Buf *x, Buf *c, Buf *mask, double *dx, Py_ssize_t cap)
{
    Py_ssize_t n = x->view.len / (Py_ssize_t)sizeof(double);
    if (c->view.len != x->view.len || mask->view.len != n) {
        PyErr_SetString(PyExc_ValueError, "x, c and mask must have one entry per state");
        return -1;
    }
    if (n > cap) {
        PyErr_Format(PyExc_ValueError, "at most %zd states", cap);
        return -1;
    }
    const double *xv = (const double *)x->view.buf, *cv = (const double *)c->view.buf;
    const unsigned char *mv = (const unsigned char *)mask->view.buf;
    for (Py_ssize_t i = 0; i < n; i++) {
        double e = xv[i] - cv[i];
        dx[i] = mv[i] ? py_mod(e + PI_, TAU_) - PI_ : e;
    }
    return n;
}

#define MAX_N 64

static PyObject *k_quad(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "quad(x, c, mask, M) takes 4 arguments");
        return NULL;
    }
    Buf x = {0}, c = {0}, mask = {0}, M = {0};
    PyObject *res = NULL;
    double dx[MAX_N];
    if (get_buf(args[0], &x, 8, "x") < 0 || get_buf(args[1], &c, 8, "c") < 0 ||
        get_buf(args[2], &mask, 1, "mask") < 0 || get_buf(args[3], &M, 8, "M") < 0) {
        goto done;
    }
    Py_ssize_t n = deviation(&x, &c, &mask, dx, MAX_N);
    if (n < 0) goto done;
    if (M.view.len != n * n * (Py_ssize_t)sizeof(double)) {
        PyErr_SetString(PyExc_ValueError, "M must be n x n");
        goto done;
    }
    const double *Mv = (const double *)M.view.buf;
    double q = 0.0;
    for (Py_ssize_t i = 0; i < n; i++) {
        double row = 0.0;
        for (Py_ssize_t j = 0; j < n; j++) row += Mv[i * n + j] * dx[j];
        q += dx[i] * row;
    }
    res = PyFloat_FromDouble(q);
done:
    release(&x);
    release(&c);
    release(&mask);
    release(&M);
    return res;
}

static PyObject *k_affine(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "affine(x, c, mask, k, bias) takes 5 arguments");
        return NULL;
    }
    double bias = PyFloat_AsDouble(args[4]);
    if (bias == -1.0 && PyErr_Occurred()) return NULL;
    Buf x = {0}, c = {0}, mask = {0}, k = {0};
    PyObject *res = NULL;
    double dx[MAX_N];
    if (get_buf(args[0], &x, 8, "x") < 0 || get_buf(args[1], &c, 8, "c") < 0 ||
        get_buf(args[2], &mask, 1, "mask") < 0 || get_buf(args[3], &k, 8, "k") < 0) {
        goto done;
    }
    Py_ssize_t n = deviation(&x, &c, &mask, dx, MAX_N);
    if (n < 0) goto done;
    if (k.view.len != n * (Py_ssize_t)sizeof(double)) {
        PyErr_SetString(PyExc_ValueError, "k must have one entry per state");
        goto done;
    }
    const double *kv = (const double *)k.view.buf;
    double u = bias;
    for (Py_ssize_t i = 0; i < n; i++) u -= kv[i] * dx[i];
    res = PyFloat_FromDouble(u);
done:
    release(&x);
    release(&c);
    release(&mask);
    release(&k);
    return res;
}

static PyMethodDef methods[] = {
    {"quad", (PyCFunction)(void (*)(void))k_quad, METH_FASTCALL,
     "quad(x, c, mask, M) -> float: dx' M dx, dx = x - c with the masked coordinates wrapped to [-pi, pi)."},
    {"affine", (PyCFunction)(void (*)(void))k_affine, METH_FASTCALL,
     "affine(x, c, mask, k, bias) -> float: bias - k . dx, dx as in quad (one input)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_kernels",
    "Compiled per-sample kernels of the hold (see dmdl.control.base.wrapped_error).", -1, methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__kernels(void)
{
    return PyModule_Create(&module);
}
