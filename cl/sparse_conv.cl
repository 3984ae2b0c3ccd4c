/* Sparse 3D convolution (docs/design.md, kernel family 3): kernel map + gather-GEMM-scatter.
 *
 * Kernel map. Coordinates (b, i, j, k) are packed mixed-radix, relative to the box of the
 * searched set widened by KEY_PAD sites along i, j and k, into ulong keys whose order is
 * (b, i, j, k) order; the searched set is sorted once (radix_sort_pairs in scan_sort.cl).
 * Submanifold maps query the searched set itself in that order: the neighbour at offset delta
 * has the key key + shift(delta), so each offset is a merge join of the sorted keys with
 * themselves shifted (kmap_shift_count, then kmap_shift_emit from the scanned counts; for 3^3,
 * the offsets up to the centre, the rest mirrored by kmap_mirror_pairs), read in an occupancy
 * bitmap of the box when it is small. Strided forward maps visit their coarse
 * queries in sorted order (kmap_query_sorted): for a fixed (dx, dy) the input sites then
 * increase along the queries, so a work-item walks a chunk of queries and the sorted keys
 * together (galloping, or the bitmap), and the z of one run are consecutive keys. It writes a
 * dense neighbour table nbr[k][t] (input row or -1) and a count per (offset, chunk); the
 * scanned counts place the pairs (kmap_emit_sorted).
 * Transposed maps (whose coarse sites do not increase along the fine queries) binary-search
 * every entry and compact 0/1 flags by a scan (kmap_query, kmap_compact). Pairs come grouped by
 * offset.
 *
 * Convolution. Within one offset every output row appears at most once, so processing the
 * offsets in turn (one launch each, empty offsets skipped) accumulates without atomics; maps
 * built in query order also split into parts that own their output rows, so one launch can walk
 * all offsets per part (sconv_gemm_parts, used on CPU drivers). The GEMM
 * gathers its input rows inside the tile: a work-group stages the offset's weight tile
 * [TK][CT] in local memory, every work-item keeps R pairs x CT output channels in registers
 * (CT / VW vectors per pair) and reads the gathered input scalars straight from their rows.
 * The weight gradient is a tiled reduction over the pairs of each offset: a work-group stages
 * the gradient rows of PCH pairs in local memory for all its input-channel tiles; the pairs may
 * be split into ranges whose partial sums are reduced afterwards in a fixed order. Every sum
 * runs in a fixed order: deterministic on every device and thread count.
 *
 * -D specialisations: CIN, COUT, CT (output channels per tile), VW (vector width, divides CT
 * and COUT), R (pairs per work-item), TK (input channels per local tile), RI (input channels
 * per work-item in the weight gradient), GATHERED (input rows already gathered into a
 * contiguous buffer: the unfused variant), PCH (pairs per local chunk of the weight gradient),
 * REAL_IS_DOUBLE.
 */
#include "common.h"

/* Quotient and remainder are computed as q = a / b, r = a - q * b, never as a `/` and `%`
 * pair: LLVM fuses such a pair with a `freeze` instruction that Oclgrind cannot simulate. */

#ifdef REAL_IS_DOUBLE
#define REAL_TOKEN double
#else
#define REAL_TOKEN float
#endif

/* Register blocks are arrays indexed by fully unrolled loops; without the unrolling PoCL keeps
 * them in memory (a load and a store per multiply-add). */
#define UNROLL _Pragma("unroll")

#ifndef VW
#define VW 1
#endif
#if VW == 1
typedef real_t vec_t;
#else
typedef CAT(REAL_TOKEN, VW) vec_t;
#endif
#define VLOAD(i, p) VEC_LOAD(vec_t, VW, i, p)
#define VSTORE(v, i, p) VEC_STORE(vec_t, VW, v, i, p)

/* ------------------------------------------------------------------------------------------ */
/* Kernel map                                                                                 */

/* Largest kernel size of the merge-join query (per-z counters in registers). */
#define MAX_KS 8

inline int floor_div(int x, int s) { return x >= 0 ? x / s : -((-x + s - 1) / s); }

inline ulong pack_key(int b, int x, int y, int z, int4 lo, ulong s1, ulong s2, ulong s3) {
    return (((ulong)(b - lo.s0) * s1 + (ulong)(x - lo.s1)) * s2 + (ulong)(y - lo.s2)) * s3
           + (ulong)(z - lo.s3);
}

/* keys[n] of (b, floor(i/div), floor(j/div), floor(k/div)) relative to lo, and rows[r] = r:
 * the values sorted with the keys (their argsort). */
__kernel void kmap_pack_keys(__global const int *coords, const uint n, const int4 lo,
                             const ulong s1, const ulong s2, const ulong s3, const int div,
                             __global ulong *keys, __global uint *rows) {
    const uint r = get_global_id(0);
    if (r >= n) return;
    rows[r] = r;
    __global const int *c = coords + 4 * (size_t)r;
    keys[r] = pack_key(c[0], floor_div(c[1], div), floor_div(c[2], div), floor_div(c[3], div),
                       lo, s1, s2, s3);
}

/* unsorted[0] = 1 when a key is smaller than the one before it. Coordinates usually arrive in
 * (b, i, j, k) order (the voxel op returns them so); the stable sort is then the identity and
 * is skipped. Several work-items may store the same 1: the host only tests for non-zero. */
__kernel void kmap_check_order(__global const ulong *keys, const uint n, __global int *unsorted) {
    const uint i = get_global_id(0);
    if (i == 0 || i >= n) return;
    if (keys[i] < keys[i - 1]) unsorted[0] = 1;
}

/* err[0] = 1 when two sorted keys are equal (duplicate coordinates). Several work-items may
 * store the same 1: the host only tests for non-zero. */
__kernel void kmap_check_unique(__global const ulong *skeys, const uint n, __global int *err) {
    const uint i = get_global_id(0);
    if (i == 0 || i >= n) return;
    if (skeys[i] == skeys[i - 1]) err[0] = 1;
}

/* heads[i] = 1 where a run of equal sorted keys starts. */
__kernel void kmap_heads(__global const ulong *skeys, const uint n, __global uint *heads) {
    const uint i = get_global_id(0);
    if (i >= n) return;
    heads[i] = (i == 0 || skeys[i] != skeys[i - 1]) ? 1u : 0u;
}

/* Decode the unique sorted keys into coordinates (the strided output sites). */
__kernel void kmap_write_unique(__global const ulong *skeys, __global const uint *heads,
                                __global const uint *rank, const uint n, const int4 lo,
                                const ulong s1, const ulong s2, const ulong s3,
                                __global int *out_coords) {
    const uint i = get_global_id(0);
    if (i >= n || !heads[i]) return;
    ulong key = skeys[i];
    ulong q = key / s3;
    const int z = (int)(key - q * s3) + lo.s3;
    key = q / s2;
    const int y = (int)(q - key * s2) + lo.s2;
    q = key / s1;
    const int x = (int)(key - q * s1) + lo.s1;
    key = q;
    __global int *c = out_coords + 4 * (size_t)rank[i];
    c[0] = (int)key + lo.s0;
    c[1] = x;
    c[2] = y;
    c[3] = z;
}

