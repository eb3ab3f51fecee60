/* services.rt_controller._tick — the controller's per-tick arithmetic and the memory it works on.
 * Built when the project is installed (setup.py); kernel.py wraps it.
 *
 * `State` owns one `ctl_t`: every array and scalar the tick reads or writes (measured state,
 * reference, follower, PID, checks, Pinocchio's configuration vector), inline, no pointers. It
 * exports that block through the buffer protocol, and `layout()` says where each field is (name,
 * offset, type, shape, from offsetof/sizeof); the Python objects (core.py, interpolation.py, pid.py,
 * safety.py) are numpy views onto it, after kernel.py checked the layout field by field. The
 * trajectory being followed is the one thing not copied in: `bind` holds its two arrays' buffers
 * (a reference each, released by the next `bind` or when the State goes).
 *
 * Methods (each one step of Controller.tick; the transitions between them stay in Python):
 *
 *   bind(q_rad=, time_to_goal_s=)
 *                     the trajectory to follow ((n, 7) and (n,) C-contiguous float64), or none (both None)
 *   start(t)          begin the bound trajectory at control time t: segment 0 from the measured angles
 *   sample(t)         the paper's reference at t (crossing a waypoint's time starts the next segment from
 *                     the measured angles, and re-bases the PID's hand-over), progress; True once arrived
 *   rebase()          the reference jumped by `jump`: hand-over -= kp * jump (when handover_s != 0)
 *   check_state()     -1, j (joint j's angle outside [lo, hi]) or 7 + j (|dq| above vfault, j the fastest)
 *   path_check()      -1, or j: |q_ref - q| is largest at joint j and above path_tol
 *   configure()       Pinocchio's configuration vector qp from q (cos/sin for continuous joints)
 *   effort(dt_s=, g=, M=)
 *                     e = q_ref - q, the PID scaled by M(q) plus g(q) (g: (7,) float64, M: (7, 7) float64,
 *                     symmetric, either order), anti-windup, clipping, saturation counts; True when every
 *                     effort is finite
 *
 * The two methods of more than one argument take them by name only (curvvae/native.h: no call can swap
 * them, and parsing allocates nothing).
 *
 * No contraction into FMAs (-ffp-contract=off): the rounding is the source's, whatever the compiler.
 * The tick's methods allocate nothing, take no locks, make no system calls, and keep the GIL.
 */
#include "native.h"

#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#define NJ 7
#define NQ_MAX (2 * NJ)

typedef struct {
    /* the controller (core.py); err, q_ref, tau, q adjacent: Controller.reported's four rows */
    double err[NJ], q_ref[NJ], tau[NJ], q[NJ];
    double dq[NJ], dq_ref[NJ], tau_ff[NJ];
    int64_t sat_ticks[NJ];
    double progress;
    /* the follower (interpolation.py) */
    double t0, t_start, t_goal;
    int64_t index;
    uint8_t arrived, rebased;
    double jump[NJ], q_start[NJ], q_goal[NJ], slope[NJ];
    /* the PID (pid.py): gains, then state */
    double kp[NJ], ki[NJ], kd[NJ], ilim[NJ], elim[NJ];
    double vff, handover_s, ff_filter_s;
    double integral[NJ], handover[NJ], dq_ff[NJ], u[NJ], raw[NJ];
    uint8_t saturated[NJ];
    /* the state check (safety.py) and the path tolerance */
    double lo[NJ], hi[NJ], vfault, path_tol;
    /* Pinocchio's configuration vector and where the angles go in it (Kinematics.configuration_layout) */
    double qp[NQ_MAX];
    int64_t n_cont, n_rev, cont_j[NJ], cos_k[NJ], sin_k[NJ], rev_j[NJ], rev_k[NJ];
} ctl_t;

