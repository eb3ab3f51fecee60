/* curvvae.models._fused_vae — fused forward + backward of the CurvVAE training losses for
 * one-hidden-layer ReLU networks (the paper's architecture), the batch sampler, the whole training
 * step, and the trajectory decoder. Built when the project is installed (setup.py); the Python side
 * is curvvae/models/fused.py, and the module's functions are listed at the bottom of this file.
 *
 * Why C: on a small CPU the training step is memory-bound. The straightforward
 * implementation evaluates the decoder at z, z+h, z-h for 512 samples and
 * materialises several 1536 x 1000 activation tensors and their gradients.
 * Here each sample's hidden units are visited in two streaming passes
 * (forward, backward) with everything per unit kept in registers, so nothing
 * larger than the weights and their gradients is ever touched.
 *
 * The loops run over hidden units in SIMD chunks of VW floats (GCC/Clang
 * vector extensions, so no intrinsics and no ISA lock-in) with the small
 * dimensions (inputs, latents, outputs) innermost. Those are compile-time
 * constants in the instances for the paper's sizes, so they unroll into
 * registers; other sizes run the same code with runtime bounds. The hidden
 * width must be a multiple of VW.
 *
 * One source, several builds: setup.py compiles this file as the baseline module (the
 * architecture's default instruction set) and, on x86-64, again through _fused_vae_v3.c and
 * _fused_vae_v4.c with -march=x86-64-v3 / -v4, which define FUSED_VARIANT; fused.py imports the
 * best one the CPU runs (see its docstring).
 *
 * The kernels never allocate and never call back into Python; the trainer splits rows across its
 * own threads and gives each its own gradient accumulators. Every call keeps the GIL.
 *
 * Deterministic mode (a sampler made with deterministic=1, and its trainer) computes the same bits in
 * every build, on any number of threads: see "deterministic mode" below.
 */
#include "native.h"

#include <math.h>
#include <stddef.h>
#include <string.h>

#define MAX_D 64
#define VW 8
#define INLINE static inline __attribute__((always_inline))

typedef float vf __attribute__((vector_size(VW * sizeof(float))));
typedef int vi __attribute__((vector_size(VW * sizeof(int))));

INLINE vf vload(const float *p) { vf v; memcpy(&v, p, sizeof v); return v; }
INLINE void vstore(float *p, vf v) { memcpy(p, &v, sizeof v); }
INLINE vf vsplat(float x) { return (vf){0} + x; }
INLINE vf vmask(vf x, vi m) { return (vf)((vi)x & m); } /* x where m, else 0 */
INLINE vf vrelu(vf x) { return vmask(x, x > (vf){0}); }
INLINE float vsum(vf v) { float s = 0.f; for (int i = 0; i < VW; ++i) s += v[i]; return s; }

/* ---- deterministic mode -----------------------------------------------------------------------
 * A sampler and trainer in deterministic mode compute the same bits in every build of this file (baseline,
 * x86-64-v3, x86-64-v4, aarch64), whatever the CPU, and on any number of threads:
 *  - their code is compiled without multiply-add contraction (EXACT): an FMA rounds once where a multiply
 *    and an add round twice, and only some builds have FMA instructions. What is left are IEEE-754
 *    operations in the source's order (no -ffast-math, no reassociation), which every build computes alike;
 *  - they call nothing from libm but sqrt (correctly rounded) and frexp / ldexp (exact). glibc picks its
 *    exp, log and pow by CPU at run time, and those round differently now and then; det_exp, det_log and
 *    det_powi below are written in those operations alone;
 *  - they run in IEEE-754's default floating-point environment (round to nearest, subnormals kept),
 *    whatever the caller set: torch.set_flush_denormal, for one, sets flush-to-zero, which the worker
 *    threads inherit;
 *  - the trainer's sums over the batch run over DET_PARTS fixed parts of the rows, each summed in row order
 *    into its own accumulator, and the parts are then added in a fixed tree: the thread count decides which
 *    thread computes a part, never how a sum is rounded.
 * Contraction is turned off per function (GCC's optimize attribute), so the default mode keeps its FMAs;
 * the kernels inlined into an EXACT function are compiled with its options. Other compilers have no such
 * attribute, and their builds refuse deterministic mode (DETERMINISTIC_BUILD 0). */
#define DET_PARTS 16
#if defined(__GNUC__) && !defined(__clang__)
#define EXACT __attribute__((noinline, optimize("fp-contract=off")))
#define DETERMINISTIC_BUILD 1
#else
#define EXACT __attribute__((noinline))
#define DETERMINISTIC_BUILD 0
#endif

/* exp(x), from a Taylor polynomial on |r| <= ln2 / 2 (truncation below 2^-57) and an exact scaling by 2^k */
INLINE double det_exp(double x)
{
    static const double inv_fact[14] = {1.0, 1.0, 1.0 / 2, 1.0 / 6, 1.0 / 24, 1.0 / 120, 1.0 / 720, 1.0 / 5040,
                                        1.0 / 40320, 1.0 / 362880, 1.0 / 3628800, 1.0 / 39916800,
                                        1.0 / 479001600, 1.0 / 6227020800.0};
    if (!(x < 709.0)) return x > 0.0 ? HUGE_VAL : x; /* overflow; NaN stays NaN */
    if (x < -745.0) return 0.0;
    const double ln2_hi = 0x1.62e42feep-1, ln2_lo = 0x1.a39ef35793c76p-33; /* k * ln2_hi is exact */
    const double k = (x * 0x1.71547652b82fep0 + 0x1.8p52) - 0x1.8p52;     /* nearest integer to x / ln2 */
    const double r = (x - k * ln2_hi) - k * ln2_lo;
    double p = inv_fact[13];
    for (int i = 12; i >= 0; --i) p = p * r + inv_fact[i];
    return ldexp(p, (int)k);
}

INLINE float det_expf(float x) { return (float)det_exp((double)x); }

/* log(x) for finite x > 0: x = m 2^e with m in [sqrt(1/2), sqrt(2)), log m = 2 atanh(s), s = (m - 1) / (m + 1),
 * |s| <= 0.172, as its series to s^25 (truncation below 2^-60) */
INLINE double det_log(double x)
{
    static const double inv_odd[13] = {1.0, 1.0 / 3, 1.0 / 5, 1.0 / 7, 1.0 / 9, 1.0 / 11, 1.0 / 13, 1.0 / 15,
                                       1.0 / 17, 1.0 / 19, 1.0 / 21, 1.0 / 23, 1.0 / 25};
    int e;
    double m = frexp(x, &e); /* [0.5, 1) */
    if (m < 0x1.6a09e667f3bcdp-1) { m *= 2.0; e -= 1; }
    const double f = m - 1.0, s = f / (2.0 + f), s2 = s * s; /* m - 1 is exact (Sterbenz) */
    double p = inv_odd[12];
    for (int i = 11; i >= 0; --i) p = p * s2 + inv_odd[i];
    return (double)e * 0x1.62e42feep-1 + (2.0 * s * p + (double)e * 0x1.a39ef35793c76p-33);
}

/* b^n, n >= 0, by squaring: Adam's bias corrections */
INLINE double det_powi(double b, long n)
{
    double r = 1.0;
    for (; n > 0; n >>= 1, b *= b)
        if (n & 1) r *= b;
    return r;
}

/* The default floating-point environment for the calling thread, returning the one it replaces. */
#if defined(__x86_64__)
typedef unsigned fp_env;
INLINE fp_env fp_env_default(void)
{
    const unsigned old = __builtin_ia32_stmxcsr();
    __builtin_ia32_ldmxcsr(old & ~0xE040u); /* flush-to-zero (0x8000), rounding (0x6000), denormals-are-zero (0x40) */
    return old;
}
INLINE void fp_env_restore(fp_env old) { __builtin_ia32_ldmxcsr(old); }
#else
#include <fenv.h>
typedef fenv_t fp_env;
INLINE fp_env fp_env_default(void) { fenv_t old; fegetenv(&old); fesetenv(FE_DFL_ENV); return old; }
INLINE void fp_env_restore(fp_env old) { fesetenv(&old); }
#endif

/* ---- curvature ------------------------------------------------------------------------------
 *   g(u) = W2 relu(W1 u + b1) + b2,  u = (z, t)
 *   Dp = g(z+h) - g(z), Dm = g(z) - g(z-h)        (b2 cancels)
 *   c  = (Dp/np - Dm/nm) / np,  np = |Dp| + e, nm = |Dm| + e  (lengths detached)
 *   loss = coef * sum_m |c_m|^2; gradients only into W1, b1, W2 (the inputs are constants).
 */
INLINE double curv_impl(
    const int rows, const int n_in, const int n_lat, const int hidden, const int out_dim,
    const float *restrict w1t,   /* (n_in, hidden): decoder[0].weight^T; first n_lat rows are the latents */
    const float *restrict b1,    /* (hidden,) */
    const float *restrict w2,    /* (out_dim, hidden): decoder[2].weight */
    const float *restrict pts,   /* (rows, n_in): (z, t) points */
    const float *restrict steps, /* (rows, n_lat): h */
    const float coef, const float div_eps,
    float *restrict g_w1t, float *restrict g_b1, float *restrict g_w2,
    float *restrict scratch)     /* (4, hidden) */
{
    float *restrict a0 = scratch, *restrict hh = scratch + hidden;
    float *restrict dp = scratch + 2 * hidden, *restrict dm = scratch + 3 * hidden;
    double loss = 0.0;

    for (int m = 0; m < rows; ++m) {
        const float *u = pts + (size_t)m * n_in;
        const float *h = steps + (size_t)m * n_lat;

        /* forward: pre-activation at z, its change along h, and the two output differences */
        vf acc_p[MAX_D], acc_m[MAX_D];
        for (int d = 0; d < out_dim; ++d) acc_p[d] = acc_m[d] = (vf){0};
        for (int j = 0; j < hidden; j += VW) {
            vf a = vload(b1 + j), s = (vf){0};
            for (int k = 0; k < n_in; ++k) a += vload(w1t + (size_t)k * hidden + j) * u[k];
            for (int k = 0; k < n_lat; ++k) s += vload(w1t + (size_t)k * hidden + j) * h[k];
            const vf r0 = vrelu(a), p = vrelu(a + s) - r0, q = r0 - vrelu(a - s);
            vstore(a0 + j, a); vstore(hh + j, s); vstore(dp + j, p); vstore(dm + j, q);
            for (int d = 0; d < out_dim; ++d) {
                const vf w = vload(w2 + (size_t)d * hidden + j);
                acc_p[d] += w * p;
                acc_m[d] += w * q;
            }
        }
        float delta_p[MAX_D], delta_m[MAX_D];
        double sp = 0.0, sm = 0.0;
        for (int d = 0; d < out_dim; ++d) {
            delta_p[d] = vsum(acc_p[d]);
            delta_m[d] = vsum(acc_m[d]);
            sp += (double)delta_p[d] * delta_p[d];
            sm += (double)delta_m[d] * delta_m[d];
        }
        const float np_ = (float)sqrt(sp) + div_eps, nm_ = (float)sqrt(sm) + div_eps;

        /* loss and its gradient w.r.t. the two output differences */
        float gdp[MAX_D], gdm[MAX_D];
        for (int d = 0; d < out_dim; ++d) {
            const float c = (delta_p[d] / np_ - delta_m[d] / nm_) / np_;
            loss += (double)c * c;
            const float gc = 2.f * coef * c;
            gdp[d] = gc / (np_ * np_);
            gdm[d] = -gc / (nm_ * np_);
        }

        /* backward: through W2, the three ReLUs and W1 */
        for (int j = 0; j < hidden; j += VW) {
            const vf p = vload(dp + j), q = vload(dm + j);
            vf gp = (vf){0}, gm = (vf){0};
            for (int d = 0; d < out_dim; ++d) {
                const vf w = vload(w2 + (size_t)d * hidden + j);
                gp += w * gdp[d];
                gm += w * gdm[d];
                float *gw = g_w2 + (size_t)d * hidden + j;
                vstore(gw, vload(gw) + p * gdp[d] + q * gdm[d]);
            }
            const vf a = vload(a0 + j), s = vload(hh + j), zero = (vf){0};
            const vf g_plus = vmask(gp, a + s > zero);
            const vf g_minus = vmask(-gm, a - s > zero);
            const vf g_zero = vmask(gm - gp, a > zero);
            const vf g_u = g_plus + g_zero + g_minus; /* multiplies u = (z, t) */
            const vf g_h = g_plus - g_minus;          /* multiplies h */
            vstore(g_b1 + j, vload(g_b1 + j) + g_u);
            for (int k = 0; k < n_in; ++k) {
                float *gw = g_w1t + (size_t)k * hidden + j;
                vstore(gw, vload(gw) + g_u * u[k] + (k < n_lat ? g_h * h[k] : zero));
            }
        }
    }
    return loss * coef;
}