/* First position in skeys[0, n) whose key is >= key. */
inline uint lower_bound(__global const ulong *skeys, const uint n, const ulong key) {
    uint lo = 0, hi = n;
    while (lo < hi) {
        const uint mid = lo + (hi - lo) / 2;
        if (skeys[mid] < key) lo = mid + 1; else hi = mid;
    }
    return lo;
}

/* nbr[k * nq + q]: the row of the searched set at the input site of output q for offset k,
 * or -1; flags[...] the same as 0/1 for the compaction scan. Global (nq, ks * ks): one work-
 * item per output row and (dx, dy). Forward: input site s*q + delta. Transposed: the coarse
 * site (q - delta) / s where that division is exact. lo/hi is the searched set's box. */
__kernel void kmap_query(__global const int *qcoords, const uint nq,
                         __global const ulong *skeys, __global const uint *sperm, const uint ns,
                         const int4 lo, const int4 hi, const ulong s1, const ulong s2,
                         const ulong s3, const int ks, const int stride, const int transposed,
                         __global int *nbr, __global uint *flags) {
    const uint q = get_global_id(0), dxy = get_global_id(1);
    if (q >= nq || dxy >= (uint)(ks * ks)) return;
    const int r = (ks - 1) / 2;
    const uint dxq = dxy / (uint)ks;
    const int dx = (int)dxq - r, dy = (int)(dxy - dxq * (uint)ks) - r;
    __global const int *c = qcoords + 4 * (size_t)q;
    const int b = c[0];
    const size_t row0 = (size_t)dxy * (size_t)ks * nq + q; /* k = dxy * ks + (dz + r) */
    if (!transposed) {
        const long x = (long)stride * c[1] + dx, y = (long)stride * c[2] + dy;
        const long z0 = (long)stride * c[3] - r;
        const bool box = b >= lo.s0 && b <= hi.s0 && x >= lo.s1 && x <= hi.s1 &&
                         y >= lo.s2 && y <= hi.s2 && z0 + ks - 1 >= lo.s3 && z0 <= hi.s3;
        uint pos = 0;
        ulong base = 0;
        if (box) {
            base = pack_key(b, (int)x, (int)y, lo.s3, lo, s1, s2, s3);
            pos = lower_bound(skeys, ns, base + (ulong)(max(z0, (long)lo.s3) - lo.s3));
        }
        for (int t = 0; t < ks; ++t) {
            const long z = z0 + t;
            int found = -1;
            if (box && z >= lo.s3 && z <= hi.s3) {
                const ulong key = base + (ulong)(z - lo.s3);
                while (pos < ns && skeys[pos] < key) ++pos;
                if (pos < ns && skeys[pos] == key) found = (int)sperm[pos];
            }
            nbr[row0 + (size_t)t * nq] = found;
            flags[row0 + (size_t)t * nq] = found >= 0 ? 1u : 0u;
        }
    } else {
        const int nx = c[1] - dx, ny = c[2] - dy;
        const int x = floor_div(nx, stride), y = floor_div(ny, stride);
        const bool exact_xy = x * stride == nx && y * stride == ny;
        const bool box = exact_xy && b >= lo.s0 && b <= hi.s0 && x >= lo.s1 && x <= hi.s1 &&
                         y >= lo.s2 && y <= hi.s2;
        for (int t = 0; t < ks; ++t) {
            const int nz = c[3] - (t - r);
            const int z = floor_div(nz, stride);
            int found = -1;
            if (box && z * stride == nz && z >= lo.s3 && z <= hi.s3) {
                const ulong key = pack_key(b, x, y, z, lo, s1, s2, s3);
                const uint pos = lower_bound(skeys, ns, key);
                if (pos < ns && skeys[pos] == key) found = (int)sperm[pos];
            }
            nbr[row0 + (size_t)t * nq] = found;
            flags[row0 + (size_t)t * nq] = found >= 0 ? 1u : 0u;
        }
    }
}

/* The dense lookup: an occupancy bitmap of the searched set's box (the bit of key k is bit
 * k % 32 of word k / 32) with the rank of each word (the number of sites before it), so that a
 * site's position in the sorted keys is its word's rank + the set bits below it; occ[2w] is
 * word w and occ[2w + 1] its rank, side by side so that a lookup touches one cache line. At 64
 * bits per 32 cells the bench case's box (2M cells) takes 512 KiB, within a core's L2, where an
 * int32 row per cell took 8 MiB. Built from the sorted keys, one work-item per key: the first
 * key of each word sets the word's bits from the keys that follow it (a word's keys are
 * consecutive) and its rank is that key's position; no atomics and no scan. The host zeroes
 * occ, so a word without sites reads 0 and rank 0. */
__kernel void kmap_bits_sorted(__global const ulong *skeys, const uint n, __global uint *occ) {
    const uint i = get_global_id(0);
    if (i >= n) return;
    const ulong w = skeys[i] >> 5;
    if (i > 0 && (skeys[i - 1] >> 5) == w) return;
    uint word = 0;
    for (uint j = i; j < n && (skeys[j] >> 5) == w; ++j)
        word |= 1u << (uint)(skeys[j] & 31ul);
    occ[2 * w] = word;
    occ[2 * w + 1] = i;
}

/* First position >= pos whose key is >= key, by galloping forward from pos (keys sorted). */
inline uint gallop(__global const ulong *skeys, const uint n, uint pos, const ulong key) {
    if (pos >= n || skeys[pos] >= key) return pos;
    uint step = 1; /* invariant: skeys[pos] < key */
    while (pos + step < n && skeys[pos + step] < key) {
        pos += step;
        step *= 2;
    }
    uint lo = pos + 1, hi = min(pos + step, n);
    while (lo < hi) {
        const uint mid = lo + (hi - lo) / 2;
        if (skeys[mid] < key) lo = mid + 1; else hi = mid;
    }
    return lo;
}

/* kmap_query for a strided forward map, whose queries (the coarse sites) come sorted in
 * (b, i, j, k) order. For a fixed (dx, dy) the input sites s*q + delta then increase with q,
 * so one work-item walks a chunk of queries and the sorted keys together (a merge join with
 * galloping) instead of a binary search per query. dense: the searched set's box is small
 * enough for its occupancy bitmap (kmap_bits_sorted), read instead (a word, its rank and a
 * popcount per lookup rather than a search).
 * Global (ceil(nq / chunk), ks * ks). */
