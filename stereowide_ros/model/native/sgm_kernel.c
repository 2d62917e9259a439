/* Semi-global matching on the network's matching cost (docs/design.md, "Regularisation"),
 * compiled on first use by loader.py like corr_kernel.c.  model/sgm.py holds the numpy reference
 * that every function here must match bit for bit (the tests compare them).
 *
 * Layouts: volumes are (rows, W, D + 1) in d-order, pixel-major, so one pixel's costs are one
 * contiguous run of D + 1 values (what both the aggregation and the readout walk along).
 *   cost  uint16  quantised matching cost, 0 = the pixel's best score
 *   S     uint16  sum over the paths of L_r
 * Integer arithmetic throughout: the caller bounds cost <= 1024 and P2 <= 4096 (quantised), so
 * L_r <= cost_max + P2 <= 5120 and 8 paths sum to <= 40960 < 65536.
 * Plain loops over d: with -O3 and the variant's target flags (native/isa.py) GCC vectorises them
 * (vpminuw over 16 uint16 lanes with AVX2, 32 with AVX-512BW, 8 with NEON).  Built with
 * -ffp-contract=off: sgm_costs must round as the numpy reference, never through an FMA.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define SENTINEL 16383u   /* L outside 0..D: larger than any L + P1, no uint16 overflow */

/* Quantised cost of rows r0..r1 of a (rows, W, D + 1) float32 score volume:
 *   cost(d) = nearbyint(min(best - s(d), cap) * q)   for d <= x with s(d) finite
 *           = nearbyint(cap * q)                       otherwise (d > x looks past the border)
 * best = the largest finite score over d <= min(D, x); pbest gets it (NAN when there is none).
 * plse (unless NULL) gets the log-sum-exp of the finite scores over d <= min(D, x), for the
 * confidence, NAN where one of them is NaN or +inf or none is finite: computed here while the
 * pixel's scores are in cache, instead of another pass over the whole float volume. */
#ifndef SW_VBYTES
#define SW_VBYTES 16
#endif
#ifndef SW_ISA_NAME
#define SW_ISA_NAME "generic"
#endif
typedef float vf __attribute__((vector_size(SW_VBYTES)));
typedef int vi __attribute__((vector_size(SW_VBYTES)));
typedef unsigned vu32 __attribute__((vector_size(SW_VBYTES)));
typedef uint16_t vu16 __attribute__((vector_size(SW_VBYTES / 2)));
#define VL (SW_VBYTES / 4)

/* Which variant this library is (the loader and the tests check it). */
const char *kernel_variant(void) { return SW_ISA_NAME; }

static inline vf vload(const float *p) {
    vf v;
    memcpy(&v, p, sizeof v);
    return v;
}

static inline vf vsel(vi m, vf a, vf b) {
    return (vf)(((vi)a & m) | ((vi)b & ~m));
}

/* exp(x) for x <= 0, ~1 ulp, 0 below -87.3: corr_kernel.c's vexp_nonpos (Cephes' expf
 * polynomial after x = k ln2 + f, k rounded by adding 1.5 * 2^23, 2^k by an integer add; about 26
 * instructions a vector of scores, against 38 for the earlier floor-based form), repeated because
 * each library is built from its one source file (loader.py hashes it).  Callers compile it with
 * FMA contraction. */
static inline vf vexp_nonpos(vf x) {
    const vf lo = (vf){} - 87.33654f, magic = (vf){} + 12582912.0f;
    /* no clamp: the lanes below lo (-inf included) compute garbage bits, masked out at the end */
    const vi under = x < lo;
    const vf t = x * 1.44269504088896341f + magic;   /* k + magic, k = rint(x / ln2) in [-126, 0] */
    const vf k = t - magic;
    const vf f = x - k * 0.693359375f + k * 2.12194440e-4f;   /* Cody-Waite: ln2 in two parts */
    vf p = (vf){} + 1.9875691500e-4f;
    p = p * f + 1.3981999507e-3f;
    p = p * f + 8.3334519073e-3f;
    p = p * f + 4.1665795894e-2f;
    p = p * f + 1.6666665459e-1f;
    p = p * f + 5.0000001201e-1f;
    p = p * (f * f) + f + 1.0f;                        /* e^f in [0.7, 1.42] */
    /* k in the exponent field, in unsigned arithmetic: a negative int's left shift is undefined in C,
     * and so is the int subtraction's overflow in the masked lanes (x below about -8.7e6) */
    const vu32 e2k = ((vu32)t - (vu32)magic) << 23;
    return (vf)(((vu32)p + e2k) & ~(vu32)under);        /* p * 2^k, normal for k >= -126 */
}

