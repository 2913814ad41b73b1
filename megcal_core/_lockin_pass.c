/* Lock-in room: the one pass over a chunk of float32 samples, as one read of each row.
 *
 * For each channel row y[c, 0:m] of a chunk this computes, while the row is in cache:
 *   - its range: lo[c] = min(lo[c], row), hi[c] = max(hi[c], row), a NaN sticking;
 *   - its products with the design's base chunk, less the channel's reference ref[c]:
 *     prod[c, j] = sum_i (y[c, i] - ref[c]) base[i, j] (double),
 *     for nc = 16, 32, 48 or 64 columns;
 *   - its segment sums, for the m / L whole segments: pairs[c, s, 0:2] = the sums over the L
 *     samples of segment s of x cos(w l) and -x sin(w l), and plain[c, s] that of x, with
 *     x = y - ref[c], l from the segment's start and w the centre's; from the products with
 *     the base columns cols[0] = sin(w t), cols[1] = cos(w t) and cols[2] = 1 (t from the
 *     chunk's start) over each segment.
 *
 * numpy makes five reads of every sample (two reductions, a GEMM, two batched matmuls with
 * the segment kernels); this makes one, and the segment sums are products it makes anyway,
 * summed a segment at a time. Written with GCC's vector extensions for AVX-512 alone: with
 * 256-bit registers the blocks below spill.
 * A design wider than 64 columns (a block's) has its products made by BLAS's GEMM,
 * faster there, and megcal_segments_f32 makes the rest in one read.
 * megcal_pass_supported() says whether this CPU has AVX-512; the lock-in uses numpy
 * where it does not, or where this file was not built. No Python API: loaded
 * with ctypes.
 */
#include <immintrin.h>
#include <stddef.h>
#include <string.h>

#if defined(__FINITE_MATH_ONLY__) && __FINITE_MATH_ONLY__
#error "the range's NaN test (v != v) needs IEEE comparisons: build without -ffast-math or -ffinite-math-only"
#endif

typedef float v16 __attribute__((vector_size(64)));
typedef float v8 __attribute__((vector_size(32)));
typedef double d8 __attribute__((vector_size(64)));
typedef int i16 __attribute__((vector_size(64)));
#define AVX512 __attribute__((target("avx512f,fma")))
#define INLINE static inline __attribute__((always_inline)) AVX512

INLINE v16 load16(const float *p) { v16 v; memcpy(&v, p, sizeof v); return v; }
INLINE void store16(float *p, v16 v) { memcpy(p, &v, sizeof v); }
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

/* the range of row[0:m] into lo, hi, and when out is not NULL the row less r into out[0:m] */
INLINE void shift_range(const float *row, ptrdiff_t m, float r, float *out, float *lo, float *hi)
{
    float mn = *lo, mx = *hi;
    ptrdiff_t i = 0;
    if (m >= 16) {
        v16 a = load16(row), b = a;
        for (i = 0; i + 16 <= m; i += 16) {
            v16 v = load16(row + i);
            a = vmin(a, v);
            b = vmax(b, v);
            if (out) store16(out + i, v - r);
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
        if (out) out[i] = v - r;
    }
    *lo = mn;
    *hi = mx;
}

/* CB rows at once against NV vectors of 16 base columns, CB NV accumulators in registers, emptied
   at the end of each segment: its products join the chunk's in double (float32 sums of 16 segments at
   a time moved amplitudes by half their sd under 2 nT offsets; so summed, 10x closer than sgemm's),
   and three of them are the segment's sums. */
#define DEFINE_BLOCK(CB, NV)                                                                                     \
    INLINE void block_##CB##_##NV(const float *y, ptrdiff_t ys, ptrdiff_t m, const float *ref, const float *base, \
                                  ptrdiff_t nc, const ptrdiff_t *cols, ptrdiff_t L, double *prod, float *pairs,  \
                                  ptrdiff_t pp, float *plain, ptrdiff_t pq, float *lo, float *hi, float *scratch) \
    {                                                                                                            \
        const float *row[CB];                                                                                    \
        v16 acc[CB][NV];                                                                                         \
        float last[16 * NV]; /* one row's products over the segment just summed */                              \
        for (int c = 0; c < CB; c++) {                                                                           \
            row[c] = y + c * ys;                                                                                 \
            if (ref[c] != 0) { /* its range, and the row less its reference into the scratch rows */           \
                shift_range(row[c], m, ref[c], scratch + c * m, lo + c, hi + c);                                 \
                row[c] = scratch + c * m;                                                                        \
            }                                                                                                    \
            for (int v = 0; v < NV; v++) acc[c][v] = (v16){};                                                    \
            memset(prod + c * nc, 0, sizeof(double) * 16 * NV);                                                  \
        }                                                                                                        \
        ptrdiff_t k = m / L, i = 0;                                                                              \
        for (ptrdiff_t s = 0; s <= k; s++) {                                                                     \
            ptrdiff_t end = s < k ? i + L : m; /* after the last whole segment, the samples left */             \
            float sn = s < k ? base[i * nc + cols[0]] : 0, cs = s < k ? base[i * nc + cols[1]] : 0; /* its start's */ \
            for (; i < end; i++) {                                                                               \
                const float *b = base + i * nc;                                                                  \
                v16 bv[NV];                                                                                      \
                for (int v = 0; v < NV; v++) bv[v] = load16(b + 16 * v);                                         \
                _Pragma("GCC unroll 12") for (int c = 0; c < CB; c++) {                                         \
                    v16 x = row[c][i] - (v16){}; /* a broadcast: x - 0 is x, -0 too */                          \
                    for (int v = 0; v < NV; v++) acc[c][v] += x * bv[v];                                         \
                }                                                                                                \
            }                                                                                                    \
            for (int c = 0; c < CB; c++) {                                                                       \
                for (int v = 0; v < NV; v++) {                                                                   \
                    memcpy(last + 16 * v, &acc[c][v], sizeof(v16));                                              \
                    add_double(prod + c * nc + 16 * v, acc[c][v]);                                               \
                    acc[c][v] = (v16){};                                                                         \
                }                                                                                                \
                if (s < k) { /* sin and cos in chunk time turned to the segment's start, and the plain sum */   \
                    float S = last[cols[0]], C = last[cols[1]], *p = pairs + c * pp + 2 * s;                     \
                    p[0] = C * cs + S * sn, p[1] = C * sn - S * cs, plain[c * pq + s] = last[cols[2]];           \
                }                                                                                                \
            }                                                                                                    \
        }                                                                                                        \
        for (int c = 0; c < CB; c++) /* from cache: the products read the rows from memory */                  \
            if (ref[c] == 0) shift_range(row[c], m, 0, NULL, lo + c, hi + c);                                    \
    }