/* ---- reconstruction + KL --------------------------------------------------------------------
 *   (mu, logvar) = Wh relu(We xin + be) + bh,   z = mu + exp(logvar / 2) * eps,
 *   y = Wo relu(Wd (z, t_b) + bd) + bo,
 *   loss = (sum_rows |y - x_b|^2 + beta * KL) / batch.
 * Writes z for the curvature step, accumulates all gradients, returns the block's
 * summed squared error; *kl_sum gets its summed KL.
 */
INLINE double recon_impl(
    const int rows, const int batch, const int n_ein, const int n_lat, const int n_t,
    const int hidden, const int out_dim,
    const float *restrict we_t, const float *restrict be,   /* (n_ein, hidden), (hidden,) */
    const float *restrict wh, const float *restrict bh,     /* (2 n_lat, hidden), (2 n_lat,) */
    const float *restrict wd_t, const float *restrict bd,   /* (n_lat + n_t, hidden), (hidden,) */
    const float *restrict wo, const float *restrict bo,     /* (out_dim, hidden), (out_dim,) */
    const float *restrict xin,   /* (rows, n_ein): (x_a, t_a) */
    const float *restrict tb,    /* (rows, n_t) */
    const float *restrict xb,    /* (rows, out_dim) */
    const float *restrict eps,   /* (rows, n_lat) */
    const float beta,
    const int exact,             /* deterministic mode: det_expf, not libm's expf */
    float *restrict z_out,       /* (rows, n_lat) */
    float *restrict g_we_t, float *restrict g_be, float *restrict g_wh, float *restrict g_bh,
    float *restrict g_wd_t, float *restrict g_bd, float *restrict g_wo, float *restrict g_bo,
    float *restrict scratch,     /* (2, hidden) */
    double *restrict kl_sum)
{
    float *restrict ae = scratch, *restrict ad = scratch + hidden;
    const int n_din = n_lat + n_t, n_head = 2 * n_lat;
    const float inv_b = 1.f / (float)batch;
    const vf zero = (vf){0};
    double sse = 0.0, kl = 0.0;

    for (int m = 0; m < rows; ++m) {
        const float *u = xin + (size_t)m * n_ein;
        const float *e = eps + (size_t)m * n_lat;
        /* encoder forward */
        vf acc[MAX_D];
        for (int o = 0; o < n_head; ++o) acc[o] = zero;
        for (int j = 0; j < hidden; j += VW) {
            vf a = vload(be + j);
            for (int k = 0; k < n_ein; ++k) a += vload(we_t + (size_t)k * hidden + j) * u[k];
            vstore(ae + j, a);
            const vf r = vrelu(a);
            for (int o = 0; o < n_head; ++o) acc[o] += vload(wh + (size_t)o * hidden + j) * r;
        }
        float head[MAX_D], din[MAX_D], sd[MAX_D];
        for (int l = 0; l < n_lat; ++l) {
            const float mu = vsum(acc[l]) + bh[l], lv = vsum(acc[n_lat + l]) + bh[n_lat + l];
            head[l] = mu; head[n_lat + l] = lv;
            sd[l] = exact ? det_expf(0.5f * lv) : expf(0.5f * lv);
            din[l] = mu + sd[l] * e[l];
            z_out[(size_t)m * n_lat + l] = din[l];
            kl += 0.5 * ((double)mu * mu + (double)sd[l] * sd[l] - lv - 1.0);
        }
        for (int k = 0; k < n_t; ++k) din[n_lat + k] = tb[(size_t)m * n_t + k];
        /* decoder forward */
        for (int d = 0; d < out_dim; ++d) acc[d] = zero;
        for (int j = 0; j < hidden; j += VW) {
            vf a = vload(bd + j);
            for (int k = 0; k < n_din; ++k) a += vload(wd_t + (size_t)k * hidden + j) * din[k];
            vstore(ad + j, a);
            const vf r = vrelu(a);
            for (int d = 0; d < out_dim; ++d) acc[d] += vload(wo + (size_t)d * hidden + j) * r;
        }
        float gy[MAX_D];
        for (int d = 0; d < out_dim; ++d) {
            const float r = vsum(acc[d]) + bo[d] - xb[(size_t)m * out_dim + d];
            sse += (double)r * r;
            gy[d] = 2.f * r * inv_b;
            g_bo[d] += gy[d];
        }
        /* decoder backward; also dL/d(z, t_b) */
        for (int k = 0; k < n_din; ++k) acc[k] = zero;
        for (int j = 0; j < hidden; j += VW) {
            const vf a = vload(ad + j), r = vrelu(a);
            vf g = zero;
            for (int d = 0; d < out_dim; ++d) {
                g += vload(wo + (size_t)d * hidden + j) * gy[d];
                float *gw = g_wo + (size_t)d * hidden + j;
                vstore(gw, vload(gw) + r * gy[d]);
            }
            g = vmask(g, a > zero);
            vstore(g_bd + j, vload(g_bd + j) + g);
            for (int k = 0; k < n_din; ++k) {
                float *gw = g_wd_t + (size_t)k * hidden + j;
                vstore(gw, vload(gw) + g * din[k]);
                acc[k] += vload(wd_t + (size_t)k * hidden + j) * g;
            }
        }
        /* through the reparameterisation and the KL term */
        float ghead[MAX_D];
        for (int l = 0; l < n_lat; ++l) {
            const float gz = vsum(acc[l]), mu = head[l];
            ghead[l] = gz + beta * mu * inv_b;
            ghead[n_lat + l] = gz * e[l] * 0.5f * sd[l] + beta * 0.5f * (sd[l] * sd[l] - 1.f) * inv_b;
        }
        for (int o = 0; o < n_head; ++o) g_bh[o] += ghead[o];
        /* encoder backward */
        for (int j = 0; j < hidden; j += VW) {
            const vf a = vload(ae + j), r = vrelu(a);
            vf g = zero;
            for (int o = 0; o < n_head; ++o) {
                g += vload(wh + (size_t)o * hidden + j) * ghead[o];
                float *gw = g_wh + (size_t)o * hidden + j;
                vstore(gw, vload(gw) + r * ghead[o]);
            }
            g = vmask(g, a > zero);
            vstore(g_be + j, vload(g_be + j) + g);
            for (int k = 0; k < n_ein; ++k) {
                float *gw = g_we_t + (size_t)k * hidden + j;
                vstore(gw, vload(gw) + g * u[k]);
            }
        }
    }
    *kl_sum = kl;
    return sse;
}

/* ---- exported entry points: the paper's sizes get constant-folded instances ------------------ */

#define CURV_ARGS w1t, b1, w2, pts, steps, coef, div_eps, g_w1t, g_b1, g_w2, scratch

INLINE double curv_dispatch(int rows, int n_in, int n_lat, int hidden, int out_dim,
                  const float *w1t, const float *b1, const float *w2, const float *pts, const float *steps,
                  float coef, float div_eps, float *g_w1t, float *g_b1, float *g_w2, float *scratch)
{
    if (out_dim > MAX_D || n_in > MAX_D || hidden % VW) return NAN;
    if (n_in == 4 && n_lat == 3 && out_dim == 7) /* trajectory model */
        return curv_impl(rows, 4, 3, hidden, 7, CURV_ARGS);
    if (n_in == 3 && n_lat == 3 && out_dim == 7) /* pose model */
        return curv_impl(rows, 3, 3, hidden, 7, CURV_ARGS);
    return curv_impl(rows, n_in, n_lat, hidden, out_dim, CURV_ARGS);
}

#define CURV_PARAMS int rows, int n_in, int n_lat, int hidden, int out_dim, const float *w1t, const float *b1, \
    const float *w2, const float *pts, const float *steps, float coef, float div_eps, float *g_w1t, float *g_b1, \
    float *g_w2, float *scratch
#define CURV_CALL rows, n_in, n_lat, hidden, out_dim, CURV_ARGS

static double curv_fused(CURV_PARAMS) { return curv_dispatch(CURV_CALL); }
static EXACT double curv_exact(CURV_PARAMS) { return curv_dispatch(CURV_CALL); } /* deterministic mode */

#define RECON_ARGS we_t, be, wh, bh, wd_t, bd, wo, bo, xin, tb, xb, eps, beta, exact, z_out, \
    g_we_t, g_be, g_wh, g_bh, g_wd_t, g_bd, g_wo, g_bo, scratch, kl_sum

INLINE double recon_dispatch(int rows, int batch, int n_ein, int n_lat, int n_t, int hidden, int out_dim,
                   const float *we_t, const float *be, const float *wh, const float *bh,
                   const float *wd_t, const float *bd, const float *wo, const float *bo,
                   const float *xin, const float *tb, const float *xb, const float *eps, float beta, const int exact,
                   float *z_out, float *g_we_t, float *g_be, float *g_wh, float *g_bh,
                   float *g_wd_t, float *g_bd, float *g_wo, float *g_bo, float *scratch, double *kl_sum)
{
    if (out_dim > MAX_D || 2 * n_lat > MAX_D || n_lat + n_t > MAX_D || n_ein > MAX_D || hidden % VW) return NAN;
    if (n_ein == 8 && n_lat == 3 && n_t == 1 && out_dim == 7) /* trajectory model */
        return recon_impl(rows, batch, 8, 3, 1, hidden, 7, RECON_ARGS);
    if (n_ein == 7 && n_lat == 3 && n_t == 0 && out_dim == 7) /* pose model */
        return recon_impl(rows, batch, 7, 3, 0, hidden, 7, RECON_ARGS);
    return recon_impl(rows, batch, n_ein, n_lat, n_t, hidden, out_dim, RECON_ARGS);
}