/* log-sum-exp of the finite s[0..m] (their maximum is best, finite), NAN when one of them is NaN
 * or +inf.  A second walk over the pixel's scores while they are in L1; compiled with FMA
 * contraction (the costs' rounding needs none of it, this polynomial runs at half speed without).
 * ``finite``: the caller saw only finite scores in s[0..m], so no lane needs a check. */
static __attribute__((noinline, optimize("fp-contract=fast"))) float pixel_lse(const float *s, int m, float best,
                                                                              int finite) {
    const vf B = (vf){} + best, ninf = (vf){} - INFINITY;
    vf acc = (vf){};
    vi bad = (vi){};
    int d = 0;
    if (finite)
        for (; d + VL <= m + 1; d += VL) acc += vexp_nonpos(vload(s + d) - B);
    else
        for (; d + VL <= m + 1; d += VL) {
            const vf v = vload(s + d);
            bad |= (v != v) | (v == INFINITY);
            acc += vexp_nonpos(vsel(v - v == 0.0f, v - B, ninf));
        }
    float sum = 0.0f;
    int isbad = 0;
    for (int i = 0; i < VL; i++) {
        sum += acc[i];
        isbad |= bad[i];
    }
    if (d <= m) {   /* the last m + 1 - d scores as one vector, the other lanes -inf (exp gives 0) */
        vf v = ninf;
        memcpy(&v, s + d, sizeof(float) * (size_t)(m + 1 - d));
        vi b = (v != v) | (v == INFINITY);
        vf e = vexp_nonpos(vsel(v - v == 0.0f, v - B, ninf));
        for (int i = 0; i < VL; i++) {
            sum += e[i];
            isbad |= b[i];
        }
    }
    return isbad ? NAN : best + logf(sum);
}

/* One pixel's costs (see sgm_costs) from its scores s[0..D] at column x: c, and its best score and
 * log-sum-exp (plse NULL: none). */
static inline __attribute__((always_inline)) void pixel_costs(const float *s, uint16_t *c, int x, int D, float cap,
                                                              float q, float *pbest, float *plse) {
    const int n = D + 1, m = x < D ? x : D;
    const float capq = nearbyintf(cap * q);
    const vf ninf = (vf){} - INFINITY, vcap = (vf){} + cap, vq = (vf){} + q, vcapq = (vf){} + capq;
    /* round to nearest even for 0 <= t < 2^22: the same result as nearbyintf */
    const vf magic = (vf){} + 12582912.0f;
    vi lane;
    for (int i = 0; i < VL; i++)
        lane[i] = i;
    /* best: the largest finite score over d <= m (s - s == 0 exactly when s is finite) */
    vf vb = ninf;
    vi fin = ~(vi){};   /* lanes that saw only finite scores (lets the log-sum-exp skip its checks) */
    int d = 0;
    for (; d + VL <= m + 1; d += VL) {
        vf v = vload(s + d);
        vi f = v - v == 0.0f;
        fin &= f;
        vb = vsel(f & (v > vb), v, vb);
    }
    float best = -INFINITY;
    int finite = 1;
    for (int i = 0; i < VL; i++) {
        best = vb[i] > best ? vb[i] : best;
        finite &= fin[i] != 0;
    }
    for (; d <= m; d++) {
        finite &= s[d] - s[d] == 0.0f;
        if (s[d] - s[d] == 0.0f && s[d] > best)
            best = s[d];
    }
    const int any = best > -INFINITY;
    *pbest = any ? best : NAN;
    const vf vbest = (vf){} + best;
    d = 0;
    for (; d + VL <= n; d += VL) {
        vf v = vload(s + d);
        vi ok = (v - v == 0.0f) & ((lane + d) <= m);
        vf t = vbest - v;
        t = vsel(t < vcap, t, vcap) * vq;
        t = (t + magic) - magic;
        t = vsel(ok, t, vcapq);
        /* through int32: GCC turns a float -> uint16 vector conversion into one scalar
         * conversion per lane (5x the pass's time), float -> int32 -> uint16 into two */
        vu16 u = __builtin_convertvector(__builtin_convertvector(t, vi), vu16);
        memcpy(c + d, &u, sizeof u);
    }
    for (; d < n; d++) {
        if (d > m || !(s[d] - s[d] == 0.0f)) {
            c[d] = (uint16_t)capq;
        } else {
            float v = best - s[d];
            v = v < cap ? v : cap;
            c[d] = (uint16_t)nearbyintf(v * q);
        }
    }
    if (plse)
        *plse = any ? pixel_lse(s, m, best, finite) : NAN;
}

