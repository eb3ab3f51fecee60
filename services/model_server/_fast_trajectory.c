/* The model server's commonest query, one latent -> one trajectory, in one call from Python.
 * Called from services/model_server/fast_path.py, which documents the contract.
 *
 * Why C: inside a Zenoh callback on a small VM every Python-level operation runs cold, and the
 * Python path (decode the request, decode, distance, flags, build and encode the reply) is a few
 * hundred of them. Here the request bytes are parsed, the network is evaluated (the fused kernel,
 * `decode_grid` in curvvae/models/_fused_vae.c, through a function pointer), the Mahalanobis
 * distance and flags computed and the reply's msgpack bytes written, with no Python in between.
 *
 * Accept-only: `trajectory_one` answers a request only when it is sure the Python path would give
 * the same reply, and returns 0 ("take the Python path") for anything else, so every refusal still
 * gets the Python path's error message. It accepts a subset of what
 * curvvae_proto.messages._fast_trajectory_request accepts: the canonical msgpack map (the bytes
 * msgpack-python writes: shortest headers, no duplicate keys, nothing after the map), exactly one
 * latent of the model's size, ASCII strings. The arithmetic is written in the Python reference's
 * order and this file is compiled without -ffast-math or FMA contraction, so the reply is
 * bit-identical to the Python path's (the tests compare bytes).
 *
 * The reply's fixed parts (keys, model name, pose names, the four flag lists) are msgpack bytes
 * that Python packs once per model (`Pieces`); this file writes only the variable parts.
 *
 * Never calls back into Python, never keeps state between calls (safe on any number of threads);
 * allocates its working buffers (times, poses, the hidden layer) per call.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef void (*decode_fn)(int K, int n, int n_lat, int hidden, int out_dim, const float *wz_t, const float *wt,
                          const float *b1, const float *w2, const float *b2, const float *z, const float *t,
                          double *out, float *scratch, const double *metric);

typedef struct { const uint8_t *p; int64_t n; } Piece;

/* Mirrors fast_path._Context field for field. */
typedef struct {
    decode_fn decode;
    const float *wz_t, *wt, *b1, *w2, *b2;
    const double *metric;                     /* the de-normalisation, LatentModel._metric */
    const double *mean, *prec, *lo, *hi;      /* the latent statistics: (L), (L, L), (L), (L) */
    int32_t n_lat, hidden, out_dim;
    int32_t schema_version;                   /* the one request version read here */
    int32_t n_min, n_max, n_default;          /* n_waypoints */
    int32_t str_max;                          /* model and request_id: at most this many characters */
    double duration_max, duration_default;    /* duration_s in (0, duration_max] */
    Piece head;        /* map header, schema_version, model and its value, the key "t_s" */
    Piece poses_key;   /* "poses" */
    Piece names_flags; /* "pose_names", its list, the key "flags" */
    Piece dist_key;    /* "latent_mahalanobis" */
    Piece id_key;      /* "request_id" */
    Piece array_keys;  /* inside a typed array after its fixmap header: "dtype", "<f8", "shape" */
    Piece data_key;    /* "data" */
    Piece flags[4];    /* [[]] and the flag lists, indexed by the flag bits */
} Context;

/* ---- reading: canonical msgpack only (what msgpack-python's packb writes for these values) ---- */

typedef struct { const uint8_t *p, *end; int ok; } Reader;

static uint8_t rd_u8(Reader *r)
{
    if (r->p >= r->end) { r->ok = 0; return 0; }
    return *r->p++;
}

static uint64_t rd_be(Reader *r, int bytes)
{
    if (r->end - r->p < bytes) { r->ok = 0; return 0; }
    uint64_t v = 0;
    for (int i = 0; i < bytes; ++i) v = v << 8 | r->p[i];
    r->p += bytes;
    return v;
}

/* A non-negative integer in its shortest form; -1 for anything else. */
static int64_t rd_uint(Reader *r)
{
    const uint8_t b = rd_u8(r);
    uint64_t v;
    if (b <= 0x7f) return b;
    if (b == 0xcc) { v = rd_be(r, 1); return v >= 0x80 ? (int64_t)v : -1; }
    if (b == 0xcd) { v = rd_be(r, 2); return v > 0xff ? (int64_t)v : -1; }
    if (b == 0xce) { v = rd_be(r, 4); return v > 0xffff ? (int64_t)v : -1; }
    return -1; /* larger than any count read here, negative, or not an integer */
}