#define RECON_PARAMS int rows, int batch, int n_ein, int n_lat, int n_t, int hidden, int out_dim, \
    const float *we_t, const float *be, const float *wh, const float *bh, const float *wd_t, const float *bd, \
    const float *wo, const float *bo, const float *xin, const float *tb, const float *xb, const float *eps, float beta, \
    float *z_out, float *g_we_t, float *g_be, float *g_wh, float *g_bh, float *g_wd_t, float *g_bd, float *g_wo, \
    float *g_bo, float *scratch, double *kl_sum
#define RECON_CALL(exact) rows, batch, n_ein, n_lat, n_t, hidden, out_dim, we_t, be, wh, bh, wd_t, bd, wo, bo, xin, \
    tb, xb, eps, beta, exact, z_out, g_we_t, g_be, g_wh, g_bh, g_wd_t, g_bd, g_wo, g_bo, scratch, kl_sum

static double recon_fused(RECON_PARAMS) { return recon_dispatch(RECON_CALL(0)); }
static EXACT double recon_exact(RECON_PARAMS) { return recon_dispatch(RECON_CALL(1)); } /* deterministic mode */

/* =============================================================================================
 * The whole training step in one call: sampling, both loss kernels, the gradient reduction and
 * the Adam update, with the rows split across a small pool of persistent worker threads.
 *
 * Why: at ~2 ms of kernel work per batch, Python-side dispatch (thread pool futures, a dozen
 * numpy/torch calls for sampling, summing and copying gradients, the optimizer) cost as much
 * again. Here Python makes one call per batch. All big buffers are allocated by the caller
 * (fused.py, as numpy arrays); C allocates only its two small control structs and the threads.
 * ============================================================================================= */
#include <pthread.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdlib.h>

#define MAX_THREADS 64
#define SPIN_ITERATIONS 200000 /* a worker spins this long for the next phase before sleeping */

#if defined(__x86_64__) || defined(__i386__)
#define CPU_RELAX() __builtin_ia32_pause()
#else
#define CPU_RELAX() ((void)0)
#endif

/* ---- random numbers: xoshiro256** seeded by splitmix64; polar-method normals ----------------- */

typedef struct { uint64_t s[4]; int has_spare; double spare; } Rng;

static uint64_t splitmix64(uint64_t *x)
{
    uint64_t z = (*x += 0x9e3779b97f4a7c15ULL);
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
    return z ^ (z >> 31);
}

static void rng_seed(Rng *r, uint64_t seed)
{
    for (int i = 0; i < 4; ++i) r->s[i] = splitmix64(&seed);
    r->has_spare = 0;
}

static inline uint64_t rotl(uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }

static inline uint64_t rng_next(Rng *r)
{
    uint64_t *s = r->s;
    const uint64_t out = rotl(s[1] * 5, 7) * 9, t = s[1] << 17;
    s[2] ^= s[0]; s[3] ^= s[1]; s[1] ^= s[2]; s[0] ^= s[3]; s[2] ^= t; s[3] = rotl(s[3], 45);
    return out;
}

static inline double rng_uniform(Rng *r) { return (double)(rng_next(r) >> 11) * 0x1.0p-53; } /* [0, 1) */

static inline int rng_below(Rng *r, int n) /* [0, n), Lemire's multiply; bias < n / 2^64 */
{
    return (int)(((unsigned __int128)rng_next(r) * (uint64_t)n) >> 64);
}

INLINE double rng_normal(Rng *r, const int exact) /* exact: det_log (deterministic mode) */
{
    if (r->has_spare) { r->has_spare = 0; return r->spare; }
    double u, v, q;
    do {
        u = 2.0 * rng_uniform(r) - 1.0;
        v = 2.0 * rng_uniform(r) - 1.0;
        q = u * u + v * v;
    } while (q >= 1.0 || q == 0.0);
    const double f = sqrt(-2.0 * (exact ? det_log(q) : log(q)) / q);
    r->spare = v * f; r->has_spare = 1;
    return u * f;
}

/* ---- the batch sampler (same draws as curvvae.train.BatchSampler, from its own generator) ------ */

typedef struct {
    const float *table;   /* (n_rows, dim + n_t): every sample, its time appended in the trajectory setting */
    const float *times;   /* (T,) trajectory setting */
    int n_rows, T, dim, n_t, batch, n_lat, m;
    float *xin, *xb, *tb, *eps, *points, *steps; /* (B, dim+n_t), (B, dim), (B, n_t), (B, L), (M, L+n_t), (M, L) */
    Rng rng;
    int exact; /* deterministic mode, for the sampler and the trainer that draws through it */
} Sampler;

static Sampler *sampler_new(const float *table, const float *times, int n_rows, int T, int dim, int n_t,
                     int batch, int n_lat, int m, float *xin, float *xb, float *tb, float *eps,
                     float *points, float *steps, uint64_t seed, int exact)
{
    if (n_lat + n_t > MAX_D || batch < 2 || m < 1 || n_rows < 1 || (n_t && n_rows % T)) return NULL;
    Sampler *s = calloc(1, sizeof *s);
    if (!s) return NULL;
    *s = (Sampler){table, times, n_rows, T, dim, n_t, batch, n_lat, m, xin, xb, tb, eps, points, steps, {{0}, 0, 0.0},
                   exact != 0};
    rng_seed(&s->rng, seed);
    return s;
}

static void sampler_free(Sampler *s) { free(s); }

/* Trajectory setting: a demonstration and two of its time indices a (encode) and b (decode);
 * pose setting: one pose, x_a = x_b. Then the reparameterisation noise. */
INLINE void sampler_batch_impl(Sampler *s, const int exact)
{
    const int width = s->dim + s->n_t;
    for (int i = 0; i < s->batch; ++i) {
        if (s->n_t == 0) {
            const float *row = s->table + (size_t)rng_below(&s->rng, s->n_rows) * width;
            memcpy(s->xin + (size_t)i * width, row, sizeof(float) * width);
            memcpy(s->xb + (size_t)i * s->dim, row, sizeof(float) * s->dim);
        } else {
            const int base = rng_below(&s->rng, s->n_rows / s->T) * s->T;
            const int a = rng_below(&s->rng, s->T), b = rng_below(&s->rng, s->T);
            memcpy(s->xin + (size_t)i * width, s->table + (size_t)(base + a) * width, sizeof(float) * width);
            memcpy(s->xb + (size_t)i * s->dim, s->table + (size_t)(base + b) * width, sizeof(float) * s->dim);
            s->tb[i] = s->times[b];
        }
    }
    for (int i = 0; i < s->batch * s->n_lat; ++i) s->eps[i] = (float)rng_normal(&s->rng, exact);
}

static EXACT void sampler_batch_exact(Sampler *s)
{
    const fp_env env = fp_env_default();
    sampler_batch_impl(s, 1);
    fp_env_restore(env);
}

static void sampler_batch(Sampler *s)
{
    if (s->exact) sampler_batch_exact(s);
    else sampler_batch_impl(s, 0);
}

/* Curvature points from a Gaussian fitted to the batch's noisy embeddings z (with their times,
 * as in the authors' code), and steps of length step * U(lo, hi) uniform on the sphere.
 * Returns 0, or -1 if the fitted covariance is not positive definite. */
INLINE int sampler_curvature_impl(Sampler *s, const float *z, double step, double lo, double hi, double cov_jitter,
                                  const int exact)
{
    const int K = s->n_lat + s->n_t, B = s->batch, width = s->dim + s->n_t;
    double mean[MAX_D] = {0}, cov[MAX_D * MAX_D] = {0}, chol[MAX_D * MAX_D] = {0}, e[MAX_D];
#define EMB(i, k) ((k) < s->n_lat ? (double)z[(size_t)(i) * s->n_lat + (k)] : (double)s->xin[(size_t)(i) * width + s->dim])
    for (int i = 0; i < B; ++i)
        for (int k = 0; k < K; ++k) mean[k] += EMB(i, k);
    for (int k = 0; k < K; ++k) mean[k] /= B;
    for (int i = 0; i < B; ++i) {
        for (int k = 0; k < K; ++k) e[k] = EMB(i, k) - mean[k];
        for (int k = 0; k < K; ++k)
            for (int l = 0; l <= k; ++l) cov[k * K + l] += e[k] * e[l];
    }
#undef EMB
    for (int k = 0; k < K; ++k) {
        for (int l = 0; l <= k; ++l) cov[k * K + l] /= (B - 1);
        cov[k * K + k] += cov_jitter;
    }
    for (int k = 0; k < K; ++k) { /* Cholesky, lower triangle */
        for (int l = 0; l <= k; ++l) {
            double acc = cov[k * K + l];
            for (int p = 0; p < l; ++p) acc -= chol[k * K + p] * chol[l * K + p];
            if (k == l) {
                if (!(acc > 0.0)) return -1;
                chol[k * K + k] = sqrt(acc);
            } else {
                chol[k * K + l] = acc / chol[l * K + l];
            }
        }
    }
    for (int j = 0; j < s->m; ++j) {
        double n[MAX_D];
        for (int k = 0; k < K; ++k) n[k] = rng_normal(&s->rng, exact);
        for (int k = 0; k < K; ++k) {
            double acc = mean[k];
            for (int l = 0; l <= k; ++l) acc += chol[k * K + l] * n[l];
            s->points[(size_t)j * K + k] = (float)acc;
        }
    }
    const double radius = step * (lo + (hi - lo) * rng_uniform(&s->rng));
    for (int j = 0; j < s->m; ++j) {
        double h[MAX_D], norm;
        do { /* an exact zero has no direction: draw again, as the authors do */
            norm = 0.0;
            for (int l = 0; l < s->n_lat; ++l) { h[l] = rng_normal(&s->rng, exact); norm += h[l] * h[l]; }
        } while (norm == 0.0);
        norm = sqrt(norm);
        for (int l = 0; l < s->n_lat; ++l) s->steps[(size_t)j * s->n_lat + l] = (float)(h[l] / norm * radius);
    }
    return 0;
}

static EXACT int sampler_curvature_exact(Sampler *s, const float *z, double step, double lo, double hi,
                                         double cov_jitter)
{
    const fp_env env = fp_env_default();
    const int rc = sampler_curvature_impl(s, z, step, lo, hi, cov_jitter, 1);
    fp_env_restore(env);
    return rc;
}

static int sampler_curvature(Sampler *s, const float *z, double step, double lo, double hi, double cov_jitter)
{
    return s->exact ? sampler_curvature_exact(s, z, step, lo, hi, cov_jitter)
                    : sampler_curvature_impl(s, z, step, lo, hi, cov_jitter, 0);
}

