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
 * Register tile: P pixels x 3 taps x one vector of VL disparities = 3P accumulators; per channel
 * that is 3 + P broadcasts and P x (max + 3 FMA).  The vector width and P are the variant's
 * (native/isa.py): 16 lanes x 8 pixels on AVX-512 (32 zmm), 8 x 3 on AVX2 (16 ymm: a 6-pixel tile
 * of 16-float vectors needed 36 and spilled), 4 x 6 on NEON, 4 x 3 generic.  Loop order: groups
 * of XG pixels, then disparity blocks, then pixel tiles, then channels.  Neighbouring pixels'
 * windows overlap all but one column, so a block's slice of c for the whole group
 * (Hd x (XG + VL) floats) is read from L2 once and then from L1; walking each pixel's whole window
 * first (an earlier kernel) streamed Hd x (D + 1) floats per pixel from L2 and ran at half this
 * speed.  GCC vector extensions keep the C one file for every variant; only vmax and the AVX-512
 * transpose use intrinsics, each with a portable fallback.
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
#if defined(__SSE__)
#include <immintrin.h>
#endif
#if defined(__ARM_NEON)
#include <arm_neon.h>
#endif

/* One variant per instruction set (native/isa.py): the build sets the vector width and the pixel
 * tile; the defaults are the generic build's. */
#ifndef SW_VBYTES
#define SW_VBYTES 16
#endif
#ifndef SW_ISA_NAME
#define SW_ISA_NAME "generic"
#endif
#define VL (SW_VBYTES / 4)

typedef float vf __attribute__((vector_size(SW_VBYTES)));
typedef float vfu __attribute__((vector_size(SW_VBYTES), aligned(4)));   /* unaligned loads */
typedef int vi __attribute__((vector_size(SW_VBYTES)));

/* Which variant this library is (the loader and the tests check it). */
const char *kernel_variant(void) { return SW_ISA_NAME; }

/* max(x, y), y where either is NaN (as x86's max instructions; NEON's gives NaN, nearer to the
 * torch reference, and only differs on NaN inputs) */
static inline vf vmax(vf x, vf y) {
#if VL == 16 && defined(__AVX512F__)
    return (vf)_mm512_max_ps((__m512)x, (__m512)y);   /* one uop instead of compare + blend */
#elif VL == 8 && defined(__AVX__)
    return (vf)_mm256_max_ps((__m256)x, (__m256)y);
#elif VL == 4 && defined(__ARM_NEON)
    return (vf)vmaxq_f32((float32x4_t)x, (float32x4_t)y);
#elif VL == 4 && defined(__SSE__)
    return (vf)_mm_max_ps((__m128)x, (__m128)y);   /* every x86-64 CPU: the generic build there */
#else
    vi keep = x > y;
    return (vf)(((vi)x & keep) | ((vi)y & ~keep));
#endif
}

/* A splat as a shuffle of lane 0, not (vf){} + s: GCC keeps that add (0 + -0 is +0, so it may
 * not fold it), which cost an add and a register broadcast per use in the hot loop instead of one
 * broadcast load (measured: bench_kernel_tiles.py).  A per-lane loop is worse still. */
#if VL == 16
#define SPLAT0 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
#elif VL == 8
#define SPLAT0 0, 0, 0, 0, 0, 0, 0, 0
#elif VL == 4
#define SPLAT0 0, 0, 0, 0
#else
#error "SW_VBYTES must be 16, 32 or 64"
#endif
static inline vf bcast(float s) {
    const vf r = {s};
    return __builtin_shufflevector(r, r, SPLAT0);
}

/* exp(x) for x <= 0 (the terms of a log-sum-exp after subtracting the maximum), ~1 ulp, 0 below
 * -87.3 (where expf leaves the normal floats): Cephes' expf polynomial on |f| <= ln2 / 2 after
 * x = k ln2 + f, k rounded by adding 1.5 * 2^23 (the sum's low bits are then k itself: no
 * conversion, no floor), 2^k put into the exponent by an integer add.  Repeated in sgm_kernel.c
 * (each library is built from its one source file). */