_Static_assert(offsetof(ctl_t, q_ref) == offsetof(ctl_t, err) + sizeof(double[NJ]), "reported rows adjacent");
_Static_assert(offsetof(ctl_t, tau) == offsetof(ctl_t, q_ref) + sizeof(double[NJ]), "reported rows adjacent");
_Static_assert(offsetof(ctl_t, q) == offsetof(ctl_t, tau) + sizeof(double[NJ]), "reported rows adjacent");

/* -- the layout table ---------------------------------------------------------------------- */

typedef struct {
    const char *name;
    size_t offset, size;
    const char *type; /* numpy's kind and item size */
    size_t item;
    Py_ssize_t n; /* -1: a scalar */
} field_t;

#define F(name, type, item) {#name, offsetof(ctl_t, name), sizeof(((ctl_t *)0)->name), type, item, \
                             sizeof(((ctl_t *)0)->name) / (item)}
#define S(name, type, item) {#name, offsetof(ctl_t, name), sizeof(((ctl_t *)0)->name), type, item, -1}

static const field_t FIELDS[] = {
    F(err, "f8", 8), F(q_ref, "f8", 8), F(tau, "f8", 8), F(q, "f8", 8),
    F(dq, "f8", 8), F(dq_ref, "f8", 8), F(tau_ff, "f8", 8), F(sat_ticks, "i8", 8), S(progress, "f8", 8),
    S(t0, "f8", 8), S(t_start, "f8", 8), S(t_goal, "f8", 8), S(index, "i8", 8),
    S(arrived, "b1", 1), S(rebased, "b1", 1),
    F(jump, "f8", 8), F(q_start, "f8", 8), F(q_goal, "f8", 8), F(slope, "f8", 8),
    F(kp, "f8", 8), F(ki, "f8", 8), F(kd, "f8", 8), F(ilim, "f8", 8), F(elim, "f8", 8),
    S(vff, "f8", 8), S(handover_s, "f8", 8), S(ff_filter_s, "f8", 8),
    F(integral, "f8", 8), F(handover, "f8", 8), F(dq_ff, "f8", 8), F(u, "f8", 8), F(raw, "f8", 8),
    F(saturated, "b1", 1),
    F(lo, "f8", 8), F(hi, "f8", 8), S(vfault, "f8", 8), S(path_tol, "f8", 8),
    F(qp, "f8", 8), S(n_cont, "i8", 8), S(n_rev, "i8", 8),
    F(cont_j, "i8", 8), F(cos_k, "i8", 8), F(sin_k, "i8", 8), F(rev_j, "i8", 8), F(rev_k, "i8", 8),
};

/* -- the arithmetic ------------------------------------------------------------------------ */

/* the bound trajectory: its length lives here, not in the exported block, so no write from Python can make
 * the tick read past its arrays */
typedef struct {
    const double *q, *t; /* (n, 7) and (n,), or NULL */
    int64_t n;
} traj_t;

/* the segment to waypoint i, from the measured angles at t (WaypointFollower's segment rule) */
static void begin_segment(ctl_t *c, const traj_t *tr, int64_t i, double t)
{
    int j;
    memcpy(c->q_start, c->q, sizeof c->q_start);
    memcpy(c->q_goal, tr->q + NJ * i, sizeof c->q_goal);
    c->t_start = t;
    c->t_goal = c->t0 + tr->t[i];
    double span = c->t_goal - t;
    if (span > 1e-9) {
        for (j = 0; j < NJ; j++) {
            double d = c->q_goal[j] - c->q_start[j];
            c->slope[j] = d / span;
        }
    } else { /* a goal at this very instant: the reference is the goal itself */
        memcpy(c->q_start, c->q_goal, sizeof c->q_start);
        memset(c->slope, 0, sizeof c->slope);
    }
}

static void rebase(ctl_t *c)
{
    if (c->handover_s == 0.0) return; /* the effort then steps with the reference */
    for (int j = 0; j < NJ; j++) {
        double a = c->kp[j] * c->jump[j];
        c->handover[j] = c->handover[j] - a;
    }
}

