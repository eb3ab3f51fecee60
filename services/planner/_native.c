/* The planner's native parts: its inverse kinematics (solve_path) and the time law's two sweeps (sweep).
 *
 * solve_path (services/planner/ik.py): damped least squares on the fork tip of a
 * serial chain of revolute joints about their local z axes (the Gen3's seven), warm-started waypoint by
 * waypoint.
 *
 * One implementation of ik.py's algorithm, step for step (its docstring; the tests hold it to damped least
 * squares stated with Pinocchio's Jacobian, tests/services/planner/ik_oracle.py, within tolerances): the chain's forward kinematics and its tip Jacobian in
 * base axes (Pinocchio's LOCAL_WORLD_ALIGNED), the rotation error log3(R_target R^T), the 6x6 damped system
 * solved by Cholesky, the step limit, the joints pinned at their margins, the null-space pull to mid-range
 * and the give-up rule. Python hands it the chain (Kinematics.chain()) and the precomputed per-joint limits;
 * the buffers are float64, C order, checked by ik.py.
 *
 * sweep (services/planner/timing.py, _sweep): the backward and forward passes of the time-optimal path
 * parameterisation over the stages' lines (timing.py's docstring states them; no FMA contraction, so the
 * same doubles come out whatever the compiler fuses).
 */
#include "native.h"

#include <math.h>
#include <stdint.h>
#include <string.h>

#define NJ 7
#define PI 3.14159265358979323846

typedef struct {
    const double *placement; /* (NJ, 12): per joint, rotation (3x3, row-major) then translation (3) */
    const double *tip;       /* (12,): the tip frame in the last joint's frame */
} Chain;

/* a = b * c for 3x3 row-major */
static void mat3_mul(double *a, const double *b, const double *c) {
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            a[3 * i + j] = b[3 * i] * c[j] + b[3 * i + 1] * c[3 + j] + b[3 * i + 2] * c[6 + j];
}

/* the tip's pose (R, p) and its Jacobian J (6 x NJ, row-major: linear rows then angular rows) at q */
static void tip_jacobian(const Chain *ch, const double *q, double *R, double *p, double *J) {
    double Rw[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1}, pw[3] = {0, 0, 0};
    double axis[NJ][3], origin[NJ][3];
    for (int j = 0; j < NJ; j++) {
        const double *P = ch->placement + 12 * j;
        double Rp[9], t[3];
        mat3_mul(Rp, Rw, P); /* the joint's frame before its rotation */
        for (int i = 0; i < 3; i++)
            t[i] = pw[i] + Rw[3 * i] * P[9] + Rw[3 * i + 1] * P[10] + Rw[3 * i + 2] * P[11];
        double c = cos(q[j]), s = sin(q[j]);
        for (int i = 0; i < 3; i++) { /* Rw = Rp * Rz(q) */
            double x = Rp[3 * i], y = Rp[3 * i + 1];
            Rw[3 * i] = x * c + y * s;
            Rw[3 * i + 1] = -x * s + y * c;
            Rw[3 * i + 2] = Rp[3 * i + 2];
            pw[i] = t[i];
            axis[j][i] = Rp[3 * i + 2];
            origin[j][i] = t[i];
        }
    }
    const double *T = ch->tip;
    mat3_mul(R, Rw, T);
    for (int i = 0; i < 3; i++)
        p[i] = pw[i] + Rw[3 * i] * T[9] + Rw[3 * i + 1] * T[10] + Rw[3 * i + 2] * T[11];
    for (int j = 0; j < NJ; j++) {
        const double *w = axis[j];
        double r[3] = {p[0] - origin[j][0], p[1] - origin[j][1], p[2] - origin[j][2]};
        J[0 * NJ + j] = w[1] * r[2] - w[2] * r[1];
        J[1 * NJ + j] = w[2] * r[0] - w[0] * r[2];
        J[2 * NJ + j] = w[0] * r[1] - w[1] * r[0];
        J[3 * NJ + j] = w[0];
        J[4 * NJ + j] = w[1];
        J[5 * NJ + j] = w[2];
    }
}

