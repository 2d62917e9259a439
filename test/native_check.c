/* Compares two builds of the package's C kernels on fixed pseudo-random inputs: a reference build
 * (the generic variant) and a candidate (neon, avx2, ...), each given as a corr_kernel and an
 * sgm_kernel library.  test_isa.py runs it under qemu-aarch64 for the ARM variants, which this
 * machine cannot run natively, and natively for the x86 ones.
 *
 *     native_check REF_CORR.so REF_SGM.so CAND_CORR.so CAND_SGM.so
 *
 * Correlation scores must agree within 1e-4 (relative to the score's size), argmax and the SGM
 * outputs exactly.  Prints one line per check and "N passed, M failed"; exit status 1 on any
 * failure, 2 on a library that cannot be loaded. */
#include <dlfcn.h>
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

typedef int (*learned_fn)(const float *, const float *, const float *, long, const float *, const float *, long,
                          long, const float *, float, float *, float *, long *, float *, int, int, int, int, int);
typedef int (*inner_fn)(const float *, long, long, long, const float *, float *, float *, long *, float *, int, int,
                        int, int, int, int);
typedef int (*peak_fn)(const float *, int, int, int, int, float *, long *, float *);
typedef int (*cm_fn)(const float *, long, long, long, float *, long, long, int, int, int, int);
typedef int (*costs_fn)(const float *, uint16_t *, float *, float *, int, int, int, int, float, float);
typedef int (*costsdown_fn)(const float *, uint16_t *, float *, float *, uint16_t *, const uint8_t *, int, int, int,
                            int, int, float, float, int, int, int);
typedef int (*agg_fn)(const uint16_t *, uint16_t *, const uint8_t *, int, int, int, int, int, long, long, int, int,
                      int);
typedef int (*vert_fn)(const uint16_t *, uint16_t *, const uint8_t *, int, int, int, int, int, int, int, int, int,
                       int);
typedef int (*rows_fn)(const uint16_t *, uint16_t *, const uint8_t *, int, int, int, int, int, int, int, int32_t *,
                       float *, int32_t *);
typedef int (*lr_fn)(const int32_t *, const int32_t *, uint8_t *, int, int, int, int, float);
typedef int (*pprep_fn)(const float *, const float *, const float *, const uint8_t *, float, float, float *, float *,
                        float *, float *, float *, float *, float *, float *, float *, int, int, int);
typedef int (*pwin_fn)(const float *, const float *, float *, uint8_t *, float *, int, int, int, int, int, float);
typedef int (*pwarp_fn)(const float *, const float *, const float *, const float *, const float *, float *, float *,
                        int, int, int);
typedef int (*pstep_fn)(const float *, const float *, const float *, const float *, const float *, const float *,
                        const uint8_t *, const float *, const float *, float *, int, int, int, int, int, float, float,
                        float, float);
typedef const char *(*name_fn)(void);

typedef struct {
    const char *corr_name, *sgm_name;
    learned_fn learned, learned16;
    inner_fn inner;
    peak_fn peak;
    cm_fn cm;
    costs_fn costs;
    costsdown_fn costsdown;
    agg_fn agg;
    vert_fn vert;
    rows_fn rows;
    lr_fn lr;
    pprep_fn pprep;
    pwin_fn pwin;
    pwarp_fn pwarp;
    pstep_fn pstep;
} kernels;

static int passed, failed;

static void *sym(void *h, const char *name, const char *path) {
    void *f = dlsym(h, name);
    if (!f) {
        fprintf(stderr, "%s: no symbol %s\n", path, name);
        exit(2);
    }
    return f;
}

