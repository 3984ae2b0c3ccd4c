/* Voxel scatter-average (docs/design.md, kernel family 2).
 *
 * points -> integer voxel indices (round(x / voxel_size)) -> one ulong key per point, packed
 * mixed-radix from (batch, i, j, k) relative to their minima so that key order is (b, i, j, k)
 * order -> stable radix sort (scan_sort.cl) -> segment heads -> per-voxel means gathered in
 * sorted order. Every sum runs in a fixed order with Kahan compensation: deterministic, no
 * float atomics. real_t is the feature type, point_t the point type (either may be double).
 */
#include "common.h"

#ifdef POINT_IS_DOUBLE
typedef double point_t;
#else
typedef float point_t;
#endif

/* Indices beyond +-2^30 would overflow the int32 coordinates once offsets are applied. */
#define INDEX_LIMIT 1073741824.0

/* From this magnitude on every point_t is an integer (2^23 in fp32, 2^52 in fp64). */
#ifdef POINT_IS_DOUBLE
#define POINT_EXACT 4503599627370496.0
#else
#define POINT_EXACT 8388608.0f
#endif

/* Round half to even, as rint and torch.round, without the builtin, which took about half of
 * voxel_quantize's time on PoCL (393k points, 2-core EPYC: 5.0 -> 2.9 ms on 3.1, 7.2 -> 3.0 ms
 * on 3.0). Adding and subtracting 2^23 (2^52) rounds in the default round-to-nearest-even
 * mode; the programs are never built with relaxed maths, so the compiler keeps both steps. */
inline point_t round_half_even(const point_t s) {
    const point_t a = s < 0 ? -s : s;
    if (!(a < (point_t)POINT_EXACT)) return s;
    const point_t r = (a + (point_t)POINT_EXACT) - (point_t)POINT_EXACT;
    return s < 0 ? -r : r;
}

/* Error bits reported to the host. */
#define ERR_POINT_NONFINITE 1
#define ERR_POINT_RANGE 2
#define ERR_FEAT_NONFINITE 4
#define ERR_BATCH_RANGE 8

/* Quantise each point and reduce index minima/maxima per chunk (host finishes the reduction). */
__kernel void voxel_quantize(__global const point_t *points, __global const int *batch,
                             const int has_batch, const uint n, const uint chunk,
                             const uint items, const point_t voxel_size, __global int *ijk,
                             __global int *chunk_minmax, __global int *err) {
    const uint gid = get_global_id(0);
    if (gid >= items) return;
    const uint begin = MIN_OF(n, gid * chunk), end = MIN_OF(n, begin + chunk);
    int lo[4] = {INT_MAX, INT_MAX, INT_MAX, INT_MAX};
    int hi[4] = {INT_MIN, INT_MIN, INT_MIN, INT_MIN};
    int flags = 0;
    for (uint p = begin; p < end; ++p) {
        int q[4];
        q[0] = has_batch ? batch[p] : 0;
        if (q[0] < 0) flags |= ERR_BATCH_RANGE;
        for (int a = 0; a < 3; ++a) {
            const point_t x = points[3 * p + a];
            const point_t s = x / voxel_size;
            if (!IS_FINITE(x)) { flags |= ERR_POINT_NONFINITE; q[a + 1] = 0; continue; }
            if (!((s < 0 ? -s : s) < (point_t)INDEX_LIMIT)) { flags |= ERR_POINT_RANGE; q[a + 1] = 0; continue; }
            q[a + 1] = (int)round_half_even(s);
        }
        for (int a = 0; a < 4; ++a) {
            lo[a] = MIN_OF(lo[a], q[a]);
            hi[a] = MAX_OF(hi[a], q[a]);
        }
        ijk[3 * p + 0] = q[1];
        ijk[3 * p + 1] = q[2];
        ijk[3 * p + 2] = q[3];
    }
    for (int a = 0; a < 4; ++a) {
        chunk_minmax[8 * gid + a] = lo[a];
        chunk_minmax[8 * gid + 4 + a] = hi[a];
    }
    if (flags) atomic_or(err, flags);
}

/* key = ((b * span_i + i - min_i) * span_j + j - min_j) * span_k + k - min_k; the host has
 * checked that B * span_i * span_j * span_k fits in 63 bits. */