/* w = log3(A): the rotation vector of the rotation matrix A (row-major) */
static void log3(const double *A, double *w) {
    double tr = A[0] + A[4] + A[8];
    double cth = (tr - 1.0) / 2.0;
    if (cth > 1.0) cth = 1.0;
    if (cth < -1.0) cth = -1.0;
    double th = acos(cth);
    double v[3] = {A[7] - A[5], A[2] - A[6], A[3] - A[1]}; /* vee(A - A^T) = 2 sin(th) axis */
    if (th < 1e-4) {
        double f = 0.5 * (1.0 + th * th / 6.0);
        for (int i = 0; i < 3; i++) w[i] = f * v[i];
    } else if (th < PI - 1e-2) {
        double f = th / (2.0 * sin(th));
        for (int i = 0; i < 3; i++) w[i] = f * v[i];
    } else { /* near pi: the axis from the symmetric part, A_ii = cos + (1 - cos) a_i^2 */
        double a[3], d = 1.0 - cth;
        int k = 0;
        for (int i = 0; i < 3; i++) {
            double x = (A[4 * i] - cth) / d;
            a[i] = x > 0.0 ? sqrt(x) : 0.0;
            if (a[i] > a[k]) k = i;
        }
        if (v[k] < 0.0) a[k] = -a[k];
        for (int i = 0; i < 3; i++) {
            if (i == k) continue;
            double sym = A[3 * i + k] + A[3 * k + i]; /* 2 (1 - cos) a_i a_k */
            a[i] = sym / (2.0 * d * a[k]);
        }
        double n = sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]);
        for (int i = 0; i < 3; i++) w[i] = th * a[i] / n;
    }
}

/* x = A^-1 b for a symmetric positive definite 6x6 A (Cholesky; A is overwritten) */
static void solve6(double *A, const double *b, double *x) {
    double L[36] = {0};
    for (int j = 0; j < 6; j++) {
        double s = A[6 * j + j];
        for (int k = 0; k < j; k++) s -= L[6 * j + k] * L[6 * j + k];
        double d = sqrt(s);
        L[6 * j + j] = d;
        for (int i = j + 1; i < 6; i++) {
            double t = A[6 * i + j];
            for (int k = 0; k < j; k++) t -= L[6 * i + k] * L[6 * j + k];
            L[6 * i + j] = t / d;
        }
    }
    double y[6];
    for (int i = 0; i < 6; i++) {
        double t = b[i];
        for (int k = 0; k < i; k++) t -= L[6 * i + k] * y[k];
        y[i] = t / L[6 * i + i];
    }
    for (int i = 5; i >= 0; i--) {
        double t = y[i];
        for (int k = i + 1; k < 6; k++) t -= L[6 * k + i] * x[k];
        x[i] = t / L[6 * i + i];
    }
}

/* solve_path(*, placement, tip, positions, rotations, q_start, lo, hi, mid, pull_gain, damping, max_iterations,
 *            max_step_rad, stop_position_m, stop_rotation_rad, give_up_position_m, give_up_rotation_rad,
 *            out_q, out_position_error_m, out_rotation_error_rad, out_iterations) -> None
 * n targets (positions (n, 3), rotations (n, 3, 3)); the out_ arrays are written, one row per target;
 * give_up_* < 0: never */
NATIVE_SIGNATURE(solve_path_sig, "solve_path", "placement", "tip", "positions", "rotations", "q_start", "lo", "hi",
                 "mid", "pull_gain", "damping", "max_iterations", "max_step_rad", "stop_position_m",
                 "stop_rotation_rad", "give_up_position_m", "give_up_rotation_rad", "out_q", "out_position_error_m",
                 "out_rotation_error_rad", "out_iterations");

