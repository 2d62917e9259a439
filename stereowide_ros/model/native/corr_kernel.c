/* Fused learned-correlation scores (docs/design.md, "Learned correlation"), compiled on first use
 * by native/loader.py.
 *
 * For every left pixel x of a row and every window position i = D - d, with nA = -(a + b1):
 *     g_t(i) = sum_ch v[t][ch] * relu(a[ch](x) + b1[ch] + c[ch](x + i))                 t = 0, 1, 2
 *            = sum_ch v[t][ch] * max(c[ch](x + i), nA[ch](x))  -  sum_ch v[t][ch] * nA[ch](x)
 * (relu(c - nA) = max(c, nA) - nA: one max instead of add + max per element; the second sum is a
 * per-pixel constant).  At the edges d = 0 / d = D the hidden layer saw one tap fewer: there the
 * left term is a0 / aD, which already has the dropped tap's right term subtracted (the caller does
 * that), so the same window of c serves all d.  Then, with d = D - i,
 *     s(d) = b2 + g_0(d - 1) + g_1(d) + g_2(d + 1)                                       (zero outside 0..D)
 *
 * Why C and not inductor: the channel sum has to stay in registers while the loop runs along d.
 * Register tile: P pixels x 3 taps x one 16-disparity vector = 18 accumulators; per channel that
 * is 3 + P broadcasts and P x (max + 3 FMA).  Loop order: groups of XG pixels, then disparity
 * blocks, then pixel tiles, then channels.  Neighbouring pixels' windows overlap all but one
 * column, so a block's slice of c for the whole group (Hd x (XG + 16) floats) is read from L2 once
 * and then from L1; walking each pixel's whole window first (the previous kernel) streamed
 * Hd x (D + 1) floats per pixel from L2 and ran at half this speed.
 * GCC vector extensions keep it portable: 16-float vectors are split into whatever SIMD width
 * -march=native offers (AVX-512, AVX2, NEON).
 *
 * Layouts (float32), for rows r of a chunk, channels ch < Hd:
 *     a, a0, aD  [ch * a_cs + r * W + x]        left terms, channel-major (straight from a GEMM)
 *     b1         [ch]                          hidden bias
 *     c          [ch * c_cs + r * c_rs + col]   right term; the i-order window of x is col = x .. x + D,
 *                                              col < W + D + 15 readable (the last vector may read past D)
 *     v          [t * Hd + ch]                  output-layer taps
 *     out        [(r * W + x) * (D + 1) + d]    scores in d-order; or, with out == NULL, only each
 *                                              pixel's masked peak (pixel_peak) into pbest / pidx / plse [r * W + x]
 */
#include <stdlib.h>
#include <string.h>
#include <math.h>
#ifdef __AVX512F__
#include <immintrin.h>
#endif

typedef float vf __attribute__((vector_size(64)));
typedef float vfu __attribute__((vector_size(64), aligned(4)));   /* unaligned loads */
typedef int vi __attribute__((vector_size(64)));

#define VL 16

static inline vf vmax(vf x, vf y) {
#ifdef __AVX512F__
    return (vf)_mm512_max_ps((__m512)x, (__m512)y);   /* one uop instead of compare + blend */
#else
    vi keep = x > y;
    return (vf)(((vi)x & keep) | ((vi)y & ~keep));
#endif
}

static inline vf bcast(float s) {
    return (vf){s, s, s, s, s, s, s, s, s, s, s, s, s, s, s, s};
}

/* exp(x) for x <= 0 (the terms of a log-sum-exp after subtracting the maximum): Cephes' expf
 * polynomial after x = k ln2 + f, |f| <= ln2 / 2, ~1 ulp; below -87.3 it returns 0 as expf
 * underflows there. */