__kernel void kmap_query_sorted(__global const int *qcoords, const uint nq, const uint chunk,
                                __global const ulong *skeys, __global const uint *sperm,
                                const uint ns, __global const uint *occ, const int dense,
                                const int4 lo, const int4 hi, const ulong s1,
                                const ulong s2, const ulong s3, const int ks, const int stride,
                                __global int *nbr, __global uint *counts) {
    const uint part = get_global_id(0), dxy = get_global_id(1);
    if (dxy >= (uint)(ks * ks)) return;
    const uint t0 = part * chunk;
    if (t0 >= nq) return;
    const uint t1 = min(nq, t0 + chunk);
    const int r = (ks - 1) / 2;
    const uint dxq = dxy / (uint)ks;
    const int dx = (int)dxq - r, dy = (int)(dxy - dxq * (uint)ks) - r;
    const size_t plane = (size_t)dxy * (size_t)ks * nq;
    const uint nparts = (nq + chunk - 1) / chunk;
    uint pos = 0;
    bool started = false;
    uint found_per_z[MAX_KS];
    for (int tz = 0; tz < ks; ++tz) found_per_z[tz] = 0;
    for (uint t = t0; t < t1; ++t) {
        __global const int *c = qcoords + 4 * (size_t)t;
        const int b = c[0];
        const long x = (long)stride * c[1] + dx, y = (long)stride * c[2] + dy;
        const long z0 = (long)stride * c[3] - r;
        const bool box = b >= lo.s0 && b <= hi.s0 && x >= lo.s1 && x <= hi.s1 &&
                         y >= lo.s2 && y <= hi.s2 && z0 + ks - 1 >= lo.s3 && z0 <= hi.s3;
        ulong base = 0;
        uint p = 0;
        if (box) {
            base = pack_key(b, (int)x, (int)y, lo.s3, lo, s1, s2, s3);
            if (!dense) {
                const ulong first = base + (ulong)(max(z0, (long)lo.s3) - lo.s3);
                pos = started ? gallop(skeys, ns, pos, first) : lower_bound(skeys, ns, first);
                started = true;
                p = pos;
            }
        }
        for (int tz = 0; tz < ks; ++tz) {
            const long z = z0 + tz;
            int found = -1;
            if (box && z >= lo.s3 && z <= hi.s3) {
                const ulong key = base + (ulong)(z - lo.s3);
                if (dense) {
                    const size_t w = (size_t)(key >> 5);
                    const uint word = occ[2 * w], bit = (uint)(key & 31ul);
                    if ((word >> bit) & 1u)
                        found = (int)sperm[occ[2 * w + 1] + popcount(word & ((1u << bit) - 1u))];
                } else {
                    while (p < ns && skeys[p] < key) ++p;
                    if (p < ns && skeys[p] == key) found = (int)sperm[p];
                }
            }
            nbr[plane + (size_t)tz * nq + t] = found;
            found_per_z[tz] += found >= 0 ? 1u : 0u;
        }
    }
    for (int tz = 0; tz < ks; ++tz)
        counts[(size_t)(dxy * ks + tz) * nparts + part] = found_per_z[tz];
}

/* The submanifold map by key arithmetic. The searched set's keys are packed in its box widened
 * by KEY_PAD sites on every side of i, j and k (the host's _KEY_PAD), so the site q + delta of a
 * site q has the key key(q) + shift(delta) whenever every |delta| <= KEY_PAD: no range check and
 * no coordinates to load, and the ks offsets along k of one (dx, dy) are ks consecutive keys.
 * The queries are the searched set in key order (query t is the site of skeys[t], row
 * sperm[t], or t itself when sperm_identity); a work-item takes a part of them and one (dx, dy).
 * dense: the ks neighbours are ks consecutive bits of the occupancy bitmap (kmap_bits_sorted),
 * read from two words per query, branch-free; else the shifted keys, which increase with t, are
 * found by galloping along the sorted keys (a merge join of the set with itself shifted,
 * shift_walk). Pairs are written in query order with no branch on a hit (a hit was a coin flip,
 * 40 % of entries in the bench case, and mispredicted branches took most of the time): every
 * entry stores at its offset's next free slot, where a miss is overwritten by the next hit. */

/* The key shift of offset k of a ks^3 kernel: k is row-major over (kx, ky, kz), the offset
 * (dx, dy, dz) = (kx, ky, kz) - r with r = (ks - 1) / 2. */
inline long offset_key_shift(const uint k, const int ks, const ulong s2, const ulong s3) {
    const uint kk = (uint)(ks * ks), kx = k / kk, kyz = k - kx * kk, ky = kyz / (uint)ks;
    const long r = (ks - 1) / 2;
    const long kz = (long)(kyz - ky * (uint)ks);
    return (((long)kx - r) * (long)s2 + ((long)ky - r)) * (long)s3 + (kz - r);
}

/* One offset k of a part by the merge join: returns its pairs; emit: writes its count pairs
 * from slot on, stopping at the last hit so that no miss lands in a neighbour's range. Always
 * inlined, so that each kernel's copy is specialised on emit. */
__attribute__((always_inline))
inline uint shift_walk(__global const ulong *skeys, __global const uint *sperm, const uint ns,
                       const int sperm_identity, const uint chunk, const int ks, const ulong s2,
                       const ulong s3, const uint part, const uint k, const bool emit,
                       const uint slot, const uint count, __global int *pair_in,
                       __global int *pair_out) {
    const uint t0 = part * chunk, t1 = min(ns, t0 + chunk);
    const long shift = offset_key_shift(k, ks, s2, s3);
    uint p = lower_bound(skeys, ns, (ulong)((long)skeys[t0] + shift));
    uint found = 0;
    for (uint t = t0; t < t1 && (!emit || found < count); ++t) {
        const ulong target = (ulong)((long)skeys[t] + shift);
        p = gallop(skeys, ns, p, target);
        const uint hit = (p < ns && skeys[p] == target) ? 1u : 0u, pos = min(p, ns - 1);
        if (emit) {
            pair_in[slot + found] = (int)(sperm_identity ? pos : sperm[pos]);
            pair_out[slot + found] = (int)(sperm_identity ? t : sperm[t]);
        }
        found += hit;
    }
    return found;
}

/* counts[k * nparts + part]: the pairs of offset k among the queries of part. Global (nparts,
 * ks^2). */