int sgm_costs(const float *vol, uint16_t *cost, float *pbest, float *plse, int r0, int r1, int W, int D, float cap,
              float q) {
    const int n = D + 1;
    for (long p = (long)r0 * W; p < (long)r1 * W; p++)
        pixel_costs(vol + p * n, cost + p * n, (int)(p % W), D, cap, q, pbest + p, plse ? plse + p : NULL);
    return 0;
}

/* One step of the recursion for one pixel: cur[1..n] = L(p, .), S(p, .) += L (or = L with init),
 * from prev[1..n] = L(p - r, .) whose minimum is mn; prev[0] and prev[n + 1] hold SENTINEL.
 * Returns min_d L(p, d). */
static inline __attribute__((always_inline)) uint16_t sgm_step(const uint16_t *restrict c, const uint16_t *restrict prev,
                                                               uint16_t *restrict cur, uint16_t *restrict s, int n,
                                                               uint16_t mn, int p2e, int p1, int init) {
    const uint16_t lim = (uint16_t)(mn + p2e), base = mn, P1 = (uint16_t)p1;
    uint16_t nm = 0xFFFF;
    for (int d = 0; d < n; d++) {
        uint16_t a = prev[d + 1];
        uint16_t b = (uint16_t)(prev[d] + P1);
        uint16_t e = (uint16_t)(prev[d + 2] + P1);
        uint16_t v = a < b ? a : b;
        v = v < e ? v : e;
        v = v < lim ? v : lim;
        uint16_t l = (uint16_t)(c[d] + v - base);
        cur[d + 1] = l;
        s[d] = init ? l : (uint16_t)(s[d] + l);
        nm = l < nm ? l : nm;
    }
    return nm;
}

/* First pixel of a path: L = C. */
static inline __attribute__((always_inline)) uint16_t sgm_first(const uint16_t *restrict c, uint16_t *restrict cur,
                                                                uint16_t *restrict s, int n, int init) {
    uint16_t mn = 0xFFFF;
    for (int d = 0; d < n; d++) {
        cur[d + 1] = c[d];
        s[d] = init ? c[d] : (uint16_t)(s[d] + c[d]);
        mn = c[d] < mn ? c[d] : mn;
    }
    return mn;
}

static inline int p2_eff(int p1, int p2, int kq, int g) {
    int p2e = kq ? (int)(((int64_t)p2 * 65280) / (65280 + (int64_t)kq * g)) : p2;
    return p2e < p1 ? p1 : p2e;
}

/* One aggregation direction (dy, dx), lines k0..k1 of it.  A line starts at each pixel whose
 * predecessor p - (dy, dx) lies outside the image: first the W lines starting on the start row
 * (when dy != 0), then the lines starting on the start column below / above it (when dx != 0).
 *   L(p, d) = C(p, d) + min(L(p', d), L(p', d -+ 1) + P1, min_k L(p', k) + P2') - min_k L(p', k)
 * with p' = p - r, L = C at a line's first pixel, and P2' = max(P1, P2 * 65280 / (65280 + kq * g)),
 * g = |gray(p) - gray(p')| (0..255): P2 shrinks across intensity edges when kq > 0.
 * S += L for every pixel visited. */
int sgm_aggregate(const uint16_t *cost, uint16_t *S, const uint8_t *gray, int H, int W, int D, int dy, int dx,
                  long k0, long k1, int p1, int p2, int kq) {
    const int n = D + 1;
    uint16_t *buf = malloc(sizeof(uint16_t) * 2 * (n + 2));
    if (!buf)
        return 1;
    uint16_t *prev = buf, *cur = buf + n + 2;
    const long row_lines = dy ? W : 0;
    for (long k = k0; k < k1; k++) {
        int y, x;
        if (k < row_lines) {
            y = dy > 0 ? 0 : H - 1;
            x = (int)k;
        } else {
            long j = k - row_lines;
            y = dy > 0 ? (int)j + 1 : dy < 0 ? H - 2 - (int)j : (int)j;
            x = dx > 0 ? 0 : W - 1;
        }
        long p = (long)y * W + x;
        prev[0] = prev[n + 1] = cur[0] = cur[n + 1] = SENTINEL;
        uint16_t mn = sgm_first(cost + p * n, prev, S + p * n, n, 0);
        int gprev = gray[p];
        for (y += dy, x += dx; y >= 0 && y < H && x >= 0 && x < W; y += dy, x += dx) {
            p = (long)y * W + x;
            int g = abs((int)gray[p] - gprev);
            gprev = gray[p];
            mn = sgm_step(cost + p * n, prev, cur, S + p * n, n, mn, p2_eff(p1, p2, kq, g), p1, 0);
            uint16_t *t = prev;
            prev = cur;
            cur = t;
        }
    }
    free(buf);
    return 0;
}