static inline vf vexp_nonpos(vf x) {
    const vf lo = bcast(-87.33654f);
    vi under = x < lo;
    x = vmax(x, lo);
    vf k = x * bcast(1.44269504088896341f) - bcast(0.5f);      /* floor(x / ln2 + 0.5) below */
    vi ki = __builtin_convertvector(k, vi);                      /* truncation toward 0 */
    ki -= (vi)(__builtin_convertvector(ki, vf) > k) & 1;          /* -> floor */
    vf kf = __builtin_convertvector(ki, vf) + bcast(1.0f);
    vf f = x - kf * bcast(0.693359375f) + kf * bcast(2.12194440e-4f);
    vf p = bcast(1.9875691500e-4f);
    p = p * f + bcast(1.3981999507e-3f);
    p = p * f + bcast(8.3334519073e-3f);
    p = p * f + bcast(4.1665795894e-2f);
    p = p * f + bcast(1.6666665459e-1f);
    p = p * f + bcast(5.0000001201e-1f);
    p = p * f * f + f + bcast(1.0f);
    vi e = ((ki + 1) + 127) << 23;                              /* 2^(k) as a float's exponent */
    vf r = p * (vf)e;
    return (vf)((vi)r & ~under);
}

/* Masked peak of one pixel's scores s[0..m) (m = min(D, x) + 1: larger d look past the left
 * border): best score, first argmax and log-sum-exp.  A NaN makes best and lse NaN (as torch). */
static void pixel_peak(const float *s, int m, float *best, long *idx, float *lse) {
    /* max and NaN check 16 lanes at a time, then the first index holding the max */
    vf vb = bcast(-INFINITY);
    vi vnan = (vi){0};
    int d = 0;
    for (; d + VL <= m; d += VL) {
        const vf v = *(const vfu *)(s + d);
        vnan |= v != v;
        vb = vmax(vb, v);
    }
    float b = -INFINITY;
    int nan = 0;
    for (int k = 0; k < VL; k++) {
        b = vb[k] > b ? vb[k] : b;
        nan |= vnan[k];
    }
    for (; d < m; d++) {
        b = s[d] > b ? s[d] : b;
        nan |= s[d] != s[d];
    }
    if (nan) {
        long first = 0;
        while (s[first] == s[first]) first++;
        *best = s[first]; *idx = first; *lse = s[first];
        return;
    }
    long bi = 0;
    while (s[bi] != b) bi++;   /* terminates inside [0, m): b is the max of s[0..m), no NaN */
    vf acc = bcast(0.f);
    const vf B = bcast(b);
    for (d = 0; d + VL <= m; d += VL) acc += vexp_nonpos(*(const vfu *)(s + d) - B);
    float sum = 0.f;
    for (int k = 0; k < VL; k++) sum += acc[k];
    if (d < m) {
        vf t = bcast(-INFINITY);
        memcpy(&t, s + d, sizeof(float) * (size_t)(m - d));
        vf e = vexp_nonpos(t - B);
        for (int k = 0; k < m - d; k++) sum += e[k];
    }
    *best = b; *idx = bi; *lse = b + logf(sum);
}

#ifndef TILE_P
#define TILE_P 6
#endif
#ifndef XG
#define XG 48   /* pixels per group (a multiple of TILE_P): the slice of c and nA stay in L1 (see top) */
#endif

/* g[t][p][1 + i] for the P pixels p0 .. p0 + P - 1 of the group and i in [i0, i0 + VL) */
#define TILE(P)                                                                              \
    do {                                                                                     \
        vf acc[P][3];                                                                        \
        for (int q = 0; q < P; q++)                                                          \
            for (int t = 0; t < 3; t++) acc[q][t] = bcast(-K[t * XG + p0 + q]);              \
        const float *cp = crow + x0 + p0 + i0;                                               \
        const float *np = nA + p0;                                                           \
        for (int ch = 0; ch < Hd; ch++) {                                                    \
            const vf V0 = bcast(v[ch]), V1 = bcast(v[Hd + ch]), V2 = bcast(v[2 * Hd + ch]);  \
            for (int q = 0; q < P; q++) {                                                    \
                vf m = vmax(*(const vfu *)(cp + q), bcast(np[q]));                           \
                acc[q][0] += V0 * m;                                                         \
                acc[q][1] += V1 * m;                                                         \
                acc[q][2] += V2 * m;                                                         \
            }                                                                                \
            cp += c_cs;                                                                      \
            np += XG;                                                                        \
        }                                                                                    \
        for (int q = 0; q < P; q++)                                                          \
            for (int t = 0; t < 3; t++)                                                      \
                memcpy(g + ((size_t)t * XG + p0 + q) * gs + 1 + i0, &acc[q][t], sizeof(vf)); \
    } while (0)