/* ---- the trainer ------------------------------------------------------------------------------ */

enum { JOB_RECON, JOB_CURV, JOB_APPLY, JOB_REDUCE, JOB_STOP };

/* Parameter order in the flat buffers (kernel layout: first-layer weights transposed):
 * we_t (n_ein, H), be (H), wh (2L, H), bh (2L), wd_t (L + n_t, H), bd (H), wo (D, H), bo (D). */
typedef struct {
    Sampler *s;
    int n_ein, n_lat, n_t, hidden, out_dim, threads;
    int exact;            /* deterministic mode (its sampler's) */
    int parts;            /* the batch's rows split in this many parts: the thread count, DET_PARTS when exact */
    long off[9], n_params;
    float *w, *m1, *m2;   /* weights and Adam moments, (n_params,) */
    float *acc;           /* (parts, n_params) gradient accumulators, zeroed after each reduction */
    float *scratch;       /* (threads, 4, hidden) */
    float *z;             /* (batch, n_lat) noisy embeddings of the current batch */
    float *grad_out;      /* JOB_REDUCE target, (n_params,) */
    float beta, gamma, div_eps, lr, adam_b1, adam_b2, adam_eps;
    long adam_t;
    double sse[MAX_THREADS], kl[MAX_THREADS], curv[MAX_THREADS]; /* per part */
    int job;
    atomic_uint generation;
    atomic_int done;
    pthread_mutex_t mu;
    pthread_cond_t cv;
    pthread_t workers[MAX_THREADS];
    struct WorkerArg { void *tr; int id; } args[MAX_THREADS];
    int n_workers;
} Trainer;


static inline float *P(Trainer *tr, float *base, int k) { return base + tr->off[k]; }

static void span(int n, int parts, int i, int *lo, int *hi)
{
    *lo = (int)((long)n * i / parts);
    *hi = (int)((long)n * (i + 1) / parts);
}

/* The sum of part i of every accumulator, which it zeroes: in part order, or (exact) in a fixed tree. */
INLINE float sum_parts(Trainer *tr, long i, const int exact)
{
    float *a = tr->acc + i;
    const long stride = tr->n_params;
    if (!exact) {
        float grad = 0.f;
        for (int p = 0; p < tr->parts; ++p, a += stride) { grad += *a; *a = 0.f; }
        return grad;
    }
    float v[DET_PARTS];
    for (int p = 0; p < DET_PARTS; ++p) { v[p] = a[p * stride]; a[p * stride] = 0.f; }
    for (int w = 1; w < DET_PARTS; w *= 2)
        for (int p = 0; p + w < DET_PARTS; p += 2 * w) v[p] += v[p + w];
    return v[0];
}

/* Thread `id`'s share of a job: the parts of the rows span(parts, threads, id), each into its own accumulator
 * (one part per thread unless exact); the parameters span(n_params, threads, id) for the reductions. */
INLINE void job_impl(Trainer *tr, int job, int id, const int exact)
{
    Sampler *s = tr->s;
    float *scr = tr->scratch + (size_t)id * 4 * tr->hidden;
    int lo, hi, first, last;
    span(tr->parts, tr->threads, id, &first, &last);
    switch (job) {
    case JOB_RECON:
        for (int part = first; part < last; ++part) {
            float *g = tr->acc + (size_t)part * tr->n_params;
            span(s->batch, tr->parts, part, &lo, &hi);
            tr->sse[part] = tr->kl[part] = 0.0;
            if (hi > lo)
                tr->sse[part] = (exact ? recon_exact : recon_fused)(
                    hi - lo, s->batch, tr->n_ein, tr->n_lat, tr->n_t, tr->hidden, tr->out_dim,
                    P(tr, tr->w, 0), P(tr, tr->w, 1), P(tr, tr->w, 2), P(tr, tr->w, 3),
                    P(tr, tr->w, 4), P(tr, tr->w, 5), P(tr, tr->w, 6), P(tr, tr->w, 7),
                    s->xin + (size_t)lo * tr->n_ein, s->tb + (size_t)lo * tr->n_t, s->xb + (size_t)lo * tr->out_dim,
                    s->eps + (size_t)lo * tr->n_lat, tr->beta, tr->z + (size_t)lo * tr->n_lat,
                    P(tr, g, 0), P(tr, g, 1), P(tr, g, 2), P(tr, g, 3), P(tr, g, 4), P(tr, g, 5), P(tr, g, 6),
                    P(tr, g, 7), scr, &tr->kl[part]);
        }
        break;
    case JOB_CURV:
        for (int part = first; part < last; ++part) {
            float *g = tr->acc + (size_t)part * tr->n_params;
            span(s->m, tr->parts, part, &lo, &hi);
            tr->curv[part] = 0.0;
            if (hi > lo)
                tr->curv[part] = (exact ? curv_exact : curv_fused)(
                    hi - lo, tr->n_lat + tr->n_t, tr->n_lat, tr->hidden, tr->out_dim,
                    P(tr, tr->w, 4), P(tr, tr->w, 5), P(tr, tr->w, 6),
                    s->points + (size_t)lo * (tr->n_lat + tr->n_t), s->steps + (size_t)lo * tr->n_lat,
                    tr->gamma / (float)s->m, tr->div_eps, P(tr, g, 4), P(tr, g, 5), P(tr, g, 6), scr);
        }
        break;
    case JOB_APPLY: { /* sum the parts' gradients and take an Adam step, on this thread's slice */
        span((int)tr->n_params, tr->threads, id, &lo, &hi);
        const float b1 = tr->adam_b1, b2 = tr->adam_b2;
        const double pow1 = exact ? det_powi(b1, tr->adam_t) : pow(b1, (double)tr->adam_t);
        const double pow2 = exact ? det_powi(b2, tr->adam_t) : pow(b2, (double)tr->adam_t);
        const float bias1 = (float)(1.0 - pow1);
        const float bias2_sqrt = (float)sqrt(1.0 - pow2);
        const float step_size = tr->lr / bias1;
        for (int i = lo; i < hi; ++i) {
            const float grad = sum_parts(tr, i, exact);
            /* torch.optim.Adam's update, in the same order of operations */
            tr->m1[i] += (grad - tr->m1[i]) * (1.f - b1);
            tr->m2[i] = tr->m2[i] * b2 + (1.f - b2) * grad * grad;
            const float denom = sqrtf(tr->m2[i]) / bias2_sqrt + tr->adam_eps;
            tr->w[i] -= step_size * tr->m1[i] / denom;
        }
        break;
    }
    case JOB_REDUCE:
        span((int)tr->n_params, tr->threads, id, &lo, &hi);
        for (int i = lo; i < hi; ++i) tr->grad_out[i] = sum_parts(tr, i, exact);
        break;
    }
}

static EXACT void run_job_exact(Trainer *tr, int job, int id)
{
    const fp_env env = fp_env_default();
    job_impl(tr, job, id, 1);
    fp_env_restore(env);
}

static void run_job(Trainer *tr, int job, int id)
{
    if (tr->exact) run_job_exact(tr, job, id);
    else job_impl(tr, job, id, 0);
}

static void *worker_main(void *p)
{
    struct WorkerArg *arg = p;
    Trainer *tr = arg->tr;
    unsigned seen = 0;
    for (;;) {
        long spins = 0;
        while (atomic_load(&tr->generation) == seen) {
            if (++spins < SPIN_ITERATIONS) { CPU_RELAX(); continue; }
            pthread_mutex_lock(&tr->mu); /* idle for a while: sleep until the next dispatch */
            while (atomic_load(&tr->generation) == seen) pthread_cond_wait(&tr->cv, &tr->mu);
            pthread_mutex_unlock(&tr->mu);
        }
        seen = atomic_load(&tr->generation);
        const int job = tr->job;
        if (job == JOB_STOP) return NULL;
        run_job(tr, job, arg->id);
        atomic_fetch_add(&tr->done, 1);
    }
}

static void dispatch(Trainer *tr, int job)
{
    tr->job = job;
    atomic_store(&tr->done, 0);
    pthread_mutex_lock(&tr->mu);
    atomic_fetch_add(&tr->generation, 1);
    pthread_cond_broadcast(&tr->cv);
    pthread_mutex_unlock(&tr->mu);
    if (job == JOB_STOP) return;
    run_job(tr, job, 0); /* the caller is thread 0 */
    while (atomic_load(&tr->done) < tr->n_workers) CPU_RELAX();
}

/* dims: n_ein, n_lat, n_t, hidden, out_dim, threads; hyper: beta, gamma, div_eps, lr, adam b1, b2, eps. */
static Trainer *trainer_new(Sampler *s, const int *dims, const float *hyper, float *w, float *m1, float *m2,
                     float *acc, float *scratch, float *z)
{
    const int n_ein = dims[0], n_lat = dims[1], n_t = dims[2], hidden = dims[3], out_dim = dims[4];
    int threads = dims[5];
    if (!s || threads < 1 || threads > MAX_THREADS || hidden % VW || out_dim > MAX_D || 2 * n_lat > MAX_D
        || n_ein > MAX_D || n_lat + n_t > MAX_D || s->n_lat != n_lat || s->n_t != n_t || s->dim != out_dim)
        return NULL;
    Trainer *tr = calloc(1, sizeof *tr);
    if (!tr) return NULL;
    tr->s = s;
    tr->n_ein = n_ein; tr->n_lat = n_lat; tr->n_t = n_t; tr->hidden = hidden; tr->out_dim = out_dim;
    if (s->exact && threads > DET_PARTS) threads = DET_PARTS; /* a part is the smallest share of the work */
    tr->threads = threads;
    tr->exact = s->exact;
    tr->parts = s->exact ? DET_PARTS : threads;
    const long sizes[8] = {(long)n_ein * hidden, hidden, 2L * n_lat * hidden, 2L * n_lat,
                           (long)(n_lat + n_t) * hidden, hidden, (long)out_dim * hidden, out_dim};
    tr->off[0] = 0;
    for (int k = 0; k < 8; ++k) tr->off[k + 1] = tr->off[k] + sizes[k];
    tr->n_params = tr->off[8];
    tr->w = w; tr->m1 = m1; tr->m2 = m2; tr->acc = acc; tr->scratch = scratch; tr->z = z;
    tr->beta = hyper[0]; tr->gamma = hyper[1]; tr->div_eps = hyper[2]; tr->lr = hyper[3];
    tr->adam_b1 = hyper[4]; tr->adam_b2 = hyper[5]; tr->adam_eps = hyper[6];
    pthread_mutex_init(&tr->mu, NULL);
    pthread_cond_init(&tr->cv, NULL);
    for (int i = 1; i < threads; ++i) {
        tr->args[i].tr = tr;
        tr->args[i].id = i;
        if (pthread_create(&tr->workers[i], NULL, worker_main, &tr->args[i]) != 0) break;
        tr->n_workers = i;
    }
    if (tr->n_workers != threads - 1) { /* could not start every worker: run with those that did */
        tr->threads = tr->n_workers + 1;
    }
    return tr;
}