/* Readout of rows r0..r1 of the aggregated volume S:
 *   dl[p]  first argmin of S(p, d) over d <= min(D, x)
 *   off[p] parabola offset at dl (0 where dl is 0 or min(D, x) or the parabola is not convex),
 *          clamped to +-0.5 and rounded to 1/16 px
 *   dr[p]  first argmin over d <= min(D, W - 1 - x) of S(x + d, d): the right view's disparity
 *          (the right pixel x sees left pixel x + d at disparity d).  Gathered while walking the
 *          left pixels in order, so S is read sequentially once: for a right pixel, its candidates
 *          arrive in increasing d, and a strict < keeps the first argmin.
 * The right pixel xr = x - d is kept at k = W - 1 - xr = (W - 1 - x) + d, so that one left pixel's
 * candidates update a contiguous run rbest[k..k + m] in the order of its d: the loop vectorises
 * (a scalar walk over rbest[x - d] did not, and took as long as the 4-path aggregation).
 * scratch: 2 W uint16 (best value, its d). */
static void readout_row(const uint16_t *row, int W, int D, int32_t *dl, float *off, int32_t *drr, uint16_t *scratch) {
    const int n = D + 1;
    uint16_t *restrict rbest = scratch, *restrict rd = scratch + W;
    for (int k = 0; k < W; k++) {
        rbest[k] = 0xFFFF;
        rd[k] = 0;
    }
    for (int x = 0; x < W; x++) {
        const uint16_t *restrict s = row + (long)x * n;
        const int m = x < D ? x : D;
        uint16_t *restrict rb = rbest + (W - 1 - x), *restrict rdd = rd + (W - 1 - x);
        uint16_t bv = 0xFFFF;
        for (int d = 0; d <= m; d++) {
            const uint16_t v = s[d], r = rb[d];
            const int lt = v < r;
            rb[d] = lt ? v : r;
            rdd[d] = lt ? (uint16_t)d : rdd[d];
            bv = v < bv ? v : bv;
        }
        int bi = 0;
        while (s[bi] != bv)   /* the first d holding the minimum: it is among d <= m */
            bi++;
        dl[x] = bi;
        float o = 0.0f;
        if (bi > 0 && bi < m) {
            int lo = s[bi - 1], mid = s[bi], hi = s[bi + 1];
            int den = lo - 2 * mid + hi;
            if (den > 0) {
                o = 0.5f * (float)(lo - hi) / (float)den;
                o = o > 0.5f ? 0.5f : o < -0.5f ? -0.5f : o;
                o = nearbyintf(o * 16.0f) / 16.0f;
            }
        }
        off[x] = o;
    }
    for (int xr = 0; xr < W; xr++)
        drr[xr] = rd[W - 1 - xr];
}

int sgm_readout(const uint16_t *S, int r0, int r1, int W, int D, int32_t *dl, float *off, int32_t *dr) {
    uint16_t *rbest = malloc(sizeof(uint16_t) * 2 * (size_t)W);
    if (!rbest)
        return 1;
    for (int r = r0; r < r1; r++)
        readout_row(S + (long)r * W * (D + 1), W, D, dl + (long)r * W, off + (long)r * W, dr + (long)r * W, rbest);
    free(rbest);
    return 0;
}

/* Vertical paths over columns x0..x1 of every row, top to bottom (dy = 1) or bottom to top (-1),
 * a whole row segment at a time so that cost and S are read in memory order.  init: S = L
 * (the first direction; no zeroing pass over S).  With vol, each pixel's costs (and best score,
 * log-sum-exp) are first computed from its scores (pixel_costs), so the step reads them from L1
 * instead of the 200 MB cost volume coming back from memory (KITTI size); always inlined, so
 * each caller's vol test folds away. */