/* the three tap products of the edge (left term aE, window column x + col) for the group's pixels,
 * 16 pixels per vector: both aE and c are contiguous along x */
static void edge_products(const float *aE, long a_cs, const float *b1, const float *crow, long c_cs, int col,
                          const float *v, float *e, int rW, int x0, int xg, int Hd) {
    int p = 0;
    for (; p + VL <= xg; p += VL) {
        vf s0 = bcast(0.f), s1 = bcast(0.f), s2 = bcast(0.f);
        for (int ch = 0; ch < Hd; ch++) {
            vf h = *(const vfu *)(aE + ch * a_cs + rW + x0 + p) + bcast(b1[ch])
                   + *(const vfu *)(crow + ch * c_cs + x0 + p + col);
            h = vmax(h, bcast(0.f));
            s0 += bcast(v[ch]) * h;
            s1 += bcast(v[Hd + ch]) * h;
            s2 += bcast(v[2 * Hd + ch]) * h;
        }
        memcpy(e + p, &s0, sizeof(vf));
        memcpy(e + XG + p, &s1, sizeof(vf));
        memcpy(e + 2 * XG + p, &s2, sizeof(vf));
    }
    for (; p < xg; p++) {
        float s0 = 0.f, s1 = 0.f, s2 = 0.f;
        for (int ch = 0; ch < Hd; ch++) {
            float h = aE[ch * a_cs + rW + x0 + p] + b1[ch] + crow[ch * c_cs + x0 + p + col];
            h = h > 0.f ? h : 0.f;
            s0 += v[ch] * h;
            s1 += v[Hd + ch] * h;
            s2 += v[2 * Hd + ch] * h;
        }
        e[p] = s0;
        e[XG + p] = s1;
        e[2 * XG + p] = s2;
    }
}

/* Rows [r0, r1) of the chunk.  Returns 0, or -1 when scratch memory could not be allocated. */
int learned_scores(const float *a, const float *a0, const float *aD, long a_cs, const float *b1,
                   const float *c, long c_cs, long c_rs, const float *v, float b2, float *out, float *pbest,
                   long *pidx, float *plse, int r0, int r1, int W, int Hd, int D) {
    const int n = D + 1;
    const int npad = (n + VL - 1) / VL * VL;
    const int gs = npad + 2;     /* g row: [0] = 0 (i = -1), [1 + i], then i = D + 1 set to 0 */
    /* calloc: the last group's unused pixel slots are read (and ignored) by the K sums */
    float *buf = (float *)calloc(3 * (size_t)XG * gs + (size_t)Hd * XG + 9 * XG + (size_t)npad, sizeof(float));
    if (!buf) return -1;
    float *g = buf, *nA = g + 3 * (size_t)XG * gs, *K = nA + (size_t)Hd * XG;
    float *e0 = K + 3 * XG, *eD = e0 + 3 * XG;
    float *scratch = eD + 3 * XG;   /* one pixel's scores when only their peak is wanted (out == NULL) */
    for (int r = r0; r < r1; r++) {
        const float *crow = c + r * c_rs;
        const long rW = (long)r * W;
        for (int x0 = 0; x0 < W; x0 += XG) {
            const int xg = W - x0 < XG ? W - x0 : XG;
            for (int ch = 0; ch < Hd; ch++)
                for (int p = 0; p < xg; p++) nA[ch * XG + p] = -(a[ch * a_cs + rW + x0 + p] + b1[ch]);
            memset(K, 0, sizeof(float) * 3 * XG);
            for (int ch = 0; ch < Hd; ch++)
                for (int t = 0; t < 3; t++)
                    for (int p = 0; p < XG; p++) K[t * XG + p] += v[t * Hd + ch] * nA[ch * XG + p];
            /* Peak mode (out == NULL) reads only d <= x, i.e. g at i >= D - x - 1 (the taps reach one
             * further): a block wholly below that for a tile's last pixel is never read, skip it.
             * That is the left D columns' invisible disparities, ~9 % of the work at KITTI size. */
#define SKIP(last) (!out && i0 + VL < D - (x0 + (last)))
            for (int i0 = 0; i0 < npad; i0 += VL) {
                int p0 = 0;
                for (; p0 + TILE_P <= xg; p0 += TILE_P)
                    if (!SKIP(p0 + TILE_P - 1)) TILE(TILE_P);
                for (; p0 < xg; p0++)
                    if (!SKIP(p0)) TILE(1);
            }
#undef SKIP
            edge_products(a0, a_cs, b1, crow, c_cs, D, v, e0, rW, x0, xg, Hd);   /* i = D <-> d = 0 */
            edge_products(aD, a_cs, b1, crow, c_cs, 0, v, eD, rW, x0, xg, Hd);   /* i = 0 <-> d = D */
            for (int p = 0; p < xg; p++) {
                float *g0 = g + (size_t)p * gs + 1, *g1 = g0 + (size_t)XG * gs, *g2 = g1 + (size_t)XG * gs;
                g0[D] = e0[p]; g1[D] = e0[XG + p]; g2[D] = e0[2 * XG + p];
                g0[0] = eD[p]; g1[0] = eD[XG + p]; g2[0] = eD[2 * XG + p];
                g0[D + 1] = 0.f;     /* tap k = -1 at d = 0 looks at d = -1 */
                g2[-1] = 0.f;        /* tap k = +1 at d = D looks at d = D + 1 */
                const size_t px = (size_t)(rW + x0 + p);
                float *o = out ? out + px * n : scratch;
                for (int d = 0; d <= D; d++) {
                    const int i = D - d;
                    o[d] = b2 + g1[i] + g0[i + 1] + g2[i - 1];
                }
                if (!out) {
                    const int x = x0 + p;
                    pixel_peak(o, (x < D ? x : D) + 1, pbest + px, pidx + px, plse + px);
                }
            }
        }
    }
    free(buf);
    return 0;
}