static kernels open_kernels(const char *corr, const char *sgm) {
    void *hc = dlopen(corr, RTLD_NOW | RTLD_LOCAL), *hs = dlopen(sgm, RTLD_NOW | RTLD_LOCAL);
    if (!hc || !hs) {
        fprintf(stderr, "cannot load: %s\n", dlerror());
        exit(2);
    }
    kernels k;
    k.corr_name = ((name_fn)sym(hc, "kernel_variant", corr))();
    k.sgm_name = ((name_fn)sym(hs, "kernel_variant", sgm))();
    k.learned = (learned_fn)sym(hc, "learned_scores", corr);
    k.learned16 = (learned_fn)sym(hc, "learned_scores_i16", corr);
    k.inner = (inner_fn)sym(hc, "inner_scores", corr);
    k.peak = (peak_fn)sym(hc, "peak_scores", corr);
    k.cm = (cm_fn)sym(hc, "to_channel_major", corr);
    k.costs = (costs_fn)sym(hs, "sgm_costs", sgm);
    k.costsdown = (costsdown_fn)sym(hs, "sgm_costs_down", sgm);
    k.agg = (agg_fn)sym(hs, "sgm_aggregate", sgm);
    k.vert = (vert_fn)sym(hs, "sgm_vertical", sgm);
    k.rows = (rows_fn)sym(hs, "sgm_rows", sgm);
    k.lr = (lr_fn)sym(hs, "sgm_lr_kind", sgm);
    k.pprep = (pprep_fn)sym(hs, "sgm_photo_prepare", sgm);
    k.pwin = (pwin_fn)sym(hs, "sgm_photo_windows", sgm);
    k.pwarp = (pwarp_fn)sym(hs, "sgm_photo_warp", sgm);
    k.pstep = (pstep_fn)sym(hs, "sgm_photo_step", sgm);
    return k;
}

static uint64_t rng_state = 0x9E3779B97F4A7C15ull;
static float frand(void) { /* xorshift64*, uniform in [-1, 1) */
    rng_state ^= rng_state >> 12;
    rng_state ^= rng_state << 25;
    rng_state ^= rng_state >> 27;
    return (float)((rng_state * 2685821657736338717ull) >> 40) / (float)(1 << 23) - 1.0f;
}
static float *frandn(size_t n, float scale) {
    float *p = malloc(n * sizeof(float));
    for (size_t i = 0; i < n; i++) p[i] = frand() * scale;
    return p;
}

static void report(const char *what, int ok, const char *detail) {
    printf("%s %s%s%s\n", ok ? "ok  " : "FAIL", what, detail[0] ? ": " : "", detail);
    if (ok) passed++; else failed++;
}

static void close_floats(const char *what, const float *a, const float *b, size_t n) {
    double worst = 0;
    size_t at = 0;
    for (size_t i = 0; i < n; i++) {
        double e = fabs((double)a[i] - b[i]) / (1.0 + fabs((double)a[i]));
        if (!(e <= worst)) { worst = e; at = i; }   /* NaN counts as the worst */
    }
    char d[128];
    snprintf(d, sizeof d, "max relative difference %.2e at %zu", worst, at);
    report(what, worst <= 1e-4, d);
}

/* as close_floats, where both may be NaN at the same places (and nowhere else) */
static void close_floats_nan(const char *what, const float *a, const float *b, size_t n) {
    double worst = 0;
    size_t at = 0;
    for (size_t i = 0; i < n; i++) {
        double e = isnan(a[i]) && isnan(b[i]) ? 0.0 : fabs((double)a[i] - b[i]) / (1.0 + fabs((double)a[i]));
        if (!(e <= worst)) { worst = e; at = i; }
    }
    char d[128];
    snprintf(d, sizeof d, "max relative difference %.2e at %zu", worst, at);
    report(what, worst <= 1e-4, d);
}

static void same_bytes(const char *what, const void *a, const void *b, size_t n) {
    report(what, memcmp(a, b, n) == 0, "");
}