static inline __attribute__((always_inline)) int vertical(const float *vol, float *pbest, float *plse, float cap,
                                                          float q, uint16_t *cost, uint16_t *S, const uint8_t *gray,
                                                          int H, int W, int D, int dy, int x0, int x1, int p1, int p2,
                                                          int kq, int init) {
    const int n = D + 1, st = n + 2, nx = x1 - x0;
    if (nx <= 0 || H <= 0)
        return 0;
    uint16_t *buf = malloc(sizeof(uint16_t) * ((size_t)2 * nx * st + nx));
    if (!buf)
        return 1;
    uint16_t *prev = buf, *cur = buf + (size_t)nx * st, *mins = buf + (size_t)2 * nx * st;
#define COSTS(p, x) \
    if (vol) pixel_costs(vol + (p) * n, cost + (p) * n, (x), D, cap, q, pbest + (p), plse ? plse + (p) : NULL)
    int y = dy > 0 ? 0 : H - 1;
    for (int i = 0; i < nx; i++) {
        long p = (long)y * W + x0 + i;
        COSTS(p, x0 + i);
        prev[i * st] = prev[i * st + n + 1] = cur[i * st] = cur[i * st + n + 1] = SENTINEL;
        mins[i] = sgm_first(cost + p * n, prev + i * st, S + p * n, n, init);
    }
    for (y += dy; y >= 0 && y < H; y += dy) {
        for (int i = 0; i < nx; i++) {
            long p = (long)y * W + x0 + i;
            COSTS(p, x0 + i);
            int g = abs((int)gray[p] - (int)gray[p - (long)dy * W]);
            mins[i] = sgm_step(cost + p * n, prev + i * st, cur + i * st, S + p * n, n, mins[i], p2_eff(p1, p2, kq, g),
                               p1, init);
        }
        uint16_t *t = prev;
        prev = cur;
        cur = t;
    }
#undef COSTS
    free(buf);
    return 0;
}

int sgm_vertical(const uint16_t *cost, uint16_t *S, const uint8_t *gray, int H, int W, int D, int dy, int x0, int x1,
                 int p1, int p2, int kq, int init) {
    /* cost is only read when vol is NULL */
    return vertical(NULL, NULL, NULL, 0.f, 0.f, (uint16_t *)cost, S, gray, H, W, D, dy, x0, x1, p1, p2, kq, init);
}

/* sgm_costs and then sgm_vertical(dy = 1, init = 1), fused: the same outputs. */
int sgm_costs_down(const float *vol, uint16_t *cost, float *pbest, float *plse, uint16_t *S, const uint8_t *gray,
                   int H, int W, int D, int x0, int x1, float cap, float q, int p1, int p2, int kq) {
    return vertical(vol, pbest, plse, cap, q, cost, S, gray, H, W, D, 1, x0, x1, p1, p2, kq, 1);
}

/* The horizontal paths of rows r0..r1 (left to right, then right to left, S += L), and, when dl is
 * not NULL, each row's readout right after (sgm_readout's outputs) while the row is in cache. */
int sgm_rows(const uint16_t *cost, uint16_t *S, const uint8_t *gray, int r0, int r1, int W, int D, int p1, int p2,
             int kq, int32_t *dl, float *off, int32_t *dr) {
    const int n = D + 1;
    uint16_t *buf = malloc(sizeof(uint16_t) * ((size_t)2 * (n + 2) + 2 * (size_t)W));
    if (!buf)
        return 1;
    uint16_t *prev = buf, *cur = buf + n + 2, *rbest = buf + 2 * (n + 2);
    prev[0] = prev[n + 1] = cur[0] = cur[n + 1] = SENTINEL;
    for (int r = r0; r < r1; r++) {
        const long row = (long)r * W;
        for (int dir = 1; dir >= -1; dir -= 2) {
            int x = dir > 0 ? 0 : W - 1;
            uint16_t mn = sgm_first(cost + (row + x) * n, prev, S + (row + x) * n, n, 0);
            for (x += dir; x >= 0 && x < W; x += dir) {
                long p = row + x;
                int g = abs((int)gray[p] - (int)gray[p - dir]);
                mn = sgm_step(cost + p * n, prev, cur, S + p * n, n, mn, p2_eff(p1, p2, kq, g), p1, 0);
                uint16_t *t = prev;
                prev = cur;
                cur = t;
            }
        }
        if (dl)
            readout_row(S + row * n, W, D, dl + row, off + row, dr + row, rbest);
    }
    free(buf);
    return 0;
}

/* Left-right check of rows r0..r1 (tol in px): kind 0 where |dl(x) - dr(x - dl(x))| <= tol;
 * otherwise 1 (mismatch) when some d <= x has |d - dr(x - d)| <= tol, else 2 (occluded). */
int sgm_lr_kind(const int32_t *dl, const int32_t *dr, uint8_t *kind, int r0, int r1, int W, int D, float tol) {
    for (int r = r0; r < r1; r++) {
        const int32_t *l = dl + (long)r * W, *rr = dr + (long)r * W;
        uint8_t *k = kind + (long)r * W;
        for (int x = 0; x < W; x++) {
            int xr = x - l[x];
            xr = xr < 0 ? 0 : xr;
            if ((float)abs(l[x] - rr[xr]) <= tol) {
                k[x] = 0;
                continue;
            }
            int m = x < D ? x : D, found = 0;
            for (int d = 0; d <= m && !found; d++)
                found = (float)abs(d - rr[x - d]) <= tol;
            k[x] = found ? 1 : 2;
        }
    }
    return 0;
}

