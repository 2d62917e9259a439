/* Fused learned-correlation scores (DESIGN.md section 3), compiled on first use by native.py.
 *
 * For every left pixel x of a row and every window position i = D - d:
 *     g_t(i) = sum_ch v[t][ch] * relu(a[ch](x) + b1[ch] + c[ch](x + i))      t = 0, 1, 2
 * and at the edges d = 0 / d = D, where the hidden layer saw
 * one tap fewer, the same with a0 + c0 / aD + cD; then with d = D - i
 *     s(d) = b2 + g_0(d - 1) + g_1(d) + g_2(d + 1)                            (zero outside 0..D)
 *
 * Why C and not inductor: the channel sum has to stay in registers while the loop runs along d.
 * Up to fifteen accumulators (3 taps x 5 vectors of 16 disparities) make every channel four
 * broadcasts and five add/max/3-FMA groups, which neither the eager form nor inductor's generated
 * loop reaches.
 * GCC vector extensions keep it portable: 16-float vectors are split into whatever SIMD width
 * -march=native offers (AVX-512, AVX2, NEON).
 *
 * Layouts (float32), for rows r of a chunk, channels ch < Hd:
 *     a, a0, aD  [ch * a_cs + r * W + x]        left terms, channel-major (straight from a GEMM)
 *     b1         [ch]                          hidden bias
 *     c          [(r * Hd + ch) * Wc + col]     right term; the i-order window of x is col = x .. x + D,
 *                                              Wc >= W + D + 15 (the last vector may read past D: zeros)
 *     c0, cD     [(r * Hd + ch) * W + x]        right terms at d = 0 and d = D
 *     v          [t * Hd + ch]                  output-layer taps
 *     out        [(r * W + x) * (D + 1) + d]    scores in d-order
 */
#include <stdlib.h>
#include <string.h>
#ifdef __AVX512F__
#include <immintrin.h>
#endif

typedef float vf __attribute__((vector_size(64)));
typedef float vfu __attribute__((vector_size(64), aligned(4)));   /* unaligned loads */
typedef int vi __attribute__((vector_size(64)));

#define VL 16

static inline vf relu_add(vf c, vf a) {
    vf h = c + a;
#ifdef __AVX512F__
    return (vf)_mm512_max_ps((__m512)h, _mm512_setzero_ps());   /* one uop instead of compare + mask */
#else
    vi keep = h > (vf){0};
    return (vf)((vi)h & keep);
#endif
}

static inline vf bcast(float s) {
    return (vf){s, s, s, s, s, s, s, s, s, s, s, s, s, s, s, s};
}

/* g[t][i] for i in [i0, i0 + NB * VL) of one pixel */
#define BLOCK(NB)                                                                    \
    do {                                                                             \
        vf acc0[NB], acc1[NB], acc2[NB];                                             \
        for (int k = 0; k < NB; k++) acc0[k] = acc1[k] = acc2[k] = bcast(0.f);       \
        for (int ch = 0; ch < Hd; ch++) {                                            \
            const vf A = bcast(ap[ch * a_cs] + b1[ch]);                                              \
            const vf V0 = bcast(v[ch]), V1 = bcast(v[Hd + ch]), V2 = bcast(v[2 * Hd + ch]); \
            const float *cp = crow + (size_t)ch * Wc + x + i0;                       \
            for (int k = 0; k < NB; k++) {                                           \
                vf h = relu_add(*(const vfu *)(cp + k * VL), A);                     \
                acc0[k] += V0 * h;                                                   \
                acc1[k] += V1 * h;                                                   \
                acc2[k] += V2 * h;                                                   \
            }                                                                        \
        }                                                                            \
        for (int k = 0; k < NB; k++) {                                               \
            memcpy(g0b + i0 + k * VL, &acc0[k], sizeof(vf));                         \
            memcpy(g1b + i0 + k * VL, &acc1[k], sizeof(vf));                         \
            memcpy(g2b + i0 + k * VL, &acc2[k], sizeof(vf));                         \
        }                                                                            \
        i0 += NB * VL;                                                               \
    } while (0)