__kernel void kmap_shift_count(__global const ulong *skeys, __global const uint *sperm,
                               const uint ns, const int sperm_identity,
                               __global const uint *occ, const int dense, const uint chunk,
                               const int ks, const ulong s2, const ulong s3,
                               __global uint *counts) {
    const uint part = get_global_id(0), dxy = get_global_id(1);
    const uint nparts = (ns + chunk - 1) / chunk;
    if (part >= nparts || dxy >= (uint)(ks * ks)) return;
    uint found[MAX_KS];
    UNROLL for (int tz = 0; tz < MAX_KS; ++tz) found[tz] = 0;
    if (dense) {
        const uint t0 = part * chunk, t1 = min(ns, t0 + chunk);
        /* the column's first offset (dz = -r); the window holds its ks offsets along k */
        const long shift = offset_key_shift(dxy * (uint)ks, ks, s2, s3);
        for (uint t = t0; t < t1; ++t) {
            const ulong base = (ulong)((long)skeys[t] + shift);
            const size_t w = (size_t)(base >> 5);
            const ulong window = ((((ulong)occ[2 * w + 2]) << 32) | (ulong)occ[2 * w])
                                 >> (uint)(base & 31ul);
            UNROLL for (int tz = 0; tz < MAX_KS; ++tz)
                if (tz < ks) found[tz] += (uint)(window >> tz) & 1u;
        }
    } else {
        for (int tz = 0; tz < ks; ++tz)
            found[tz] = shift_walk(skeys, sperm, ns, sperm_identity, chunk, ks, s2, s3, part,
                                   dxy * (uint)ks + (uint)tz, false, 0, 0, 0, 0);
    }
    for (int tz = 0; tz < ks; ++tz) counts[(size_t)(dxy * ks + tz) * nparts + part] = found[tz];
}

/* The pairs of (part, k) from slots[k * nparts + part] (the scanned counts). Global (nparts,
 * ks^3): one offset per work-item, so that it stops at its last hit and no miss lands in a
 * neighbour's range. */
__kernel void kmap_shift_emit(__global const ulong *skeys, __global const uint *sperm,
                              const uint ns, const int sperm_identity,
                              __global const uint *occ, const int dense, const uint chunk,
                              const int ks, const ulong s2, const ulong s3,
                              __global const uint *counts, __global const uint *slots,
                              __global int *pair_in, __global int *pair_out) {
    const uint part = get_global_id(0), k = get_global_id(1);
    const uint nparts = (ns + chunk - 1) / chunk;
    if (part >= nparts || k >= (uint)(ks * ks * ks)) return;
    const size_t e = (size_t)k * nparts + part;
    const uint slot = slots[e], count = counts[e];
    if (!dense) {
        shift_walk(skeys, sperm, ns, sperm_identity, chunk, ks, s2, s3, part, k, true, slot,
                   count, pair_in, pair_out);
        return;
    }
    const uint t0 = part * chunk, t1 = min(ns, t0 + chunk);
    const long shift = offset_key_shift(k, ks, s2, s3);
    uint found = 0;
    for (uint t = t0; t < t1 && found < count; ++t) {
        const ulong target = (ulong)((long)skeys[t] + shift);
        const size_t w = (size_t)(target >> 5);
        const uint word = occ[2 * w], bit = (uint)(target & 31ul);
        const uint pos = min(occ[2 * w + 1] + popcount(word & ((1u << bit) - 1u)), ns - 1);
        pair_in[slot + found] = (int)(sperm_identity ? pos : sperm[pos]);
        pair_out[slot + found] = (int)(sperm_identity ? t : sperm[t]);
        found += (word >> bit) & 1u;
    }
}

/* kmap_shift_emit for 3^3 kernels with the bitmap (every submanifold map of the model), 17 %
 * faster in the bench case: a work-item takes one (dx, dy) and a part, its 3 offsets along k
 * being 3 consecutive bits of one 64-bit window; an offset whose pairs are all written stores
 * its misses in the work-item's own two ints of sink instead (a pointer select, not a branch).
 * Global (nparts, 5): (dx, dy) up to the centre column, offsets 0..14; kmap_mirror_pairs
 * writes 15..26 from 11..0. */
__kernel void kmap_shift_emit3(__global const ulong *skeys, __global const uint *sperm,
                               const uint ns, const int sperm_identity,
                               __global const uint *occ, const uint chunk, const ulong s2,
                               const ulong s3, __global const uint *counts,
                               __global const uint *slots, __global int *sink,
                               __global int *pair_in, __global int *pair_out) {
    const uint part = get_global_id(0), dxy = get_global_id(1);
    const uint nparts = (ns + chunk - 1) / chunk;
    if (part >= nparts || dxy >= 5u) return;
    const size_t e0 = (size_t)(dxy * 3) * nparts + part;
    uint slot0 = slots[e0], slot1 = slots[e0 + nparts], slot2 = slots[e0 + 2 * nparts];
    const uint end0 = slot0 + counts[e0], end1 = slot1 + counts[e0 + nparts],
               end2 = slot2 + counts[e0 + 2 * nparts];
    __global int *own_sink = sink + 2 * ((size_t)dxy * nparts + part);
    const uint t0 = part * chunk, t1 = min(ns, t0 + chunk);
    const long shift = offset_key_shift(dxy * 3u, 3, s2, s3); /* the column's dz = -1 */
    for (uint t = t0; t < t1; ++t) {
        const ulong base = (ulong)((long)skeys[t] + shift);
        const size_t w = (size_t)(base >> 5);
        const uint bit0 = (uint)(base & 31ul);
        const ulong word = ((ulong)occ[2 * w + 2] << 32) | (ulong)occ[2 * w];
        const uint rank0 = occ[2 * w + 1], rank1 = occ[2 * w + 3];
        const int dst = (int)(sperm_identity ? t : sperm[t]);
        /* the position of the first site at or after bit0: word w's rank plus its sites below
         * bit0 when w holds a site; else none lies below and it is word w + 1's rank */
        const uint below = popcount((uint)word & ((1u << bit0) - 1u));
        const uint pos0 = min(((uint)word ? rank0 : rank1) + below, ns - 1);
        const uint h0 = (uint)(word >> bit0) & 1u, h1 = (uint)(word >> (bit0 + 1)) & 1u,
                   h2 = (uint)(word >> (bit0 + 2)) & 1u;
        const uint pos1 = min(pos0 + h0, ns - 1), pos2 = min(pos0 + h0 + h1, ns - 1);
        __global int *i0 = slot0 < end0 ? pair_in + slot0 : own_sink;
        __global int *o0 = slot0 < end0 ? pair_out + slot0 : own_sink + 1;
        *i0 = (int)(sperm_identity ? pos0 : sperm[pos0]);
        *o0 = dst;
        __global int *i1 = slot1 < end1 ? pair_in + slot1 : own_sink;
        __global int *o1 = slot1 < end1 ? pair_out + slot1 : own_sink + 1;
        *i1 = (int)(sperm_identity ? pos1 : sperm[pos1]);
        *o1 = dst;
        __global int *i2 = slot2 < end2 ? pair_in + slot2 : own_sink;
        __global int *o2 = slot2 < end2 ? pair_out + slot2 : own_sink + 1;
        *i2 = (int)(sperm_identity ? pos2 : sperm[pos2]);
        *o2 = dst;
        slot0 += h0;
        slot1 += h1;
        slot2 += h2;
    }
}