__kernel void voxel_pack_keys(__global const int *ijk, __global const int *batch,
                              const int has_batch, const uint n, const int min_i,
                              const int min_j, const int min_k, const ulong span_i,
                              const ulong span_j, const ulong span_k, __global ulong *keys) {
    const uint p = get_global_id(0);
    if (p >= n) return;
    const ulong b = has_batch ? (ulong)batch[p] : 0ul;
    const ulong i = (ulong)(ijk[3 * p + 0] - min_i);
    const ulong j = (ulong)(ijk[3 * p + 1] - min_j);
    const ulong k = (ulong)(ijk[3 * p + 2] - min_k);
    keys[p] = ((b * span_i + i) * span_j + j) * span_k + k;
}

/* heads[t] = 1 where sorted position t starts a new voxel. */
__kernel void voxel_segment_heads(__global const ulong *sorted_keys, const uint n,
                                  __global uint *heads) {
    const uint t = get_global_id(0);
    if (t >= n) return;
    heads[t] = (t == 0 || sorted_keys[t] != sorted_keys[t - 1]) ? 1u : 0u;
}

/* From heads and their exclusive scan: starts[v] = first sorted position of voxel v,
 * starts[m] = n. `heads` is read before the scan overwrote it, so the scan goes to `voxel_of`. */
__kernel void voxel_segment_starts(__global const uint *heads, __global const uint *head_scan,
                                   const uint n, const uint m, __global uint *starts) {
    const uint t = get_global_id(0);
    if (t >= n) return;
    if (heads[t]) starts[head_scan[t]] = t;
    if (t == n - 1) starts[m] = n;
}

/* Rows gathered in sorted or voxel order are random rows of their table, which no hardware
 * prefetcher follows; CPU drivers fetch ROWS_AHEAD rows ahead (the host's choice; 0 on GPUs,
 * whose many work-items in flight hide the latency instead). At 393k random points x 64 channels
 * on PoCL 3.1 (2-core EPYC): the reduction 0.9x, the backward's gather with it 0.7x. */
#ifndef ROWS_AHEAD
#define ROWS_AHEAD 0
#endif
inline void prefetch_row(__global const real_t *row, const uint len) {
    for (uint q = 0; q < len; q += CACHE_LINE_BYTES / sizeof(real_t)) PREFETCH_LINE(row + q);
}

/* CHANNEL_VEC consecutive channels per work-item (16 on CPU drivers, which then stream whole
 * rows, 1 on GPUs, whose neighbouring work-items then read neighbouring floats). */
#ifndef CHANNEL_VEC
#define CHANNEL_VEC 1
#endif

/* out[v, c] = mean of feats[perm[t], c] over t in [starts[v], starts[v+1]), CHANNEL_VEC
 * channels at a time: dim 0 strides over the channel blocks (GPUs: one block per work-item; CPU
 * drivers: one work-item walks them all, so each row is read whole), dim 1 = a range of
 * `per_item` voxels (CPU drivers: a few hundred, since a work-item's own overhead there is
 * some 20 ns, as much as a voxel's reduction; GPUs: 1).
 * A full block keeps its Kahan sums in one vector each (CHANNEL_VEC lanes): an array of
 * per-lane sums went to private memory on CPU drivers (the op's forward: 85 -> 70 ms at 393k
 * points x 64 channels on PoCL 3.1). */
