/* Device-wide primitives shared by the kernel families: exclusive scan of uint counts and a
 * stable LSD radix sort of (ulong key, uint value) pairs.
 *
 * Both split the input into `items` contiguous chunks, one per work-item, processed in order.
 * That makes every result deterministic and stable without atomics, runs at memory speed on CPU
 * drivers (each work-item streams its chunk) and is correct on any GPU; the host picks `items`
 * from the device's limits.
 */
#include "common.h"

/* Per-chunk totals of `in` (phase 1 of the scan). */
__kernel void scan_chunk_sums(__global const uint *in, const uint n, const uint chunk,
                              const uint items, __global uint *chunk_sums) {
    const uint gid = get_global_id(0);
    if (gid >= items) return;
    const uint begin = min(n, gid * chunk), end = min(n, begin + chunk);
    uint s = 0;
    for (uint i = begin; i < end; ++i) s += in[i];
    chunk_sums[gid] = s;
}

/* Exclusive scan of the (few) chunk totals in place by one work-item; total goes to
 * chunk_sums[items]. Serial on purpose: `items` is at most a few thousand. */
__kernel void scan_chunk_offsets(__global uint *chunk_sums, const uint items) {
    if (get_global_id(0) != 0) return;
    uint run = 0;
    for (uint i = 0; i < items; ++i) {
        const uint v = chunk_sums[i];
        chunk_sums[i] = run;
        run += v;
    }
    chunk_sums[items] = run;
}

/* Phase 3: each chunk writes its exclusive prefix sums starting at its offset. `out` may alias
 * `in` (each element is read before it is written by the same work-item). */
__kernel void scan_chunk_write(__global const uint *in, const uint n, const uint chunk,
                               const uint items, __global const uint *chunk_offsets,
                               __global uint *out) {
    const uint gid = get_global_id(0);
    if (gid >= items) return;
    const uint begin = min(n, gid * chunk), end = min(n, begin + chunk);
    uint run = chunk_offsets[gid];
    for (uint i = begin; i < end; ++i) {
        const uint v = in[i];
        out[i] = run;
        run += v;
    }
}

/* Digit counts of one radix pass of `bits`-bit digits, laid out digit-major:
 * hist[digit * items + chunk]. Scanning that array gives every (digit, chunk) its first output
 * slot, which keeps the sort stable. Each work-item counts in its own contiguous block of
 * `counts` (item-major) and writes hist once at the end: counting in hist itself put the 16
 * counters of a digit, one per chunk, in one cache line, which the cores of a CPU driver then
 * passed to and fro on every increment. */
__kernel void radix_histogram(__global const ulong *keys, const uint n, const uint chunk,
                              const uint items, const uint shift, const uint bits,
                              __global uint *counts, __global uint *hist) {
    const uint gid = get_global_id(0);
    if (gid >= items) return;
    const uint radix = 1u << bits, mask = radix - 1u;
    __global uint *own = counts + (size_t)gid * radix;
    for (uint d = 0; d < radix; ++d) own[d] = 0;
    const uint begin = min(n, gid * chunk), end = min(n, begin + chunk);
    for (uint i = begin; i < end; ++i) own[(uint)(keys[i] >> shift) & mask] += 1;
    for (uint d = 0; d < radix; ++d) hist[d * items + gid] = own[d];
}

/* Scatter one radix pass from the scanned histogram: each work-item copies its first output
 * slots into its own block of `cursor` and advances them there (item-major, as the counts). */
__kernel void radix_scatter(__global const ulong *keys_in, __global const uint *vals_in,
                            const uint n, const uint chunk, const uint items, const uint shift,
                            const uint bits, __global const uint *offsets,
                            __global uint *cursor, __global ulong *keys_out,
                            __global uint *vals_out) {
    const uint gid = get_global_id(0);
    if (gid >= items) return;
    const uint radix = 1u << bits, mask = radix - 1u;
    __global uint *own = cursor + (size_t)gid * radix;
    for (uint d = 0; d < radix; ++d) own[d] = offsets[d * items + gid];
    const uint begin = min(n, gid * chunk), end = min(n, begin + chunk);
    for (uint i = begin; i < end; ++i) {
        const ulong k = keys_in[i];
        const uint pos = own[(uint)(k >> shift) & mask]++;
        keys_out[pos] = k;
        vals_out[pos] = vals_in[i];
    }
}

/* vals[i] = i, the identity permutation sorted alongside the keys. */
__kernel void iota_uint(__global uint *vals, const uint n) {
    const uint i = get_global_id(0);
    if (i < n) vals[i] = i;
}