/* the three tap products at d = 0 or d = D for every x of row r: e[t * W + x] */
static void edge_products(const float *a, long a_cs, const float *b1, const float *c, const float *v, float *e,
                          int r, int W, int Hd) {
    int x = 0;
    for (; x + VL <= W; x += VL) {
        vf acc0 = bcast(0.f), acc1 = bcast(0.f), acc2 = bcast(0.f);
        for (int ch = 0; ch < Hd; ch++) {
            const vf A = *(const vfu *)(a + ch * a_cs + (long)r * W + x) + bcast(b1[ch]);
            vf h = relu_add(*(const vfu *)(c + ((long)r * Hd + ch) * W + x), A);
            acc0 += bcast(v[ch]) * h;
            acc1 += bcast(v[Hd + ch]) * h;
            acc2 += bcast(v[2 * Hd + ch]) * h;
        }
        memcpy(e + x, &acc0, sizeof(vf));
        memcpy(e + W + x, &acc1, sizeof(vf));
        memcpy(e + 2 * W + x, &acc2, sizeof(vf));
    }
    for (; x < W; x++) {
        float s0 = 0.f, s1 = 0.f, s2 = 0.f;
        for (int ch = 0; ch < Hd; ch++) {
            float h = a[ch * a_cs + (long)r * W + x] + b1[ch] + c[((long)r * Hd + ch) * W + x];
            h = h > 0.f ? h : 0.f;
            s0 += v[ch] * h;
            s1 += v[Hd + ch] * h;
            s2 += v[2 * Hd + ch] * h;
        }
        e[x] = s0;
        e[W + x] = s1;
        e[2 * W + x] = s2;
    }
}

/* Rows [r0, r1) of the chunk.  Returns 0, or -1 when scratch memory could not be allocated. */
int learned_scores(const float *a, const float *a0, const float *aD, long a_cs, const float *b1,
                   const float *c, const float *c0, const float *cD, const float *v,
                   float b2, float *out, int r0, int r1, int W, int Hd, int Wc, int D) {
    const int n = D + 1;
    const int npad = (n + VL - 1) / VL * VL;
    float *buf = (float *)malloc(sizeof(float) * (3 * (size_t)npad + 6 * (size_t)W));
    if (!buf) return -1;
    float *g0b = buf, *g1b = buf + npad, *g2b = buf + 2 * npad;
    float *e0 = buf + 3 * npad, *eD = e0 + 3 * W;
    for (int r = r0; r < r1; r++) {
        const float *crow = c + (size_t)r * Hd * Wc;
        edge_products(a0, a_cs, b1, c0, v, e0, r, W, Hd);
        edge_products(aD, a_cs, b1, cD, v, eD, r, W, Hd);
        for (int x = 0; x < W; x++) {
            const float *ap = a + (long)r * W + x;   /* channel ch at ap[ch * a_cs] */
            /* blocks of up to 5 vectors: 15 accumulators + 4 broadcasts fit AVX-512's 32 registers,
             * and D + 1 = 229 (KITTI) or 65 pads to whole blocks of 5 */
            int i0 = 0;
            while (npad - i0 >= 5 * VL) BLOCK(5);
            switch ((npad - i0) / VL) {
                case 4: BLOCK(4); break;
                case 3: BLOCK(3); break;
                case 2: BLOCK(2); break;
                case 1: BLOCK(1); break;
                default: break;
            }
            /* d = D - i; the edges come from the one-tap-fewer products */
            g0b[D] = e0[x]; g1b[D] = e0[W + x]; g2b[D] = e0[2 * W + x];    /* i = D <-> d = 0 */
            g0b[0] = eD[x]; g1b[0] = eD[W + x]; g2b[0] = eD[2 * W + x];    /* i = 0 <-> d = D */
            float *o = out + ((size_t)r * W + x) * n;
            for (int d = 0; d <= D; d++) {
                const int i = D - d;
                float s = b2 + g1b[i];
                if (d > 0) s += g0b[i + 1];     /* tap k = -1 at d - 1 */
                if (d < D) s += g2b[i - 1];     /* tap k = +1 at d + 1 */
                o[d] = s;
            }
        }
    }
    free(buf);
    return 0;
}

/* Inner product s(d) = sum_ch a[ch](x) * c[ch](x + D - d): the same window walk with one FMA per
 * element instead of add + max + 3 FMAs.  a at [ch * a_cs + r * a_rs + x * a_xs] (any strided view
 * of the left features: channels_last, cropped), c as above with Hd = C channels. */
int inner_scores(const float *a, long a_cs, long a_rs, long a_xs, const float *c, float *out,
                 int r0, int r1, int W, int C, int Wc, int D) {
    const int n = D + 1;
    const int npad = (n + VL - 1) / VL * VL;
    float *g = (float *)malloc(sizeof(float) * (size_t)npad);
    if (!g) return -1;
    for (int r = r0; r < r1; r++) {
        const float *crow = c + (size_t)r * C * Wc;
        for (int x = 0; x < W; x++) {
            const float *ap = a + (long)r * a_rs + (long)x * a_xs;
            int i0 = 0;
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
            float *o = out + ((size_t)r * W + x) * n;
            for (int d = 0; d <= D; d++) o[d] = g[D - d];
        }
    }
    free(g);
    return 0;
}
