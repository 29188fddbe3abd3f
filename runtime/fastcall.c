/* The runtime's single-call path in C: a compiled CasADi function called on numpy vectors with no
   Python in between. Inputs must be float64, 1-D, C-contiguous, of the right sizes and finite, and
   the parameters None (the defaults) or the last vector the Python path checked against the
   domains (accept); anything else returns NotImplemented and the Python path converts, checks and
   raises. Outputs are fresh arrays (matrices column-major, as CasADi writes them). */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>
#include <math.h>
#include <string.h>

typedef long long casadi_int;
typedef int (*casadi_fn)(const double **arg, double **res, casadi_int *iw, double *w, int mem);

typedef struct {
    PyObject_HEAD
    casadi_fn fn;
    int n_sig, has_p, n_out;
    Py_ssize_t *sig_size;
    Py_ssize_t p_size;
    double *p_default, *p_checked;
    int p_valid;
    Py_ssize_t *out_rows, *out_cols;
    int *out_scalar;
    const double **arg;
    double **res;
    casadi_int *iw;
    double *w;
} Caller;

static void Caller_dealloc(Caller *self) {
    PyMem_Free(self->sig_size); PyMem_Free(self->p_default); PyMem_Free(self->p_checked);
    PyMem_Free(self->out_rows); PyMem_Free(self->out_cols); PyMem_Free(self->out_scalar);
    PyMem_Free(self->arg); PyMem_Free(self->res); PyMem_Free(self->iw); PyMem_Free(self->w);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* a float64, 1-D, C-contiguous, aligned, native array of n entries, all finite: its data, else NULL */
static const double *vector_of(PyObject *o, Py_ssize_t n) {
    if (!PyArray_CheckExact(o)) return NULL;
    PyArrayObject *a = (PyArrayObject *)o;
    if (PyArray_NDIM(a) != 1 || PyArray_DIM(a, 0) != n || PyArray_TYPE(a) != NPY_DOUBLE ||
        !PyArray_ISCARRAY_RO(a) || !PyArray_ISNOTSWAPPED(a)) return NULL;
    const double *d = (const double *)PyArray_DATA(a);
    for (Py_ssize_t i = 0; i < n; i++) if (!isfinite(d[i])) return NULL;
    return d;
}

static int Caller_init(Caller *self, PyObject *args, PyObject *kw) {
    unsigned long long fptr; PyObject *sig, *outs, *pdef; int has_p; long long sz_arg, sz_res, sz_iw, sz_w;
    if (!PyArg_ParseTuple(args, "KOpOOLLLL", &fptr, &sig, &has_p, &pdef, &outs, &sz_arg, &sz_res, &sz_iw, &sz_w))
        return -1;
    if (self->fn != NULL || !PyTuple_Check(sig) || !PyTuple_Check(outs) || fptr == 0) {
        PyErr_SetString(PyExc_TypeError, "Caller(function address, signal sizes, has_p, defaults, outputs, work sizes), once");
        return -1;
    }
    self->n_sig = (int)PyTuple_Size(sig);
    self->sig_size = PyMem_Calloc(self->n_sig + 1, sizeof(Py_ssize_t));
    for (int i = 0; i < self->n_sig; i++) self->sig_size[i] = PyLong_AsSsize_t(PyTuple_GetItem(sig, i));
    self->has_p = has_p;
    if (has_p) {
        PyArrayObject *pa = (PyArrayObject *)PyArray_FROM_OTF(pdef, NPY_DOUBLE, NPY_ARRAY_IN_ARRAY);
        if (!pa) return -1;
        self->p_size = PyArray_SIZE(pa);
        self->p_default = PyMem_Calloc(self->p_size + 1, sizeof(double));
        self->p_checked = PyMem_Calloc(self->p_size + 1, sizeof(double));
        memcpy(self->p_default, PyArray_DATA(pa), self->p_size * sizeof(double));
        Py_DECREF(pa);
    }
    self->n_out = (int)PyTuple_Size(outs);
    self->out_rows = PyMem_Calloc(self->n_out + 1, sizeof(Py_ssize_t));
    self->out_cols = PyMem_Calloc(self->n_out + 1, sizeof(Py_ssize_t));
    self->out_scalar = PyMem_Calloc(self->n_out + 1, sizeof(int));
    for (int i = 0; i < self->n_out; i++) {
        PyObject *t = PyTuple_GetItem(outs, i);
        self->out_rows[i] = PyLong_AsSsize_t(PyTuple_GetItem(t, 0));
        self->out_cols[i] = PyLong_AsSsize_t(PyTuple_GetItem(t, 1));
        self->out_scalar[i] = PyObject_IsTrue(PyTuple_GetItem(t, 2));
    }
    self->arg = PyMem_Calloc(sz_arg + 1, sizeof(double *));
    self->res = PyMem_Calloc(sz_res + 1, sizeof(double *));
    self->iw = PyMem_Calloc(sz_iw + 1, sizeof(casadi_int));
    self->w = PyMem_Calloc(sz_w + 1, sizeof(double));
    if (PyErr_Occurred()) return -1;
    if (!self->sig_size || !self->out_rows || !self->out_cols || !self->out_scalar || !self->arg || !self->res ||
        !self->iw || !self->w || (has_p && (!self->p_default || !self->p_checked))) {
        PyErr_NoMemory();
        return -1;
    }
    self->fn = (casadi_fn)(uintptr_t)fptr;  /* set last: a Caller that failed to initialise never calls */
    return 0;
}

/* call(args_tuple, p) -> outputs (p may also end the tuple), or NotImplemented when an input is not a plain finite float64 vector
   or p is neither None nor the last parameters the caller accepted */
static PyObject *Caller_call(Caller *self, PyObject *const *args, Py_ssize_t nargs) {
    if (self->fn == NULL || nargs != 2 || !PyTuple_Check(args[0])) Py_RETURN_NOTIMPLEMENTED;
    PyObject *tup = args[0], *p = args[1];
    Py_ssize_t given = PyTuple_GET_SIZE(tup);
    if (given == self->n_sig + 1 && self->has_p && p == Py_None) p = PyTuple_GET_ITEM(tup, self->n_sig);  /* p positional */
    else if (given != self->n_sig) Py_RETURN_NOTIMPLEMENTED;
    for (int i = 0; i < self->n_sig; i++) {
        const double *d = vector_of(PyTuple_GET_ITEM(tup, i), self->sig_size[i]);
        if (!d) Py_RETURN_NOTIMPLEMENTED;
        self->arg[i] = d;
    }
    if (self->has_p) {
        if (p == Py_None) self->arg[self->n_sig] = self->p_default;
        else {
            const double *d = vector_of(p, self->p_size);
            if (!d || !self->p_valid || memcmp(d, self->p_checked, self->p_size * sizeof(double)) != 0)
                Py_RETURN_NOTIMPLEMENTED;
            self->arg[self->n_sig] = d;
        }
    } else if (p != Py_None) Py_RETURN_NOTIMPLEMENTED;
    PyObject *outs[16];
    double scal[16];
    if (self->n_out > 16) Py_RETURN_NOTIMPLEMENTED;
    for (int i = 0; i < self->n_out; i++) {
        if (self->out_scalar[i]) { outs[i] = NULL; self->res[i] = &scal[i]; continue; }
        npy_intp dims[2] = {self->out_rows[i], self->out_cols[i]};
        outs[i] = self->out_cols[i] == 1 ? PyArray_SimpleNew(1, dims, NPY_DOUBLE)
                                         : PyArray_New(&PyArray_Type, 2, dims, NPY_DOUBLE, NULL, NULL, 0, NPY_ARRAY_F_CONTIGUOUS, NULL);
        if (!outs[i]) { for (int j = 0; j < i; j++) Py_XDECREF(outs[j]); return NULL; }
        self->res[i] = (double *)PyArray_DATA((PyArrayObject *)outs[i]);
    }
    if (self->fn(self->arg, self->res, self->iw, self->w, 0)) {
        for (int j = 0; j < self->n_out; j++) Py_XDECREF(outs[j]);
        PyErr_SetString(PyExc_RuntimeError, "the compiled function failed");
        return NULL;
    }
    int failed = 0;
    for (int i = 0; i < self->n_out; i++)
        if (self->out_scalar[i] && !(outs[i] = PyFloat_FromDouble(scal[i]))) failed = 1;
    PyObject *t = failed || self->n_out == 1 ? NULL : PyTuple_New(self->n_out);
    if (failed || (self->n_out > 1 && !t)) {
        for (int j = 0; j < self->n_out; j++) Py_XDECREF(outs[j]);
        return NULL;
    }
    if (self->n_out == 1) return outs[0];
    for (int i = 0; i < self->n_out; i++) PyTuple_SET_ITEM(t, i, outs[i]);
    return t;
}

/* accept(p): p (already checked by the caller) becomes the parameters a call may take without a check */
static PyObject *Caller_accept(Caller *self, PyObject *p) {
    const double *d = self->has_p ? vector_of(p, self->p_size) : NULL;
    self->p_valid = d != NULL;
    if (d) memcpy(self->p_checked, d, self->p_size * sizeof(double));
    Py_RETURN_NONE;
}

static PyMethodDef Caller_methods[] = {
    {"call", (PyCFunction)(void (*)(void))Caller_call, METH_FASTCALL, "call(args, p)"},
    {"accept", (PyCFunction)Caller_accept, METH_O, "accept(p)"},
    {NULL}};

static PyTypeObject CallerType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "eomc_fastcall.Caller",
    .tp_basicsize = sizeof(Caller), .tp_flags = Py_TPFLAGS_DEFAULT, .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Caller_init, .tp_dealloc = (destructor)Caller_dealloc, .tp_methods = Caller_methods};

static struct PyModuleDef mod = {PyModuleDef_HEAD_INIT, "eomc_fastcall", NULL, -1, NULL};

PyMODINIT_FUNC PyInit_eomc_fastcall(void) {
    import_array();
    if (PyType_Ready(&CallerType) < 0) return NULL;
    PyObject *m = PyModule_Create(&mod);
    if (!m) return NULL;
    Py_INCREF(&CallerType);
    if (PyModule_AddObject(m, "Caller", (PyObject *)&CallerType) < 0) {
        Py_DECREF(&CallerType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
