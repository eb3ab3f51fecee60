/* The C side of curvvae/native.py, included by every native module (setup.py puts curvvae/ on the include
 * path; the header is then one of each module's sources, in its digest).
 *
 * - native_add_source(m): the module's SOURCE_SHA256 and SOURCES, which setup.py compiles in and
 *   curvvae.native.require compares with the files in the tree (a stale build refuses to load).
 * - NATIVE_SIGNATURE / native_keywords: a function of two or more arguments is METH_FASTCALL |
 *   METH_KEYWORDS and takes every argument by its name, none positionally, so no call can hand two of
 *   them over in the wrong order. The vectorcall passes the names as a tuple (a constant of the calling
 *   code), so parsing builds no tuple or dict: nothing is allocated, which the realtime tick needs.
 * - native_array: an array argument's buffer, checked for element type, dimensions, contiguity and
 *   writability, with an error that names the function and the argument and says what it got.
 */
#ifndef CURVVAE_NATIVE_H
#define CURVVAE_NATIVE_H

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <string.h>

#ifndef CURVVAE_SOURCE_SHA256
#error "build the native modules with setup.py (pip install -e .): it compiles in their sources' digest"
#endif

static inline int native_add_source(PyObject *m)
{
    return PyModule_AddStringConstant(m, "SOURCE_SHA256", CURVVAE_SOURCE_SHA256) < 0
           || PyModule_AddStringConstant(m, "SOURCES", CURVVAE_SOURCES) < 0 ? -1 : 0;
}

/* -- keyword-only arguments ------------------------------------------------------------------ */

typedef struct {
    const char *function;     /* for messages */
    const char *const *names; /* NULL-terminated, in the order of `out` */
    PyObject **interned;      /* as many: the names as interned str, made on first use */
} native_signature;

/* static native_signature NAME: function `fn` taking the keyword arguments listed */
#define NATIVE_SIGNATURE(var, fn, ...)                                                                 \
    static const char *const var##_names[] = {__VA_ARGS__, NULL};                                       \
    static PyObject *var##_interned[sizeof var##_names / sizeof var##_names[0]];                        \
    static native_signature var = {fn, var##_names, var##_interned}

/* "name(*, a, b, c)" for messages */
static inline PyObject *native_signature_text(const native_signature *sig)
{
    PyObject *text = PyUnicode_FromFormat("%s(*", sig->function);
    for (int i = 0; text != NULL && sig->names[i] != NULL; i++) {
        PyObject *more = PyUnicode_FromFormat("%U, %s", text, sig->names[i]);
        Py_DECREF(text);
        text = more;
    }
    if (text == NULL) return NULL;
    PyObject *out = PyUnicode_FromFormat("%U)", text);
    Py_DECREF(text);
    return out;
}

static inline void native_signature_error(const native_signature *sig, const char *what, PyObject *detail)
{
    PyObject *text = native_signature_text(sig);
    if (text == NULL) return;
    if (detail != NULL)
        PyErr_Format(PyExc_TypeError, "%s() %s %R: it is %U", sig->function, what, detail, text);
    else
        PyErr_Format(PyExc_TypeError, "%s() %s: it is %U", sig->function, what, text);
    Py_DECREF(text);
}

/* out[i] = the argument named sig->names[i] (borrowed); 0 with a TypeError naming what was wrong when a
 * positional argument, an unknown name or a missing one was given */
static inline int native_keywords(native_signature *sig, PyObject *const *args, Py_ssize_t nargs, PyObject *kwnames,
                           PyObject **out)
{
    int n = 0;
    for (; sig->names[n] != NULL; n++) {
        if (sig->interned[n] == NULL && (sig->interned[n] = PyUnicode_InternFromString(sig->names[n])) == NULL)
            return 0;
        out[n] = NULL;
    }
    if (nargs != 0) {
        native_signature_error(sig, "takes its arguments by name only", NULL);
        return 0;
    }
    Py_ssize_t nk = kwnames == NULL ? 0 : PyTuple_GET_SIZE(kwnames);
    for (Py_ssize_t k = 0; k < nk; k++) {
        PyObject *key = PyTuple_GET_ITEM(kwnames, k);
        int i = 0;
        while (i < n && sig->interned[i] != key) i++; /* the calling code's names are interned: found by identity */
        if (i == n)
            for (i = 0; i < n; i++) {
                int c = PyUnicode_Compare(key, sig->interned[i]);
                if (c == 0) break;
                if (c == -1 && PyErr_Occurred()) return 0;
            }
        if (i == n) {
            native_signature_error(sig, "got an unexpected argument", key);
            return 0;
        }
        out[i] = args[k];
    }
    for (int i = 0; i < n; i++)
        if (out[i] == NULL) {
            PyObject *name = sig->interned[i];
            native_signature_error(sig, "is missing the argument", name);
            return 0;
        }
    return 1;
}

/* a float argument (an int or anything with __float__); 0 with a TypeError naming it */
static inline int native_double(const native_signature *sig, const char *name, PyObject *o, double *out)
{
    *out = PyFloat_AsDouble(o);
    if (*out == -1.0 && PyErr_Occurred()) {
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError, "%s: %s must be a number, got %s", sig->function, name, Py_TYPE(o)->tp_name);
        return 0;
    }
    return 1;
}