/* The learned correlation at (rows, W, Hd, D): volume and peak modes. */
static void check_learned(kernels *r, kernels *c, int rows, int W, int Hd, int D) {
    const long a_cs = (long)rows * W, cw = W + D + 15, c_rs = cw, c_cs = (long)rows * cw;
    float *a = frandn(3 * (size_t)Hd * a_cs, 1.f), *b1 = frandn(Hd, 0.5f), *cc = frandn((size_t)Hd * c_cs, 1.f);
    float *v = frandn(3 * (size_t)Hd, 0.3f);
    const size_t n = (size_t)rows * W * (D + 1), px = (size_t)rows * W;
    float *o1 = malloc(n * 4), *o2 = malloc(n * 4), *pb1 = malloc(px * 4), *pb2 = malloc(px * 4);
    float *pl1 = malloc(px * 4), *pl2 = malloc(px * 4);
    long *pi1 = malloc(px * 8), *pi2 = malloc(px * 8);
    const float *a0 = a + Hd * a_cs, *aD = a + 2 * Hd * a_cs;
    char what[96];
    r->learned(a, a0, aD, a_cs, b1, cc, c_cs, c_rs, v, 0.25f, o1, NULL, NULL, NULL, 0, rows, W, Hd, D);
    c->learned(a, a0, aD, a_cs, b1, cc, c_cs, c_rs, v, 0.25f, o2, NULL, NULL, NULL, 0, rows, W, Hd, D);
    snprintf(what, sizeof what, "learned_scores volume W=%d Hd=%d D=%d", W, Hd, D);
    close_floats(what, o1, o2, n);
    r->learned(a, a0, aD, a_cs, b1, cc, c_cs, c_rs, v, 0.25f, NULL, pb1, pi1, pl1, 0, rows, W, Hd, D);
    c->learned(a, a0, aD, a_cs, b1, cc, c_cs, c_rs, v, 0.25f, NULL, pb2, pi2, pl2, 0, rows, W, Hd, D);
    snprintf(what, sizeof what, "learned_scores peak W=%d Hd=%d D=%d: best", W, Hd, D);
    close_floats(what, pb1, pb2, px);
    snprintf(what, sizeof what, "learned_scores peak W=%d Hd=%d D=%d: log-sum-exp", W, Hd, D);
    close_floats(what, pl1, pl2, px);
    snprintf(what, sizeof what, "learned_scores peak W=%d Hd=%d D=%d: argmax", W, Hd, D);
    same_bytes(what, pi1, pi2, px * 8);
    /* the int16 kernel: the same quantisation and exact integer sums in both builds, so only the
     * float epilogue (edges, scaling) may differ */
    r->learned16(a, a0, aD, a_cs, b1, cc, c_cs, c_rs, v, 0.25f, o1, NULL, NULL, NULL, 0, rows, W, Hd, D);
    c->learned16(a, a0, aD, a_cs, b1, cc, c_cs, c_rs, v, 0.25f, o2, NULL, NULL, NULL, 0, rows, W, Hd, D);
    snprintf(what, sizeof what, "learned_scores_i16 volume W=%d Hd=%d D=%d", W, Hd, D);
    close_floats(what, o1, o2, n);
    r->learned16(a, a0, aD, a_cs, b1, cc, c_cs, c_rs, v, 0.25f, NULL, pb1, pi1, pl1, 0, rows, W, Hd, D);
    c->learned16(a, a0, aD, a_cs, b1, cc, c_cs, c_rs, v, 0.25f, NULL, pb2, pi2, pl2, 0, rows, W, Hd, D);
    snprintf(what, sizeof what, "learned_scores_i16 peak W=%d Hd=%d D=%d: best", W, Hd, D);
    close_floats(what, pb1, pb2, px);
    /* o1 back to the fp32 volume, which the peak checks below read */
    r->learned(a, a0, aD, a_cs, b1, cc, c_cs, c_rs, v, 0.25f, o1, NULL, NULL, NULL, 0, rows, W, Hd, D);
    /* the peak routine on the reference's volume, in both builds */
    r->peak(o1, 0, rows, W, D, pb1, pi1, pl1);
    c->peak(o1, 0, rows, W, D, pb2, pi2, pl2);
    snprintf(what, sizeof what, "peak_scores W=%d D=%d", W, D);
    close_floats(what, pl1, pl2, px);
    same_bytes(what, pi1, pi2, px * 8);
    free(a); free(b1); free(cc); free(v); free(o1); free(o2);
    free(pb1); free(pb2); free(pl1); free(pl2); free(pi1); free(pi2);
}