/* Hole filling of rows r0..r1 (docs/design.md): kind[p] 0 = valid, 1 = mismatch, 2 = occluded,
 * 3 = beyond the published range.
 * Mismatches take the lower median of the nearest valid (kind 0) disparity along each of 16
 * directions (MC-CNN); pixels with none stay unfilled (filled[p] = 0).  Reads only kind-0 pixels,
 * so rows are independent.  Occlusions are filled afterwards, along rows (sgm_fill_occluded). */
static const int DIRS[16][2] = {{0, 1}, {1, 2}, {1, 1}, {2, 1}, {1, 0}, {2, -1}, {1, -1}, {1, -2},
                                {0, -1}, {-1, -2}, {-1, -1}, {-2, -1}, {-1, 0}, {-2, 1}, {-1, 1}, {-1, 2}};

int sgm_fill_mismatch(const float *disp, const uint8_t *kind, float *out, uint8_t *filled, int r0, int r1, int H, int W) {
    float vals[16];
    for (int y = r0; y < r1; y++)
        for (int x = 0; x < W; x++) {
            long p = (long)y * W + x;
            out[p] = disp[p];
            filled[p] = 0;
            if (kind[p] != 1)
                continue;
            int nv = 0;
            for (int k = 0; k < 16; k++) {
                int yy = y + DIRS[k][0], xx = x + DIRS[k][1];
                while (yy >= 0 && yy < H && xx >= 0 && xx < W) {
                    long q = (long)yy * W + xx;
                    if (kind[q] == 0) {
                        vals[nv++] = disp[q];
                        break;
                    }
                    yy += DIRS[k][0];
                    xx += DIRS[k][1];
                }
            }
            if (nv == 0)
                continue;
            for (int i = 1; i < nv; i++) {   /* insertion sort: at most 16 values */
                float v = vals[i];
                int j = i - 1;
                while (j >= 0 && vals[j] > v) {
                    vals[j + 1] = vals[j];
                    j--;
                }
                vals[j + 1] = v;
            }
            out[p] = vals[(nv - 1) / 2];
            filled[p] = 1;
        }
    return 0;
}

/* Occluded pixels (kind 2) of rows r0..r1 take the smaller (background) of the nearest usable
 * disparities left and right of them along the row, as the KITTI devkit interpolates; usable =
 * valid or a filled mismatch (kind 3, beyond the published range, is neither filled nor used);
 * with only one side, that side's value. */
int sgm_fill_occluded(float *disp, const uint8_t *kind, uint8_t *filled, int r0, int r1, int W) {
    for (int y = r0; y < r1; y++) {
        float *d = disp + (long)y * W;
        const uint8_t *k = kind + (long)y * W;
        uint8_t *f = filled + (long)y * W;
        int x = 0;
        while (x < W) {
            if (!(k[x] >= 2 || (k[x] == 1 && !f[x]))) {
                x++;
                continue;
            }
            int e = x;
            while (e < W && (k[e] >= 2 || (k[e] == 1 && !f[e])))
                e++;
            /* [x, e) is a run of unusable pixels; fill its occluded ones */
            int has_l = x > 0, has_r = e < W;
            if (has_l || has_r) {
                float v = has_l && has_r ? fminf(d[x - 1], d[e]) : has_l ? d[x - 1] : d[e];
                for (int i = x; i < e; i++)
                    if (k[i] == 2) {
                        d[i] = v;
                        f[i] = 1;
                    }
            }
            x = e;
        }
    }
    return 0;
}

/* Photometric sub-pixel alignment (model/photometric.py: the numpy form `refine_numpy`, whose
 * steps these mirror, and the per-pixel reference).  One iteration is sgm_photo_warp over every
 * row, then sgm_photo_step; images are (H, W) float32, centred grey levels. */

/* rw, gw = R, G sampled at x - d (clamped to the image), linearly: v[x0] + a (v[x0 + 1] - v[x0]),
 * with the forward differences fR, fG precomputed (0 in the last column). */
