/* Lock-in room: the one pass over a chunk of float32 samples, as one read of each row.
 *
 * For each channel row y[c, 0:m] of a chunk this computes, while the row is in cache:
 *   - its range: lo[c] = min(lo[c], row), hi[c] = max(hi[c], row), a NaN sticking;
 *   - its products with the design's base chunk: prod[c, j] = sum_i y[c, i] base[i, j] (double),
 *     for nc columns, a multiple of 16 up to 64 (0: none, the caller's BLAS does them);
 *   - its segment sums: parts[c, s, 0:3] = sum over the L samples of segment s of
 *     y * (kern[l, 0], kern[l, 1], kern[l, 2]), for the m / L whole segments.
 *
 * numpy makes four reads of every sample (two reductions, a GEMM, a batched matmul
 * of 3 columns); this makes one, and the segment sums ride on the GEMM's broadcasts
 * as one more 16-lane FMA per sample. Written with GCC's vector
 * extensions for AVX-512 alone: with 256-bit registers the blocks below spill.
 * megcal_pass_supported() says whether this CPU has it; the lock-in uses numpy
 * where it does not, or where this file was not built. No Python API: loaded
 * with ctypes.
 */
#include <stddef.h>
#include <string.h>

typedef float v16 __attribute__((vector_size(64)));
typedef float v8 __attribute__((vector_size(32)));
typedef double d8 __attribute__((vector_size(64)));
typedef int i16 __attribute__((vector_size(64)));
#define AVX512 __attribute__((target("avx512f,fma")))
#define INLINE static inline __attribute__((always_inline)) AVX512

INLINE v16 load16(const float *p) { v16 v; memcpy(&v, p, sizeof v); return v; }
INLINE d8 load8d(const double *p) { d8 v; memcpy(&v, p, sizeof v); return v; }
INLINE void store8d(double *p, d8 v) { memcpy(p, &v, sizeof v); }

/* p[0:16] += a, in double */
INLINE void add_double(double *p, v16 a)
{
    v8 low = __builtin_shufflevector(a, a, 0, 1, 2, 3, 4, 5, 6, 7), high = __builtin_shufflevector(a, a, 8, 9, 10, 11, 12, 13, 14, 15);
    store8d(p, load8d(p) + __builtin_convertvector(low, d8));
    store8d(p + 8, load8d(p + 8) + __builtin_convertvector(high, d8));
}

/* the smaller (larger) of a and b, a NaN in either winning */
INLINE v16 vmin(v16 a, v16 b) { i16 t = (b < a) | (b != b); return (v16)(((i16)b & t) | ((i16)a & ~t)); }
INLINE v16 vmax(v16 a, v16 b) { i16 t = (b > a) | (b != b); return (v16)(((i16)b & t) | ((i16)a & ~t)); }

INLINE void row_range(const float *row, ptrdiff_t m, float *lo, float *hi)
{
    float mn = *lo, mx = *hi;
    ptrdiff_t i = 0;
    if (m >= 16) {
        v16 a = load16(row), b = a;
        for (i = 16; i + 16 <= m; i += 16) {
            v16 v = load16(row + i);
            a = vmin(a, v);
            b = vmax(b, v);
        }
        for (int j = 0; j < 16; j++) {
            if (a[j] < mn || a[j] != a[j]) mn = a[j];
            if (b[j] > mx || b[j] != b[j]) mx = b[j];
        }
    }
    for (; i < m; i++) {
        float v = row[i];
        if (v < mn || v != v) mn = v;
        if (v > mx || v != v) mx = v;
    }
    *lo = mn;
    *hi = mx;
}

/* each segment's float32 products join the chunk's in double: float32 sums of 16 segments at a time
   moved amplitudes by half their sd under 2 nT offsets; so summed, 10x closer than sgemm's */
#define FLUSH_INTO(CB, NV)                                                                                       \
    for (int c = 0; c < CB; c++)                                                                                 \
        for (int v = 0; v < NV; v++) {                                                                           \
            add_double(prod + c * nc + 16 * v, acc[c][v]);                                                       \
            acc[c][v] = (v16){};                                                                                 \
        }

