/* The controller's steady tick in C: what runs 500 times a second when nothing changes.
 *
 * Why: on a small (virtual) CPU the tick's cost is not arithmetic, it is the
 * number of Python and numpy operations, and each of them runs several times
 * slower after the loop thread slept between ticks (caches and predictors go
 * cold). The numpy version of the tick is ~60 small array operations; this file
 * does the same arithmetic in four calls. The Python modules (interpolation.py,
 * pid.py, safety.py, core.py) remain the reference and the general path:
 * every transition (a new trajectory, arrival, a fault, a hold request, the
 * first state) runs there, and the tests hold this file to the same numbers.
 *
 *   ctl_decode_state   RobotState bytes -> the controller's q and dq (when its seq is new), stamp, seq;
 *                      only the canonical encoding that curvvae_proto writes, every field checked as
 *                      its decoder checks it; anything else returns -1 and the generic decoder
 *                      decides (and words the error)
 *   ctl_reference      the reference at t (the paper's segment from the measured angles, re-basing
 *                      the PID's hand-over), the state check, the path tolerance, e = q_ref - q and
 *                      Pinocchio's configuration vector; returns non-zero *before changing anything*
 *                      when the tick needs a transition, so Python can run the general tick instead
 *   ctl_effort         the PID scaled by M(q) plus g(q) (read from Pinocchio's data), anti-windup,
 *                      clipping, saturation counts
 *   ctl_encode_effort  RobotEffort's canonical bytes (identical to RobotEffort.encode)
 *
 * Operations are written in the order of the numpy code with no contraction
 * into FMAs (-ffp-contract=off), so results match it to the last bit except
 * where numpy's own kernels (matmul, cos/sin) round differently.
 * No allocation, no locks, no system calls.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

#define NJ 7

/* follower scalars (interpolation.py: WaypointFollower._s) */
enum { F_T0, F_T_START, F_T_GOAL, F_INDEX, F_ARRIVED, F_REBASED, F_N };

/* Field order and types must match fasttick._Ctl. */
typedef struct {
    /* controller (core.py) */
    double *q, *dq, *q_ref, *dq_ref, *err, *tau, *tau_ff;
    int64_t *sat_ticks;
    /* follower (interpolation.py) */
    double *fs, *jump, *q_start, *q_goal, *slope;
    const double *traj_q, *traj_t; /* the trajectory being followed: (n, 7) and (n,), or NULL */
    int64_t traj_n;
    /* PID (pid.py) */
    const double *kp, *ki, *kd, *ilim, *elim;
    double vff, handover_s, ff_filter_s;
    double *integral, *handover, *dq_ff, *u, *raw;
    uint8_t *saturated;
    /* state check (safety.py) and path tolerance */
    const double *lo, *hi;
    double vfault, path_tol;
    /* Pinocchio: configuration vector and where its data keeps g(q) and M(q) */
    double *qp;
    int64_t n_cont, n_rev;
    int64_t cont_j[NJ], cos_k[NJ], sin_k[NJ], rev_j[NJ], rev_k[NJ];
    const double *g, *M; /* M: 7x7, symmetric */
} ctl_t;

enum { OK = 0, BAIL_STATE = 1, BAIL_ARRIVED = 2, BAIL_PATH = 3 };

int ctl_abi(void) { return (int)sizeof(ctl_t); }

/* -- the tick ------------------------------------------------------------------------------ */

