/* Hand-written AVX2 kernels for benchmarks/forward_bound.py: the best case for fusing the U-Net's
 * elementwise work on this kind of CPU. Not part of the package; the benchmark compiles this file
 * with `cc -O3 -mavx2 -mfma -shared -fPIC` when a compiler and an AVX2 CPU are there.
 *
 *   silu(x, y, n)            y = x / (1 + exp(-x)), n % 8 == 0
 *   norm_silu(x, y, rows, W, L, e, p, gamma, beta, eps)
 *                            for each row r of W floats (W in 16, 32, 48, 64; rows % 8 == 0):
 *                            h = x[r] + e[r / L] + p[r % L]   (e [rows / L, W], p [L, W]; either NULL)
 *                            y[r] = SiLU(gamma * (h - mean(h)) / sqrt(var(h) + eps) + beta)
 *                            i.e. one pass for the residual block's embedding adds, LayerNorm and SiLU.
 *
 * exp: Cody-Waite reduction x = n ln2 + r, a degree-7 polynomial for e^r, 2^n through the exponent
 * bits (about 2e-7 relative error, as the benchmark checks against torch). The row statistics of
 * 8 rows are reduced together (one horizontal-add tree, one vector sqrt and division for 8 rows),
 * so short rows do not serialise on scalar sqrt/div latency.
 */
#include <immintrin.h>

static inline __m256 exp_ps(__m256 x) {
    x = _mm256_min_ps(_mm256_max_ps(x, _mm256_set1_ps(-87.3f)), _mm256_set1_ps(88.3f));
    __m256 n = _mm256_round_ps(_mm256_mul_ps(x, _mm256_set1_ps(1.44269504088896341f)),
                               _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    __m256 r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693359375f), x);
    r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.12194440e-4f), r);
    __m256 q = _mm256_set1_ps(1.9875691500e-4f);
    q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(1.3981999507e-3f));
    q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(8.3334519073e-3f));
    q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(4.1665795894e-2f));
    q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(1.6666665459e-1f));
    q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(5.0000001201e-1f));
    q = _mm256_fmadd_ps(q, _mm256_mul_ps(r, r), _mm256_add_ps(r, _mm256_set1_ps(1.0f)));
    __m256i e = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
    return _mm256_mul_ps(q, _mm256_castsi256_ps(e));
}

static inline __m256 silu_ps(__m256 v) {
    __m256 e = exp_ps(_mm256_sub_ps(_mm256_setzero_ps(), v));
    return _mm256_div_ps(v, _mm256_add_ps(e, _mm256_set1_ps(1.0f)));
}

/* lane i of the result: the sum of the 8 lanes of a[i] */
static inline __m256 lane_sums(const __m256 *a) {
    __m256 b0 = _mm256_hadd_ps(a[0], a[1]), b1 = _mm256_hadd_ps(a[2], a[3]);
    __m256 b2 = _mm256_hadd_ps(a[4], a[5]), b3 = _mm256_hadd_ps(a[6], a[7]);
    __m256 c0 = _mm256_hadd_ps(b0, b1), c1 = _mm256_hadd_ps(b2, b3);
    return _mm256_add_ps(_mm256_permute2f128_ps(c0, c1, 0x20), _mm256_permute2f128_ps(c0, c1, 0x31));
}

static inline __m256 lane(__m256 v, int i) { return _mm256_permutevar8x32_ps(v, _mm256_set1_epi32(i)); }

void silu(const float *x, float *y, long n) {
    for (long i = 0; i + 8 <= n; i += 8) _mm256_storeu_ps(y + i, silu_ps(_mm256_loadu_ps(x + i)));
}

#define NORM_SILU(NV)                                                                              \
    static void norm_silu_##NV(const float *x, float *y, long rows, long L, const float *e,        \
                               const float *p, const float *gamma, const float *beta, float eps) { \
        enum { W = 8 * NV };                                                                       \
        const __m256 inv_w = _mm256_set1_ps(1.0f / W);                                             \
        float h[8 * W] __attribute__((aligned(32)));                                               \
        __m256 acc[8];                                                                             \
        long b = 0, t = 0; /* row r = b L + t: sample b, step t (no division per row) */          \
        for (long r0 = 0; r0 + 8 <= rows; r0 += 8) {                                               \
            for (int i = 0; i < 8; i++) { /* h = x + e + p, and its row sums */                    \
                const float *xr = x + (r0 + i) * W, *er = e ? e + b * W : 0, *pr = p ? p + t * W : 0; \
                __m256 s = _mm256_setzero_ps();                                                    \
                for (int j = 0; j < NV; j++) {                                                     \
                    __m256 a = _mm256_loadu_ps(xr + 8 * j);                                        \
                    if (er) a = _mm256_add_ps(a, _mm256_loadu_ps(er + 8 * j));                     \
                    if (pr) a = _mm256_add_ps(a, _mm256_loadu_ps(pr + 8 * j));                     \
                    _mm256_store_ps(h + i * W + 8 * j, a);                                         \
                    s = _mm256_add_ps(s, a);                                                       \
                }                                                                                  \
                acc[i] = s;                                                                        \
                if (++t == L) { t = 0; b++; }                                                      \
            }                                                                                      \
            __m256 mean = _mm256_mul_ps(lane_sums(acc), inv_w);                                    \
            for (int i = 0; i < 8; i++) { /* centred sums of squares */                            \
                __m256 m = lane(mean, i), s = _mm256_setzero_ps();                                 \
                for (int j = 0; j < NV; j++) {                                                     \
                    __m256 d = _mm256_sub_ps(_mm256_load_ps(h + i * W + 8 * j), m);                \
                    s = _mm256_fmadd_ps(d, d, s);                                                  \
                }                                                                                  \
                acc[i] = s;                                                                        \
            }                                                                                      \
            __m256 var = _mm256_fmadd_ps(lane_sums(acc), inv_w, _mm256_set1_ps(eps));              \
            __m256 rstd = _mm256_div_ps(_mm256_set1_ps(1.0f), _mm256_sqrt_ps(var));                \
            for (int i = 0; i < 8; i++) { /* affine, SiLU */                                       \
                __m256 m = lane(mean, i), rs = lane(rstd, i);                                      \
                for (int j = 0; j < NV; j++) {                                                     \
                    __m256 d = _mm256_mul_ps(_mm256_sub_ps(_mm256_load_ps(h + i * W + 8 * j), m), rs); \
                    __m256 a = _mm256_fmadd_ps(d, _mm256_loadu_ps(gamma + 8 * j), _mm256_loadu_ps(beta + 8 * j)); \
                    _mm256_storeu_ps(y + (r0 + i) * W + 8 * j, silu_ps(a));                        \
                }                                                                                  \
            }                                                                                      \
        }                                                                                          \
    }

NORM_SILU(2)
NORM_SILU(4)
NORM_SILU(6)
NORM_SILU(8)

/* 0 on success, 1 for a width or row count it does not handle */
int norm_silu(const float *x, float *y, long rows, long W, long L, const float *e, const float *p,
              const float *gamma, const float *beta, float eps) {
    if (rows % 8 || L < 1) return 1;
    switch (W) {
        case 16: norm_silu_2(x, y, rows, L, e, p, gamma, beta, eps); return 0;
        case 32: norm_silu_4(x, y, rows, L, e, p, gamma, beta, eps); return 0;
        case 48: norm_silu_6(x, y, rows, L, e, p, gamma, beta, eps); return 0;
        case 64: norm_silu_8(x, y, rows, L, e, p, gamma, beta, eps); return 0;
    }
    return 1;
}