static int sample(ctl_t *c, const traj_t *tr, double t)
{
    int j;
    c->rebased = 0;
    if (tr->q != NULL && !c->arrived && t >= c->t_goal) {
        int64_t n = tr->n, i = c->index < 0 ? 0 : c->index + 1;
        double rel = t - c->t0;
        while (i < n && tr->t[i] <= rel) i++; /* skip waypoints whose time already passed */
        if (i >= n) {
            c->index = n - 1;
            c->arrived = 1;
            memcpy(c->q_goal, tr->q + NJ * (n - 1), sizeof c->q_goal);
            memset(c->slope, 0, sizeof c->slope);
        } else {
            /* the reference at this instant was the old goal (its time has passed) */
            for (j = 0; j < NJ; j++) c->jump[j] = c->q[j] - c->q_goal[j];
            c->index = i;
            begin_segment(c, tr, i, t);
            c->rebased = 1;
            rebase(c);
        }
    }
    if (c->arrived || tr->q == NULL) {
        memcpy(c->q_ref, c->q_goal, sizeof c->q_ref);
        memset(c->dq_ref, 0, sizeof c->dq_ref);
    } else {
        double dt = t - c->t_start;
        for (j = 0; j < NJ; j++) {
            double d = c->slope[j] * dt;
            c->q_ref[j] = c->q_start[j] + d;
        }
        memcpy(c->dq_ref, c->slope, sizeof c->dq_ref);
    }
    if (tr->q == NULL) {
        c->progress = c->arrived ? 1.0 : 0.0;
    } else {
        double p = (t - c->t0) / tr->t[tr->n - 1];
        c->progress = p > 0.0 ? (p < 1.0 ? p : 1.0) : 0.0;
    }
    return c->arrived != 0;
}

static int check_state(const ctl_t *c)
{
    int j, jm = 0;
    for (j = 0; j < NJ; j++)
        if (!(c->q[j] >= c->lo[j] && c->q[j] <= c->hi[j])) return j; /* NaN is out of bounds too */
    for (j = 0; j < NJ; j++)
        if (isnan(c->dq[j])) return NJ + j;
    double m = fabs(c->dq[0]);
    for (j = 1; j < NJ; j++) {
        double a = fabs(c->dq[j]);
        if (a > m) { m = a; jm = j; }
    }
    return m > c->vfault ? NJ + jm : -1;
}

static int path_check(const ctl_t *c)
{
    int j, jm = 0;
    double m = fabs(c->q_ref[0] - c->q[0]);
    for (j = 1; j < NJ; j++) {
        double a = fabs(c->q_ref[j] - c->q[j]);
        if (a > m) { m = a; jm = j; }
    }
    return m > c->path_tol ? jm : -1;
}

static int configure(ctl_t *c)
{
    int64_t k;
    if (c->n_cont < 0 || c->n_cont > NJ || c->n_rev < 0 || c->n_rev > NJ) return 0;
    for (k = 0; k < c->n_cont; k++)
        if (c->cont_j[k] < 0 || c->cont_j[k] >= NJ || c->cos_k[k] < 0 || c->cos_k[k] >= NQ_MAX || c->sin_k[k] < 0
            || c->sin_k[k] >= NQ_MAX) return 0;
    for (k = 0; k < c->n_rev; k++)
        if (c->rev_j[k] < 0 || c->rev_j[k] >= NJ || c->rev_k[k] < 0 || c->rev_k[k] >= NQ_MAX) return 0;
    for (k = 0; k < c->n_cont; k++) {
        double a = c->q[c->cont_j[k]];
        c->qp[c->cos_k[k]] = cos(a);
        c->qp[c->sin_k[k]] = sin(a);
    }
    for (k = 0; k < c->n_rev; k++) c->qp[c->rev_k[k]] = c->q[c->rev_j[k]];
    return 1;
}