int ctl_reference(ctl_t *c, double t, int tracking, double *progress)
{
    int j;
    /* the state check first: it reads only the measured state (StateCheck.check; NaN bails too) */
    for (j = 0; j < NJ; j++)
        if (!(c->q[j] >= c->lo[j] && c->q[j] <= c->hi[j]) || !(fabs(c->dq[j]) <= c->vfault)) return BAIL_STATE;

    /* WaypointFollower.sample, into locals until nothing can bail */
    double *fs = c->fs;
    int rebased = 0;
    int64_t index = (int64_t)fs[F_INDEX];
    double t_start = fs[F_T_START], t_goal = fs[F_T_GOAL];
    double q_start[NJ], q_goal[NJ], slope[NJ], jump[NJ], q_ref[NJ], dq_ref[NJ];
    memcpy(q_start, c->q_start, sizeof q_start);
    memcpy(q_goal, c->q_goal, sizeof q_goal);
    memcpy(slope, c->slope, sizeof slope);
    int arrived = fs[F_ARRIVED] != 0.0;
    if (c->traj_q != NULL && !arrived && t >= t_goal) {
        int64_t n = c->traj_n, i = index + 1;
        double rel = t - fs[F_T0];
        while (i < n && c->traj_t[i] <= rel) i++;
        if (i >= n) return BAIL_ARRIVED; /* holding at the end is a transition */
        for (j = 0; j < NJ; j++) jump[j] = c->q[j] - q_goal[j];
        index = i;
        memcpy(q_start, c->q, sizeof q_start);
        memcpy(q_goal, c->traj_q + NJ * i, sizeof q_goal);
        t_start = t;
        t_goal = fs[F_T0] + c->traj_t[i];
        double span = t_goal - t;
        if (span > 1e-9) {
            for (j = 0; j < NJ; j++) slope[j] = (q_goal[j] - q_start[j]) / span;
        } else {
            memcpy(q_start, q_goal, sizeof q_start);
            memset(slope, 0, sizeof slope);
        }
        rebased = 1;
    }
    if (arrived || c->traj_q == NULL) {
        memcpy(q_ref, q_goal, sizeof q_ref);
        memset(dq_ref, 0, sizeof dq_ref);
    } else {
        double dt = t - t_start;
        for (j = 0; j < NJ; j++) {
            double d = slope[j] * dt;
            q_ref[j] = q_start[j] + d;
        }
        memcpy(dq_ref, slope, sizeof dq_ref);
    }
    /* the path tolerance (Controller.tick), on the new reference */
    if (tracking && c->path_tol > 0.0) {
        double emax = 0.0;
        for (j = 0; j < NJ; j++) {
            double e = fabs(q_ref[j] - c->q[j]);
            if (e > emax) emax = e;
        }
        if (emax > c->path_tol) return BAIL_PATH;
    }

    /* commit */
    fs[F_REBASED] = rebased;
    if (rebased) {
        fs[F_INDEX] = (double)index;
        fs[F_T_START] = t_start;
        fs[F_T_GOAL] = t_goal;
        memcpy(c->jump, jump, sizeof jump);
        memcpy(c->q_start, q_start, sizeof q_start);
        memcpy(c->q_goal, q_goal, sizeof q_goal);
        memcpy(c->slope, slope, sizeof slope);
        if (c->handover_s != 0.0) /* JointPid.rebase */
            for (j = 0; j < NJ; j++) c->handover[j] = c->handover[j] - c->kp[j] * jump[j];
    }
    memcpy(c->q_ref, q_ref, sizeof q_ref);
    memcpy(c->dq_ref, dq_ref, sizeof dq_ref);
    if (tracking && c->traj_q != NULL) {
        double p = (t - fs[F_T0]) / c->traj_t[c->traj_n - 1];
        *progress = p < 0.0 ? 0.0 : (p > 1.0 ? 1.0 : p);
    }
    for (j = 0; j < NJ; j++) c->err[j] = c->q_ref[j] - c->q[j];
    for (int64_t k = 0; k < c->n_cont; k++) {
        double a = c->q[c->cont_j[k]];
        c->qp[c->cos_k[k]] = cos(a);
        c->qp[c->sin_k[k]] = sin(a);
    }
    for (int64_t k = 0; k < c->n_rev; k++) c->qp[c->rev_k[k]] = c->q[c->rev_j[k]];
    return OK;
}

static void pid_output(ctl_t *c)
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
        for (j = 0; j < NJ; j++) s += c->M[i + NJ * j] * c->u[j];
        c->raw[i] = s + c->g[i];
    }
}