#if CHANNEL_VEC > 1
#define REAL_VEC CAT(REAL_NAME, CHANNEL_VEC)
#endif
__kernel void voxel_reduce_feats(__global const real_t *feats, __global const uint *perm,
                                 __global const uint *starts, const uint m, const uint c_total,
                                 const uint per_item, __global real_t *out, __global int *err) {
    const uint v0 = get_global_id(1) * per_item;
    const uint v1 = MIN_OF(m, v0 + per_item);
    const uint c_step = get_global_size(0) * CHANNEL_VEC;
    int finite = 1;
#if CHANNEL_VEC > 1
    REAL_VEC bad = (REAL_VEC)(REAL_C(0.0));
    /* streaming stores where every output row starts at an aligned block (as the backward) */
    const int stream = ((size_t)out % sizeof(REAL_VEC)) == 0 && c_total % CHANNEL_VEC == 0;
#endif
#if ROWS_AHEAD > 0
    uint ahead = v0 < v1 ? starts[v0] : 0;  /* next sorted position to prefetch */
    const uint ahead_end = v0 < v1 ? starts[v1] : 0;
#endif
    for (uint v = v0; v < v1; ++v) {
        const uint begin = starts[v], end = starts[v + 1];
        const real_t count = (real_t)(end - begin);
#if ROWS_AHEAD > 0
        for (const uint until = MIN_OF(ahead_end, end + ROWS_AHEAD); ahead < until; ++ahead)
            prefetch_row(feats + (size_t)perm[ahead] * c_total, c_total);
#endif
        for (uint c0 = get_global_id(0) * CHANNEL_VEC; c0 < c_total; c0 += c_step) {
            __global real_t *dst = out + (size_t)v * c_total + c0;
#if CHANNEL_VEC > 1
            if (c0 + CHANNEL_VEC <= c_total) {
                REAL_VEC sum = (REAL_VEC)(REAL_C(0.0)), comp = sum;
                for (uint t = begin; t < end; ++t) {
                    const REAL_VEC x = VEC_LOAD(REAL_VEC, CHANNEL_VEC, 0,
                                                feats + (size_t)perm[t] * c_total + c0);
                    bad += x - x;  /* 0 while every x is finite, NaN from the first that isn't */
                    const REAL_VEC y = x - comp;
                    const REAL_VEC s = sum + y;
                    comp = (s - sum) - y;
                    sum = s;
                }
                if (stream)
                    STORE_STREAMING(sum / count, (__global REAL_VEC *)dst);
                else
                    VEC_STORE(REAL_VEC, CHANNEL_VEC, sum / count, 0, dst);
                continue;
            }
#endif
            const uint nc = MIN_OF((uint)CHANNEL_VEC, c_total - c0);
            kahan_t acc[CHANNEL_VEC];
            for (int q = 0; q < CHANNEL_VEC; ++q) acc[q].sum = acc[q].comp = REAL_C(0.0);
            for (uint t = begin; t < end; ++t) {
                __global const real_t *row = feats + (size_t)perm[t] * c_total + c0;
                for (uint q = 0; q < nc; ++q) {
                    finite &= IS_FINITE(row[q]);
                    kahan_add(&acc[q], row[q]);
                }
            }
            for (uint q = 0; q < nc; ++q) dst[q] = acc[q].sum / count;
        }
    }
    /* The input check rides along the one read of every feature. Its lanes are read through
     * a union, not tested with any(isnan(bad)): PoCL 3.0 on a target without AVX-512 (LLVM 14
     * calls a Zen 4 "znver3") passes 16-wide vectors to its builtins under another ABI, and the
     * kernel then reported finite inputs as NaN, or crashed. (Summing the lanes by .lo/.hi
     * halves crashed Oclgrind 21.10.) */
#if CHANNEL_VEC > 1
    union { REAL_VEC v; real_t s[CHANNEL_VEC]; } lanes;
    lanes.v = bad;
    for (int q = 0; q < CHANNEL_VEC; ++q) finite &= IS_FINITE(lanes.s[q]);
#endif
    if (!finite) atomic_or(err, ERR_FEAT_NONFINITE);
}

/* Per voxel: (b, i, j, k), point count, mean point; and point_to_voxel for its points. One
 * work-item per range of `per_item` voxels. */
__kernel void voxel_finalize(__global const point_t *points, __global const int *batch,
                             const int has_batch, __global const int *ijk,
                             __global const uint *perm, __global const uint *starts,
                             const uint m, const uint per_item, __global int *coords,
                             __global int *counts, __global point_t *mean_points,
                             __global int *point_to_voxel) {
    const uint v0 = get_global_id(0) * per_item;
    const uint v1 = MIN_OF(m, v0 + per_item);
    for (uint v = v0; v < v1; ++v) {
        const uint begin = starts[v], end = starts[v + 1];
        const uint first = perm[begin];
        coords[4 * v + 0] = has_batch ? batch[first] : 0;
        coords[4 * v + 1] = ijk[3 * first + 0];
        coords[4 * v + 2] = ijk[3 * first + 1];
        coords[4 * v + 3] = ijk[3 * first + 2];
        counts[v] = (int)(end - begin);
        point_t sum[3] = {0, 0, 0}, comp[3] = {0, 0, 0};
        for (uint t = begin; t < end; ++t) {
            const uint p = perm[t];
            point_to_voxel[p] = (int)v;
            for (int a = 0; a < 3; ++a) {
                const point_t y = points[3 * p + a] - comp[a];
                const point_t s = sum[a] + y;
                comp[a] = (s - sum[a]) - y;
                sum[a] = s;
            }
        }
        const point_t inv = (point_t)1 / (point_t)(end - begin);
        for (int a = 0; a < 3; ++a) mean_points[3 * v + a] = sum[a] * inv;
    }
}