static void trainer_free(Trainer *tr)
{
    if (!tr) return;
    dispatch(tr, JOB_STOP);
    for (int i = 1; i <= tr->n_workers; ++i) pthread_join(tr->workers[i], NULL);
    pthread_cond_destroy(&tr->cv);
    pthread_mutex_destroy(&tr->mu);
    free(tr);
}

static int trainer_threads(const Trainer *tr) { return tr->threads; }

/* Loss terms of the sampler's current batch into the accumulators; out: sse mean, kl mean. */
static void trainer_recon(Trainer *tr, double *out)
{
    dispatch(tr, JOB_RECON);
    double sse = 0.0, kl = 0.0;
    for (int p = 0; p < tr->parts; ++p) { sse += tr->sse[p]; kl += tr->kl[p]; }
    out[0] = sse / tr->s->batch;
    out[1] = kl / tr->s->batch;
}

/* gamma * curvature penalty at the sampler's current points, into the accumulators. */
static double trainer_curvature(Trainer *tr)
{
    dispatch(tr, JOB_CURV);
    double c = 0.0;
    for (int p = 0; p < tr->parts; ++p) c += tr->curv[p];
    return c;
}

/* The summed gradients (kernel layout) into out, accumulators zeroed; for tests and inspection. */
static void trainer_gradients(Trainer *tr, float *out)
{
    tr->grad_out = out;
    dispatch(tr, JOB_REDUCE);
    tr->grad_out = NULL;
}

/* One full training step. out: sse mean, kl mean, curvature penalty (without gamma).
 * Returns 0, or -1 when the curvature points could not be drawn (degenerate embeddings). */
static int trainer_step(Trainer *tr, const double *curv_sampling, double *out)
{
    sampler_batch(tr->s);
    trainer_recon(tr, out);
    out[2] = 0.0;
    if (tr->gamma > 0.f) {
        if (sampler_curvature(tr->s, tr->z, curv_sampling[0], curv_sampling[1], curv_sampling[2],
                              curv_sampling[3]) != 0)
            return -1;
        out[2] = trainer_curvature(tr) / tr->gamma;
    }
    tr->adam_t += 1;
    dispatch(tr, JOB_APPLY);
    return 0;
}

/* Undo the normalisation of one pose (x = y / scale + mean); a quaternion, if any, is renormalised
 * and put in the hemisphere of a reference quaternion (curvvae.model.LatentModel.to_metric). */
static void to_metric_row(double *x, int out_dim, const double *metric)
{
    const double *scale = metric, *mean = metric + out_dim, *ref = metric + 2 * out_dim + 1;
    const int q = (int)metric[2 * out_dim];
    for (int d = 0; d < out_dim; ++d) x[d] = x[d] / scale[d] + mean[d];
    if (q >= 0) {
        double norm = 0.0, dot = 0.0;
        for (int c = 0; c < 4; ++c) { norm += x[q + c] * x[q + c]; dot += x[q + c] * ref[c]; }
        norm = sqrt(norm);
        const double f = (norm > 0.0 ? 1.0 / norm : 1.0) * (dot < 0.0 ? -1.0 : 1.0);
        for (int c = 0; c < 4; ++c) x[q + c] *= f;
    }
}

/* ---- inference: every latent at every time (the model server's hot path) ---------------------
 *   y[k, i] = W2 relu(Wz z_k + wt t_i + b1) + b2,   z (K, L), t (n,) -> y (K, n, D)
 * The first layer's latent part is computed once per latent and its time part once per time;
 * each output row then costs one pass over the hidden units in registers. Single-threaded. */
/* B waypoints at a time: each weight vector loaded once serves B accumulators (load-bound otherwise) */
INLINE void decode_rows(const int B, const int hidden, const int out_dim,
                        const float *restrict wt, const float *restrict w2, const float *restrict b2,
                        const float *restrict scratch, const float *restrict t, double *restrict out,
                        const double *restrict metric)
{
    vf acc[4][MAX_D];
    for (int b = 0; b < B; ++b)
        for (int d = 0; d < out_dim; ++d) acc[b][d] = (vf){0};
    for (int j = 0; j < hidden; j += VW) {
        const vf s = vload(scratch + j), w = vload(wt + j);
        vf r[4];
        for (int b = 0; b < B; ++b) r[b] = vrelu(s + w * t[b]);
        for (int d = 0; d < out_dim; ++d) {
            const vf w2d = vload(w2 + (size_t)d * hidden + j);
            for (int b = 0; b < B; ++b) acc[b][d] += w2d * r[b];
        }
    }
    for (int b = 0; b < B; ++b) {
        double *y = out + (size_t)b * out_dim;
        for (int d = 0; d < out_dim; ++d) y[d] = (double)(vsum(acc[b][d]) + b2[d]);
        if (metric) to_metric_row(y, out_dim, metric);
    }
}

INLINE void decode_grid_impl(const int K, const int n, const int n_lat, const int hidden, const int out_dim,
                 const float *restrict wz_t,  /* (n_lat, hidden): decoder[0].weight[:, :L]^T */
                 const float *restrict wt,    /* (hidden,): decoder[0].weight[:, L] */
                 const float *restrict b1, const float *restrict w2, const float *restrict b2,
                 const double *restrict z,    /* (K, n_lat), rounded to float as it is read */
                 const float *restrict t, double *restrict out, /* (K, n, D) */
                 float *restrict scratch,     /* (hidden,) */
                 const double *restrict metric) /* NULL, or (2 D + 5): scale, mean, quaternion index, reference */
{
    /* 3 rows x 7 outputs = 21 accumulators: they and the operands fit the 32 vector registers of AVX-512VL */
    const int B = out_dim <= 8 ? 3 : 1;
    for (int k = 0; k < K; ++k) {
        for (int j = 0; j < hidden; j += VW) { /* latent part of the pre-activation */
            vf a = vload(b1 + j);
            for (int l = 0; l < n_lat; ++l) a += vload(wz_t + (size_t)l * hidden + j) * (float)z[(size_t)k * n_lat + l];
            vstore(scratch + j, a);
        }
        double *y = out + (size_t)k * n * out_dim;
        int i = 0;
        if (B == 3)
            for (; i + 3 <= n; i += 3) decode_rows(3, hidden, out_dim, wt, w2, b2, scratch, t + i, y + (size_t)i * out_dim, metric);
        for (; i < n; ++i) decode_rows(1, hidden, out_dim, wt, w2, b2, scratch, t + i, y + (size_t)i * out_dim, metric);
    }
}

static void decode_grid(int K, int n, int n_lat, int hidden, int out_dim,
                 const float *wz_t, const float *wt, const float *b1, const float *w2, const float *b2,
                 const double *z, const float *t, double *out, float *scratch, const double *metric)
{
    if (out_dim > MAX_D || hidden % VW) return;
    if (n_lat == 3 && out_dim == 7) /* the fork model: the output accumulators stay in registers */
        decode_grid_impl(K, n, 3, hidden, 7, wz_t, wt, b1, w2, b2, z, t, out, scratch, metric);
    else
        decode_grid_impl(K, n, n_lat, hidden, out_dim, wz_t, wt, b1, w2, b2, z, t, out, scratch, metric);
}

/* =============================================================================================
 * The Python module. Every array comes in through the buffer protocol and is checked here (type,
 * C order, element count) before a kernel sees it; a sampler, trainer or decoder keeps the views of
 * the arrays it points into (so they outlive it) and is handed to Python as a capsule, freed when
 * the capsule is (or at close). fused.py wraps these in its classes.
 * ============================================================================================= */

#ifndef FUSED_MODULE /* the baseline build; _fused_vae_v3.c / _fused_vae_v4.c define both first */
#define FUSED_MODULE _fused_vae
#define FUSED_VARIANT "baseline"
#endif
#define STR_(x) #x
#define STR(x) STR_(x)
#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
#define MODULE_NAME "curvvae.models." STR(FUSED_MODULE)
#define SAMPLER_CAPSULE MODULE_NAME ".Sampler"
#define TRAINER_CAPSULE MODULE_NAME ".Trainer"
#define DECODER_CAPSULE MODULE_NAME ".Decoder"

/* A view of `obj` as `count` C-ordered float32 ('f') or float64 ('d') numbers (count < 0: any). */
static int get_view(PyObject *obj, Py_buffer *v, char kind, Py_ssize_t count, int writable, const char *what)
{
    if (PyObject_GetBuffer(obj, v, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0)) < 0) {
        PyErr_Format(PyExc_TypeError, "%s must be a %sC-contiguous %s array", what, writable ? "writable " : "",
                     kind == 'f' ? "float32" : kind == 'B' ? "uint8" : "float64");
        return -1;
    }
    const char *f = v->format ? v->format : "B";
#if __BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__
    if (*f == '<') ++f;
#endif
    if (*f == '=' || *f == '@') ++f;
    const Py_ssize_t item = kind == 'f' ? 4 : kind == 'B' ? 1 : 8;
    if (f[0] != kind || f[1] != '\0' || v->itemsize != item) {
        PyErr_Format(PyExc_TypeError, "%s must be %s, got buffer format '%s'", what,
                     kind == 'f' ? "float32" : kind == 'B' ? "uint8" : "float64", v->format ? v->format : "B");
        PyBuffer_Release(v);
        return -1;
    }
    if (count >= 0 && v->len != count * item) {
        PyErr_Format(PyExc_ValueError, "%s has %zd numbers, expected %zd", what, v->len / item, count);
        PyBuffer_Release(v);
        return -1;
    }
    return 0;
}

/* an int argument (curvvae/native.h's native_long, within int's range) */
static int int_arg(const native_signature *sig, const char *name, PyObject *o, int *out)
{
    long long v;
    if (!native_long(sig, name, o, INT32_MIN, INT32_MAX, &v)) return 0;
    *out = (int)v;
    return 1;
}

/* a float argument rounded to float32, as the kernels take it */
static int float_arg(const native_signature *sig, const char *name, PyObject *o, float *out)
{
    double v;
    if (!native_double(sig, name, o, &v)) return 0;
    *out = (float)v;
    return 1;
}

static void release_views(Py_buffer *views, int n)
{
    for (int i = 0; i < n; ++i) PyBuffer_Release(&views[i]);
}

/* ---- sampler ---------------------------------------------------------------------------------- */

enum { SV_TABLE, SV_TIMES, SV_XIN, SV_XB, SV_TB, SV_EPS, SV_POINTS, SV_STEPS, SV_N };
typedef struct { Sampler *s; Py_buffer views[SV_N]; } SamplerBox;

static void sampler_box_free(SamplerBox *box)
{
    if (box->s) {
        sampler_free(box->s);
        box->s = NULL;
        release_views(box->views, SV_N);
    }
}

static void sampler_capsule_destructor(PyObject *cap)
{
    SamplerBox *box = PyCapsule_GetPointer(cap, SAMPLER_CAPSULE);
    if (box) { sampler_box_free(box); PyMem_Free(box); }
}