/* JointPid.update + the controller's bookkeeping; returns 1 when every effort is finite */
int ctl_effort(ctl_t *c, double dt)
{
    int j;
    double prev_i[NJ];
    if (c->ff_filter_s > 0.0) {
        double k = -expm1(-dt / c->ff_filter_s);
        for (j = 0; j < NJ; j++) {
            double a = c->dq_ref[j] - c->dq_ff[j];
            a *= k;
            c->dq_ff[j] += a;
        }
    } else {
        memcpy(c->dq_ff, c->dq_ref, sizeof prev_i);
    }
    memcpy(prev_i, c->integral, sizeof prev_i);
    for (j = 0; j < NJ; j++) {
        double a = c->ki[j] * c->err[j];
        a *= dt;
        double v = c->integral[j] + a, l = c->ilim[j];
        c->integral[j] = v < -l ? -l : (v > l ? l : v);
    }
    pid_output(c);
    int any = 0;
    for (j = 0; j < NJ; j++) {
        int hi = c->raw[j] > c->elim[j] && c->err[j] > 0.0;
        int lo = c->raw[j] < -c->elim[j] && c->err[j] < 0.0;
        if (hi || lo) {
            c->integral[j] = prev_i[j];
            any = 1;
        }
    }
    if (any) pid_output(c);
    double sum = 0.0;
    for (j = 0; j < NJ; j++) {
        double r = c->raw[j], l = c->elim[j];
        double v = r < -l ? -l : (r > l ? l : r);
        c->tau[j] = v;
        c->saturated[j] = v != r;
        c->sat_ticks[j] += v != r;
        c->tau_ff[j] = c->g[j];
        sum += v;
    }
    if (c->handover_s > 0.0) {
        double k = exp(-dt / c->handover_s);
        for (j = 0; j < NJ; j++) c->handover[j] *= k;
    }
    return isfinite(sum) ? 1 : 0;
}

/* -- the wire ------------------------------------------------------------------------------ */

static void put_f64(uint8_t *p, double v)
{
    uint64_t u;
    memcpy(&u, &v, 8);
    for (int k = 7; k >= 0; k--) { p[k] = (uint8_t)u; u >>= 8; }
}

static double get_f64(const uint8_t *p)
{
    uint64_t u = 0;
    for (int k = 0; k < 8; k++) u = (u << 8) | p[k];
    double v;
    memcpy(&v, &u, 8);
    return v;
}

/* msgpack's smallest encoding of an unsigned integer, as msgpack-python writes it */
static int put_uint(uint8_t *p, uint64_t v)
{
    if (v < 128) { p[0] = (uint8_t)v; return 1; }
    int n, tag;
    if (v <= 0xff) { n = 1; tag = 0xcc; }
    else if (v <= 0xffff) { n = 2; tag = 0xcd; }
    else if (v <= 0xffffffffu) { n = 4; tag = 0xce; }
    else { n = 8; tag = 0xcf; }
    p[0] = (uint8_t)tag;
    for (int k = n; k >= 1; k--) { p[k] = (uint8_t)v; v >>= 8; }
    return n + 1;
}

static int put_key(uint8_t *p, const char *s)
{
    int n = (int)strlen(s);
    p[0] = (uint8_t)(0xa0 | n);
    memcpy(p + 1, s, (size_t)n);
    return n + 1;
}

#define EFFORT_MAX_BYTES 128

int ctl_encode_effort(const double *tau, double stamp_s, uint64_t seq, uint8_t *out)
{
    uint8_t *p = out;
    *p++ = 0x84;
    p += put_key(p, "schema_version");
    *p++ = 0x01;
    p += put_key(p, "tau_nm");
    *p++ = 0x90 | NJ;
    for (int j = 0; j < NJ; j++) { *p++ = 0xcb; put_f64(p, tau[j]); p += 8; }
    p += put_key(p, "stamp_s");
    *p++ = 0xcb; put_f64(p, stamp_s); p += 8;
    p += put_key(p, "seq");
    p += put_uint(p, seq);
    return (int)(p - out);
}

typedef struct { const uint8_t *p, *end; } rd_t;

static int expect(rd_t *r, const uint8_t *bytes, size_t n)
{
    if ((size_t)(r->end - r->p) < n || memcmp(r->p, bytes, n) != 0) return 0;
    r->p += n;
    return 1;
}

static int key(rd_t *r, const char *s)
{
    uint8_t buf[32];
    int n = put_key(buf, s);
    return expect(r, buf, (size_t)n);
}

/* a fixarray of n float64 (0xcb), all finite */
static int floats(rd_t *r, int n, double *out)
{
    if (r->end - r->p < 1 + 9 * n || r->p[0] != (0x90 | n)) return 0;
    r->p++;
    for (int k = 0; k < n; k++) {
        if (r->p[0] != 0xcb) return 0;
        double v = get_f64(r->p + 1);
        if (!isfinite(v)) return 0;
        out[k] = v;
        r->p += 9;
    }
    return 1;
}