static void check_inner(kernels *r, kernels *c, int rows, int W, int C, int D) {
    const int Wc = W + D + 15;
    float *a = frandn((size_t)C * rows * W, 1.f), *cc = frandn((size_t)rows * C * Wc, 1.f);
    const size_t n = (size_t)rows * W * (D + 1);
    float *o1 = malloc(n * 4), *o2 = malloc(n * 4);
    char what[96];
    r->inner(a, (long)rows * W, W, 1, cc, o1, NULL, NULL, NULL, 0, rows, W, C, Wc, D);
    c->inner(a, (long)rows * W, W, 1, cc, o2, NULL, NULL, NULL, 0, rows, W, C, Wc, D);
    snprintf(what, sizeof what, "inner_scores W=%d C=%d D=%d", W, C, D);
    close_floats(what, o1, o2, n);
    free(a); free(cc); free(o1); free(o2);
}

static void check_channel_major(kernels *r, kernels *c, int rows, int W, int C) {
    float *src = frandn((size_t)rows * W * C, 1.f);   /* channels_last: [r][x][ch] */
    float *d1 = calloc((size_t)C * rows * W, 4), *d2 = calloc((size_t)C * rows * W, 4);
    r->cm(src, 1, (long)W * C, C, d1, (long)rows * W, W, 0, rows, C, W);
    c->cm(src, 1, (long)W * C, C, d2, (long)rows * W, W, 0, rows, C, W);
    char what[96];
    snprintf(what, sizeof what, "to_channel_major W=%d C=%d", W, C);
    same_bytes(what, d1, d2, (size_t)C * rows * W * 4);
    free(src); free(d1); free(d2);
}

/* SGM on a random volume with NaN and +inf scores: costs, the aggregation of every direction,
 * the horizontal passes with their readout, and the left-right classification; all exact. */