/* Inner product s(d) = sum_ch a[ch](x) * c[ch](x + D - d): the same window walk with one FMA per
 * element instead of max + 3 FMAs (out == NULL: peaks only, as above).  a at [ch * a_cs + r * a_rs + x * a_xs] (any strided view
 * of the left features: channels_last, cropped); c at [(r * C + ch) * Wc + col], the window as above. */
int inner_scores(const float *a, long a_cs, long a_rs, long a_xs, const float *c, float *out, float *pbest,
                 long *pidx, float *plse, int r0, int r1, int W, int C, int Wc, int D) {
    const int n = D + 1;
    const int npad = (n + VL - 1) / VL * VL;
    float *g = (float *)calloc(2 * (size_t)npad, sizeof(float));
    if (!g) return -1;
    for (int r = r0; r < r1; r++) {
        const float *crow = c + (size_t)r * C * Wc;
        for (int x = 0; x < W; x++) {
            const float *ap = a + (long)r * a_rs + (long)x * a_xs;
            /* peak mode reads only d <= x, i.e. i >= D - x: start at the block holding that */
            int i0 = out || x >= D ? 0 : (D - x) / (4 * VL) * (4 * VL);
            for (; i0 + 4 * VL <= npad; i0 += 4 * VL) {
                vf acc[4] = {bcast(0.f), bcast(0.f), bcast(0.f), bcast(0.f)};
                for (int ch = 0; ch < C; ch++) {
                    const vf A = bcast(ap[ch * a_cs]);
                    const float *cp = crow + (size_t)ch * Wc + x + i0;
                    for (int k = 0; k < 4; k++) acc[k] += A * *(const vfu *)(cp + k * VL);
                }
                memcpy(g + i0, acc, sizeof(acc));
            }
            for (; i0 < npad; i0 += VL) {
                vf acc = bcast(0.f);
                for (int ch = 0; ch < C; ch++)
                    acc += bcast(ap[ch * a_cs]) * *(const vfu *)(crow + (size_t)ch * Wc + x + i0);
                memcpy(g + i0, &acc, sizeof(vf));
            }
            const size_t px = (size_t)r * W + x;
            float *o = out ? out + px * n : g + npad;
            for (int d = 0; d <= D; d++) o[d] = g[D - d];
            if (!out) pixel_peak(o, (x < D ? x : D) + 1, pbest + px, pidx + px, plse + px);
        }
    }
    free(g);
    return 0;
}