static void pid_output(ctl_t *c, const double *g, const double *M)
{
    int i, j;
    for (j = 0; j < NJ; j++) {
        double u = c->kp[j] * c->err[j];
        u += c->handover[j];
        u += c->integral[j];
        double a = c->dq_ff[j] * c->vff;
        a = a - c->dq[j];
        a *= c->kd[j];
        c->u[j] = u + a;
    }
    for (i = 0; i < NJ; i++) {
        double s = 0.0;
        for (j = 0; j < NJ; j++) {
            double p = M[i + NJ * j] * c->u[j];
            s += p;
        }
        c->raw[i] = s + g[i];
    }
}

static int effort(ctl_t *c, double dt, const double *g, const double *M)
{
    int j;
    double prev_i[NJ];
    for (j = 0; j < NJ; j++) c->err[j] = c->q_ref[j] - c->q[j];
    if (c->ff_filter_s > 0.0) { /* the fed-forward slope through a first-order low-pass */
        double k = -expm1(-dt / c->ff_filter_s);
        for (j = 0; j < NJ; j++) {
            double a = c->dq_ref[j] - c->dq_ff[j];
            a *= k;
            c->dq_ff[j] += a;
        }
    } else {
        memcpy(c->dq_ff, c->dq_ref, sizeof c->dq_ff);
    }
    memcpy(prev_i, c->integral, sizeof prev_i);
    for (j = 0; j < NJ; j++) { /* I += Ki e dt, clamped */
        double a = c->ki[j] * c->err[j];
        a *= dt;
        double v = c->integral[j] + a, l = c->ilim[j];
        c->integral[j] = v < -l ? -l : (v > l ? l : v);
    }
    pid_output(c, g, M);
    /* conditional integration: where the effort is clipped and the error pushes further into the limit,
     * that joint keeps its previous integral (and the output is computed again) */
    int any = 0;
    for (j = 0; j < NJ; j++) {
        int hi = c->raw[j] > c->elim[j] && c->err[j] > 0.0;
        int lo = c->raw[j] < -c->elim[j] && c->err[j] < 0.0;
        if (hi || lo) {
            c->integral[j] = prev_i[j];
            any = 1;
        }
    }
    if (any) pid_output(c, g, M);
    double sum = 0.0;
    for (j = 0; j < NJ; j++) {
        double r = c->raw[j], l = c->elim[j];
        double v = r < -l ? -l : (r > l ? l : r);
        c->tau[j] = v;
        c->saturated[j] = v != r;
        c->sat_ticks[j] += v != r;
        c->tau_ff[j] = g[j];
        sum += v;
    }
    if (c->handover_s > 0.0) { /* fades from the next tick on */
        double k = exp(-dt / c->handover_s);
        for (j = 0; j < NJ; j++) c->handover[j] *= k;
    }
    return isfinite(sum) ? 1 : 0;
}

/* -- the Python type ----------------------------------------------------------------------- */

typedef struct {
    PyObject_HEAD
    ctl_t c;
    Py_buffer q_buf, t_buf; /* the bound trajectory's arrays (obj NULL when none) */
    traj_t tr;
} State;

static void unbind(State *s)
{
    if (s->q_buf.obj != NULL) PyBuffer_Release(&s->q_buf);
    if (s->t_buf.obj != NULL) PyBuffer_Release(&s->t_buf);
    s->q_buf.obj = s->t_buf.obj = NULL;
    s->tr.q = s->tr.t = NULL;
    s->tr.n = 0;
}

static PyObject *State_new(PyTypeObject *type, PyObject *args, PyObject *kwds)
{
    if (PyTuple_GET_SIZE(args) != 0 || (kwds != NULL && PyDict_GET_SIZE(kwds) != 0)) {
        PyErr_SetString(PyExc_TypeError, "State() takes no arguments");
        return NULL;
    }
    State *s = (State *)type->tp_alloc(type, 0); /* zeroed */
    return (PyObject *)s;
}

static void State_dealloc(State *s)
{
    unbind(s);
    Py_TYPE(s)->tp_free((PyObject *)s);
}

static int State_getbuffer(State *s, Py_buffer *view, int flags)
{
    return PyBuffer_FillInfo(view, (PyObject *)s, &s->c, sizeof s->c, 0, flags);
}

