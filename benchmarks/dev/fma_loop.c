/* The learned-correlation kernel's inner loop with its data in L1: the rate this machine gives that
 * instruction mix (per channel: 3 + 6 broadcasts, 6 loads, 6 max, 18 FMAs on 18 accumulators).
 *
 *     gcc -O3 -march=native -o /tmp/fma_loop benchmarks/dev/fma_loop.c && /tmp/fma_loop
 *
 * Prints 16-wide FMAs per second for one thread; run two at once (`/tmp/fma_loop & /tmp/fma_loop`)
 * to see what the two cores give together.  Compare with corr_kernel.c's rate in the pipeline. */
#include <stdio.h>
#include <time.h>
#ifdef __AVX512F__
#include <immintrin.h>
#endif

typedef float vf __attribute__((vector_size(64)));
typedef float vfu __attribute__((vector_size(64), aligned(4)));
typedef int vi __attribute__((vector_size(64)));

static inline vf bcast(float s) { return (vf){s, s, s, s, s, s, s, s, s, s, s, s, s, s, s, s}; }
static inline vf vmax(vf x, vf y) {   /* as in corr_kernel.c */
#ifdef __AVX512F__
    return (vf)_mm512_max_ps((__m512)x, (__m512)y);
#else
    vi keep = x > y;
    return (vf)(((vi)x & keep) | ((vi)y & ~keep));
#endif
}
static double now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec + t.tv_nsec * 1e-9;
}

static float c[128 * 64 + 64], v[3 * 128], na[128 * 8];

int main(void) {
    for (int i = 0; i < 128 * 64 + 64; i++) c[i] = (i % 7) * 0.01f;
    for (int i = 0; i < 3 * 128; i++) v[i] = 0.001f * (i % 5);
    for (int i = 0; i < 128 * 8; i++) na[i] = 0.002f * (i % 3);
    const long iters = 200000;
    vf acc[6][3];
    for (int q = 0; q < 6; q++)
        for (int t = 0; t < 3; t++) acc[q][t] = bcast(0.f);
    double t0 = now();
    for (long it = 0; it < iters; it++) {
        const float *cp = c, *np = na;
        for (int ch = 0; ch < 128; ch++) {
            const vf V0 = bcast(v[ch]), V1 = bcast(v[128 + ch]), V2 = bcast(v[256 + ch]);
            for (int q = 0; q < 6; q++) {
                vf m = vmax(*(const vfu *)(cp + q), bcast(np[q]));
                acc[q][0] += V0 * m;
                acc[q][1] += V1 * m;
                acc[q][2] += V2 * m;
            }
            cp += 64;
            np += 8;
        }
        __asm__ volatile("" ::: "memory");
    }
    double dt = now() - t0;
    float s = 0.f;
    for (int q = 0; q < 6; q++)
        for (int t = 0; t < 3; t++)
            for (int l = 0; l < 16; l++) s += acc[q][t][l];
    printf("%.2f G 16-wide FMAs/s, one thread (checksum %g)\n", iters * 128.0 * 18 / dt / 1e9, s);
    return 0;
}