/* A str (head 0: fixstr / str8 / str16, shortest form) or a bin (bin8 / bin16 / bin32); its bytes. */
static const uint8_t *rd_raw(Reader *r, int bin, int64_t *len)
{
    const uint8_t b = rd_u8(r);
    int64_t n = -1;
    if (!bin && (b & 0xe0) == 0xa0) n = b & 0x1f;
    else if (b == (bin ? 0xc4 : 0xd9)) { n = (int64_t)rd_be(r, 1); if (!bin && n < 32) n = -1; }
    else if (b == (bin ? 0xc5 : 0xda)) { n = (int64_t)rd_be(r, 2); if (n < 256) n = -1; }
    else if (bin && b == 0xc6) { n = (int64_t)rd_be(r, 4); if (n < 65536) n = -1; }
    if (!r->ok || n < 0 || r->end - r->p < n) { r->ok = 0; return NULL; }
    const uint8_t *s = r->p;
    r->p += n;
    *len = n;
    return s;
}

static int is(const uint8_t *s, int64_t n, const char *word)
{
    return s && (int64_t)strlen(word) == n && memcmp(s, word, (size_t)n) == 0;
}

/* ASCII (so characters = bytes) and at most max characters; with `name`, also NAME_PATTERN. */
static int ascii_ok(const uint8_t *s, int64_t n, int max, int name)
{
    if (n > max) return 0;
    for (int64_t i = 0; i < n; ++i) {
        const uint8_t c = s[i];
        if (c > 0x7f) return 0;
        if (name && !((c >= 'A' && c <= 'Z') || (c >= 'a' && c <= 'z') || (c >= '0' && c <= '9') || c == '_'
                      || c == '.' || c == '-'))
            return 0;
    }
    return 1;
}

typedef struct {
    double z[64];
    int n;
    double duration;
    const uint8_t *id;
    int64_t id_len;
} Request;

/* The typed-array map {"dtype": "<f8", "shape": [1, L], "data": <8 L bytes>}, any key order. */
static int rd_latent(Reader *r, const Context *c, Request *q)
{
    if (rd_u8(r) != 0x83) return 0;
    int seen = 0;
    for (int e = 0; e < 3 && r->ok; ++e) {
        int64_t n, m;
        const uint8_t *k = rd_raw(r, 0, &n);
        if (is(k, n, "dtype") && !(seen & 1)) {
            seen |= 1;
            const uint8_t *dtype = rd_raw(r, 0, &m);
            if (!is(dtype, m, "<f8")) return 0;
        } else if (is(k, n, "shape") && !(seen & 2)) {
            seen |= 2;
            if (rd_u8(r) != 0x92 || rd_uint(r) != 1 || rd_uint(r) != c->n_lat) return 0;
        } else if (is(k, n, "data") && !(seen & 4)) {
            seen |= 4;
            const uint8_t *d = rd_raw(r, 1, &m);
            if (!d || m != 8 * (int64_t)c->n_lat) return 0;
            memcpy(q->z, d, (size_t)m); /* '<f8' on a little-endian machine (fast_path.py checks) */
        } else {
            return 0;
        }
    }
    return r->ok && seen == 7;
}