/* CB rows at once against NV vectors of 16 base columns: CB (NV + 1) accumulators in registers */
#define DEFINE_BLOCK(CB, NV)                                                                                     \
    INLINE void block_##CB##_##NV(const float *y, ptrdiff_t ys, ptrdiff_t m, const float *base, ptrdiff_t nc,    \
                                  const float *kern, ptrdiff_t L, double *prod, float *parts, ptrdiff_t pr,      \
                                  float *lo, float *hi)                                                          \
    {                                                                                                            \
        const float *row[CB];                                                                                    \
        v16 acc[CB][NV + 1], seg[CB];                                                                            \
        for (int c = 0; c < CB; c++) {                                                                           \
            row[c] = y + c * ys;                                                                                 \
            for (int v = 0; v < NV; v++) acc[c][v] = (v16){};                                                    \
            memset(prod + c * nc, 0, sizeof(double) * 16 * NV);                                                  \
        }                                                                                                        \
        ptrdiff_t k = m / L, i = 0;                                                                              \
        for (ptrdiff_t s = 0; s < k; s++) {                                                                      \
            for (int c = 0; c < CB; c++) seg[c] = (v16){};                                                       \
            for (ptrdiff_t l = 0; l < L; l++, i++) {                                                             \
                const float *b = base + i * nc;                                                                  \
                v16 kv = load16(kern + 16 * l), bv[NV + 1];                                                      \
                for (int v = 0; v < NV; v++) bv[v] = load16(b + 16 * v);                                         \
                _Pragma("GCC unroll 8") for (int c = 0; c < CB; c++) {                                          \
                    v16 x = row[c][i] - (v16){}; /* a broadcast: x - 0 is x, -0 too */                          \
                    for (int v = 0; v < NV; v++) acc[c][v] += x * bv[v];                                         \
                    seg[c] += x * kv;                                                                            \
                }                                                                                                \
            }                                                                                                    \
            for (int c = 0; c < CB; c++) {                                                                       \
                float *p = parts + c * pr + 3 * s;                                                               \
                p[0] = seg[c][0], p[1] = seg[c][1], p[2] = seg[c][2];                                            \
            }                                                                                                    \
            FLUSH_INTO(CB, NV)                                                                                   \
        }                                                                                                        \
        for (; NV && i < m; i++) { /* the samples after the last whole segment */                               \
            const float *b = base + i * nc;                                                                      \
            v16 bv[NV + 1];                                                                                      \
            for (int v = 0; v < NV; v++) bv[v] = load16(b + 16 * v);                                             \
            for (int c = 0; c < CB; c++) {                                                                       \
                v16 x = row[c][i] - (v16){};                                                                     \
                for (int v = 0; v < NV; v++) acc[c][v] += x * bv[v];                                             \
            }                                                                                                    \
        }                                                                                                        \
        FLUSH_INTO(CB, NV)                                                                                       \
        for (int c = 0; c < CB; c++)                                                                             \
            row_range(row[c], m, lo + c, hi + c); /* from cache: the products read the rows from memory */      \
    }

/* rows per block, by base vectors: what fits the 32 vector registers of AVX-512 */
DEFINE_BLOCK(8, 0)
DEFINE_BLOCK(8, 1)
DEFINE_BLOCK(8, 2)
DEFINE_BLOCK(6, 3)
DEFINE_BLOCK(4, 4)
DEFINE_BLOCK(1, 0)
DEFINE_BLOCK(1, 1)
DEFINE_BLOCK(1, 2)
DEFINE_BLOCK(1, 3)
DEFINE_BLOCK(1, 4)

#define RUN(CB, NV)                                                                                              \
    for (; c + CB <= n_ch; c += CB)                                                                              \
        block_##CB##_##NV(y + c * ys, ys, m, base, nc, kern, L, prod + c * nc, parts + c * pr, pr, lo + c, hi + c)

/* Returns 0, or -1 when nc is not a multiple of 16 in [0, 64]. */
int megcal_pass_supported(void)
{
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("fma");
}

AVX512 int megcal_pass_f32(const float *y, ptrdiff_t ys, ptrdiff_t n_ch, ptrdiff_t m, const float *base, ptrdiff_t nc,
                    const float *kern, ptrdiff_t L, double *prod, float *parts, ptrdiff_t pr, float *lo, float *hi)
{
    ptrdiff_t c = 0;
    switch (nc) {
    case 0: RUN(8, 0); RUN(1, 0); break;
    case 16: RUN(8, 1); RUN(1, 1); break;
    case 32: RUN(8, 2); RUN(1, 2); break;
    case 48: RUN(6, 3); RUN(1, 3); break;
    case 64: RUN(4, 4); RUN(1, 4); break;
    default: return -1;
    }
    return 0;
}