/* an integer argument in [lo, hi]; 0 with a TypeError or ValueError naming it */
static inline int native_long(const native_signature *sig, const char *name, PyObject *o, long long lo, long long hi,
                       long long *out)
{
    if (!PyLong_Check(o)) {
        PyErr_Format(PyExc_TypeError, "%s: %s must be an int, got %s", sig->function, name, Py_TYPE(o)->tp_name);
        return 0;
    }
    int overflow = 0;
    *out = PyLong_AsLongLongAndOverflow(o, &overflow);
    if (*out == -1 && PyErr_Occurred()) return 0;
    if (overflow || *out < lo || *out > hi) {
        PyErr_Format(PyExc_ValueError, "%s: %s must be in [%lld, %lld], got %R", sig->function, name, lo, hi, o);
        return 0;
    }
    return 1;
}

/* -- array arguments ------------------------------------------------------------------------- */

enum { NATIVE_F64, NATIVE_F32, NATIVE_I64 }; /* element types */
#define NATIVE_OUT 1       /* written to: must be writable */
#define NATIVE_ANY_ORDER 2 /* C or Fortran order (a symmetric matrix reads the same either way); else C order */
#define NATIVE_ANY (-1)    /* a dimension of any length */

static const char *const native_type_names[] = {"float64", "float32", "int64"};

/* numpy's name for a buffer's element type (struct-module format), or NULL when it is none of the simple ones */
static inline const char *native_format_name(const char *f, Py_ssize_t itemsize)
{
    if (f == NULL) return itemsize == 1 ? "uint8" : NULL;
#if PY_LITTLE_ENDIAN
    if (*f == '@' || *f == '=' || *f == '<') f++;
#else
    if (*f == '@' || *f == '=' || *f == '>' || *f == '!') f++;
#endif
    if (f[0] == '\0' || f[1] != '\0') return NULL;
    switch (f[0]) {
    case 'd': return "float64";
    case 'f': return "float32";
    case 'e': return "float16";
    case '?': return "bool";
    case 'b': case 'h': case 'i': case 'l': case 'q': case 'n':
        return itemsize == 8 ? "int64" : itemsize == 4 ? "int32" : itemsize == 2 ? "int16" : "int8";
    case 'B': case 'H': case 'I': case 'L': case 'Q': case 'N':
        return itemsize == 8 ? "uint64" : itemsize == 4 ? "uint32" : itemsize == 2 ? "uint16" : "uint8";
    }
    return NULL;
}

/* "float64 of shape (3, 7)" */
static inline PyObject *native_describe(const Py_buffer *b)
{
    const char *type = native_format_name(b->format, b->itemsize);
    PyObject *text = type != NULL ? PyUnicode_FromFormat("%s of shape (", type)
                                  : PyUnicode_FromFormat("elements '%s' of %zd bytes, shape (",
                                                         b->format ? b->format : "B", b->itemsize);
    for (int d = 0; text != NULL && d < b->ndim; d++) {
        PyObject *more = PyUnicode_FromFormat(d ? "%U, %zd" : "%U%zd", text, b->shape ? b->shape[d] : b->len);
        Py_DECREF(text);
        text = more;
    }
    if (text == NULL) return NULL;
    PyObject *out = PyUnicode_FromFormat(b->ndim == 1 ? "%U,)" : "%U)", text);
    Py_DECREF(text);
    return out;
}