static int parse_request(const Context *c, const uint8_t *data, int64_t len, Request *q)
{
    Reader r = {data, data + len, 1};
    const uint8_t head = rd_u8(&r);
    if ((head & 0xf0) != 0x80) return 0; /* a fixmap: the request has at most 6 fields */
    q->n = c->n_default;
    q->duration = c->duration_default;
    q->id = NULL;
    q->id_len = 0;
    int seen = 0;
    for (int e = 0; e < (head & 0x0f) && r.ok; ++e) {
        int64_t n, m;
        const uint8_t *k = rd_raw(&r, 0, &n);
        int bit;
        if (is(k, n, "schema_version")) {
            bit = 1;
            if (rd_u8(&r) != c->schema_version || c->schema_version > 0x7f) return 0;
        } else if (is(k, n, "latents")) {
            bit = 2;
            if (!rd_latent(&r, c, q)) return 0;
        } else if (is(k, n, "model")) {
            bit = 4; /* the key names the model served; the field only has to be valid */
            const uint8_t *s = rd_raw(&r, 0, &m);
            if (!s || !ascii_ok(s, m, c->str_max, 1)) return 0;
        } else if (is(k, n, "n_waypoints")) {
            bit = 8;
            const int64_t v = rd_uint(&r);
            if (v < c->n_min || v > c->n_max) return 0;
            q->n = (int)v;
        } else if (is(k, n, "duration_s")) {
            bit = 16;
            if (rd_u8(&r) != 0xcb) return 0; /* a float64 (an int or float32 is not canonical) */
            const uint64_t bits = rd_be(&r, 8);
            memcpy(&q->duration, &bits, 8);
            if (!(q->duration > 0.0 && q->duration <= c->duration_max)) return 0; /* NaN fails */
        } else if (is(k, n, "request_id")) {
            bit = 32;
            q->id = rd_raw(&r, 0, &q->id_len);
            if (!q->id || !ascii_ok(q->id, q->id_len, c->str_max, 0)) return 0;
        } else {
            return 0;
        }
        if (seen & bit) return 0; /* a duplicate key: a dict would keep one, so it is not canonical */
        seen |= bit;
    }
    return r.ok && r.p == r.end && (seen & 3) == 3;
}

/* ---- writing: the shortest forms, as msgpack-python packs them ---- */

typedef struct { uint8_t *p; } Writer;

static void put(Writer *w, const void *s, int64_t n)
{
    if (n > 0) memcpy(w->p, s, (size_t)n);
    w->p += n;
}
static void put_piece(Writer *w, Piece piece) { put(w, piece.p, piece.n); }

static void put_be(Writer *w, uint64_t v, int bytes)
{
    for (int i = bytes - 1; i >= 0; --i) *w->p++ = (uint8_t)(v >> (8 * i));
}

static void put_uint(Writer *w, uint64_t v)
{
    if (v <= 0x7f) *w->p++ = (uint8_t)v;
    else if (v <= 0xff) { *w->p++ = 0xcc; put_be(w, v, 1); }
    else if (v <= 0xffff) { *w->p++ = 0xcd; put_be(w, v, 2); }
    else { *w->p++ = 0xce; put_be(w, v, 4); }
}

static void put_header(Writer *w, uint64_t n, uint8_t fix, uint8_t fix_max, uint8_t h8, uint8_t h16, uint8_t h32)
{
    if (fix && n <= fix_max) *w->p++ = (uint8_t)(fix | n);
    else if (h8 && n <= 0xff) { *w->p++ = h8; put_be(w, n, 1); }
    else if (n <= 0xffff) { *w->p++ = h16; put_be(w, n, 2); }
    else { *w->p++ = h32; put_be(w, n, 4); }
}

/* {"dtype": "<f8", "shape": [...], "data": <bytes>}: curvvae_proto's typed float64 array */
static void put_array(Writer *w, const Context *c, const int64_t *shape, int ndim, const double *v)
{
    int64_t count = 1;
    *w->p++ = 0x83;
    put_piece(w, c->array_keys);
    put_header(w, (uint64_t)ndim, 0x90, 15, 0, 0xdc, 0xdd);
    for (int i = 0; i < ndim; ++i) { put_uint(w, (uint64_t)shape[i]); count *= shape[i]; }
    put_piece(w, c->data_key);
    put_header(w, (uint64_t)(8 * count), 0, 0, 0xc4, 0xc5, 0xc6);
    put(w, v, 8 * count); /* '<f8' on a little-endian machine */
}

/* Bytes the reply takes at most beyond the pieces and the arrays' data: headers, shapes, the id. */
#define REPLY_SLACK 256

/* The reply to one request, in out[0 .. return value); 0: take the Python path instead.
 * ood: the model's distance limit. flags_out: bit 0 beyond it (latent_outside_training_distribution, or
 * latent_outside_prior_distribution for a model with prior statistics), bit 1 outside [lo, hi]
 * (latent_outside_training_range; lo/hi are infinite where there is no training range). */