int sgm_photo_warp(const float *R, const float *fR, const float *G, const float *fG, const float *d, float *rw,
                   float *gw, int r0, int r1, int W) {
    const float xmax = (float)(W - 1);
    for (long y = r0; y < r1; y++) {
        const long o = y * W;
        for (int x = 0; x < W; x++) {
            float xr = (float)x - d[o + x];
            xr = xr < 0.0f ? 0.0f : xr > xmax ? xmax : xr;
            const float f = floorf(xr);
            const long i = o + (long)f;
            const float a = xr - f;
            rw[o + x] = R[i] + a * fR[i];
            gw[o + x] = G[i] + a * fG[i];
        }
    }
    return 0;
}

#define PHOTO_K 7   /* window sums of m rw, m gw, m rw^2, m rw gw, m gw^2, lm rw, lm gw */

/* col[k][x] += sign * product k of row y (one loop over x per row: it vectorises) */
static void photo_accumulate(const float *rw, const float *gw, const float *m, const float *lm, long o, int W,
                             double *col, double sign) {
    double *restrict c0 = col, *restrict c1 = col + W, *restrict c2 = col + 2 * W, *restrict c3 = col + 3 * W;
    double *restrict c4 = col + 4 * W, *restrict c5 = col + 5 * W, *restrict c6 = col + 6 * W;
    for (int x = 0; x < W; x++) {
        const float r = rw[o + x], g = gw[o + x], mm = m[o + x], l = lm[o + x];
        c0[x] += sign * (double)(mm * r);
        c1[x] += sign * (double)(mm * g);
        c2[x] += sign * (double)((r * r) * mm);
        c3[x] += sign * (double)((r * g) * mm);
        c4[x] += sign * (double)((g * g) * mm);
        c5[x] += sign * (double)(l * r);
        c6[x] += sign * (double)(l * g);
    }
}

int sgm_photo_step(const float *rw, const float *gw, const float *m, const float *lm, const float *inv,
                   const float *mean_l, const uint8_t *enough, const float *lo, const float *hi, float *d, int r0,
                   int r1, int H, int W, int rad, float max_step, float min_gvar, float min_gain, float max_gain) {
    double *col = malloc(sizeof(double) * PHOTO_K * (size_t)W);
    if (!col)
        return 1;
    const int win = 2 * rad + 1;
    const double area_inv = 1.0 / ((double)win * win);
    memset(col, 0, sizeof(double) * PHOTO_K * (size_t)W);
    /* column sums of row r0 - 1's window, rows r0 - rad - 1 .. r0 + rad - 1 (inside the image);
     * each output row y adds row y + rad and drops row y - rad - 1 */
    for (int py = r0 - rad - 1; py < r0 + rad; py++)
        if (py >= 0 && py < H)
            photo_accumulate(rw, gw, m, lm, (long)py * W, W, col, 1.0);
    for (int y = r0; y < r1; y++) {
        const int add = y + rad, drop = y - rad - 1;
        if (add < H)
            photo_accumulate(rw, gw, m, lm, (long)add * W, W, col, 1.0);
        if (drop >= 0)
            photo_accumulate(rw, gw, m, lm, (long)drop * W, W, col, -1.0);
        double h[PHOTO_K] = {0};
        for (int x = 0; x < rad && x < W; x++)
            for (int k = 0; k < PHOTO_K; k++)
                h[k] += col[k * W + x];
        const long o = (long)y * W;
        for (int x = 0; x < W; x++) {
            if (x + rad < W)
                for (int k = 0; k < PHOTO_K; k++)
                    h[k] += col[k * W + x + rad];
            if (x - rad - 1 >= 0)
                for (int k = 0; k < PHOTO_K; k++)
                    h[k] -= col[k * W + x - rad - 1];
            float s[PHOTO_K];
            for (int k = 0; k < PHOTO_K; k++)
                s[k] = (float)(h[k] * area_inv) * inv[o + x];
            const float mr = s[0], mg = s[1], ml = mean_l[o + x];
            const float c_rr = s[2] - mr * mr, c_rg = s[3] - mr * mg, c_gg = s[4] - mg * mg;
            const float c_lr = s[5] - ml * mr, c_lg = s[6] - ml * mg;
            const float det = c_rr * c_gg - c_rg * c_rg;
            const float a = c_lr * c_gg - c_lg * c_rg;
            const int ok = c_gg > min_gvar && enough[o + x] && det > 0.0f && a > det * min_gain && a < det * max_gain;
            float delta = ok ? -((c_rr * c_lg - c_rg * c_lr) / a) : 0.0f;
            delta = delta < -max_step ? -max_step : delta > max_step ? max_step : delta;
            float v = d[o + x] + delta;
            v = v < lo[o + x] ? lo[o + x] : v;   /* np.clip: the lower bound, then the upper */
            v = v > hi[o + x] ? hi[o + x] : v;
            d[o + x] = v;
        }
    }
    free(col);
    return 0;
}