/* rows per block, by base vectors: what fits the 32 vector registers of AVX-512 */
DEFINE_BLOCK(12, 1)
DEFINE_BLOCK(12, 2)
DEFINE_BLOCK(8, 3)
DEFINE_BLOCK(6, 4)
DEFINE_BLOCK(1, 1)
DEFINE_BLOCK(1, 2)
DEFINE_BLOCK(1, 3)
DEFINE_BLOCK(1, 4)

#define RUN(CB, NV)                                                                                              \
    for (; c + CB <= n_ch; c += CB)                                                                              \
        block_##CB##_##NV(y + c * ys, ys, m, ref + c, base, nc, cols, L, prod + c * nc, pairs + c * pp, pp,         \
                          plain + c * pq, pq, lo + c, hi + c, scratch)

int megcal_pass_supported(void)
{
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("fma");
}

/* For a design wider than 64 columns (a block's, whose products BLAS's GEMM makes): each row's range
   and its segment sums alone, in one read: 16 segments at a time, their l-th samples gathered
   (stride L), against kernel[2 l] = cos(w l), kernel[2 l + 1] = -sin(w l); pairs and plain as
   megcal_pass_f32 writes them. numpy's two reductions and two segment matmuls read each row four times. */
AVX512 void megcal_segments_f32(const float *y, ptrdiff_t ys, ptrdiff_t n_ch, ptrdiff_t m, const float *ref,
                                const float *kernel, ptrdiff_t L, float *pairs, ptrdiff_t pp, float *plain, ptrdiff_t pq,
                                float *lo, float *hi)
{
    ptrdiff_t k = m / L;
    __m512i index = _mm512_mullo_epi32(_mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0), _mm512_set1_epi32((int)L));
    /* re and im interleaved: the first 8 of each, then the last 8 */
    __m512i first = _mm512_set_epi32(23, 7, 22, 6, 21, 5, 20, 4, 19, 3, 18, 2, 17, 1, 16, 0);
    __m512i last = _mm512_set_epi32(31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8);
    for (ptrdiff_t c = 0; c < n_ch; c++) {
        const float *row = y + c * ys;
        float r = ref[c], *pair = pairs + c * pp, *sum = plain + c * pq;
        shift_range(row, m, 0, NULL, lo + c, hi + c);
        ptrdiff_t s = 0;
        for (; s + 16 <= k; s += 16) {
            __m512 re = _mm512_setzero_ps(), im = re, total = re;
            for (ptrdiff_t l = 0; l < L; l++) {
                __m512 x = _mm512_sub_ps(_mm512_i32gather_ps(index, row + s * L + l, 4), _mm512_set1_ps(r));
                re = _mm512_fmadd_ps(x, _mm512_set1_ps(kernel[2 * l]), re);
                im = _mm512_fmadd_ps(x, _mm512_set1_ps(kernel[2 * l + 1]), im);
                total = _mm512_add_ps(total, x);
            }
            _mm512_storeu_ps(pair + 2 * s, _mm512_permutex2var_ps(re, first, im));
            _mm512_storeu_ps(pair + 2 * s + 16, _mm512_permutex2var_ps(re, last, im));
            _mm512_storeu_ps(sum + s, total);
        }
        for (; s < k; s++) {
            float re = 0, im = 0, total = 0;
            for (ptrdiff_t l = 0; l < L; l++) {
                float x = row[s * L + l] - r;
                re += x * kernel[2 * l], im += x * kernel[2 * l + 1], total += x;
            }
            pair[2 * s] = re, pair[2 * s + 1] = im, sum[s] = total;
        }
    }
}

/* scratch: 12 m floats (lockin.COMPILED_BLOCK_ROWS), the rows of one block less their references. Returns 0, or -1 when nc is not
   16, 32, 48 or 64. */
AVX512 int megcal_pass_f32(const float *y, ptrdiff_t ys, ptrdiff_t n_ch, ptrdiff_t m, const float *ref,
                           const float *base, ptrdiff_t nc, const ptrdiff_t *cols, ptrdiff_t L, double *prod,
                           float *pairs, ptrdiff_t pp, float *plain, ptrdiff_t pq, float *lo, float *hi, float *scratch)
{
    ptrdiff_t c = 0;
    switch (nc) {
    case 16: RUN(12, 1); RUN(1, 1); break;
    case 32: RUN(12, 2); RUN(1, 2); break;
    case 48: RUN(8, 3); RUN(1, 3); break;
    case 64: RUN(6, 4); RUN(1, 4); break;
    default: return -1;
    }
    return 0;
}