/* The second half of a symmetric submanifold map (odd kernel) from its first: offset
 * kvol - 1 - k (delta -> -delta) holds the pairs of offset k with input and output exchanged,
 * in the same order. k's pairs run in sorted-position order of their outputs, and so do their
 * inputs, whose keys are the outputs' plus a constant shift: the exchanged list is the one
 * kmap_shift_emit would write for -delta, and its slots, scanned from -delta's own counts,
 * split it by the same parts. The offsets before the centre ((kvol - 1) / 2, which maps onto
 * itself) are the source; `per_item` pairs per work-item, 1D. */
__kernel void kmap_mirror_pairs(__global const uint *offsets, const uint kvol, const uint per_item,
                                __global int *pair_in, __global int *pair_out) {
    const uint centre = (kvol - 1u) / 2u;
    const uint j0 = get_global_id(0) * per_item;
    const uint j1 = min(offsets[centre], j0 + per_item);
    uint k = 0;
    for (uint j = j0; j < j1; ++j) {
        while (j >= offsets[k + 1]) ++k;
        const uint dst = offsets[kvol - 1u - k] + (j - offsets[k]);
        pair_in[dst] = pair_out[j];
        pair_out[dst] = pair_in[j];
    }
}

/* Pairs of the strided merge-join map: each (part, dxy) work-item writes its found entries in
 * query order from its slot of the scanned counts (pairs of an offset are then in row order of
 * the outputs). */
__kernel void kmap_emit_sorted(__global const int *nbr, const uint nq, const uint chunk,
                               const int ks, __global const uint *slots, __global int *pair_in,
                               __global int *pair_out) {
    const uint part = get_global_id(0), dxy = get_global_id(1);
    if (dxy >= (uint)(ks * ks)) return;
    const uint t0 = part * chunk;
    if (t0 >= nq) return;
    const uint t1 = min(nq, t0 + chunk);
    const uint nparts = (nq + chunk - 1) / chunk;
    for (int tz = 0; tz < ks; ++tz) {
        const uint k = dxy * ks + tz;
        __global const int *row = nbr + (size_t)k * nq;
        uint p = slots[(size_t)k * nparts + part];
        for (uint t = t0; t < t1; ++t) {
            const int src = row[t];
            if (src >= 0) {
                pair_in[p] = src;
                pair_out[p] = (int)t;
                ++p;
            }
        }
    }
}

/* Compact the neighbour table into pairs (scan = exclusive scan of the flags). */
__kernel void kmap_compact(__global const int *nbr, __global const uint *scan, const uint total,
                           __global int *pair_in, __global int *pair_out, const uint nq) {
    const uint e = get_global_id(0);
    if (e >= total) return;
    const int src = nbr[e];
    if (src < 0) return;
    const uint p = scan[e];
    pair_in[p] = src;
    pair_out[p] = (int)(e % nq);
}

/* offsets[k] = first pair of offset k; offsets[kvol] = number of pairs. */
__kernel void kmap_offsets(__global const uint *scan, __global const uint *flags, const uint nq,
                           const uint kvol, __global uint *offsets) {
    const uint k = get_global_id(0);
    if (k > kvol) return;
    if (k < kvol) {
        offsets[k] = scan[(size_t)k * nq];
    } else {
        const size_t last = (size_t)kvol * nq - 1;
        offsets[kvol] = scan[last] + flags[last];
    }
}

/* ------------------------------------------------------------------------------------------ */
/* Convolution                                                                                */

#ifdef CIN

#define CTV (CT / VW)

#ifdef GATHERED
#define SRC_ROW(p) ((int)(p))
#else
#define SRC_ROW(p) pair_in[p0 + (p)]
#endif

/* out[dst] (+)= x[src] . W_k (+ bias) for the pairs [p0, p0 + np) of one offset.
 * Global (ceil(np / (R * blocks)), ceil(COUT / CT)); any local size along dim 0 (dim 1 is 1).
 * Each work-item takes `blocks` consecutive blocks of R pairs: CPU drivers amortise the local
 * weight tile over many rows per work-item, GPUs use blocks = 1 and many work-items.
 * accumulate = 0 stores instead of adding: allowed when this offset covers every output row
 * exactly once (the centre offset of a submanifold map), or when no other offset has pairs for
 * its rows (a transposed map whose kernel equals its stride); the bias is added then. */
