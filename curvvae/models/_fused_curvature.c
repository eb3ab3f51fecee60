/* Fused forward + backward of the CurvVAE training losses for one-hidden-layer
 * ReLU networks (the paper's architecture). Called from curvvae/models/fused.py.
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
 * constants in the instances for the paper's sizes at the bottom, so they
 * unroll into registers; other sizes run the same code with runtime bounds.
 * The hidden width must be a multiple of VW (fused.py checks).
 *
 * Never allocates and never calls back into Python; the caller splits rows
 * across threads and gives each call its own gradient accumulators.
 */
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

int fused_vector_width(void) { return VW; }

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
            sd[l] = expf(0.5f * lv);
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

double curv_fused(int rows, int n_in, int n_lat, int hidden, int out_dim,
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

#define RECON_ARGS we_t, be, wh, bh, wd_t, bd, wo, bo, xin, tb, xb, eps, beta, z_out, \
    g_we_t, g_be, g_wh, g_bh, g_wd_t, g_bd, g_wo, g_bo, scratch, kl_sum

double recon_fused(int rows, int batch, int n_ein, int n_lat, int n_t, int hidden, int out_dim,
                   const float *we_t, const float *be, const float *wh, const float *bh,
                   const float *wd_t, const float *bd, const float *wo, const float *bo,
                   const float *xin, const float *tb, const float *xb, const float *eps, float beta,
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