/* dst[ch * d_cs + r * d_rs + x] = src[ch * s_cs + r * s_rs + x * s_xs] for ch < C, r in [r0, r1),
 * x < W: channels_last features into the channel-major layouts above.  torch's strided copy does
 * this transpose at ~1 GB/s; 16 x 16 register blocks run it near memory speed. */
#ifdef __AVX512F__
static inline void transpose16(const float *src, long s_xs, float *dst, long d_cs) {
    __m512 r[16], t[16];
    for (int i = 0; i < 16; i++) r[i] = _mm512_loadu_ps(src + i * s_xs);   /* row i = pixel x0 + i */
    for (int i = 0; i < 8; i++) {
        t[2 * i] = _mm512_unpacklo_ps(r[2 * i], r[2 * i + 1]);
        t[2 * i + 1] = _mm512_unpackhi_ps(r[2 * i], r[2 * i + 1]);
    }
    /* then s[4g + k], lane L = channel 4L + k of pixels 4g .. 4g + 3 */
    for (int g = 0; g < 4; g++) {
        __m512d a = _mm512_castps_pd(t[4 * g]), b = _mm512_castps_pd(t[4 * g + 1]);
        __m512d c = _mm512_castps_pd(t[4 * g + 2]), d = _mm512_castps_pd(t[4 * g + 3]);
        r[4 * g + 0] = _mm512_castpd_ps(_mm512_unpacklo_pd(a, c));
        r[4 * g + 1] = _mm512_castpd_ps(_mm512_unpackhi_pd(a, c));
        r[4 * g + 2] = _mm512_castpd_ps(_mm512_unpacklo_pd(b, d));
        r[4 * g + 3] = _mm512_castpd_ps(_mm512_unpackhi_pd(b, d));
    }
    for (int k = 0; k < 4; k++) {
        __m512 p = _mm512_shuffle_f32x4(r[k], r[4 + k], 0x44), q = _mm512_shuffle_f32x4(r[k], r[4 + k], 0xEE);
        __m512 p2 = _mm512_shuffle_f32x4(r[8 + k], r[12 + k], 0x44), q2 = _mm512_shuffle_f32x4(r[8 + k], r[12 + k], 0xEE);
        _mm512_storeu_ps(dst + (0 + k) * d_cs, _mm512_shuffle_f32x4(p, p2, 0x88));
        _mm512_storeu_ps(dst + (4 + k) * d_cs, _mm512_shuffle_f32x4(p, p2, 0xDD));
        _mm512_storeu_ps(dst + (8 + k) * d_cs, _mm512_shuffle_f32x4(q, q2, 0x88));
        _mm512_storeu_ps(dst + (12 + k) * d_cs, _mm512_shuffle_f32x4(q, q2, 0xDD));
    }
}
#endif

int to_channel_major(const float *src, long s_cs, long s_rs, long s_xs, float *dst, long d_cs, long d_rs,
                     int r0, int r1, int C, int W) {
    for (int r = r0; r < r1; r++) {
        const float *s = src + r * s_rs;
        float *d = dst + r * d_rs;
        int x0 = 0;
#ifdef __AVX512F__
        if (s_cs == 1 && C % 16 == 0)
            for (; x0 + 16 <= W; x0 += 16)
                for (int c0 = 0; c0 < C; c0 += 16) transpose16(s + x0 * s_xs + c0, s_xs, d + c0 * d_cs + x0, d_cs);
#endif
        for (int ch = 0; ch < C; ch++)
            for (int x = x0; x < W; x++) d[ch * d_cs + x] = s[ch * s_cs + x * s_xs];
    }
    return 0;
}

/* Masked peak of a cost volume (rows r of (r, x, d) contiguous, n = D + 1 per pixel), for the
 * volumes the kernels above wrote: best score, first argmax and log-sum-exp per pixel. */
int peak_scores(const float *vol, int r0, int r1, int W, int D, float *best, long *idx, float *lse) {
    const int n = D + 1;
    for (int r = r0; r < r1; r++)
        for (int x = 0; x < W; x++) {
            const size_t o = (size_t)r * W + x;
            pixel_peak(vol + o * n, (x < D ? x : D) + 1, best + o, idx + o, lse + o);
        }
    return 0;
}