static void check_sgm(kernels *r, kernels *c, int H, int W, int D) {
    const int n = D + 1;
    const size_t vn = (size_t)H * W * n, px = (size_t)H * W;
    float *vol = frandn(vn, 5.f);
    for (size_t i = 0; i < vn; i += 17) vol[i] = NAN;
    for (int d = 0; d < n; d++) vol[vn - n + d] = INFINITY;
    uint8_t *gray = malloc(px);
    for (size_t i = 0; i < px; i++) gray[i] = (uint8_t)((frand() + 1.f) * 127.f);
    uint16_t *c1 = malloc(vn * 2), *c2 = malloc(vn * 2), *s1 = malloc(vn * 2), *s2 = malloc(vn * 2);
    float *b1 = malloc(px * 4), *b2 = malloc(px * 4), *f1 = malloc(px * 4), *f2 = malloc(px * 4);
    int32_t *l1 = malloc(px * 4), *l2 = malloc(px * 4), *q1 = malloc(px * 4), *q2 = malloc(px * 4);
    uint8_t *k1 = malloc(px), *k2 = malloc(px);
    char what[96];
    float *e1 = malloc(px * 4), *e2 = malloc(px * 4);
    r->costs(vol, c1, b1, e1, 0, H, W, D, 6.0f, 16.0f);
    c->costs(vol, c2, b2, e2, 0, H, W, D, 6.0f, 16.0f);
    snprintf(what, sizeof what, "sgm_costs %dx%d D=%d", W, H, D);
    same_bytes(what, c1, c2, vn * 2);
    same_bytes(what, b1, b2, px * 4);
    snprintf(what, sizeof what, "sgm_costs log-sum-exp %dx%d D=%d", W, H, D);
    close_floats_nan(what, e1, e2, px);
    {   /* the fused costs + first vertical pass, columns split in two as the threads do */
        uint16_t *c3 = malloc(vn * 2), *s3 = malloc(vn * 2), *s4 = malloc(vn * 2);
        float *b3 = malloc(px * 4), *e3 = malloc(px * 4);
        c->costsdown(vol, c3, b3, e3, s3, gray, H, W, D, 0, W / 2, 6.0f, 16.0f, 24, 160, 8);
        c->costsdown(vol, c3, b3, e3, s3, gray, H, W, D, W / 2, W, 6.0f, 16.0f, 24, 160, 8);
        r->vert(c1, s4, gray, H, W, D, 1, 0, W, 24, 160, 8, 1);
        snprintf(what, sizeof what, "sgm_costs_down = sgm_costs + sgm_vertical %dx%d D=%d", W, H, D);
        same_bytes(what, c3, c1, vn * 2);
        same_bytes(what, b3, b1, px * 4);
        same_bytes(what, s3, s4, vn * 2);
        close_floats_nan(what, e3, e1, px);
        free(c3); free(s3); free(s4); free(b3); free(e3);
    }
    free(e1);
    free(e2);
    static const int dirs[4][2] = {{1, 1}, {1, -1}, {-1, 1}, {-1, -1}};
    for (int init = 1; init >= 0; init--) {   /* vertical passes: S = L, then S += L */
        r->vert(c1, s1, gray, H, W, D, init ? 1 : -1, 0, W, 24, 160, 8, init);
        c->vert(c1, s2, gray, H, W, D, init ? 1 : -1, 0, W, 24, 160, 8, init);
    }
    for (int k = 0; k < 4; k++) {   /* the diagonals, every line of each */
        long lines = W + (long)(H - 1);
        r->agg(c1, s1, gray, H, W, D, dirs[k][0], dirs[k][1], 0, lines, 24, 160, 8);
        c->agg(c1, s2, gray, H, W, D, dirs[k][0], dirs[k][1], 0, lines, 24, 160, 8);
    }
    r->rows(c1, s1, gray, 0, H, W, D, 24, 160, 8, l1, f1, q1);
    c->rows(c1, s2, gray, 0, H, W, D, 24, 160, 8, l2, f2, q2);
    snprintf(what, sizeof what, "sgm aggregation, 8 paths, %dx%d D=%d", W, H, D);
    same_bytes(what, s1, s2, vn * 2);
    snprintf(what, sizeof what, "sgm readout %dx%d D=%d", W, H, D);
    same_bytes(what, l1, l2, px * 4);
    same_bytes(what, f1, f2, px * 4);
    same_bytes(what, q1, q2, px * 4);
    r->lr(l1, q1, k1, 0, H, W, D, 1.0f);
    c->lr(l1, q1, k2, 0, H, W, D, 1.0f);
    snprintf(what, sizeof what, "sgm_lr_kind %dx%d D=%d", W, H, D);
    same_bytes(what, k1, k2, px);
    free(vol); free(gray); free(c1); free(c2); free(s1); free(s2); free(b1); free(b2);
    free(f1); free(f2); free(l1); free(l2); free(q1); free(q2); free(k1); free(k2);
}