/* grad_feats[p, c] = grad_out[point_to_voxel[p], c] / counts[point_to_voxel[p]]: a gather, so
 * the backward needs no reduction at all. dim 0 strides over the channel blocks, dim 1 = a
 * range of `per_item` points (as voxel_reduce_feats). The whole blocks run in a loop of their
 * own and the partial one after it: with the test for a partial block inside the loop (one
 * branch per block) the kernel took 14.5-20.6 ms at 393k points x 64 channels on PoCL 3.0 and
 * 3.1, without it 9.9-15.2 ms, near a plain gather's 8-12. */
__kernel void voxel_scatter_mean_backward(__global const real_t *grad_out,
                                          __global const int *point_to_voxel,
                                          __global const int *counts, const uint n,
                                          const uint c_total, const uint per_item,
                                          __global real_t *grad_feats) {
    const uint p0 = get_global_id(1) * per_item;
    const uint p1 = MIN_OF(n, p0 + per_item);
    const uint c_step = get_global_size(0) * CHANNEL_VEC;
#if CHANNEL_VEC > 1
    /* streaming stores: one work-item per row (CPU drivers), a base aligned to a block, and
     * rows of whole blocks or of at least eight (393k points, against plain stores: 164
     * channels 0.75x; 68 channels 0.98x and 36 1.04-1.28x, so shorter rows store plainly) */
    const int stream = get_global_size(0) == 1 && ((size_t)grad_feats % sizeof(REAL_VEC)) == 0
                       && (c_total % CHANNEL_VEC == 0 || c_total >= 8 * CHANNEL_VEC);
#endif
    for (uint p = p0; p < p1; ++p) {
        const int v = point_to_voxel[p];
#if ROWS_AHEAD > 0
        if (p + ROWS_AHEAD < p1)
            prefetch_row(grad_out + (size_t)point_to_voxel[p + ROWS_AHEAD] * c_total, c_total);
#endif
        const real_t inv = REAL_C(1.0) / (real_t)counts[v];
        __global const real_t *src = grad_out + (size_t)v * c_total;
        __global real_t *dst = grad_feats + (size_t)p * c_total;
        uint c0 = get_global_id(0) * CHANNEL_VEC;
#if CHANNEL_VEC > 1
        if (stream && c_total % CHANNEL_VEC == 0) {  /* every row starts aligned (64: 0.5x) */
            for (; c0 < c_total; c0 += CHANNEL_VEC)
                STORE_STREAMING(VEC_LOAD(REAL_VEC, CHANNEL_VEC, 0, src + c0) * inv,
                                (__global REAL_VEC *)(dst + c0));
            continue;
        }
        if (stream) {
            /* the row's whole aligned blocks streamed, the partial ones it shares with the
             * rows beside it stored plainly: a line that took both kinds of store cost more
             * than either (streaming every row in 4- or 1-lane stores: 164 channels 1.7x) */
            const size_t row0 = (size_t)p * c_total;
            const uint a0 = (uint)(CEIL_DIV(row0, CHANNEL_VEC) * CHANNEL_VEC - row0);
            const uint a1 = (uint)((row0 + c_total) / CHANNEL_VEC * CHANNEL_VEC - row0);
            for (uint q = 0; q < a0; ++q) dst[q] = src[q] * inv;
            for (uint q = a0; q < a1; q += CHANNEL_VEC)
                STORE_STREAMING(VEC_LOAD(REAL_VEC, CHANNEL_VEC, 0, src + q) * inv,
                                (__global REAL_VEC *)(dst + q));
            for (uint q = a1; q < c_total; ++q) dst[q] = src[q] * inv;
            continue;
        }
#endif
        for (; c0 + CHANNEL_VEC <= c_total; c0 += c_step) {
#if CHANNEL_VEC > 1
            VEC_STORE(REAL_VEC, CHANNEL_VEC, VEC_LOAD(REAL_VEC, CHANNEL_VEC, 0, src + c0) * inv,
                      0, dst + c0);
#else
            dst[c0] = src[c0] * inv;
#endif
        }
        /* the partial last block, by the work-item whose stride lands on it (none for others) */
        for (uint q = c0; q < c_total && q < c0 + CHANNEL_VEC; ++q) dst[q] = src[q] * inv;
    }
}