static Sampler *get_sampler(PyObject *cap)
{
    SamplerBox *box = PyCapsule_GetPointer(cap, SAMPLER_CAPSULE);
    if (!box) return NULL;
    if (!box->s) PyErr_SetString(PyExc_ValueError, "the sampler is closed");
    return box->s;
}

/* sampler_new(*, table, times, T, dim, n_t, batch, latent_dim, curv_samples, xin, xb, tb, eps, points, steps, seed,
 *             deterministic): deterministic mode for the sampler and any trainer that draws through it */
NATIVE_SIGNATURE(sampler_new_sig, "sampler_new", "table", "times", "T", "dim", "n_t", "batch", "latent_dim",
                 "curv_samples", "xin", "xb", "tb", "eps", "points", "steps", "seed", "deterministic");

static PyObject *py_sampler_new(PyObject *self, PyObject *const *args, Py_ssize_t nargs, PyObject *kwnames)
{
    const native_signature *sig = &sampler_new_sig;
    PyObject *a[16], *obj[SV_N];
    int T, dim, n_t, batch, n_lat, m, exact;
    unsigned long long seed;
    if (!native_keywords(&sampler_new_sig, args, nargs, kwnames, a) || !int_arg(sig, "T", a[2], &T)
        || !int_arg(sig, "dim", a[3], &dim) || !int_arg(sig, "n_t", a[4], &n_t) || !int_arg(sig, "batch", a[5], &batch)
        || !int_arg(sig, "latent_dim", a[6], &n_lat) || !int_arg(sig, "curv_samples", a[7], &m))
        return NULL;
    if (!PyLong_Check(a[14])) {
        PyErr_Format(PyExc_TypeError, "sampler_new: seed must be an int, got %s", Py_TYPE(a[14])->tp_name);
        return NULL;
    }
    seed = PyLong_AsUnsignedLongLongMask(a[14]); /* its low 64 bits */
    if ((exact = PyObject_IsTrue(a[15])) < 0) return NULL;
    obj[SV_TABLE] = a[0]; obj[SV_TIMES] = a[1];
    for (int i = SV_XIN; i < SV_N; ++i) obj[i] = a[8 + i - SV_XIN];
    if (exact && !DETERMINISTIC_BUILD) {
        PyErr_SetString(PyExc_ValueError, "sampler: deterministic mode needs the kernels built by GCC (this build "
                        "cannot turn off multiply-add contraction per function)");
        return NULL;
    }
    if (T < 1 || dim < 1 || n_t < 0 || n_t > 1 || batch < 2 || n_lat < 1 || m < 1 || n_lat + n_t > MAX_D) {
        PyErr_Format(PyExc_ValueError, "sampler: unsupported sizes (T %d, dim %d, n_t %d, batch %d, latent %d, "
                     "%d curvature samples; batch >= 2, latent + n_t <= %d)", T, dim, n_t, batch, n_lat, m, MAX_D);
        return NULL;
    }
    const int width = dim + n_t;
    const Py_ssize_t counts[SV_N] = {-1, T, (Py_ssize_t)batch * width, (Py_ssize_t)batch * dim, (Py_ssize_t)batch * n_t,
                                     (Py_ssize_t)batch * n_lat, (Py_ssize_t)m * (n_lat + n_t), (Py_ssize_t)m * n_lat};
    static const char *names[SV_N] = {"table", "times", "xin", "xb", "tb", "eps", "points", "steps"};
    SamplerBox *box = PyMem_Calloc(1, sizeof *box);
    if (!box) return PyErr_NoMemory();
    int got = 0;
    for (; got < SV_N; ++got)
        if (get_view(obj[got], &box->views[got], 'f', counts[got], got >= SV_XIN, names[got]) < 0) break;
    if (got < SV_N) { release_views(box->views, got); PyMem_Free(box); return NULL; }
    const Py_ssize_t cells = box->views[SV_TABLE].len / 4;
    const Py_ssize_t n_rows = cells / width;
    if (n_rows < 1 || n_rows * width != cells || n_rows > INT32_MAX || n_rows % T) {
        PyErr_Format(PyExc_ValueError, "table: %zd numbers are not whole rows of %d for %d times", cells, width, T);
        release_views(box->views, SV_N); PyMem_Free(box);
        return NULL;
    }
    float *buf[SV_N];
    for (int i = 0; i < SV_N; ++i) buf[i] = box->views[i].buf;
    /* the pose setting has T = 1: any number of rows */
    box->s = sampler_new(buf[SV_TABLE], buf[SV_TIMES], (int)n_rows, T, dim, n_t, batch, n_lat, m, buf[SV_XIN],
                         buf[SV_XB], buf[SV_TB], buf[SV_EPS], buf[SV_POINTS], buf[SV_STEPS], (uint64_t)seed, exact);
    if (!box->s) { release_views(box->views, SV_N); PyMem_Free(box); return PyErr_NoMemory(); }
    PyObject *cap = PyCapsule_New(box, SAMPLER_CAPSULE, sampler_capsule_destructor);
    if (!cap) { sampler_box_free(box); PyMem_Free(box); }
    return cap;
}

static PyObject *py_sampler_batch(PyObject *self, PyObject *cap)
{
    Sampler *s = get_sampler(cap);
    if (!s) return NULL;
    sampler_batch(s);
    Py_RETURN_NONE;
}

static PyObject *degenerate(void)
{
    PyErr_SetString(PyExc_FloatingPointError, "the batch's noisy embeddings have a degenerate covariance");
    return NULL;
}

/* sampler_curvature(*, sampler, z_noisy (batch, latent) float32, step, jitter_lo, jitter_hi, cov_jitter) */
NATIVE_SIGNATURE(sampler_curvature_sig, "sampler_curvature", "sampler", "z_noisy", "step", "jitter_lo", "jitter_hi",
                 "cov_jitter");

static PyObject *py_sampler_curvature(PyObject *self, PyObject *const *args, Py_ssize_t nargs, PyObject *kwnames)
{
    const native_signature *sig = &sampler_curvature_sig;
    PyObject *a[6];
    if (!native_keywords(&sampler_curvature_sig, args, nargs, kwnames, a)) return NULL;
    PyObject *cap = a[0], *zobj = a[1];
    double step, lo, hi, cov_jitter;
    if (!native_double(sig, "step", a[2], &step) || !native_double(sig, "jitter_lo", a[3], &lo)
        || !native_double(sig, "jitter_hi", a[4], &hi) || !native_double(sig, "cov_jitter", a[5], &cov_jitter))
        return NULL;
    Sampler *s = get_sampler(cap);
    if (!s) return NULL;
    Py_buffer z;
    if (get_view(zobj, &z, 'f', (Py_ssize_t)s->batch * s->n_lat, 0, "z_noisy") < 0) return NULL;
    const int rc = sampler_curvature(s, z.buf, step, lo, hi, cov_jitter);
    PyBuffer_Release(&z);
    if (rc != 0) return degenerate();
    Py_RETURN_NONE;
}

static PyObject *py_sampler_close(PyObject *self, PyObject *cap)
{
    SamplerBox *box = PyCapsule_GetPointer(cap, SAMPLER_CAPSULE);
    if (!box) return NULL;
    sampler_box_free(box);
    Py_RETURN_NONE;
}

/* ---- trainer ---------------------------------------------------------------------------------- */

enum { TV_W, TV_M1, TV_M2, TV_ACC, TV_SCRATCH, TV_Z, TV_N };
typedef struct { Trainer *tr; PyObject *sampler; Py_buffer views[TV_N]; } TrainerBox;

static void trainer_box_free(TrainerBox *box)
{
    if (box->tr) {
        trainer_free(box->tr);
        box->tr = NULL;
        release_views(box->views, TV_N);
        Py_CLEAR(box->sampler);
    }
}

static void trainer_capsule_destructor(PyObject *cap)
{
    TrainerBox *box = PyCapsule_GetPointer(cap, TRAINER_CAPSULE);
    if (box) { trainer_box_free(box); PyMem_Free(box); }
}

static Trainer *get_trainer(PyObject *cap)
{
    TrainerBox *box = PyCapsule_GetPointer(cap, TRAINER_CAPSULE);
    if (!box) return NULL;
    if (!box->tr) PyErr_SetString(PyExc_ValueError, "the trainer is closed");
    else if (!((SamplerBox *)PyCapsule_GetPointer(box->sampler, SAMPLER_CAPSULE))->s) {
        PyErr_SetString(PyExc_ValueError, "the trainer's sampler is closed");
        return NULL;
    }
    return box->tr;
}

/* trainer_new(*, sampler, inputs, latent_dim, time_dim, hidden, outputs, threads, beta, gamma, div_eps, lr, adam_b1,
 *             adam_b2, adam_eps, weights, m1, m2, accumulators, scratch, z)
 * w, m1, m2: (n_params,); acc: (threads, n_params), in deterministic mode (the sampler's) (DETERMINISTIC_PARTS,
 * n_params); scratch: (threads, 4, hidden); z: (batch, latent). */
NATIVE_SIGNATURE(trainer_new_sig, "trainer_new", "sampler", "inputs", "latent_dim", "time_dim", "hidden", "outputs",
                 "threads", "beta", "gamma", "div_eps", "lr", "adam_b1", "adam_b2", "adam_eps", "weights", "m1", "m2",
                 "accumulators", "scratch", "z");

