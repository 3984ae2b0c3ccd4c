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
 * slot, which keeps the sort stable. */
__kernel void radix_histogram(__global const ulong *keys, const uint n, const uint chunk,
                              const uint items, const uint shift, const uint bits,
                              __global uint *hist) {
    const uint gid = get_global_id(0);
    if (gid >= items) return;
    const uint radix = 1u << bits, mask = radix - 1u;
    for (uint d = 0; d < radix; ++d) hist[d * items + gid] = 0;
    const uint begin = min(n, gid * chunk), end = min(n, begin + chunk);
    for (uint i = begin; i < end; ++i) {
        const uint d = (uint)(keys[i] >> shift) & mask;
        hist[d * items + gid] += 1;
    }
}

/* Scatter one radix pass using the scanned histogram as running output positions. */
__kernel void radix_scatter(__global const ulong *keys_in, __global const uint *vals_in,
                            const uint n, const uint chunk, const uint items, const uint shift,
                            const uint bits, __global uint *offsets, __global ulong *keys_out,
                            __global uint *vals_out) {
    const uint gid = get_global_id(0);
    if (gid >= items) return;
    const uint mask = (1u << bits) - 1u;
    const uint begin = min(n, gid * chunk), end = min(n, begin + chunk);
    for (uint i = begin; i < end; ++i) {
        const ulong k = keys_in[i];
        const uint d = (uint)(k >> shift) & mask;
        const uint pos = offsets[d * items + gid]++;
        keys_out[pos] = k;
        vals_out[pos] = vals_in[i];
    }
}

/* vals[i] = i, the identity permutation sorted alongside the keys. */
__kernel void iota_uint(__global uint *vals, const uint n) {
    const uint i = get_global_id(0);
    if (i < n) vals[i] = i;
}