static PyObject *py_solve_path(PyObject *self, PyObject *const *args, Py_ssize_t nargs, PyObject *kwnames) {
    enum { PLACEMENT, TIP, POSITIONS, ROTATIONS, Q_START, LO, HI, MID, PULL_GAIN, DAMPING, MAX_ITERATIONS,
           MAX_STEP, STOP_P, STOP_R, GIVE_P, GIVE_R, OUT_Q, OUT_EP, OUT_ER, OUT_IT, N_ARGS };
    PyObject *a[N_ARGS];
    if (!native_keywords(&solve_path_sig, args, nargs, kwnames, a)) return NULL;
    const native_signature *sig = &solve_path_sig;
    double damping, max_step, stop_p, stop_r, give_p, give_r;
    long long max_it;
    if (!(native_double(sig, "damping", a[DAMPING], &damping) &&
          native_long(sig, "max_iterations", a[MAX_ITERATIONS], 0, INT32_MAX, &max_it) &&
          native_double(sig, "max_step_rad", a[MAX_STEP], &max_step) &&
          native_double(sig, "stop_position_m", a[STOP_P], &stop_p) &&
          native_double(sig, "stop_rotation_rad", a[STOP_R], &stop_r) &&
          native_double(sig, "give_up_position_m", a[GIVE_P], &give_p) &&
          native_double(sig, "give_up_rotation_rad", a[GIVE_R], &give_r)))
        return NULL;
    Py_buffer b[13] = {{0}};
    PyObject *result = NULL;
    const int out = NATIVE_OUT;
    if (!(native_array(sig, "placement", a[PLACEMENT], &b[0], NATIVE_F64, 0, 2, (Py_ssize_t[]){NJ, 12}) &&
          native_array(sig, "tip", a[TIP], &b[1], NATIVE_F64, 0, 1, (Py_ssize_t[]){12}) &&
          native_array(sig, "positions", a[POSITIONS], &b[2], NATIVE_F64, 0, 2, (Py_ssize_t[]){NATIVE_ANY, 3})))
        goto done;
    Py_ssize_t n = b[2].shape[0];
    if (!(native_array(sig, "rotations", a[ROTATIONS], &b[3], NATIVE_F64, 0, 3, (Py_ssize_t[]){n, 3, 3}) &&
          native_array(sig, "q_start", a[Q_START], &b[4], NATIVE_F64, 0, 1, (Py_ssize_t[]){NJ}) &&
          native_array(sig, "lo", a[LO], &b[5], NATIVE_F64, 0, 1, (Py_ssize_t[]){NJ}) &&
          native_array(sig, "hi", a[HI], &b[6], NATIVE_F64, 0, 1, (Py_ssize_t[]){NJ}) &&
          native_array(sig, "mid", a[MID], &b[7], NATIVE_F64, 0, 1, (Py_ssize_t[]){NJ}) &&
          native_array(sig, "pull_gain", a[PULL_GAIN], &b[8], NATIVE_F64, 0, 1, (Py_ssize_t[]){NJ}) &&
          native_array(sig, "out_q", a[OUT_Q], &b[9], NATIVE_F64, out, 2, (Py_ssize_t[]){n, NJ}) &&
          native_array(sig, "out_position_error_m", a[OUT_EP], &b[10], NATIVE_F64, out, 1, (Py_ssize_t[]){n}) &&
          native_array(sig, "out_rotation_error_rad", a[OUT_ER], &b[11], NATIVE_F64, out, 1, (Py_ssize_t[]){n}) &&
          native_array(sig, "out_iterations", a[OUT_IT], &b[12], NATIVE_I64, out, 1, (Py_ssize_t[]){n})))
        goto done;
    {
        Chain ch = {b[0].buf, b[1].buf};
        const double *P = b[2].buf, *Rt = b[3].buf, *q0 = b[4].buf, *lo = b[5].buf, *hi = b[6].buf;
        const double *mid = b[7].buf, *gain = b[8].buf;
        double *oq = b[9].buf, *oep = b[10].buf, *oer = b[11].buf;
        int64_t *oit = b[12].buf;
        double lam2 = damping * damping;
        double q[NJ], R[9], p[3], J[6 * NJ], e[6];
        for (int j = 0; j < NJ; j++) q[j] = fmin(fmax(q0[j], lo[j]), hi[j]);
        tip_jacobian(&ch, q, R, p, J);
        for (Py_ssize_t i = 0; i < n; i++) {
            const double *pt = P + 3 * i, *rt = Rt + 9 * i;
            double freej[NJ];
            for (int j = 0; j < NJ; j++) freej[j] = 1.0;
            int it = 0;
            double ep, er;
            for (;;) {
                double E[9];
                for (int k = 0; k < 3; k++) e[k] = pt[k] - p[k];
                for (int r = 0; r < 3; r++) /* E = R_t R^T */
                    for (int c = 0; c < 3; c++)
                        E[3 * r + c] = rt[3 * r] * R[3 * c] + rt[3 * r + 1] * R[3 * c + 1] + rt[3 * r + 2] * R[3 * c + 2];
                log3(E, e + 3);
                ep = sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]);
                er = sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5]);
                if ((ep <= stop_p && er <= stop_r) || it >= max_it) break;
                double Jf[6 * NJ], pull[NJ], A[36], rhs[6], x[6], dq[NJ];
                for (int r = 0; r < 6; r++)
                    for (int j = 0; j < NJ; j++) Jf[r * NJ + j] = J[r * NJ + j] * freej[j];
                for (int j = 0; j < NJ; j++) {
                    double d = mid[j] - q[j];
                    pull[j] = freej[j] * (gain[j] * d * (d * d));
                }
                for (int r = 0; r < 6; r++) {
                    for (int c = 0; c <= r; c++) {
                        double s = 0.0;
                        for (int j = 0; j < NJ; j++) s += Jf[r * NJ + j] * Jf[c * NJ + j];
                        A[6 * r + c] = A[6 * c + r] = s;
                    }
                    A[6 * r + r] += lam2;
                    double s = 0.0;
                    for (int j = 0; j < NJ; j++) s += Jf[r * NJ + j] * pull[j];
                    rhs[r] = e[r] - s;
                }
                solve6(A, rhs, x);
                double step = 0.0;
                for (int j = 0; j < NJ; j++) {
                    double s = pull[j];
                    for (int r = 0; r < 6; r++) s += Jf[r * NJ + j] * x[r];
                    dq[j] = s;
                    if (fabs(s) > step) step = fabs(s);
                }
                if (step > max_step)
                    for (int j = 0; j < NJ; j++) dq[j] *= max_step / step;
                for (int j = 0; j < NJ; j++) {
                    double v = q[j] + dq[j];
                    if (v < lo[j] || v > hi[j]) {
                        freej[j] = 0.0;
                        v = fmin(fmax(v, lo[j]), hi[j]);
                    }
                    q[j] = v;
                }
                tip_jacobian(&ch, q, R, p, J);
                it++;
            }
            memcpy(oq + NJ * i, q, sizeof q);
            oep[i] = ep;
            oer[i] = er;
            oit[i] = it;
            if (give_p >= 0.0 && (ep > give_p || er > give_r)) {
                for (Py_ssize_t k = i + 1; k < n; k++) {
                    memcpy(oq + NJ * k, q, sizeof q);
                    oep[k] = oer[k] = INFINITY;
                    oit[k] = 0;
                }
                break;
            }
        }
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    native_release(b, 13);
    return result;
}