static PyObject *py_trainer_new(PyObject *self, PyObject *const *args, Py_ssize_t nargs, PyObject *kwnames)
{
    const native_signature *sig = &trainer_new_sig;
    PyObject *a[20], *scap, *obj[TV_N];
    int dims[6];
    float hyper[7];
    if (!native_keywords(&trainer_new_sig, args, nargs, kwnames, a)) return NULL;
    scap = a[0];
    for (int i = 0; i < 6; ++i)
        if (!int_arg(sig, sig->names[1 + i], a[1 + i], &dims[i])) return NULL;
    for (int i = 0; i < 7; ++i)
        if (!float_arg(sig, sig->names[7 + i], a[7 + i], &hyper[i])) return NULL;
    for (int i = 0; i < TV_N; ++i) obj[i] = a[14 + i];
    Sampler *s = get_sampler(scap);
    if (!s) return NULL;
    const int n_ein = dims[0], n_lat = dims[1], n_t = dims[2], hidden = dims[3], out_dim = dims[4], threads = dims[5];
    if (threads < 1 || threads > MAX_THREADS || hidden < VW || hidden % VW || out_dim > MAX_D || 2 * n_lat > MAX_D
        || n_ein < 1 || n_ein > MAX_D || n_lat + n_t > MAX_D || s->n_lat != n_lat || s->n_t != n_t
        || s->dim != out_dim || n_ein != s->dim + s->n_t) {
        PyErr_Format(PyExc_ValueError, "fused trainer: model (inputs %d, latent %d, times %d, hidden %d, outputs %d) "
                     "and sampler (pose dim %d, latent %d, times %d) do not fit together, or %d threads is not "
                     "in 1..%d", n_ein, n_lat, n_t, hidden, out_dim, s->dim, s->n_lat, s->n_t, threads, MAX_THREADS);
        return NULL;
    }
    const Py_ssize_t n_params = (Py_ssize_t)(n_ein + 1) * hidden + 2L * n_lat * (hidden + 1)
                                + (Py_ssize_t)(n_lat + n_t + 1) * hidden + (Py_ssize_t)out_dim * (hidden + 1);
    const Py_ssize_t parts = s->exact ? DET_PARTS : threads;
    const Py_ssize_t counts[TV_N] = {n_params, n_params, n_params, parts * n_params, threads * 4L * hidden,
                                     (Py_ssize_t)s->batch * n_lat};
    static const char *names[TV_N] = {"weights", "m1", "m2", "accumulators", "scratch", "z"};
    TrainerBox *box = PyMem_Calloc(1, sizeof *box);
    if (!box) return PyErr_NoMemory();
    int got = 0;
    for (; got < TV_N; ++got)
        if (get_view(obj[got], &box->views[got], 'f', counts[got], 1, names[got]) < 0) break;
    if (got < TV_N) { release_views(box->views, got); PyMem_Free(box); return NULL; }
    float *buf[TV_N];
    for (int i = 0; i < TV_N; ++i) buf[i] = box->views[i].buf;
    box->tr = trainer_new(s, dims, hyper, buf[TV_W], buf[TV_M1], buf[TV_M2], buf[TV_ACC], buf[TV_SCRATCH], buf[TV_Z]);
    if (!box->tr) { release_views(box->views, TV_N); PyMem_Free(box); return PyErr_NoMemory(); }
    box->sampler = Py_NewRef(scap); /* the trainer draws through it: it lives as long */
    PyObject *cap = PyCapsule_New(box, TRAINER_CAPSULE, trainer_capsule_destructor);
    if (!cap) { trainer_box_free(box); PyMem_Free(box); }
    return cap;
}

static PyObject *py_trainer_threads(PyObject *self, PyObject *cap)
{
    Trainer *tr = get_trainer(cap);
    return tr ? PyLong_FromLong(trainer_threads(tr)) : NULL;
}

/* a (n,) float64 out-array argument */
static double *get_out(PyObject *obj, Py_buffer *v, Py_ssize_t n)
{
    return get_view(obj, v, 'd', n, 1, "out") < 0 ? NULL : v->buf;
}

/* trainer_recon(*, trainer, out (2,) float64): the current batch's mean squared error and mean KL */
NATIVE_SIGNATURE(trainer_recon_sig, "trainer_recon", "trainer", "out");

static PyObject *py_trainer_recon(PyObject *self, PyObject *const *args, Py_ssize_t nargs, PyObject *kwnames)
{
    PyObject *a[2];
    if (!native_keywords(&trainer_recon_sig, args, nargs, kwnames, a)) return NULL;
    PyObject *cap = a[0], *oobj = a[1];
    Trainer *tr = get_trainer(cap);
    Py_buffer o;
    double *out = tr ? get_out(oobj, &o, 2) : NULL;
    if (!out) return NULL;
    trainer_recon(tr, out);
    PyBuffer_Release(&o);
    Py_RETURN_NONE;
}

static PyObject *py_trainer_curvature(PyObject *self, PyObject *cap)
{
    Trainer *tr = get_trainer(cap);
    return tr ? PyFloat_FromDouble(trainer_curvature(tr)) : NULL;
}

/* trainer_gradients(*, trainer, out (n_params,) float32): the accumulated gradients, which are reset */
NATIVE_SIGNATURE(trainer_gradients_sig, "trainer_gradients", "trainer", "out");

static PyObject *py_trainer_gradients(PyObject *self, PyObject *const *args, Py_ssize_t nargs, PyObject *kwnames)
{
    PyObject *a[2];
    if (!native_keywords(&trainer_gradients_sig, args, nargs, kwnames, a)) return NULL;
    PyObject *cap = a[0], *oobj = a[1];
    Trainer *tr = get_trainer(cap);
    if (!tr) return NULL;
    Py_buffer o;
    if (get_view(oobj, &o, 'f', tr->n_params, 1, "out") < 0) return NULL;
    trainer_gradients(tr, o.buf);
    PyBuffer_Release(&o);
    Py_RETURN_NONE;
}

/* trainer_step(*, trainer, curv_sampling (4,) float64: step, jitter lo, hi, cov_jitter; out (3,) float64) */
NATIVE_SIGNATURE(trainer_step_sig, "trainer_step", "trainer", "curv_sampling", "out");

static PyObject *py_trainer_step(PyObject *self, PyObject *const *args, Py_ssize_t nargs, PyObject *kwnames)
{
    PyObject *a[3];
    if (!native_keywords(&trainer_step_sig, args, nargs, kwnames, a)) return NULL;
    PyObject *cap = a[0], *cobj = a[1], *oobj = a[2];
    Trainer *tr = get_trainer(cap);
    if (!tr) return NULL;
    Py_buffer c, o;
    if (get_view(cobj, &c, 'd', 4, 0, "curv_sampling") < 0) return NULL;
    if (get_view(oobj, &o, 'd', 3, 1, "out") < 0) { PyBuffer_Release(&c); return NULL; }
    const int rc = trainer_step(tr, c.buf, o.buf);
    PyBuffer_Release(&c);
    PyBuffer_Release(&o);
    if (rc != 0) return degenerate();
    Py_RETURN_NONE;
}

static PyObject *py_trainer_close(PyObject *self, PyObject *cap)
{
    TrainerBox *box = PyCapsule_GetPointer(cap, TRAINER_CAPSULE);
    if (!box) return NULL;
    trainer_box_free(box);
    Py_RETURN_NONE;
}

/* ---- decoder ---------------------------------------------------------------------------------- */

enum { DV_WZ_T, DV_WT, DV_B1, DV_W2, DV_B2, DV_N };
typedef struct { int n_lat, hidden, out_dim; float *scratch; Py_buffer views[DV_N]; } DecoderBox;

static void decoder_capsule_destructor(PyObject *cap)
{
    DecoderBox *box = PyCapsule_GetPointer(cap, DECODER_CAPSULE);
    if (box) { release_views(box->views, DV_N); PyMem_Free(box->scratch); PyMem_Free(box); }
}

/* decoder_new(*, latent_dim, hidden, out_dim, wz_t (L, H), wt (H,), b1 (H,), w2 (D, H), b2 (D,)) */
NATIVE_SIGNATURE(decoder_new_sig, "decoder_new", "latent_dim", "hidden", "out_dim", "wz_t", "wt", "b1", "w2", "b2");

static PyObject *py_decoder_new(PyObject *self, PyObject *const *args, Py_ssize_t nargs, PyObject *kwnames)
{
    const native_signature *sig = &decoder_new_sig;
    int L, H, D;
    PyObject *a[8], *obj[DV_N];
    if (!native_keywords(&decoder_new_sig, args, nargs, kwnames, a) || !int_arg(sig, "latent_dim", a[0], &L)
        || !int_arg(sig, "hidden", a[1], &H) || !int_arg(sig, "out_dim", a[2], &D))
        return NULL;
    for (int i = 0; i < DV_N; ++i) obj[i] = a[3 + i];
    if (L < 1 || H < VW || H % VW || D < 1 || D > MAX_D) {
        PyErr_Format(PyExc_ValueError, "decoder: latent %d, hidden %d, outputs %d: the hidden width must be a "
                     "positive multiple of %d and the outputs at most %d", L, H, D, VW, MAX_D);
        return NULL;
    }
    const Py_ssize_t counts[DV_N] = {(Py_ssize_t)L * H, H, H, (Py_ssize_t)D * H, D};
    static const char *names[DV_N] = {"wz_t", "wt", "b1", "w2", "b2"};
    DecoderBox *box = PyMem_Calloc(1, sizeof *box);
    if (!box) return PyErr_NoMemory();
    int got = 0;
    for (; got < DV_N; ++got)
        if (get_view(obj[got], &box->views[got], 'f', counts[got], 0, names[got]) < 0) break;
    if (got < DV_N) { release_views(box->views, got); PyMem_Free(box); return NULL; }
    box->n_lat = L; box->hidden = H; box->out_dim = D;
    box->scratch = PyMem_Malloc(sizeof(float) * H); /* one per decoder: a call keeps the GIL */
    PyObject *cap = box->scratch ? PyCapsule_New(box, DECODER_CAPSULE, decoder_capsule_destructor) : PyErr_NoMemory();
    if (!cap) { release_views(box->views, DV_N); PyMem_Free(box->scratch); PyMem_Free(box); }
    return cap;
}

/* decode(*, decoder, z (K, L) float64, t (n,) float32, out (K, n, D) float64, metric (2 D + 5) float64 | None)
 *   -> True when every number written to out is finite (False: the weights or latents made a NaN or inf).
 * The latents are rounded to float32 as they are read, as the kernels compute. */
NATIVE_SIGNATURE(decode_sig, "decode", "decoder", "z", "t", "out", "metric");

static PyObject *py_decode(PyObject *self, PyObject *const *kw_args, Py_ssize_t nargs, PyObject *kwnames)
{
    PyObject *args[5]; /* in the signature's order */
    if (!native_keywords(&decode_sig, kw_args, nargs, kwnames, args)) return NULL;
    DecoderBox *box = PyCapsule_GetPointer(args[0], DECODER_CAPSULE);
    if (!box) return NULL;
    const int L = box->n_lat, D = box->out_dim;
    Py_buffer z, t, o, m;
    if (get_view(args[1], &z, 'd', -1, 0, "z") < 0) return NULL;
    const Py_ssize_t K = z.len / 8 / L;
    if (K * L * 8 != z.len) {
        PyErr_Format(PyExc_ValueError, "z has %zd numbers, not whole latents of %d", z.len / 8, L);
        PyBuffer_Release(&z);
        return NULL;
    }
    if (get_view(args[2], &t, 'f', -1, 0, "t") < 0) { PyBuffer_Release(&z); return NULL; }
    const Py_ssize_t n = t.len / 4;
    if (K > INT32_MAX || n > INT32_MAX || get_view(args[3], &o, 'd', K * n * D, 1, "out") < 0) {
        if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "decode: too many latents or times");
        PyBuffer_Release(&z); PyBuffer_Release(&t);
        return NULL;
    }
    const double *metric = NULL;
    if (args[4] != Py_None) {
        if (get_view(args[4], &m, 'd', 2L * D + 5, 0, "metric") < 0) {
            PyBuffer_Release(&z); PyBuffer_Release(&t); PyBuffer_Release(&o);
            return NULL;
        }
        metric = m.buf;
    }
    decode_grid((int)K, (int)n, L, box->hidden, D, box->views[DV_WZ_T].buf, box->views[DV_WT].buf,
                box->views[DV_B1].buf, box->views[DV_W2].buf, box->views[DV_B2].buf, z.buf, t.buf, o.buf,
                box->scratch, metric);
    /* x - x is 0 for every finite x and NaN (which compares unequal to 0) for NaN and inf */
    const double *y = o.buf;
    int bad = 0;
    for (Py_ssize_t i = 0; i < K * n * D; ++i) bad |= (y[i] - y[i]) != 0.0;
    if (metric) PyBuffer_Release(&m);
    PyBuffer_Release(&z); PyBuffer_Release(&t); PyBuffer_Release(&o);
    return PyBool_FromLong(!bad);
}