/* The photometric alignment's four kernels, two iterations, rows split in two as the threads do. */
static void check_photo(kernels *r, kernels *c, int H, int W, int rad) {
    const size_t px = (size_t)H * W;
    float *left = frandn(px, 40.f), *right = frandn(px, 40.f), *d0 = malloc(px * 4);
    uint8_t *valid = malloc(px);
    for (size_t i = 0; i < px; i++) {   /* right(x) = left(x + 3) + noise: the true disparity 3 */
        const int x = (int)(i % W);
        d0[i] = 3.f + 0.6f * frand();
        valid[i] = frand() > -0.6f;
        right[i] = left[i - x + (x + 3 < W ? x + 3 : W - 1)] + 0.05f * right[i];
    }
    kernels *k2[2] = {r, c};
    float *a[2][13];
    uint8_t *en[2];
    for (int v = 0; v < 2; v++) {
        for (int j = 0; j < 13; j++) a[v][j] = malloc(px * 4);
        en[v] = malloc(px);
        /* R fR G fG d m lm lo hi | inv mean_l | rw gw */
        float **t = a[v];
        const int half = H / 2;
        for (int part = 0; part < 2; part++) {
            int r0 = part ? half : 0, r1 = part ? H : half;
            k2[v]->pprep(left, right, d0, valid, 1.5f, 0.75f, t[0], t[1], t[2], t[3], t[4], t[5], t[6], t[7], t[8], r0, r1, W);
        }
        for (int part = 0; part < 2; part++) {
            int r0 = part ? half : 0, r1 = part ? H : half;
            k2[v]->pwin(t[5], t[6], t[9], en[v], t[10], r0, r1, H, W, rad, 0.5f);
        }
        for (int it = 0; it < 2; it++) {
            for (int part = 0; part < 2; part++) {
                int r0 = part ? half : 0, r1 = part ? H : half;
                k2[v]->pwarp(t[0], t[1], t[2], t[3], t[4], t[11], t[12], r0, r1, W);
            }
            for (int part = 0; part < 2; part++) {
                int r0 = part ? half : 0, r1 = part ? H : half;
                k2[v]->pstep(t[11], t[12], t[5], t[6], t[9], t[10], en[v], t[7], t[8], t[4], r0, r1, H, W, rad, 0.5f,
                             1e-3f, 0.5f, 2.0f);
            }
        }
    }
    char what[96];
    snprintf(what, sizeof what, "sgm_photo windows %dx%d r=%d", W, H, rad);
    close_floats(what, a[0][10], a[1][10], px);
    same_bytes(what, en[0], en[1], px);
    snprintf(what, sizeof what, "sgm_photo disparities %dx%d r=%d", W, H, rad);
    close_floats(what, a[0][4], a[1][4], px);
    size_t moved = 0, n_valid = 0;
    for (size_t i = 0; i < px; i++) {
        n_valid += valid[i];
        moved += valid[i] && fabsf(a[0][4][i] - d0[i]) > 1e-3f;
    }
    char d[64];
    snprintf(d, sizeof d, "%zu of %zu valid pixels moved", moved, n_valid);
    snprintf(what, sizeof what, "sgm_photo moves most disparities %dx%d r=%d", W, H, rad);
    report(what, 2 * moved > n_valid, d);
    for (int v = 0; v < 2; v++) {
        for (int j = 0; j < 13; j++) free(a[v][j]);
        free(en[v]);
    }
    free(left); free(right); free(d0); free(valid);
}

int main(int argc, char **argv) {
    if (argc != 5) {
        fprintf(stderr, "usage: %s REF_CORR.so REF_SGM.so CAND_CORR.so CAND_SGM.so\n", argv[0]);
        return 2;
    }
    kernels ref = open_kernels(argv[1], argv[2]), cand = open_kernels(argv[3], argv[4]);
    printf("reference: %s / %s, candidate: %s / %s\n", ref.corr_name, ref.sgm_name, cand.corr_name, cand.sgm_name);
    /* {rows, W, hidden (2 theta), D}; {2, 213, 32, 43}: the fast profile's (theta 16, a VGA row at
       a third of the resolution, D 128 / 3); {1, 320, 64, 64}: balanced's (theta 32, at half) */
    static const int learned_cases[][4] = {{2, 5, 16, 1}, {3, 37, 32, 7}, {2, 90, 128, 64}, {1, 300, 128, 228},
                                           {2, 21, 7, 9}, {2, 213, 32, 43}, {1, 320, 64, 64}};
    for (int i = 0; i < 7; i++)
        check_learned(&ref, &cand, learned_cases[i][0], learned_cases[i][1], learned_cases[i][2], learned_cases[i][3]);
    check_inner(&ref, &cand, 2, 37, 16, 7);
    check_inner(&ref, &cand, 2, 130, 64, 100);
    check_channel_major(&ref, &cand, 3, 70, 64);
    check_channel_major(&ref, &cand, 2, 13, 5);
    check_sgm(&ref, &cand, 7, 9, 4);
    check_sgm(&ref, &cand, 20, 31, 12);
    check_sgm(&ref, &cand, 9, 3, 6);
    check_sgm(&ref, &cand, 16, 120, 64);
    check_photo(&ref, &cand, 17, 45, 4);
    check_photo(&ref, &cand, 30, 80, 2);
    printf("%d passed, %d failed\n", passed, failed);
    return failed ? 1 : 0;
}