/* the largest x over lines (a_j, b_j) of one stage: min(best, x_in * a_j + b_j) */
static double lowest(double best, double x_in, const double *a, const double *b, int64_t from, int64_t to) {
    for (int64_t j = from; j < to; j++) {
        double v = x_in * a[j] + b[j];
        if (v < best) best = v;
    }
    return best;
}

/* sweep(*, x_max, back_a, back_b, back_ends, forward_a, forward_b, forward_ends, out_x) -> None: n grid points
 * (x_max (n,), n >= 2), n - 1 stages; stage k's lines are [ends[k-1], ends[k]) of its a and b (ends: (n - 1,)
 * int64) */
NATIVE_SIGNATURE(sweep_sig, "sweep", "x_max", "back_a", "back_b", "back_ends", "forward_a", "forward_b",
                 "forward_ends", "out_x");

static PyObject *py_sweep(PyObject *self, PyObject *const *args, Py_ssize_t nargs, PyObject *kwnames) {
    PyObject *a[8];
    if (!native_keywords(&sweep_sig, args, nargs, kwnames, a)) return NULL;
    const native_signature *sig = &sweep_sig;
    Py_buffer b[8] = {{0}};
    PyObject *result = NULL;
    const Py_ssize_t any[] = {NATIVE_ANY};
    if (!native_array(sig, "x_max", a[0], &b[0], NATIVE_F64, 0, 1, any)) goto done;
    Py_ssize_t n = b[0].shape[0];
    if (n < 2) {
        PyErr_Format(PyExc_ValueError, "sweep: x_max must have n >= 2 grid points, got %zd", n);
        goto done;
    }
    if (!(native_array(sig, "back_a", a[1], &b[1], NATIVE_F64, 0, 1, any) &&
          native_array(sig, "back_b", a[2], &b[2], NATIVE_F64, 0, 1, (Py_ssize_t[]){b[1].shape[0]}) &&
          native_array(sig, "back_ends", a[3], &b[3], NATIVE_I64, 0, 1, (Py_ssize_t[]){n - 1}) &&
          native_array(sig, "forward_a", a[4], &b[4], NATIVE_F64, 0, 1, any) &&
          native_array(sig, "forward_b", a[5], &b[5], NATIVE_F64, 0, 1, (Py_ssize_t[]){b[4].shape[0]}) &&
          native_array(sig, "forward_ends", a[6], &b[6], NATIVE_I64, 0, 1, (Py_ssize_t[]){n - 1}) &&
          native_array(sig, "out_x", a[7], &b[7], NATIVE_F64, NATIVE_OUT, 1, (Py_ssize_t[]){n})))
        goto done;
    {
        const double *xm = b[0].buf, *ba = b[1].buf, *bb = b[2].buf, *fa = b[4].buf, *fb = b[5].buf;
        const int64_t *be = b[3].buf, *fe = b[6].buf;
        Py_ssize_t nb = b[1].len / (Py_ssize_t)sizeof(double), nf = b[4].len / (Py_ssize_t)sizeof(double);
        for (Py_ssize_t k = 0; k < n - 1; k++) {
            int64_t lo_b = k ? be[k - 1] : 0, lo_f = k ? fe[k - 1] : 0;
            if (lo_b > be[k] || be[k] > nb || lo_f > fe[k] || fe[k] > nf) {
                PyErr_SetString(PyExc_ValueError,
                                "sweep: stage ends out of order or past their lines (back_ends, forward_ends)");
                goto done;
            }
        }
        double *x = b[7].buf; /* K first (the backward pass), then x over it */
        double k_next = 0.0;
        x[n - 1] = 0.0;
        for (Py_ssize_t k = n - 2; k >= 0; k--)
            x[k] = k_next = lowest(xm[k], k_next, ba, bb, k ? be[k - 1] : 0, be[k]);
        double xk = 0.0;
        x[0] = 0.0;
        for (Py_ssize_t k = 0; k < n - 1; k++) {
            double best = lowest(x[k + 1], xk, fa, fb, k ? fe[k - 1] : 0, fe[k]);
            x[k + 1] = xk = best > 0.0 ? best : 0.0;
        }
        x[n - 1] = 0.0;
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    native_release(b, 8);
    return result;
}

static PyMethodDef methods[] = {
    {"solve_path", (PyCFunction)(void (*)(void))py_solve_path, METH_FASTCALL | METH_KEYWORDS,
     "solve_path(*, placement, tip, positions, rotations, q_start, lo, hi, mid, pull_gain, damping, max_iterations, "
     "max_step_rad, stop_position_m, stop_rotation_rad, give_up_position_m, give_up_rotation_rad, out_q, "
     "out_position_error_m, out_rotation_error_rad, out_iterations): damped least squares IK along a path of tip "
     "poses (ik.py)."},
    {"sweep", (PyCFunction)(void (*)(void))py_sweep, METH_FASTCALL | METH_KEYWORDS,
     "sweep(*, x_max, back_a, back_b, back_ends, forward_a, forward_b, forward_ends, out_x): the time law's "
     "backward and forward sweeps (timing.py)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_native", NULL, -1, methods};

PyMODINIT_FUNC PyInit__native(void)
{
    PyObject *m = PyModule_Create(&module);
    if (m != NULL && native_add_source(m) < 0) Py_CLEAR(m);
    return m;
}