/* to_metric(*, x, metric): undo the normalisation of every pose of x in place (to_metric_row on each row of
 * D numbers: float64, C-contiguous, writable; metric as GridDecoder.metric_params packs it, 2 D + 5 numbers).
 * The one de-normalisation of the project: LatentModel.to_metric and the decoder's own pass both run it. */
NATIVE_SIGNATURE(to_metric_sig, "to_metric", "x", "metric");

static PyObject *py_to_metric(PyObject *self, PyObject *const *kw_args, Py_ssize_t nargs, PyObject *kwnames)
{
    PyObject *args[2]; /* in the signature's order */
    if (!native_keywords(&to_metric_sig, kw_args, nargs, kwnames, args)) return NULL;
    Py_buffer x, m;
    if (get_view(args[1], &m, 'd', -1, 0, "metric") < 0) return NULL;
    const Py_ssize_t nm = m.len / 8;
    if (nm < 7 || (nm - 5) % 2 != 0 || (nm - 5) / 2 > MAX_D) {
        PyErr_Format(PyExc_ValueError, "metric has %zd numbers, expected 2 D + 5 with 1 <= D <= %d", nm, MAX_D);
        PyBuffer_Release(&m);
        return NULL;
    }
    const int D = (int)((nm - 5) / 2);
    const double *metric = m.buf;
    const double q = metric[2 * D];
    if (!(q == -1.0 || (q >= 0.0 && q + 4.0 <= D && q == (double)(int)q))) {
        PyErr_Format(PyExc_ValueError, "metric's quaternion index %g is neither -1 nor a start of 4 of %d numbers", q, D);
        PyBuffer_Release(&m);
        return NULL;
    }
    if (get_view(args[0], &x, 'd', -1, 1, "x") < 0) { PyBuffer_Release(&m); return NULL; }
    const Py_ssize_t n = x.len / 8;
    if (n % D != 0) {
        PyErr_Format(PyExc_ValueError, "x has %zd numbers, not whole poses of %d", n, D);
        PyBuffer_Release(&x); PyBuffer_Release(&m);
        return NULL;
    }
    double *row = x.buf;
    for (Py_ssize_t r = 0; r < n / D; ++r) to_metric_row(row + r * D, D, metric);
    PyBuffer_Release(&x); PyBuffer_Release(&m);
    Py_RETURN_NONE;
}

/* ---- where latents lie: the model server's out-of-distribution screen --------------------------- */

/* screen(*, z (K, L) float64, stats (L + L L + 2 L) float64: mean, precision (row-major), min, max; limit;
 *        dist (K) float64 out, flags (K) uint8 out) -> the number of latents with a flag.
 *   dist[k]  = sqrt(max(d' P d, 0)), d = z[k] - mean: the Mahalanobis distance
 *   flags[k] = SCREEN_FAR (dist > limit) | SCREEN_OUTSIDE (some z[k, l] < min[l] or > max[l]) */
enum { SCREEN_FAR = 1, SCREEN_OUTSIDE = 2 };

NATIVE_SIGNATURE(screen_sig, "screen", "z", "stats", "limit", "dist", "flags");

static PyObject *py_screen(PyObject *self, PyObject *const *kw_args, Py_ssize_t nargs, PyObject *kwnames)
{
    PyObject *args[5]; /* in the signature's order */
    double limit;
    if (!native_keywords(&screen_sig, kw_args, nargs, kwnames, args)
        || !native_double(&screen_sig, "limit", args[2], &limit))
        return NULL;
    Py_buffer st, z, dist, flags;
    if (get_view(args[1], &st, 'd', -1, 0, "stats") < 0) return NULL;
    const Py_ssize_t ns = st.len / 8;
    Py_ssize_t L = 0;
    while ((L + 1) * (L + 4) <= ns) ++L; /* L + L^2 + 2 L = L (L + 3) numbers */
    if (L * (L + 3) != ns || L < 1) {
        PyErr_Format(PyExc_ValueError, "stats has %zd numbers, expected L (L + 3) for L latents", ns);
        PyBuffer_Release(&st);
        return NULL;
    }
    if (get_view(args[0], &z, 'd', -1, 0, "z") < 0) { PyBuffer_Release(&st); return NULL; }
    const Py_ssize_t K = z.len / 8 / L;
    if (K * L * 8 != z.len) {
        PyErr_Format(PyExc_ValueError, "z has %zd numbers, not whole latents of %zd", z.len / 8, L);
        PyBuffer_Release(&z); PyBuffer_Release(&st);
        return NULL;
    }
    if (get_view(args[3], &dist, 'd', K, 1, "dist") < 0) { PyBuffer_Release(&z); PyBuffer_Release(&st); return NULL; }
    if (get_view(args[4], &flags, 'B', K, 1, "flags") < 0) {
        PyBuffer_Release(&dist); PyBuffer_Release(&z); PyBuffer_Release(&st);
        return NULL;
    }
    const double *mean = st.buf, *prec = mean + L, *lo = prec + L * L, *hi = lo + L, *zk = z.buf;
    double *out = dist.buf;
    unsigned char *fl = flags.buf;
    Py_ssize_t flagged = 0;
    for (Py_ssize_t k = 0; k < K; ++k, zk += L) {
        unsigned char f = 0;
        double q = 0.0;
        for (Py_ssize_t i = 0; i < L; ++i) {
            if (zk[i] < lo[i] || zk[i] > hi[i]) f |= SCREEN_OUTSIDE;
            double acc = 0.0;
            for (Py_ssize_t j = 0; j < L; ++j) acc += prec[i * L + j] * (zk[j] - mean[j]);
            q += (zk[i] - mean[i]) * acc;
        }
        out[k] = sqrt(q > 0.0 ? q : 0.0);
        if (out[k] > limit) f |= SCREEN_FAR;
        fl[k] = f;
        flagged += f != 0;
    }
    PyBuffer_Release(&flags); PyBuffer_Release(&dist); PyBuffer_Release(&z); PyBuffer_Release(&st);
    return PyLong_FromSsize_t(flagged);
}

/* ---- which builds this CPU runs ---------------------------------------------------------------- */

/* cpu_runs(level): whether this CPU (and OS) runs code built with -march=level ("x86-64-v3", "x86-64-v4") */
static PyObject *py_cpu_runs(PyObject *self, PyObject *arg)
{
    const char *level = PyUnicode_AsUTF8(arg);
    if (!level) return NULL;
    int v3 = strcmp(level, "x86-64-v3") == 0, v4 = strcmp(level, "x86-64-v4") == 0;
    if (!v3 && !v4) {
        PyErr_Format(PyExc_ValueError, "unknown instruction-set level %R (x86-64-v3 or x86-64-v4)", arg);
        return NULL;
    }
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && __GNUC__ >= 12
    __builtin_cpu_init(); /* GCC 12 knows the levels exactly (every feature, and the OS's register state) */
    return PyBool_FromLong(v3 ? __builtin_cpu_supports("x86-64-v3") : __builtin_cpu_supports("x86-64-v4"));
#elif defined(__x86_64__)
    __builtin_cpu_init(); /* the features the kernels' instructions come from */
    const int has_v3 = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")
                       && __builtin_cpu_supports("bmi") && __builtin_cpu_supports("bmi2");
    return PyBool_FromLong(has_v3 && (v3 || (__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl")
                                            && __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx512dq")
                                            && __builtin_cpu_supports("avx512cd"))));
#else
    (void)v3;
    Py_RETURN_FALSE;
#endif
}

static PyMethodDef methods[] = {
    {"sampler_new", (PyCFunction)(void (*)(void))py_sampler_new, METH_FASTCALL | METH_KEYWORDS, "A seeded batch sampler writing into the given float32 arrays."},
    {"sampler_batch", py_sampler_batch, METH_O, "Draw a batch of pairs and the reparameterisation noise."},
    {"sampler_curvature", (PyCFunction)(void (*)(void))py_sampler_curvature, METH_FASTCALL | METH_KEYWORDS, "Draw the curvature points and steps."},
    {"sampler_close", py_sampler_close, METH_O, "Free the sampler now."},
    {"trainer_new", (PyCFunction)(void (*)(void))py_trainer_new, METH_FASTCALL | METH_KEYWORDS, "A fused trainer over the given weights, Adam state and sampler."},
    {"trainer_threads", py_trainer_threads, METH_O, "Threads the trainer runs on."},
    {"trainer_recon", (PyCFunction)(void (*)(void))py_trainer_recon, METH_FASTCALL | METH_KEYWORDS, "Reconstruction and KL terms of the current batch."},
    {"trainer_curvature", py_trainer_curvature, METH_O, "gamma * curvature at the current points."},
    {"trainer_gradients", (PyCFunction)(void (*)(void))py_trainer_gradients, METH_FASTCALL | METH_KEYWORDS, "The accumulated gradients (reset)."},
    {"trainer_step", (PyCFunction)(void (*)(void))py_trainer_step, METH_FASTCALL | METH_KEYWORDS, "One whole training step."},
    {"trainer_close", py_trainer_close, METH_O, "Stop the trainer's threads and free it now."},
    {"decoder_new", (PyCFunction)(void (*)(void))py_decoder_new, METH_FASTCALL | METH_KEYWORDS, "A trajectory decoder over the given weights."},
    {"decode", (PyCFunction)(void (*)(void))py_decode, METH_FASTCALL | METH_KEYWORDS, "Every latent at every time."},
    {"to_metric", (PyCFunction)(void (*)(void))py_to_metric, METH_FASTCALL | METH_KEYWORDS, "Undo the normalisation of poses, in place."},
    {"screen", (PyCFunction)(void (*)(void))py_screen, METH_FASTCALL | METH_KEYWORDS, "Mahalanobis distances and range flags of latents."},
    {"cpu_runs", py_cpu_runs, METH_O, "Whether this CPU runs code built for an x86-64 level."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, MODULE_NAME, NULL, -1, methods};

PyMODINIT_FUNC CAT(PyInit_, FUSED_MODULE)(void)
{
    PyObject *m = PyModule_Create(&module);
    if (!m) return NULL;
    if (PyModule_AddIntConstant(m, "VECTOR_WIDTH", VW) < 0 || PyModule_AddIntConstant(m, "MAX_DIM", MAX_D) < 0
        || PyModule_AddIntConstant(m, "MAX_THREADS", MAX_THREADS) < 0
        || PyModule_AddIntConstant(m, "DETERMINISTIC_PARTS", DET_PARTS) < 0
        || PyModule_AddIntConstant(m, "DETERMINISTIC_BUILD", DETERMINISTIC_BUILD) < 0
        || PyModule_AddStringConstant(m, "VARIANT", FUSED_VARIANT) < 0 || native_add_source(m) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