static PyBufferProcs State_as_buffer = {(getbufferproc)State_getbuffer, NULL};

static int float_arg(PyObject *o, double *out)
{
    *out = PyFloat_AsDouble(o);
    return !(*out == -1.0 && PyErr_Occurred());
}

NATIVE_SIGNATURE(bind_sig, "bind", "q_rad", "time_to_goal_s");

static PyObject *State_bind(State *s, PyObject *const *args, Py_ssize_t nargs, PyObject *kwnames)
{
    PyObject *a[2];
    if (!native_keywords(&bind_sig, args, nargs, kwnames, a)) return NULL;
    if (a[0] == Py_None && a[1] == Py_None) {
        unbind(s);
        Py_RETURN_NONE;
    }
    Py_buffer b[2] = {{0}};
    if (!native_array(&bind_sig, "q_rad", a[0], &b[0], NATIVE_F64, 0, 2, (Py_ssize_t[]){NATIVE_ANY, NJ})
        || !native_array(&bind_sig, "time_to_goal_s", a[1], &b[1], NATIVE_F64, 0, 1, (Py_ssize_t[]){NATIVE_ANY})) {
        native_release(b, 2);
        return NULL;
    }
    if (b[0].shape[0] < 1 || b[1].shape[0] != b[0].shape[0]) {
        PyErr_Format(PyExc_ValueError, "bind: a trajectory needs n >= 1 waypoints and n times, got %zd and %zd",
                     b[0].shape[0], b[1].shape[0]);
        native_release(b, 2);
        return NULL;
    }
    unbind(s);
    s->q_buf = b[0];
    s->t_buf = b[1];
    s->tr.q = b[0].buf;
    s->tr.t = b[1].buf;
    s->tr.n = b[0].shape[0];
    Py_RETURN_NONE;
}

static PyObject *State_start(State *s, PyObject *t_obj)
{
    double t;
    if (!float_arg(t_obj, &t)) return NULL;
    if (s->tr.q == NULL) {
        PyErr_SetString(PyExc_ValueError, "start: no trajectory bound");
        return NULL;
    }
    s->c.t0 = t;
    s->c.arrived = 0;
    s->c.index = 0;
    begin_segment(&s->c, &s->tr, 0, t);
    Py_RETURN_NONE;
}

static PyObject *State_sample(State *s, PyObject *t_obj)
{
    double t;
    if (!float_arg(t_obj, &t)) return NULL;
    return PyBool_FromLong(sample(&s->c, &s->tr, t));
}

static PyObject *State_rebase(State *s, PyObject *unused)
{
    rebase(&s->c);
    Py_RETURN_NONE;
}

static PyObject *State_check_state(State *s, PyObject *unused)
{
    return PyLong_FromLong(check_state(&s->c));
}

static PyObject *State_path_check(State *s, PyObject *unused)
{
    return PyLong_FromLong(path_check(&s->c));
}

static PyObject *State_configure(State *s, PyObject *unused)
{
    if (!configure(&s->c)) {
        PyErr_SetString(PyExc_ValueError, "configure: the configuration layout (n_cont, n_rev, *_j, *_k) is out "
                        "of range");
        return NULL;
    }
    Py_RETURN_NONE;
}

NATIVE_SIGNATURE(effort_sig, "effort", "dt_s", "g", "M");

static PyObject *State_effort(State *s, PyObject *const *args, Py_ssize_t nargs, PyObject *kwnames)
{
    PyObject *a[3];
    double dt;
    if (!native_keywords(&effort_sig, args, nargs, kwnames, a) || !native_double(&effort_sig, "dt_s", a[0], &dt))
        return NULL;
    Py_buffer b[2] = {{0}};
    if (!native_array(&effort_sig, "g", a[1], &b[0], NATIVE_F64, 0, 1, (Py_ssize_t[]){NJ})
        || !native_array(&effort_sig, "M", a[2], &b[1], NATIVE_F64, NATIVE_ANY_ORDER, 2, (Py_ssize_t[]){NJ, NJ})) {
        native_release(b, 2);
        return NULL;
    }
    int finite = effort(&s->c, dt, b[0].buf, b[1].buf);
    native_release(b, 2);
    return PyBool_FromLong(finite);
}