int64_t trajectory_one(const Context *c, const uint8_t *data, int64_t len, double ood, uint8_t *out, int64_t cap,
                       int32_t *flags_out)
{
    Request q;
    const int L = c->n_lat, D = c->out_dim;
    if (L < 1 || L > 64 || !parse_request(c, data, len, &q)) return 0;
    for (int l = 0; l < L; ++l) /* a finite sum is what the Python path checks: |z| <= 1e300 ensures it */
        if (!(fabs(q.z[l]) <= 1e300)) return 0;
    const int n = q.n;
    int64_t need = c->head.n + c->poses_key.n + c->names_flags.n + c->dist_key.n + c->id_key.n
                   + 3 * (c->array_keys.n + c->data_key.n) + 8 * ((int64_t)n * (D + 1) + 1) + q.id_len + REPLY_SLACK;
    for (int f = 0; f < 4; ++f) need += c->flags[f].n;
    if (need > cap) return 0;

    /* np.linspace(0, stop, n), step by step: i * (stop / (n - 1)) + 0.0, the last one exactly stop
     * (numpy's special case for a step that underflows to 0 included) */
    double *t_s = malloc(sizeof(double) * (size_t)n);
    double *poses = malloc(sizeof(double) * (size_t)n * (size_t)D);
    float *buf = malloc(sizeof(float) * ((size_t)n + (size_t)c->hidden));
    int64_t written = 0;
    if (!t_s || !poses || !buf) goto done;
    float *t_unit = buf, *scratch = buf + n;
    const double div = (double)(n - 1), unit_step = 1.0 / div, step = q.duration / div;
    for (int i = 0; i < n; ++i) {
        t_unit[i] = (float)((double)i * unit_step + 0.0);
        t_s[i] = (step == 0.0 ? ((double)i / div) * q.duration : (double)i * step) + 0.0;
    }
    t_unit[n - 1] = 1.0f;
    t_s[n - 1] = q.duration;

    float z32[64];
    for (int l = 0; l < L; ++l) z32[l] = (float)q.z[l];
    c->decode(1, n, L, c->hidden, D, c->wz_t, c->wt, c->b1, c->w2, c->b2, z32, t_unit, poses, scratch, c->metric);
    for (int64_t i = 0; i < (int64_t)n * D; ++i) /* the Python path refuses non-finite poses: let it */
        if (!(fabs(poses[i]) <= 1e300)) goto done;

    /* Mahalanobis distance, in the order of ModelService._mahalanobis's one-latent loop */
    double d[64], qf = 0.0;
    for (int i = 0; i < L; ++i) d[i] = q.z[i] - c->mean[i];
    for (int i = 0; i < L; ++i) {
        double s = 0.0;
        for (int j = 0; j < L; ++j) s += c->prec[(size_t)i * L + j] * d[j];
        qf += d[i] * s;
    }
    if (!isfinite(qf)) goto done;
    const double dist = qf > 0.0 ? sqrt(qf) : 0.0;
    int outside = 0;
    for (int i = 0; i < L; ++i) outside |= q.z[i] < c->lo[i] || q.z[i] > c->hi[i];
    const int flags = (dist > ood) | outside << 1;

    Writer w = {out};
    const int64_t t_shape[1] = {n}, pose_shape[3] = {1, n, D}, dist_shape[1] = {1};
    put_piece(&w, c->head);
    put_array(&w, c, t_shape, 1, t_s);
    put_piece(&w, c->poses_key);
    put_array(&w, c, pose_shape, 3, poses);
    put_piece(&w, c->names_flags);
    put_piece(&w, c->flags[flags]);
    put_piece(&w, c->dist_key);
    put_array(&w, c, dist_shape, 1, &dist);
    put_piece(&w, c->id_key);
    put_header(&w, (uint64_t)q.id_len, 0xa0, 31, 0xd9, 0xda, 0xdb);
    put(&w, q.id, q.id_len);
    *flags_out = flags;
    written = w.p - out;
done:
    free(t_s);
    free(poses);
    free(buf);
    return written;
}