__kernel void sconv_gemm(__global const real_t *x, __global const real_t *w, const uint w_off,
                         __global const int *pair_in, __global const int *pair_out,
                         const uint p0, const uint np, const uint blocks, __global real_t *out,
                         const int accumulate, __global const real_t *bias, const int has_bias) {
    __local real_t wl[TK * CT];
    const uint lid = get_local_id(0), lsize = get_local_size(0);
    const uint item = get_global_id(0);
    const uint ct0 = get_group_id(1) * CT;
#if TK < CIN
    /* Input channels in several local tiles: the accumulators of all blocks cannot stay in
     * registers across the tiles, so this path takes one block per work-item. */
    vec_t acc[R][CTV];
    UNROLL for (int r = 0; r < R; ++r)
        UNROLL for (int v = 0; v < CTV; ++v) acc[r][v] = (vec_t)(0);
    const uint pb = item * R;
    for (uint k0 = 0; k0 < CIN; k0 += TK) {
        const uint kn = min((uint)TK, (uint)CIN - k0);
        barrier(CLK_LOCAL_MEM_FENCE); /* the previous tile is consumed */
#else
    const uint k0 = 0, kn = CIN;
    {
#endif
        for (uint e = lid; e < TK * CTV; e += lsize) {
            const uint c = e / CTV, col = ct0 + (e - c * CTV) * VW;
            const vec_t val = (c < kn && col < COUT) ? VLOAD(0, w + w_off + (k0 + c) * COUT + col)
                                                     : (vec_t)(0);
            VSTORE(val, e, wl);
        }
        barrier(CLK_LOCAL_MEM_FENCE);
#if TK >= CIN
    }
    /* Single tile: everything below lives after the only barrier, so it stays in registers on
     * CPU drivers (which spill values that live across barriers). */
    for (uint blk = 0; blk < blocks; ++blk) {
        const uint pb = (item * blocks + blk) * R;
        if (pb >= np) break;
        vec_t acc[R][CTV];
        UNROLL for (int r = 0; r < R; ++r)
            UNROLL for (int v = 0; v < CTV; ++v) acc[r][v] = (vec_t)(0);
#endif
        /* Rows past the end repeat the last pair's (their sums are never stored): the loads
         * below stay unconditional, so they broadcast straight from memory. */
        __global const real_t *row[R];
        UNROLL for (int r = 0; r < R; ++r)
            row[r] = x + (size_t)SRC_ROW(min(pb + r, np - 1)) * CIN + k0;
        for (uint c = 0; c < kn; ++c) {
            real_t a[R];
            UNROLL for (int r = 0; r < R; ++r) a[r] = row[r][c];
            UNROLL for (int v = 0; v < CTV; ++v) {
                const vec_t bw = VLOAD(v, wl + c * CT);
                UNROLL for (int r = 0; r < R; ++r)
                    acc[r][v] = MUL_ADD((vec_t)(a[r]), bw, acc[r][v]);
            }
        }
#if TK < CIN
    }
    {
#endif
        UNROLL for (int r = 0; r < R; ++r) {
            const uint p = pb + r;
            if (p >= np) break;
            __global real_t *o = out + (size_t)pair_out[p0 + p] * COUT;
            UNROLL for (int v = 0; v < CTV; ++v) {
                const uint col = ct0 + v * VW;
                if (col >= COUT) break;
                vec_t val = acc[r][v];
                if (accumulate) val += VLOAD(0, o + col);
                else if (has_bias) val += VLOAD(0, bias + col);
                VSTORE(val, 0, o + col);
            }
        }
    }
}

/* Start of offset k's pairs of part p in a query-ordered map: [k * nparts + p] of the scanned
 * counts, npairs past the last slot. */
inline uint parts_slot(__global const uint *slots, const uint k, const uint p, const uint nparts,
                       const uint kvol, const uint npairs) {
    const size_t slot = (size_t)k * nparts + p;
    return slot < (size_t)kvol * nparts ? slots[slot] : npairs;
}

#if TK >= CIN
/* All offsets in one launch (CPU drivers): work-item = one part of the map, i.e. a chunk of
 * outputs in the order the map's queries were visited; its pairs of offset k are
 * [slots[k * nparts + part], the next slot) (the scanned counts of kmap_query_sorted), and no
 * other work-item touches its output rows, so it walks the offsets in turn with no atomics and
 * one launch instead of one per offset. The work-group stages W_k in local memory per offset.
 * Offsets are visited first (the one that covers every output once, which stores with the
 * bias; -1: none, the rows were filled with the bias) and then in ascending order, as the
 * per-offset launches do, so both paths give the same sums.
 * Global (nparts rounded up to the local size, ceil(COUT / CT)). */
__kernel void sconv_gemm_parts(__global const real_t *x, __global const real_t *w,
                               __global const int *pair_in, __global const int *pair_out,
                               __global const uint *slots, const uint nparts, const uint kvol,
                               const uint npairs, const int first, __global real_t *out,
                               __global const real_t *bias, const int has_bias) {
    __local real_t wl[CIN * CT];
    const uint lid = get_local_id(0), lsize = get_local_size(0);
    const uint part = get_global_id(0);
    const uint ct0 = get_group_id(1) * CT;
    for (uint kk = 0; kk < kvol; ++kk) {
        const uint k = first < 0 ? kk : (kk == 0 ? (uint)first : (kk <= (uint)first ? kk - 1 : kk));
        const int accumulate = first < 0 || kk > 0;
        barrier(CLK_LOCAL_MEM_FENCE); /* the previous offset's tile is consumed */
        for (uint e = lid; e < CIN * CTV; e += lsize) {
            const uint c = e / CTV, col = ct0 + (e - c * CTV) * VW;
            const vec_t val = col < COUT ? VLOAD(0, w + ((size_t)k * CIN + c) * COUT + col)
                                         : (vec_t)(0);
            VSTORE(val, e, wl);
        }
        barrier(CLK_LOCAL_MEM_FENCE);
        if (part >= nparts) continue;
        const uint pbeg = parts_slot(slots, k, part, nparts, kvol, npairs);
        const uint pend = parts_slot(slots, k, part + 1, nparts, kvol, npairs);
        for (uint pb = pbeg; pb < pend; pb += R) {
            vec_t acc[R][CTV];
            UNROLL for (int r = 0; r < R; ++r)
                UNROLL for (int v = 0; v < CTV; ++v) acc[r][v] = (vec_t)(0);
            /* as in sconv_gemm: rows past the end repeat the last pair's, loads unconditional */
            __global const real_t *row[R];
            UNROLL for (int r = 0; r < R; ++r)
                row[r] = x + (size_t)pair_in[min(pb + r, pend - 1)] * CIN;
            for (uint c = 0; c < CIN; ++c) {
                real_t a[R];
                UNROLL for (int r = 0; r < R; ++r) a[r] = row[r][c];
                UNROLL for (int v = 0; v < CTV; ++v) {
                    const vec_t bw = VLOAD(v, wl + c * CT);
                    UNROLL for (int r = 0; r < R; ++r)
                        acc[r][v] = MUL_ADD((vec_t)(a[r]), bw, acc[r][v]);
                }
            }
            UNROLL for (int r = 0; r < R; ++r) {
                if (pb + r >= pend) break;
                __global real_t *o = out + (size_t)pair_out[pb + r] * COUT;
                UNROLL for (int v = 0; v < CTV; ++v) {
                    const uint col = ct0 + v * VW;
                    if (col >= COUT) break;
                    vec_t val = acc[r][v];
                    if (accumulate) val += VLOAD(0, o + col);
                    else if (has_bias) val += VLOAD(0, bias + col);
                    VSTORE(val, 0, o + col);
                }
            }
        }
    }
}
#endif

/* out[m, COUT] = bias (or 0): the start of an accumulation. */
__kernel void sconv_fill_bias(__global real_t *out, const uint m, __global const real_t *bias,
                              const int has_bias) {
    const uint e = get_global_id(0);
    if (e >= m * (uint)COUT) return;
    out[e] = has_bias ? bias[e % COUT] : REAL_C(0.0);
}

/* xg[p] = x[pair_in[p0 + p]]: the gather of the unfused variant. */
__kernel void sconv_gather_rows(__global const real_t *x, __global const int *pair_in,
                                const uint p0, const uint np, __global real_t *xg) {
    const uint p = get_global_id(1), c = get_global_id(0);
    if (p >= np || c >= CIN) return;
    xg[(size_t)p * CIN + c] = x[(size_t)pair_in[p0 + p] * CIN + c];
}

/* The pairs [pb, pe) of split `ks % nsplit` of offset `ks / nsplit` (both weight-gradient
 * kernels split an offset's pairs the same way). */
inline void wgrad_split_range(__global const uint *offsets, const uint ks, const uint nsplit,
                              uint *pb, uint *pe) {
    const uint k = ks / nsplit, split = ks - k * nsplit;
    const uint begin = offsets[k], count = offsets[k + 1] - begin;
    const uint chunk = (count + nsplit - 1) / nsplit;
    *pb = begin + min(count, split * chunk);
    *pe = begin + min(count, (split + 1) * chunk);
}

/* acc[i][v] = dst[ci0 + i][ct0 + v * VW ...] inside CIN x COUT, 0 outside. */
inline void wgrad_load_partial(vec_t acc[RI][CTV], const uint ci0, const uint ct0,
                               __global const real_t *dst) {
    UNROLL for (int i = 0; i < RI; ++i)
        UNROLL for (int v = 0; v < CTV; ++v) {
            const bool in = ci0 + i < CIN && ct0 + v * VW < COUT;
            acc[i][v] = in ? VLOAD(0, dst + (size_t)(ci0 + i) * COUT + ct0 + v * VW) : (vec_t)(0);
        }
}

/* acc[i][v] += xr[i] * gr[v * VW ...]: one pair's product into a register tile; xr points at
 * input channel ci0 of its row, gr at output channel ct0 of its gradient row. A macro, as the
 * CPU kernels read the rows from local or from global memory. */
#define WGRAD_ADD_PAIR(acc, xr, gr, ci0, ct0)                                                 \
    do {                                                                                     \
        real_t a_[RI];                                                                       \
        UNROLL for (int i_ = 0; i_ < RI; ++i_) a_[i_] = (ci0) + i_ < CIN ? (xr)[i_] : REAL_C(0.0); \
        UNROLL for (int v_ = 0; v_ < CTV; ++v_) {                                            \
            const vec_t gv_ = (ct0) + v_ * VW < COUT ? VLOAD(v_, gr) : (vec_t)(0);          \
            UNROLL for (int i_ = 0; i_ < RI; ++i_)                                           \
                (acc)[i_][v_] = MUL_ADD((vec_t)(a_[i_]), gv_, (acc)[i_][v_]);               \
        }                                                                                    \
    } while (0)

/* dst[ci0 + i][ct0 + v * VW ...] = acc[i][v] for the rows and columns inside CIN x COUT. */
inline void wgrad_store_partial(vec_t acc[RI][CTV], const uint ci0, const uint ct0,
                                __global real_t *dst) {
    UNROLL for (int i = 0; i < RI; ++i) {
        if (ci0 + i >= CIN) break;
        UNROLL for (int v = 0; v < CTV; ++v) {
            const uint col = ct0 + v * VW;
            if (col >= COUT) break;
            VSTORE(acc[i][v], 0, dst + (size_t)(ci0 + i) * COUT + col);
        }
    }
}

/* Weight gradient: part[k, split][ci, co] = sum over the split's pairs of x[in][ci] * g[out][co].
 * Global (ceil(CIN / RI) rounded up to the local size, ceil(COUT / CT), kvol * nsplit), local
 * (L, 1, 1): a work-group shares one (offset, split, column tile); it stages the gradient rows of
 * PCH pairs at a time in local memory (read once for all input-channel tiles), each work-item
 * keeps RI x CT sums in registers. */
__kernel void sconv_weight_grad(__global const real_t *x, __global const real_t *g,
                                __global const int *pair_in, __global const int *pair_out,
                                __global const uint *offsets, const uint kvol, const uint nsplit,
                                __global real_t *part) {
    __local real_t gl[PCH * CT];
    const uint lid = get_local_id(0), lsize = get_local_size(0);
    const uint ci0 = get_global_id(0) * RI, ct0 = get_group_id(1) * CT;
    const uint ks = get_group_id(2);
    const bool active = ci0 < CIN;
    uint pb, pe;
    wgrad_split_range(offsets, ks, nsplit, &pb, &pe);
    vec_t acc[RI][CTV];
    UNROLL for (int i = 0; i < RI; ++i)
        UNROLL for (int v = 0; v < CTV; ++v) acc[i][v] = (vec_t)(0);
    for (uint cb = pb; cb < pe; cb += PCH) {
        const uint n = min((uint)PCH, pe - cb);
        barrier(CLK_LOCAL_MEM_FENCE); /* the previous chunk is consumed */
        for (uint e = lid; e < PCH * CTV; e += lsize) {
            const uint pp = e / CTV, v = e - pp * CTV;
            const uint col = ct0 + v * VW; /* VW divides COUT: a vector is wholly in or out */
            const vec_t val = (pp < n && col < COUT)
                ? VLOAD(0, g + (size_t)pair_out[cb + pp] * COUT + col) : (vec_t)(0);
            VSTORE(val, e, gl);
        }
        barrier(CLK_LOCAL_MEM_FENCE);
        if (active) {
            for (uint pp = 0; pp < n; ++pp) {
                __global const real_t *xr = x + (size_t)pair_in[cb + pp] * CIN + ci0;
                real_t a[RI];
                UNROLL for (int i = 0; i < RI; ++i) a[i] = ci0 + i < CIN ? xr[i] : REAL_C(0.0);
                UNROLL for (int v = 0; v < CTV; ++v) {
                    const vec_t gv = VLOAD(v, gl + pp * CT);
                    UNROLL for (int i = 0; i < RI; ++i)
                        acc[i][v] = MUL_ADD((vec_t)(a[i]), gv, acc[i][v]);
                }
            }
        }
    }
    if (!active) return;
    wgrad_store_partial(acc, ci0, ct0, part + (size_t)ks * CIN * COUT);
}

/* Weight gradient for CPU drivers: one work-item per (offset, split) computes all CIN x COUT
 * partial sums of its split, PCH pairs at a time. It gathers the chunk's input and gradient rows
 * into local memory (a few KiB: it stays in L1), then sweeps every RI x CT tile of the sums over
 * the chunk with the tile in registers, loading it from and storing it to the split's partial
 * sums (cache-resident) once per chunk. Without the chunking every tile streamed the whole
 * split's rows, which exceed L2 (the kernel was cache-bound: 80 ms for 578k pairs 64->64 against
 * 34 ms for the forward on 2 EPYC cores). No barrier: CPU drivers keep values that live across a
 * barrier in memory. Each sum still runs over the split's pairs in order.
 * Global (kvol * nsplit), local (1). */
__kernel void sconv_weight_grad_chunked(__global const real_t *x, __global const real_t *g,
                                        __global const int *pair_in,
                                        __global const int *pair_out,
                                        __global const uint *offsets, const uint kvol,
                                        const uint nsplit, __global real_t *part) {
    __local real_t xs[PCH * CIN];
    __local real_t gs[PCH * COUT];
    const uint ks = get_global_id(0);
    if (ks >= kvol * nsplit) return;
    uint pb, pe;
    wgrad_split_range(offsets, ks, nsplit, &pb, &pe);
    __global real_t *dst = part + (size_t)ks * CIN * COUT;
    for (uint e = 0; e < (uint)CIN * COUT; ++e) dst[e] = REAL_C(0.0);
    for (uint cb = pb; cb < pe; cb += PCH) {
        const uint n = min((uint)PCH, pe - cb);
        for (uint pp = 0; pp < n; ++pp) {
            __global const real_t *xr = x + (size_t)pair_in[cb + pp] * CIN;
            __global const real_t *gr = g + (size_t)pair_out[cb + pp] * COUT;
            for (uint c = 0; c < CIN; ++c) xs[pp * CIN + c] = xr[c];
            for (uint c = 0; c < COUT; c += VW) VSTORE(VLOAD(0, gr + c), 0, gs + pp * COUT + c);
        }
        for (uint ci0 = 0; ci0 < CIN; ci0 += RI) {
            for (uint ct0 = 0; ct0 < COUT; ct0 += CT) {
                vec_t acc[RI][CTV];
                wgrad_load_partial(acc, ci0, ct0, dst);
                for (uint pp = 0; pp < n; ++pp)
                    WGRAD_ADD_PAIR(acc, xs + pp * CIN + ci0, gs + pp * COUT + ct0, ci0, ct0);
                wgrad_store_partial(acc, ci0, ct0, dst);
            }
        }
    }
}

/* Weight gradient for CPU drivers over a map built in query order (its parts, as in
 * sconv_gemm_parts): work-item `item` takes the parts [item * per_item, + per_item) and, part by
 * part, walks every offset's pairs of that part, adding x[in] (x) g[out] into its own partial
 * sums part[k, item] (CIN x COUT per offset). A part's gradient rows and its neighbours' input
 * rows are read from memory once and stay in cache across its offsets; a work-item per (offset,
 * split) instead gathers every pair's two rows afresh (539k pairs x 512 B for 64->64 at 50k
 * sites), and that gather, not the arithmetic, bounded it. The sums of offset k run over items,
 * then parts, then pairs in order (sconv_reduce_splits adds the items in order).
 * An item's first pairs of an offset start its sums from zero (no separate zeroing pass over
 * the partial sums); offsets it has no pairs of are zeroed at its end.
 * has_bias: the bias gradient comes in the same pass, from the offset `first` that covers
 * every output row once (a submanifold map's centre): bias_part[item] = the sum of its parts'
 * gradient rows (read there for the weights anyway), instead of another pass over them.
 * Global (nitems), local (1). */
__kernel void sconv_weight_grad_parts(__global const real_t *x, __global const real_t *g,
                                      __global const int *pair_in, __global const int *pair_out,
                                      __global const uint *slots, const uint nparts,
                                      const uint kvol, const uint npairs, const uint per_item,
                                      const uint nitems, __global real_t *part, const int first,
                                      __global real_t *bias_part, const int has_bias) {
    const uint item = get_global_id(0);
    if (item >= nitems) return;
    const size_t per = (size_t)CIN * COUT;
    const uint p0 = min(nparts, item * per_item), p1 = min(nparts, p0 + per_item);
    for (uint p = p0; p < p1; ++p) {
        for (uint k = 0; k < kvol; ++k) {
            const uint pbeg = parts_slot(slots, k, p, nparts, kvol, npairs);
            const uint pend = parts_slot(slots, k, p + 1, nparts, kvol, npairs);
            if (pbeg == pend) continue;
            /* no earlier part of this item had pairs of offset k */
            const bool fresh = parts_slot(slots, k, p0, nparts, kvol, npairs) == pbeg;
            const bool bias_here = has_bias && (int)k == first;
            __global real_t *dst = part + ((size_t)k * nitems + item) * per;
            for (uint ci0 = 0; ci0 < CIN; ci0 += RI) {
                for (uint ct0 = 0; ct0 < COUT; ct0 += CT) {
                    vec_t acc[RI][CTV];
                    if (fresh) {
                        UNROLL for (int i = 0; i < RI; ++i)
                            UNROLL for (int v = 0; v < CTV; ++v) acc[i][v] = (vec_t)(0);
                    } else {
                        wgrad_load_partial(acc, ci0, ct0, dst);
                    }
                    for (uint pp = pbeg; pp < pend; ++pp)
                        WGRAD_ADD_PAIR(acc, x + (size_t)pair_in[pp] * CIN + ci0,
                                       g + (size_t)pair_out[pp] * COUT + ct0, ci0, ct0);
                    wgrad_store_partial(acc, ci0, ct0, dst);
                    if (bias_here && ci0 == 0) {
                        __global real_t *bd = bias_part + (size_t)item * COUT + ct0;
                        UNROLL for (int v = 0; v < CTV; ++v) {
                            if (ct0 + v * VW >= COUT) break;
                            vec_t s = fresh ? (vec_t)(0) : VLOAD(v, bd);
                            for (uint pp = pbeg; pp < pend; ++pp)
                                s += VLOAD(v, g + (size_t)pair_out[pp] * COUT + ct0);
                            VSTORE(s, v, bd);
                        }
                    }
                }
            }
        }
    }
    for (uint k = 0; k < kvol; ++k) {
        if (parts_slot(slots, k, p0, nparts, kvol, npairs) !=
            parts_slot(slots, k, p1, nparts, kvol, npairs)) continue;
        __global real_t *dst = part + ((size_t)k * nitems + item) * per;
        for (size_t e = 0; e < per; ++e) dst[e] = REAL_C(0.0);
        if (has_bias && (int)k == first)
            for (uint c = 0; c < COUT; ++c) bias_part[(size_t)item * COUT + c] = REAL_C(0.0);
    }
}

/* grad_w[k] = sum over splits of part[k, split], in split order. */
__kernel void sconv_reduce_splits(__global const real_t *part, const uint kvol, const uint nsplit,
                                  __global real_t *grad_w) {
    const uint e = get_global_id(0);
    const uint per = (uint)CIN * COUT;
    if (e >= kvol * per) return;
    const uint k = e / per, j = e - k * per;
    real_t s = REAL_C(0.0);
    for (uint t = 0; t < nsplit; ++t) s += part[((size_t)k * nsplit + t) * per + j];
    grad_w[e] = s;
}

/* part[chunk][co] = sum of g[row][co] over the rows [chunk * rows, + rows), in order; the
 * chunks are added in order by sconv_reduce_splits (CIN = 1): deterministic, and enough
 * work-items for every core (one per column vector took 21 ms for 50k rows on Intel's runtime).
 * Global (ceil(COUT / VW), chunks). */
__kernel void sconv_bias_grad(__global const real_t *g, const uint m, const uint rows,
                              const uint chunks, __global real_t *part) {
    const uint col = get_global_id(0) * VW, chunk = get_global_id(1);
    if (chunk >= chunks || col >= COUT) return;
    const uint r0 = chunk * rows, r1 = min(m, r0 + rows);
    vec_t s = (vec_t)(0);
    for (uint row = r0; row < r1; ++row) s += VLOAD(0, g + (size_t)row * COUT + col);
    VSTORE(s, 0, part + (size_t)chunk * COUT + col);
}

#endif /* CIN */