/* msgpack uint in its smallest encoding (a longer one is valid msgpack, but not ours: generic path) */
static int uint_canonical(rd_t *r, uint64_t *out)
{
    if (r->p >= r->end) return 0;
    uint8_t tag = r->p[0];
    if (tag < 0x80) { *out = tag; r->p++; return 1; }
    int n = tag == 0xcc ? 1 : tag == 0xcd ? 2 : tag == 0xce ? 4 : tag == 0xcf ? 8 : 0;
    if (n == 0 || r->end - r->p < 1 + n) return 0;
    uint64_t v = 0;
    for (int k = 1; k <= n; k++) v = (v << 8) | r->p[k];
    uint64_t min = n == 1 ? 0x80 : n == 2 ? 0x100 : n == 4 ? 0x10000 : 0x100000000ull;
    if (v < min) return 0;
    r->p += 1 + n;
    *out = v;
    return 1;
}

/* Where ctl_decode_state puts a state (field order must match fasttick._Rd). */
typedef struct {
    double *q, *dq;     /* the controller's measured state, written only for a new seq */
    double stamp_s;
    uint64_t seq, last_seq;
    int64_t have_last;  /* last_seq is valid */
} rd_t_out;

int ctl_rd_abi(void) { return (int)sizeof(rd_t_out); }

/* RobotState (curvvae_proto.messages): 0 = a new state (seq differs from last_seq: q and dq written,
 * last_seq = seq), 1 = the state already taken (same seq: nothing written), -1 = not decoded here, ask
 * the generic decoder (nothing written). stamp_s and seq are set for 0 and 1.
 * Accepted: exactly the bytes RobotState.encode writes (keys in order, float64 arrays, finite values,
 * stamp >= 0, a unit quaternion with margin, at most 15 printable-ASCII contact names of 1..31 bytes). */
int ctl_decode_state(const uint8_t *buf, int64_t len, rd_t_out *out)
{
    static const uint8_t head[] = {0x89};
    rd_t r = {buf, buf + len};
    double tmp_q[NJ], tmp_dq[NJ], other[NJ], stamp;
    uint64_t s;
    if (!expect(&r, head, 1) || !key(&r, "schema_version") || r.p >= r.end || *r.p++ != 0x01) return -1;
    if (!key(&r, "q_rad") || !floats(&r, NJ, tmp_q)) return -1;
    if (!key(&r, "dq_rad_s") || !floats(&r, NJ, tmp_dq)) return -1;
    if (!key(&r, "tau_nm") || !floats(&r, NJ, other)) return -1;
    if (!key(&r, "tip_position_m") || !floats(&r, 3, other)) return -1;
    if (!key(&r, "tip_quat_wxyz") || !floats(&r, 4, other)) return -1;
    double nn = other[0] * other[0] + other[1] * other[1] + other[2] * other[2] + other[3] * other[3];
    if (!(fabs(sqrt(nn) - 1.0) <= 0.9e-6)) return -1; /* the decoder's tolerance is 1e-6: a margin for rounding */
    if (!key(&r, "contacts") || r.p >= r.end || (r.p[0] & 0xf0) != 0x90) return -1;
    int nc = *r.p++ & 0x0f;
    for (int k = 0; k < nc; k++) {
        if (r.p >= r.end || (r.p[0] & 0xe0) != 0xa0) return -1;
        int n = r.p[0] & 0x1f;
        if (n < 1 || r.end - r.p < 1 + n) return -1;
        for (int b = 1; b <= n; b++)
            if (r.p[b] < 0x20 || r.p[b] > 0x7e) return -1;
        r.p += 1 + n;
    }
    if (!key(&r, "stamp_s") || r.end - r.p < 9 || r.p[0] != 0xcb) return -1;
    stamp = get_f64(r.p + 1);
    if (!isfinite(stamp) || !(stamp >= 0.0)) return -1;
    r.p += 9;
    if (!key(&r, "seq") || !uint_canonical(&r, &s) || r.p != r.end) return -1;
    out->stamp_s = stamp;
    out->seq = s;
    if (out->have_last && s == out->last_seq) return 1;
    memcpy(out->q, tmp_q, sizeof tmp_q);
    memcpy(out->dq, tmp_dq, sizeof tmp_dq);
    out->last_seq = s;
    out->have_last = 1;
    return 0;
}