/* "a writable C-contiguous float64 array of shape (n, 7)", with the lengths asked for */
static inline PyObject *native_wanted(int type, int flags, int ndim, const Py_ssize_t *shape)
{
    PyObject *text = PyUnicode_FromFormat("a %s%s %s array of shape (", flags & NATIVE_OUT ? "writable " : "",
                                          flags & NATIVE_ANY_ORDER ? "contiguous" : "C-contiguous",
                                          native_type_names[type]);
    for (int d = 0; text != NULL && d < ndim; d++) {
        PyObject *more = shape[d] == NATIVE_ANY ? PyUnicode_FromFormat(d ? "%U, any" : "%Uany", text)
                                                : PyUnicode_FromFormat(d ? "%U, %zd" : "%U%zd", text, shape[d]);
        Py_DECREF(text);
        text = more;
    }
    if (text == NULL) return NULL;
    PyObject *out = PyUnicode_FromFormat(ndim == 1 ? "%U,)" : "%U)", text);
    Py_DECREF(text);
    return out;
}

/* `o` as the array argument `name`: elements of `type`, `ndim` dimensions of `shape` (NATIVE_ANY: any
 * length), contiguous as `flags` says, writable with NATIVE_OUT. 1 with `b` held (PyBuffer_Release it);
 * 0 with a ValueError (or TypeError: not an array) that names the argument, what it must be and what it is. */
static inline int native_array(const native_signature *sig, const char *name, PyObject *o, Py_buffer *b, int type,
                        int flags, int ndim, const Py_ssize_t *shape)
{
    int order = flags & NATIVE_ANY_ORDER ? PyBUF_ANY_CONTIGUOUS : PyBUF_C_CONTIGUOUS;
    int ok = PyObject_GetBuffer(o, b, order | PyBUF_FORMAT | (flags & NATIVE_OUT ? PyBUF_WRITABLE : 0)) == 0;
    if (ok) {
        const char *got = native_format_name(b->format, b->itemsize);
        ok = got != NULL && strcmp(got, native_type_names[type]) == 0 && b->ndim == ndim;
        for (int d = 0; ok && d < ndim; d++) ok = shape[d] == NATIVE_ANY || b->shape[d] == shape[d];
        if (ok) return 1;
    }
    PyObject *wanted = native_wanted(type, flags, ndim, shape), *got = NULL, *error = PyExc_ValueError;
    if (wanted == NULL) {
        if (b->obj != NULL) PyBuffer_Release(b);
        return 0;
    }
    if (b->obj != NULL) { /* held, but of the wrong type or shape */
        got = native_describe(b);
        PyBuffer_Release(b);
    } else { /* not a buffer, or not one that is contiguous or writable: say which */
        PyErr_Clear();
        Py_buffer any;
        if (PyObject_GetBuffer(o, &any, PyBUF_RECORDS_RO) == 0) {
            PyObject *what = native_describe(&any);
            int read_only = any.readonly && (flags & NATIVE_OUT);
            PyBuffer_Release(&any);
            if (what != NULL) {
                got = PyUnicode_FromFormat("%U, %s", what, read_only ? "read-only"
                                           : flags & NATIVE_ANY_ORDER ? "not contiguous" : "not C-contiguous");
                Py_DECREF(what);
            }
        } else {
            PyErr_Clear();
            got = PyUnicode_FromFormat("%s, not an array", Py_TYPE(o)->tp_name);
            error = PyExc_TypeError;
        }
    }
    if (got != NULL) {
        PyErr_Format(error, "%s: %s must be %U, got %U", sig->function, name, wanted, got);
        Py_DECREF(got);
    }
    Py_DECREF(wanted);
    return 0;
}

/* release every buffer of `b` that is held (b[i].obj != NULL) */
static inline void native_release(Py_buffer *b, int n)
{
    for (int i = 0; i < n; i++)
        if (b[i].obj != NULL) PyBuffer_Release(&b[i]);
}

#endif