static PyMethodDef State_methods[] = {
    {"bind", (PyCFunction)(void (*)(void))State_bind, METH_FASTCALL | METH_KEYWORDS,
     "bind(*, q_rad, time_to_goal_s): the trajectory to follow (held until the next bind); both None: none"},
    {"start", (PyCFunction)State_start, METH_O, "start(t): begin the bound trajectory at t from the measured angles"},
    {"sample", (PyCFunction)State_sample, METH_O, "sample(t): the reference at t; True once arrived"},
    {"rebase", (PyCFunction)State_rebase, METH_NOARGS, "rebase(): the PID's hand-over absorbs the reference's jump"},
    {"check_state", (PyCFunction)State_check_state, METH_NOARGS,
     "check_state(): -1, j (angle out of bounds) or 7 + j (speed above the fault threshold)"},
    {"path_check", (PyCFunction)State_path_check, METH_NOARGS,
     "path_check(): -1, or the joint whose |q_ref - q| is largest and above path_tol"},
    {"configure", (PyCFunction)State_configure, METH_NOARGS, "configure(): Pinocchio's configuration vector qp from q"},
    {"effort", (PyCFunction)(void (*)(void))State_effort, METH_FASTCALL | METH_KEYWORDS,
     "effort(*, dt_s, g, M): the PID effort into tau; True when it is finite"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject StateType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "services.rt_controller._tick.State",
    .tp_basicsize = sizeof(State),
    .tp_dealloc = (destructor)State_dealloc,
    .tp_as_buffer = &State_as_buffer,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The controller's state, one block of memory (buffer protocol; layout() says where each field is).",
    .tp_methods = State_methods,
    .tp_new = State_new,
};

static PyObject *layout(PyObject *module, PyObject *unused)
{
    size_t n = sizeof FIELDS / sizeof FIELDS[0];
    PyObject *out = PyTuple_New((Py_ssize_t)n);
    if (out == NULL) return NULL;
    for (size_t k = 0; k < n; k++) {
        const field_t *f = &FIELDS[k];
        PyObject *row = f->n < 0 ? Py_BuildValue("(sns())", f->name, (Py_ssize_t)f->offset, f->type)
                                 : Py_BuildValue("(sns(n))", f->name, (Py_ssize_t)f->offset, f->type, f->n);
        if (row == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        PyTuple_SET_ITEM(out, (Py_ssize_t)k, row);
    }
    return out;
}

static PyMethodDef module_methods[] = {
    {"layout", layout, METH_NOARGS, "layout(): State's fields, in order, as (name, offset, type, shape)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "_tick", "The realtime controller's per-tick arithmetic (kernel.py wraps it).", -1,
    module_methods,
};

PyMODINIT_FUNC PyInit__tick(void)
{
    for (size_t k = 0; k < sizeof FIELDS / sizeof FIELDS[0]; k++) /* the table describes whole fields */
        if ((FIELDS[k].n < 0 ? 1 : (size_t)FIELDS[k].n) * FIELDS[k].item != FIELDS[k].size) {
            PyErr_Format(PyExc_ImportError, "_tick: field %s's size does not match its table row", FIELDS[k].name);
            return NULL;
        }
    if (PyType_Ready(&StateType) < 0) return NULL;
    PyObject *m = PyModule_Create(&module_def);
    if (m == NULL) return NULL;
    Py_INCREF(&StateType);
    if (PyModule_AddObject(m, "State", (PyObject *)&StateType) < 0
        || PyModule_AddIntConstant(m, "SIZE", (long)sizeof(ctl_t)) < 0 || native_add_source(m) < 0) {
        Py_DECREF(&StateType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