typedef unsigned vu32 __attribute__((vector_size(SW_VBYTES)));
static inline vf vexp_nonpos(vf x) {
    const vf magic = bcast(12582912.0f);
    /* no clamp: the lanes below -87.3 (-inf included) compute garbage bits, masked out at the end */
    const vi under = x < bcast(-87.33654f);
    const vf t = x * bcast(1.44269504088896341f) + magic;   /* k + magic, k = rint(x / ln2) */
    const vf k = t - magic;
    const vf f = x - k * bcast(0.693359375f) + k * bcast(2.12194440e-4f);   /* Cody-Waite */
    vf p = bcast(1.9875691500e-4f);
    p = p * f + bcast(1.3981999507e-3f);
    p = p * f + bcast(8.3334519073e-3f);
    p = p * f + bcast(4.1665795894e-2f);
    p = p * f + bcast(1.6666665459e-1f);
    p = p * f + bcast(5.0000001201e-1f);
    p = p * (f * f) + f + bcast(1.0f);                         /* e^f in [0.7, 1.42] */
    /* k in the exponent field, in unsigned arithmetic: a negative int's left shift is undefined in C,
     * and so is the int subtraction's overflow in the masked lanes (x below about -8.7e6) */
    const vu32 e2k = ((vu32)t - (vu32)magic) << 23;
    return (vf)(((vu32)p + e2k) & ~(vu32)under);              /* p * 2^k, normal for k >= -126 */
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

#ifndef SW_TILE_P
#define SW_TILE_P 3
#endif
#define TILE_P SW_TILE_P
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

/* ------------------------------------------------------------------------------------------------
 * int16 path (precision int16 / auto on x86 without the AMX kernel): the same scores with the hidden
 * units and the output taps in 16-bit integers and exact 32-bit sums (docs/design.md, "int16
 * correlation").  PMADDWD multiplies 2 x VL int16 pairs and adds each pair into one of VL int32
 * lanes: with the lanes holding two channels of one window position, one max + three multiply-adds
 * cover two channels where the fp32 tile spends two max + six FMAs (the register tile alone, in a
 * microbenchmark on a Xeon Skylake: 1.6x the elements per second on AVX-512 and on AVX2; the whole
 * kernel, whose fp32 edges and epilogue stay, 1.3-1.45x).
 *
 * Quantisation, per row (each row's scores are a function of that row's terms only): channel ch
 * gets the scale s = Q / max(|c[ch]| over the row's window, |nA[ch]| over its pixels), so c and nA
 * share it and max(q(c), q(nA)) - q(nA) is relu(q(c) - q(nA)) exactly; tap t's weights u = v / s
 * get one scale S_t = Wm / max |u|, and g_t = (integer sum) / S_t.  2 Q Wm Hd < 2^31 keeps every
 * |sum_ch w * relu| below 2^31, so the int32 sums (wrapping on the way, as PMADDWD/PADDD do) end
 * exact.  A row with a non-finite term (or non-finite taps) goes through the fp32 tile instead.
 * The edges (d = 0, D) stay fp32 (edge_products).
 *
 * Layouts (int16), pairs pr < Hd2 = ceil(Hd / 2) of channels (2 pr, 2 pr + 1), k = 0, 1:
 *     cq  [(pr * cqs + col) * 2 + k]   the row's c, window columns col < cqs
 *     nq  [(pr * XG + p) * 2 + k]      the group's nA
 *     vq  [((t * Hd2) + pr) * 2 + k]   the taps' weights
 * ---------------------------------------------------------------------------------------------- */
typedef short vs16 __attribute__((vector_size(SW_VBYTES)));
typedef short vs16u __attribute__((vector_size(SW_VBYTES), aligned(2)));

static inline vs16 vmax16(vs16 x, vs16 y) {
#if VL == 16 && defined(__AVX512BW__)
    return (vs16)_mm512_max_epi16((__m512i)x, (__m512i)y);
#elif VL == 8 && defined(__AVX2__)
    return (vs16)_mm256_max_epi16((__m256i)x, (__m256i)y);
#elif VL == 4 && defined(__ARM_NEON)
    return (vs16)vmaxq_s16((int16x8_t)x, (int16x8_t)y);
#elif VL == 4 && defined(__SSE2__)
    return (vs16)_mm_max_epi16((__m128i)x, (__m128i)y);
#else
    const vs16 keep = x > y;
    return (x & keep) | (y & ~keep);
#endif
}

/* lane k: x[2k] y[2k] + x[2k + 1] y[2k + 1] in 32 bits (PMADDWD) */
static inline vu32 vmadd16(vs16 x, vs16 y) {
#if VL == 16 && defined(__AVX512BW__)
    return (vu32)_mm512_madd_epi16((__m512i)x, (__m512i)y);
#elif VL == 8 && defined(__AVX2__)
    return (vu32)_mm256_madd_epi16((__m256i)x, (__m256i)y);
#elif VL == 4 && defined(__ARM_NEON)
    const int16x8_t a = (int16x8_t)x, b = (int16x8_t)y;
    return (vu32)vpaddq_s32(vmull_s16(vget_low_s16(a), vget_low_s16(b)), vmull_high_s16(a, b));
#elif VL == 4 && defined(__SSE2__)
    return (vu32)_mm_madd_epi16((__m128i)x, (__m128i)y);
#else
    vu32 r;
    for (int k = 0; k < VL; k++)   /* in unsigned: the sum may wrap, as PMADDWD's */
        r[k] = (unsigned)((int)x[2 * k] * y[2 * k]) + (unsigned)((int)x[2 * k + 1] * y[2 * k + 1]);
    return r;
#endif
}

/* acc + vmadd16(x, y): one VPDPWSSD where the CPU has AVX-512 VNNI (the avx512vnni variant),
 * against PMADDWD + PADDD; both wrap modulo 2^32, so the sums are the same integers */
static inline vu32 vdot16(vu32 acc, vs16 x, vs16 y) {
#if VL == 16 && defined(__AVX512VNNI__)
    return (vu32)_mm512_dpwssd_epi32((__m512i)acc, (__m512i)x, (__m512i)y);
#else
    return acc + vmadd16(x, y);
#endif
}

/* a pair of int16 (two channels' values) in every 32-bit lane */
static inline vs16 bcast_pair(const short *p) {
    unsigned w;
    memcpy(&w, p, sizeof w);
    const vu32 r = {w};
    return (vs16)__builtin_shufflevector(r, r, SPLAT0);
}

static inline vu32 bcast_u(unsigned s) {
    const vu32 r = {s};
    return __builtin_shufflevector(r, r, SPLAT0);
}

/* rint(x * s) clamped to [-q, q], q < 2^22 (the 1.5 * 2^23 rounding of vexp_nonpos); fmaxf /
 * fminf return the number for a NaN (padding columns past the scanned window may hold one), so the
 * conversion never sees a NaN */
static inline short quant(float x, float s, float q) {
    const float y = fminf(fmaxf(x * s, -q), q);
    return (short)(int)((y + 12582912.0f) - 12582912.0f);
}

/* quant for VL values at once, as int32 lanes (a NaN, possible only in the padding columns that
 * the finiteness scan skips, gives a meaningless value there, never undefined behaviour: those
 * lanes feed only window positions past D, which are never read) */
static inline vi vquant(vf x, float s, float q) {
    vf y = vmax(x * bcast(s), bcast(-q));
    y = -vmax(-y, bcast(-q));
    return (vi)(y + bcast(12582912.0f)) - (vi)bcast(12582912.0f);
}

/* two channels' int16 values into the pair layout: channel 2 pr in the low half of each word */
static inline vu32 vpair(vi lo, vi hi) { return ((vu32)lo & bcast_u(0xffffu)) | ((vu32)hi << 16); }

/* n values of two channels' rows x0, x1 (x1 NULL: a zero channel) as n words of pairs into o */
static void pack_pairs(const float *x0, const float *x1, float s0, float s1, float q, int n, short *o) {
    int i = 0;
    for (; i + VL <= n; i += VL) {
        const vu32 w = vpair(vquant(*(const vfu *)(x0 + i), s0, q),
                             x1 ? vquant(*(const vfu *)(x1 + i), s1, q) : (vi){0});
        memcpy(o + 2 * i, &w, sizeof w);
    }
    for (; i < n; i++) {
        o[2 * i] = quant(x0[i], s0, q);
        o[2 * i + 1] = x1 ? quant(x1[i], s1, q) : 0;
    }
}

/* The row's quantised c, tap weights and per-channel scales (see above).  Returns 0 when a term
 * is not finite (the row then takes the fp32 tile). */
static int quantize_row(const float *crow, long c_cs, int ncols, int cqs, const float *a, long a_cs, long rW,
                        int W, const float *b1, const float *v, int Hd, short *cq, short *vq, float *qs,
                        float *inv, float *qmax) {
    const int Hd2 = (Hd + 1) / 2;
    /* |sum| <= Hd * 2Q * Wm must stay below 2^31: Q * Wm <= (2^31 - 1) / (2 Hd), in integers */
    const long budget = ((1L << 31) - 1) / (2L * Hd);
    long iq = (long)sqrt((double)budget);
    while (iq * iq > budget) iq--;
    while ((iq + 1) * (iq + 1) <= budget) iq++;
    if (iq > 32767) iq = 32767;
    long iw = budget / iq;
    if (iw > 32767) iw = 32767;
    const float Q = (float)iq, Wm = (float)iw;
    for (int k = 0; k < 3 * Hd; k++)
        if (!(fabsf(v[k]) <= 3.0e38f)) return 0;   /* a non-finite tap: fp32, which shows it */
    for (int ch = 0; ch < Hd; ch++) {
        const float *cp = crow + ch * c_cs;
        const float *ap = a + ch * a_cs + rW;
        vf m = bcast(0.f);
        vi ok = (vi){0} == (vi){0};
        int col = 0;
        for (; col + VL <= ncols; col += VL) {
            const vf x = *(const vfu *)(cp + col);
            const vf ax = vmax(x, -x);
            ok &= ax <= bcast(3.0e38f);   /* false for inf and NaN */
            m = vmax(m, ax);
        }
        float mm = 0.f;
        int bad = 0;
        for (int k = 0; k < VL; k++) {
            mm = m[k] > mm ? m[k] : mm;
            bad |= !ok[k];
        }
        for (; col < ncols; col++) {
            const float ax = fabsf(cp[col]);
            bad |= !(ax <= 3.0e38f);
            mm = ax > mm ? ax : mm;
        }
        int x = 0;
        m = bcast(0.f);
        for (; x + VL <= W; x += VL) {
            const vf y = *(const vfu *)(ap + x) + bcast(b1[ch]);
            const vf ay = vmax(y, -y);
            ok &= ay <= bcast(3.0e38f);
            m = vmax(m, ay);
        }
        for (int k = 0; k < VL; k++) {
            mm = m[k] > mm ? m[k] : mm;
            bad |= !ok[k];
        }
        for (; x < W; x++) {
            const float ax = fabsf(ap[x] + b1[ch]);
            bad |= !(ax <= 3.0e38f);
            mm = ax > mm ? ax : mm;
        }
        if (bad) return 0;
        /* a channel whose terms are all below 1e-30 (denormals included) contributes nothing that
         * fp32 would not round away: treated as zero, so that Q / mm stays finite */
        qs[ch] = mm >= 1e-30f ? Q / mm : 0.f;
    }
    for (int pr = 0; pr < Hd2; pr++) {
        const int c0 = 2 * pr, c1 = 2 * pr + 1;
        pack_pairs(crow + c0 * c_cs, c1 < Hd ? crow + c1 * c_cs : NULL, qs[c0], c1 < Hd ? qs[c1] : 0.f, Q, cqs,
                   cq + (size_t)pr * cqs * 2);
    }
    for (int t = 0; t < 3; t++) {
        float um = 0.f;
        for (int ch = 0; ch < Hd; ch++) {
            const float u = qs[ch] > 0.f ? fabsf(v[t * Hd + ch] / qs[ch]) : 0.f;
            um = u > um ? u : um;
        }
        const float S = um > 0.f ? Wm / um : 1.f;
        inv[t] = 1.f / S;
        for (int ch = 0; ch < 2 * Hd2; ch++)
            vq[(t * Hd2) * 2 + ch] = ch < Hd && qs[ch] > 0.f ? quant(v[t * Hd + ch] / qs[ch], S, Wm) : 0;
    }
    *qmax = Q;
    return 1;
}

_Static_assert(XG % VL == 0, "the int16 K sums run over whole vectors of a group's pixels");

/* g[t][p][1 + i] as TILE, from the int16 terms */
#define TILE16(P)                                                                                  \
    do {                                                                                           \
        vu32 acc[P][3];                                                                            \
        for (int q = 0; q < P; q++)                                                                \
            for (int t = 0; t < 3; t++) acc[q][t] = bcast_u(0u - Kq[t * XG + p0 + q]);             \
        const short *cp = cq + (size_t)(x0 + p0 + i0) * 2;                                         \
        const short *np = nq + (size_t)p0 * 2;                                                     \
        for (int pr = 0; pr < Hd2; pr++) {                                                         \
            const vs16 V0 = bcast_pair(vq + pr * 2), V1 = bcast_pair(vq + (Hd2 + pr) * 2),         \
                       V2 = bcast_pair(vq + (2 * Hd2 + pr) * 2);                                   \
            for (int q = 0; q < P; q++) {                                                          \
                const vs16 m = vmax16(*(const vs16u *)(cp + q * 2), bcast_pair(np + q * 2));       \
                acc[q][0] = vdot16(acc[q][0], V0, m);                                              \
                acc[q][1] = vdot16(acc[q][1], V1, m);                                              \
                acc[q][2] = vdot16(acc[q][2], V2, m);                                              \
            }                                                                                      \
            cp += (size_t)cqs * 2;                                                                 \
            np += XG * 2;                                                                          \
        }                                                                                          \
        for (int q = 0; q < P; q++)                                                                \
            for (int t = 0; t < 3; t++) {                                                          \
                const vf gv = __builtin_convertvector((vi)acc[q][t], vf) * bcast(inv[t]);          \
                memcpy(g + ((size_t)t * XG + p0 + q) * gs + 1 + i0, &gv, sizeof(vf));              \
            }                                                                                      \
    } while (0)

/* Rows [r0, r1) of the chunk, in fp32 or (i16) int16 arithmetic.  Returns 0, or -1 when scratch
 * memory could not be allocated. */
static int learned_rows(const float *a, const float *a0, const float *aD, long a_cs, const float *b1,
                        const float *c, long c_cs, long c_rs, const float *v, float b2, float *out, float *pbest,
                        long *pidx, float *plse, int r0, int r1, int W, int Hd, int D, int i16) {
    const int n = D + 1;
    const int npad = (n + VL - 1) / VL * VL;
    const int gs = npad + 2;     /* g row: [0] = 0 (i = -1), [1 + i], then i = D + 1 set to 0 */
    const int Hd2 = (Hd + 1) / 2;
    const int cqs = W + npad - 1;   /* window columns a tile reads (x + i0 + VL - 1 < W + npad - 1) */
    /* calloc: the last group's unused pixel slots are read (and ignored) by the K sums */
    float *buf = (float *)calloc(3 * (size_t)XG * gs + (size_t)Hd * XG + 9 * XG + (size_t)npad, sizeof(float));
    short *qbuf = i16 ? (short *)calloc((size_t)Hd2 * 2 * (cqs + XG + 3) + 64, sizeof(short)) : NULL;
    unsigned *Kq = i16 ? (unsigned *)calloc(3 * XG, sizeof(unsigned)) : NULL;
    float *qs = i16 ? (float *)calloc((size_t)Hd, sizeof(float)) : NULL;
    if (!buf || (i16 && (!qbuf || !Kq || !qs))) {
        free(buf); free(qbuf); free(Kq); free(qs);
        return -1;
    }
    float *g = buf, *nA = g + 3 * (size_t)XG * gs, *K = nA + (size_t)Hd * XG;
    float *e0 = K + 3 * XG, *eD = e0 + 3 * XG;
    float *scratch = eD + 3 * XG;   /* one pixel's scores when only their peak is wanted (out == NULL) */
    short *cq = qbuf, *nq = i16 ? cq + (size_t)Hd2 * 2 * cqs : NULL, *vq = i16 ? nq + (size_t)Hd2 * 2 * XG : NULL;
    float inv[3] = {1.f, 1.f, 1.f}, Q = 0.f;
    for (int r = r0; r < r1; r++) {
        const float *crow = c + r * c_rs;
        const long rW = (long)r * W;
        const int q16 = i16 && quantize_row(crow, c_cs, W + D, cqs, a, a_cs, rW, W, b1, v, Hd, cq, vq, qs, inv, &Q);
        for (int x0 = 0; x0 < W; x0 += XG) {
            const int xg = W - x0 < XG ? W - x0 : XG;
            if (q16) {
                /* -(a + b1) of the group's pixels (zero past the row's end) */
                for (int ch = 0; ch < Hd; ch++) {
                    const float *ap = a + ch * a_cs + rW + x0;
                    int p = 0;
                    for (; p + VL <= xg; p += VL) *(vfu *)(nA + ch * XG + p) = -(*(const vfu *)(ap + p) + bcast(b1[ch]));
                    for (; p < xg; p++) nA[ch * XG + p] = -(ap[p] + b1[ch]);
                    for (; p < XG; p++) nA[ch * XG + p] = 0.f;
                }
                for (int pr = 0; pr < Hd2; pr++) {
                    const int c0 = 2 * pr, c1 = 2 * pr + 1;
                    pack_pairs(nA + c0 * XG, c1 < Hd ? nA + c1 * XG : NULL, qs[c0], c1 < Hd ? qs[c1] : 0.f, Q, XG,
                               nq + (size_t)pr * XG * 2);
                }
                /* K_t = sum_ch w_t q(nA): |K| <= Hd * Q * Wm <= 2^30, exact */
                for (int t = 0; t < 3; t++)
                    for (int p = 0; p < XG; p += VL) {
                        vu32 k = bcast_u(0u);
                        for (int pr = 0; pr < Hd2; pr++)
                            k = vdot16(k, bcast_pair(vq + (t * Hd2 + pr) * 2), *(const vs16u *)(nq + ((size_t)pr * XG + p) * 2));
                        memcpy(Kq + t * XG + p, &k, sizeof k);
                    }
            } else {
                for (int ch = 0; ch < Hd; ch++)
                    for (int p = 0; p < xg; p++) nA[ch * XG + p] = -(a[ch * a_cs + rW + x0 + p] + b1[ch]);
                memset(K, 0, sizeof(float) * 3 * XG);
                for (int ch = 0; ch < Hd; ch++)
                    for (int t = 0; t < 3; t++)
                        for (int p = 0; p < XG; p++) K[t * XG + p] += v[t * Hd + ch] * nA[ch * XG + p];
            }
            /* Peak mode (out == NULL) reads only d <= x, i.e. g at i >= D - x - 1 (the taps reach one
             * further): a block wholly below that for a tile's last pixel is never read, skip it.
             * That is the left D columns' invisible disparities, ~9 % of the work at KITTI size. */
#define SKIP(last) (!out && i0 + VL < D - (x0 + (last)))
            for (int i0 = 0; i0 < npad; i0 += VL) {
                int p0 = 0;
                if (q16) {
                    for (; p0 + TILE_P <= xg; p0 += TILE_P)
                        if (!SKIP(p0 + TILE_P - 1)) TILE16(TILE_P);
                    for (; p0 < xg; p0++)
                        if (!SKIP(p0)) TILE16(1);
                } else {
                    for (; p0 + TILE_P <= xg; p0 += TILE_P)
                        if (!SKIP(p0 + TILE_P - 1)) TILE(TILE_P);
                    for (; p0 < xg; p0++)
                        if (!SKIP(p0)) TILE(1);
                }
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
    free(buf); free(qbuf); free(Kq); free(qs);
    return 0;
}

int learned_scores(const float *a, const float *a0, const float *aD, long a_cs, const float *b1,
                   const float *c, long c_cs, long c_rs, const float *v, float b2, float *out, float *pbest,
                   long *pidx, float *plse, int r0, int r1, int W, int Hd, int D) {
    return learned_rows(a, a0, aD, a_cs, b1, c, c_cs, c_rs, v, b2, out, pbest, pidx, plse, r0, r1, W, Hd, D, 0);
}

/* learned_scores in int16 arithmetic (see above); same arguments */
int learned_scores_i16(const float *a, const float *a0, const float *aD, long a_cs, const float *b1,
                       const float *c, long c_cs, long c_rs, const float *v, float b2, float *out, float *pbest,
                       long *pidx, float *plse, int r0, int r1, int W, int Hd, int D) {
    return learned_rows(a, a0, aD, a_cs, b1, c, c_cs, c_rs, v, b2, out, pbest, pidx, plse, r0, r1, W, Hd, D, 1);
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
#if VL == 16 && defined(__AVX512F__)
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
#if VL == 16 && defined(__AVX512F__)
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

/* ------------------------------------------------------------------------------------------------
 * bf16 path (precision bf16 / auto): the same scores with bf16 inputs and fp32 accumulation on AMX.
 *
 * Per pixel x and window position i the hidden unit is max(c(x + i), nA(x)) as above; here c and nA
 * are bf16, so the max is exact on the rounded values and needs no float unit: for nA >= 0 the
 * signed 16-bit max of the bit patterns is the float max (a negative c has its sign bit set, i.e.
 * is a negative int16), for nA < 0 the unsigned 16-bit min is (negative floats order backwards by
 * magnitude, and any non-negative c is below 0x8000).  Two instructions per 32 elements, against
 * eight (max + 3 FMA per 16) in the fp32 kernel.  The products with the output taps v and their sum
 * over the hidden channels are one AMX matrix product per 16 window positions: A = the 16 x 32
 * block of hidden units (rows i, columns channels), B = v^T (32 channels x 3 taps), C += A B in
 * fp32 (TDPBF16PS; bf16 x bf16 products are exact in fp32).  K_t = sum_ch v_t nA is computed from
 * the same rounded nA and v, so an inactive channel contributes exactly 0, as in fp32.
 *
 * Layouts (bf16 as uint16), chunk rows r, channels ch < Hd (Hd % 32 == 0, Hd <= 128):
 *     nk  [((term * rows + r) * W + x) * Hd + ch]   term 0: -(a + b1), 1: d = 0 edge, 2: d = D edge
 *     ck  [r * c_rs + col * Hd + ch]                c on the window axis, col < W + D + 16 readable
 * The edge terms (d = 0, d = D) are computed in fp32 from the same bf16 values.
 * ---------------------------------------------------------------------------------------------- */
#if defined(__AMX_TILE__) && defined(__AMX_BF16__) && defined(__AVX512BF16__) && defined(__AVX512BW__)
#define HAVE_AMX 1
#include <stdint.h>
#include <sys/syscall.h>
#include <unistd.h>

static int amx_state = -1;   /* -1 unknown, 0 refused, 1 usable */

/* Linux hands out the AMX tile state only on request (ARCH_REQ_XCOMP_PERM for XTILEDATA); a
 * kernel or hypervisor that refuses it makes the bf16 path unavailable (the caller falls back). */
int bf16_kernel_available(void) {
    if (amx_state < 0) amx_state = syscall(SYS_arch_prctl, 0x1023 /* ARCH_REQ_XCOMP_PERM */, 18) == 0;
    return amx_state;
}

static inline __m512 bf16x16_to_ps(const uint16_t *p) {
    return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm256_loadu_si256((const __m256i *)p)), 16));
}

static inline float bf16_to_f(uint16_t b) {
    uint32_t u = (uint32_t)b << 16;
    float f;
    memcpy(&f, &u, 4);
    return f;
}

static inline uint16_t f_to_bf16(float f) {   /* round to nearest even, as VCVTNEPS2BF16 (no NaN here) */
    uint32_t u;
    memcpy(&u, &f, 4);
    return (uint16_t)((u + 0x7FFF + ((u >> 16) & 1)) >> 16);
}

static inline void store_bf16x16(uint16_t *p, __m512 x) {
    _mm256_storeu_si256((__m256i *)p, (__m256i)_mm512_cvtneps_pbh(x));
}

/* The kernel's inputs from the bf16 projection GEMMs, rows [r0, r1) of the chunk:
 *     E  [q * 3Hd + k * Hd + ch]  e_k = WB_k psi_r (k = -1, 0, +1) at flat column q = r * wcs + 1 + j
 *                                 of window column j = -1 .. wc (zero outside the right view)
 *     A  [(r * W + x) * 3Hd + t * Hd + ch]  WA psi_l: a, a0, aD
 * into ck (c(j) = e_-1(j + 1) + e_0(j) + e_+1(j - 1), j < wc) and nk (nA, the edges' left terms with
 * the dropped tap's right term subtracted: a0 - e_-1(x + D + 1), aD - e_+1(x - 1)), summed in fp32
 * and rounded once. */
int learned_prep_bf16(const uint16_t *E, const uint16_t *A, const float *b1, uint16_t *ck, long c_rs,
                      uint16_t *nk, int rows, int r0, int r1, int W, int Hd, int D, int wc, int wcs) {
    const long h3 = 3L * Hd;
    for (int r = r0; r < r1; r++) {
        for (int j = 0; j < wc; j++) {
            const uint16_t *q = E + ((long)r * wcs + 1 + j) * h3;
            uint16_t *o = ck + r * c_rs + (long)j * Hd;
            for (int ch = 0; ch < Hd; ch += 16)
                store_bf16x16(o + ch, _mm512_add_ps(_mm512_add_ps(bf16x16_to_ps(q + h3 + ch), bf16x16_to_ps(q + Hd + ch)),
                                                    bf16x16_to_ps(q - h3 + 2 * Hd + ch)));
        }
        for (int x = 0; x < W; x++) {
            const uint16_t *a = A + ((long)r * W + x) * h3;
            const uint16_t *em = E + ((long)r * wcs + 1 + x + D + 1) * h3;        /* e_-1 at j = x + D + 1 */
            const uint16_t *ep = E + ((long)r * wcs + 1 + x - 1) * h3 + 2 * Hd;   /* e_+1 at j = x - 1 */
            uint16_t *n0 = nk + ((long)r * W + x) * Hd, *n1 = n0 + (long)rows * W * Hd, *n2 = n1 + (long)rows * W * Hd;
            for (int ch = 0; ch < Hd; ch += 16) {
                const __m512 b = _mm512_loadu_ps(b1 + ch);
                const __m512 z = _mm512_setzero_ps();
                store_bf16x16(n0 + ch, _mm512_sub_ps(z, _mm512_add_ps(bf16x16_to_ps(a + ch), b)));
                store_bf16x16(n1 + ch, _mm512_sub_ps(_mm512_sub_ps(bf16x16_to_ps(em + ch), bf16x16_to_ps(a + Hd + ch)), b));
                store_bf16x16(n2 + ch, _mm512_sub_ps(_mm512_sub_ps(bf16x16_to_ps(ep + ch), bf16x16_to_ps(a + 2 * Hd + ch)), b));
            }
        }
    }
    return 0;
}

typedef struct {
    uint8_t palette, start_row, reserved[14];
    uint16_t colsb[16];
    uint8_t rows[16];
} tilecfg;

/* sum_ch v_t[ch] * relu(c[ch] - nE[ch]) for the three taps (the edge terms), fp32 from bf16 */
static inline void edge_bf16(const uint16_t *c, const uint16_t *nE, const float *vr, int Hd, float *e) {
    __m512 s0 = _mm512_setzero_ps(), s1 = s0, s2 = s0;
    for (int ch = 0; ch < Hd; ch += 16) {
        __m512 h = _mm512_max_ps(_mm512_sub_ps(bf16x16_to_ps(c + ch), bf16x16_to_ps(nE + ch)), _mm512_setzero_ps());
        s0 = _mm512_fmadd_ps(_mm512_loadu_ps(vr + ch), h, s0);
        s1 = _mm512_fmadd_ps(_mm512_loadu_ps(vr + Hd + ch), h, s1);
        s2 = _mm512_fmadd_ps(_mm512_loadu_ps(vr + 2 * Hd + ch), h, s2);
    }
    e[0] = _mm512_reduce_add_ps(s0);
    e[1] = _mm512_reduce_add_ps(s1);
    e[2] = _mm512_reduce_add_ps(s2);
}

/* the hidden units of window positions i0 .. i0 + 15 of one pixel into m[16][Hd] */
#define HIDDEN(m, i0)                                                                             \
    for (int ii = 0; ii < 16; ii++)                                                               \
        for (int kb = 0; kb < nkb; kb++) {                                                        \
            const __m512i cv = _mm512_loadu_si512(cb + (long)((i0) + ii) * Hd + 32 * kb);        \
            __m512i mv = _mm512_min_epu16(cv, nav[kb]);                                           \
            mv = _mm512_mask_max_epi16(mv, pos[kb], cv, nav[kb]);                                 \
            _mm512_storeu_si512((m) + ii * Hd + 32 * kb, mv);                                     \
        }

/* Rows [r0, r1) of the chunk, as learned_scores (out / peak modes alike).  Returns 0, -1 when scratch
 * memory could not be allocated, -2 when the shape is not served (Hd) or AMX is unavailable. */
int learned_scores_bf16(const uint16_t *nk, const uint16_t *ck, long c_rs, const float *v, float b2, float *out,
                        float *pbest, long *pidx, float *plse, int rows, int r0, int r1, int W, int Hd, int D) {
    if (Hd % 32 || Hd > 128 || Hd <= 0 || !bf16_kernel_available()) return -2;
    const int nkb = Hd / 32;
    const int n = D + 1;
    const int npad = (n + 15) / 16 * 16;
    const int gs = npad + 2;
    float *buf = (float *)calloc(3 * (size_t)gs + 3 * (size_t)Hd + 2 * 16 * 3 + (size_t)npad, sizeof(float));
    uint16_t *mb = (uint16_t *)aligned_alloc(64, 2 * 16 * (size_t)Hd * sizeof(uint16_t) + 4 * 16 * 16 * sizeof(uint32_t));
    if (!buf || !mb) {
        free(buf);
        free(mb);
        return -1;
    }
    float *g = buf, *vr = g + 3 * (size_t)gs, *gt = vr + 3 * (size_t)Hd, *scratch = gt + 2 * 16 * 3;
    uint16_t *m0 = mb, *m1 = mb + 16 * Hd;
    uint32_t *vb = (uint32_t *)(mb + 2 * 16 * Hd);   /* B tiles: [kb][k pair row 16][3 taps], bf16 pairs */
    memset(vb, 0, 4 * 16 * 16 * sizeof(uint32_t));
    for (int t = 0; t < 3; t++)
        for (int ch = 0; ch < Hd; ch++) vr[t * Hd + ch] = bf16_to_f(f_to_bf16(v[t * Hd + ch]));
    for (int kb = 0; kb < nkb; kb++)
        for (int k = 0; k < 16; k++)
            for (int t = 0; t < 3; t++) {
                const int ch = 32 * kb + 2 * k;
                vb[(kb * 16 + k) * 3 + t] = (uint32_t)f_to_bf16(v[t * Hd + ch]) | (uint32_t)f_to_bf16(v[t * Hd + ch + 1]) << 16;
            }
    tilecfg cfg __attribute__((aligned(64)));
    memset(&cfg, 0, sizeof(cfg));
    cfg.palette = 1;
    for (int t = 0; t < 4; t++) { cfg.rows[t] = 16; cfg.colsb[t] = 12; }   /* B: v^T blocks */
    for (int t = 4; t < 6; t++) { cfg.rows[t] = 16; cfg.colsb[t] = 64; }   /* A: hidden units */
    for (int t = 6; t < 8; t++) { cfg.rows[t] = 16; cfg.colsb[t] = 12; }   /* C: 16 positions x 3 taps */
    _tile_loadconfig(&cfg);
    _tile_loadd(0, vb, 12);
    if (nkb > 1) _tile_loadd(1, vb + 48, 12);
    if (nkb > 2) _tile_loadd(2, vb + 96, 12);
    if (nkb > 3) _tile_loadd(3, vb + 144, 12);
    const long plane = (long)rows * W * Hd;
    const int stride = Hd * 2;
    for (int r = r0; r < r1; r++) {
        for (int x = 0; x < W; x++) {
            const long px = (long)r * W + x;
            const uint16_t *na = nk + px * Hd;
            const uint16_t *cb = ck + r * c_rs + (long)x * Hd;   /* window position i = column x + i */
            __m512i nav[4];
            __mmask32 pos[4];
            float K[3] = {0.f, 0.f, 0.f};
            for (int kb = 0; kb < nkb; kb++) {
                nav[kb] = _mm512_loadu_si512(na + 32 * kb);
                pos[kb] = _mm512_cmpge_epi16_mask(nav[kb], _mm512_setzero_si512());
            }
            {
                __m512 k0 = _mm512_setzero_ps(), k1 = k0, k2 = k0;
                for (int ch = 0; ch < Hd; ch += 16) {
                    const __m512 a = bf16x16_to_ps(na + ch);
                    k0 = _mm512_fmadd_ps(_mm512_loadu_ps(vr + ch), a, k0);
                    k1 = _mm512_fmadd_ps(_mm512_loadu_ps(vr + Hd + ch), a, k1);
                    k2 = _mm512_fmadd_ps(_mm512_loadu_ps(vr + 2 * Hd + ch), a, k2);
                }
                K[0] = _mm512_reduce_add_ps(k0);
                K[1] = _mm512_reduce_add_ps(k1);
                K[2] = _mm512_reduce_add_ps(k2);
            }
            /* peak mode reads only d <= x, i.e. g at i >= D - x - 1: skip the blocks wholly below */
            int i0 = 0;
            if (!out && D - x - 1 > 0) i0 = (D - x - 1) / 16 * 16;
            float *g0 = g + 1, *g1 = g0 + gs, *g2 = g1 + gs;
            for (; i0 < npad; i0 += 32) {
                const int two = i0 + 16 < npad;
                HIDDEN(m0, i0);
                if (two) HIDDEN(m1, i0 + 16);
                _tile_zero(6);
                _tile_zero(7);
#define STEP(kb)                                     \
    _tile_loadd(4, m0 + 32 * (kb), stride);          \
    _tile_dpbf16ps(6, 4, kb);                        \
    if (two) {                                       \
        _tile_loadd(5, m1 + 32 * (kb), stride);      \
        _tile_dpbf16ps(7, 5, kb);                    \
    }
                STEP(0);
                if (nkb > 1) { STEP(1); }
                if (nkb > 2) { STEP(2); }
                if (nkb > 3) { STEP(3); }
#undef STEP
                _tile_stored(6, gt, 12);
                _tile_stored(7, gt + 48, 12);
                const int nb = two ? 32 : 16;
                for (int ii = 0; ii < nb; ii++) {
                    g0[i0 + ii] = gt[ii * 3 + 0] - K[0];
                    g1[i0 + ii] = gt[ii * 3 + 1] - K[1];
                    g2[i0 + ii] = gt[ii * 3 + 2] - K[2];
                }
            }
            float e0[3], eD[3];
            edge_bf16(cb + (long)D * Hd, na + plane, vr, Hd, e0);       /* i = D <-> d = 0 */
            edge_bf16(cb, na + 2 * plane, vr, Hd, eD);                  /* i = 0 <-> d = D */
            g0[D] = e0[0]; g1[D] = e0[1]; g2[D] = e0[2];
            g0[0] = eD[0]; g1[0] = eD[1]; g2[0] = eD[2];
            g0[D + 1] = 0.f;     /* tap k = -1 at d = 0 looks at d = -1 */
            g2[-1] = 0.f;        /* tap k = +1 at d = D looks at d = D + 1 */
            float *o = out ? out + (size_t)px * n : scratch;
            for (int d = 0; d <= D; d++) {
                const int i = D - d;
                o[d] = b2 + g1[i] + g0[i + 1] + g2[i - 1];
            }
            if (!out) pixel_peak(o, (x < D ? x : D) + 1, pbest + px, pidx + px, plse + px);
        }
    }
    _tile_release();
    free(buf);
    free(mb);
    return 0;
}
#else
int bf16_kernel_available(void) { return 0; }
int learned_prep_bf16(void) { return -2; }
int learned_scores_bf16(void) { return -2; }
#endif