/* photometric._prepare, rows r0..r1, the row-local part: centred images L, R (minus c), R's
 * x-gradient G (central difference, one-sided at the ends), the forward differences fR, fG (0 in
 * the last column), d = d0 where valid else 0, the window mask m (valid and x - d inside the
 * right image), lm = L m, and the correction's bounds lo = max(d - maxc, 0), hi = d + maxc. */
int sgm_photo_prepare(const float *left, const float *right, const float *d0, const uint8_t *valid, float c,
                      float maxc, float *R, float *fR, float *G, float *fG, float *d, float *m, float *lm, float *lo,
                      float *hi, int r0, int r1, int W) {
    const float xmax = (float)(W - 1);
    for (long y = r0; y < r1; y++) {
        const long o = y * W;
        for (int x = 0; x < W; x++)
            R[o + x] = right[o + x] - c;
        for (int x = 1; x < W - 1; x++)
            G[o + x] = (R[o + x + 1] - R[o + x - 1]) * 0.5f;
        G[o] = R[o + 1] - R[o];
        G[o + W - 1] = R[o + W - 1] - R[o + W - 2];
        for (int x = 0; x < W - 1; x++) {
            fR[o + x] = R[o + x + 1] - R[o + x];
            fG[o + x] = G[o + x + 1] - G[o + x];
        }
        fR[o + W - 1] = fG[o + W - 1] = 0.0f;
        for (int x = 0; x < W; x++) {
            const float dv = valid[o + x] ? d0[o + x] : 0.0f;
            const float xr = (float)x - dv;
            const float mv = valid[o + x] && xr >= 0.0f && xr <= xmax ? 1.0f : 0.0f;
            d[o + x] = dv;
            m[o + x] = mv;
            lm[o + x] = (left[o + x] - c) * mv;
            const float l = dv - maxc;
            lo[o + x] = l > 0.0f ? l : 0.0f;
            hi[o + x] = dv + maxc;
        }
    }
    return 0;
}

/* photometric._prepare, rows r0..r1, the window part (after sgm_photo_prepare on every row): the
 * normalised box sums n = box(m), inv = 1 / max(n, 0.5 / win^2), enough = n >= min_share,
 * mean_l = box(lm) inv (running sums in double, as sgm_photo_step). */
int sgm_photo_windows(const float *m, const float *lm, float *inv, uint8_t *enough, float *mean_l, int r0, int r1,
                      int H, int W, int rad, float min_share) {
    double *col = calloc(2 * (size_t)W, sizeof(double));
    if (!col)
        return 1;
    const int win = 2 * rad + 1;
    const double area_inv = 1.0 / ((double)win * win);
    const float floor_n = 0.5f / (float)(win * win);
    /* column sums of row r0 - 1's window (rows r0 - rad - 1 .. r0 + rad - 1 inside the image);
     * each output row y adds row y + rad and drops row y - rad - 1 */
    for (int py = r0 - rad - 1; py < r0 + rad; py++)
        if (py >= 0 && py < H)
            for (int x = 0; x < W; x++) {
                col[x] += (double)m[(long)py * W + x];
                col[W + x] += (double)lm[(long)py * W + x];
            }
    for (int y = r0; y < r1; y++) {
        const int add = y + rad, drop = y - rad - 1;
        if (add < H)
            for (int x = 0; x < W; x++) {
                col[x] += (double)m[(long)add * W + x];
                col[W + x] += (double)lm[(long)add * W + x];
            }
        if (drop >= 0)
            for (int x = 0; x < W; x++) {
                col[x] -= (double)m[(long)drop * W + x];
                col[W + x] -= (double)lm[(long)drop * W + x];
            }
        double hm = 0.0, hl = 0.0;
        for (int x = 0; x < rad && x < W; x++) {
            hm += col[x];
            hl += col[W + x];
        }
        const long o = (long)y * W;
        for (int x = 0; x < W; x++) {
            if (x + rad < W) {
                hm += col[x + rad];
                hl += col[W + x + rad];
            }
            if (x - rad - 1 >= 0) {
                hm -= col[x - rad - 1];
                hl -= col[W + x - rad - 1];
            }
            const float n = (float)(hm * area_inv);
            const float iv = 1.0f / (n > floor_n ? n : floor_n);
            inv[o + x] = iv;
            enough[o + x] = n >= min_share;
            mean_l[o + x] = (float)(hl * area_inv) * iv;
        }
    }
    free(col);
    return 0;
}
