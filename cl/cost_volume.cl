/* Plane-sweep cost volume (docs/design.md, kernel family 1), forward and backward.
 *
 * cost[b,d,p] = scale * sum_s sum_c ref[b,p,c] * bilinear(src[b,s,:,c], pi_s(depth[b,d,p] *
 * K_ref^-1 (x+0.5, y+0.5, 1))), scale = 1 / (S sqrt(C)). The host passes features channels-last
 * and zero-padded to CP = NVEC * VEC channels, ref [B, hw, CP] and src [B, S, hw + 1, CP]: row hw
 * of every source image is zeros, and a bilinear tap outside the image reads that row, so the
 * channel loops have no branches and padding_mode="zeros" holds exactly.
 *
 * A sample (b, s, d, p) is *valid* when its camera depth z > 1e-6 and at least one of its taps
 * lies inside the source image with non-zero weight; only valid samples cost channel work.
 *
 * Backward without float atomics:
 *   grad_ref: a gather per reference pixel (the forward's loop with the roles swapped).
 *   grad_src: a bilinear scatter, made deterministic by binning. Every valid sample is keyed by
 *     the source tile (TILE x TILE top-left taps) it lands in, the (key, sample) list is sorted
 *     stably (scan_sort.cl), and one work-item per tile accumulates its samples, in that fixed
 *     order, into a private (TILE+1)^2 x CP slice of a partial buffer. A last gather adds the
 *     at most four slices that overlap every source pixel.
 *
 * The host packs features channels-last with cost_volume_pack (a pooled device buffer, no page
 * faults per call); the gradients come back NCHW through cost_volume_unpack.
 *
 * Defines: REAL_IS_DOUBLE (common.h), VEC (1, 2, 4, 8 or 16 channels per vector), NVEC (vectors
 * per padded channel row), NUM_SOURCES, TILE.
 */
#include "common.h"

/* Channel loops may fuse a*b+c (FMA); the geometry below may not: the backward recomputes the
 * forward's sample positions and must get the same bits (the forward's per-source counts size
 * its buffers), so every geometry function switches contraction off for itself. */
#pragma OPENCL FP_CONTRACT ON

/* VLOAD/VSTORE touch packed rows of device buffers: CP is a multiple of VEC and OpenCL aligns
 * buffers to CL_DEVICE_MEM_BASE_ADDR_ALIGN (at least the largest vector type), so every row is
 * vector-aligned and is read with whole aligned vector loads. PSTORE writes private arrays. */
#if VEC == 1
#define REALV real_t
#define PSTORE(val, ptr) (*(ptr) = (val))
#else
#define REALV CAT(REAL_NAME, VEC)
#define PSTORE(val, ptr) VEC_STORE(REALV, VEC, val, 0, ptr)
#endif
#define VLOAD(ptr) (*(__global const REALV *)(ptr))
#define VSTORE(val, ptr) (*(__global REALV *)(ptr) = (val))

#define CP (NVEC * VEC)
#define Z_MIN REAL_C(1e-6)

inline real_t hsum(const REALV v) {
#if VEC == 1
    return v;
#else
#if VEC == 16
    const CAT(REAL_NAME, 8) v8 = v.lo + v.hi;
#elif VEC == 8
    const CAT(REAL_NAME, 8) v8 = v;
#endif
#if VEC >= 8
    const CAT(REAL_NAME, 4) v4 = v8.lo + v8.hi;
#elif VEC == 4
    const CAT(REAL_NAME, 4) v4 = v;
#endif
#if VEC >= 4
    const CAT(REAL_NAME, 2) v2 = v4.lo + v4.hi;
#else
    const CAT(REAL_NAME, 2) v2 = v;
#endif
    return v2.s0 + v2.s1;
#endif
}

/* features [N, C, hw] (NCHW) -> packed [N, rows, CP]: channels-last, channels C..CP-1 zero and
 * rows hw..rows-1 zero (rows = hw + 1 for source images: the tap that misses the image reads
 * the zero row, so the channel loops need no branches and padding_mode="zeros" holds). One
 * work-item transposes a VEC x VEC block (pixels x channels) through private memory: rows of
 * the input are read contiguously, the output is written in whole aligned vectors. */
__kernel void cost_volume_pack(__global const real_t *feats, const uint images, const uint c_in,
                               const uint hw, const uint rows, __global real_t *packed) {
    /* 3D launch (pixel block, channel block, image): neighbouring work-items stream along the
     * same input rows; no div/rem index arithmetic */
    const uint pb = get_global_id(0), cb = get_global_id(1), img = get_global_id(2);
    /* dim 1 is launched as exactly NVEC with local size 1 (no cb test: see cost_volume_unpack) */
    if (pb * VEC >= rows || img >= images) return;
    const uint c0 = cb * VEC, p0 = pb * VEC;
    real_t tile[VEC][VEC]; /* [pixel][channel] */
    for (uint ci = 0; ci < VEC; ++ci) {
        const uint c = c0 + ci;
        for (uint pi = 0; pi < VEC; ++pi) {
            const uint p = p0 + pi;
            tile[pi][ci] = (c < c_in && p < hw) ? feats[((size_t)img * c_in + c) * hw + p]
                                                : REAL_C(0.0);
        }
    }
    for (uint pi = 0; pi < VEC && p0 + pi < rows; ++pi) {
        __global real_t *dst = packed + ((size_t)img * rows + p0 + pi) * CP + c0;
#if VEC == 1
        VSTORE(tile[pi][0], dst);
#else
        VSTORE(VEC_LOAD(REALV, VEC, 0, tile[pi]), dst);
#endif
    }
}

/* The inverse of cost_volume_pack for the gradients: rows [N, hw, CP] -> NCHW [N, c_out, hw],
 * one VEC x VEC block per work-item (aligned vector reads, contiguous writes per channel). */
__kernel void cost_volume_unpack(__global const real_t *rows, const uint images, const uint c_out,
                                 const uint hw, const ulong out_offset, __global real_t *out) {
    const uint pb = get_global_id(0), cb = get_global_id(1), img = get_global_id(2);
    /* dim 1 is launched as exactly NVEC with local size 1. A `cb >= NVEC` test here, redundant,
     * crashes Intel's CPU compiler 2025.3-2026.2 for NVEC=1 (SimplifyCFG: "Illegal instruction",
     * tests/intel_ocl_nvec1_repro.py) */
    if (pb * VEC >= hw || img >= images) return;
    const uint c0 = cb * VEC, p0 = pb * VEC;
    real_t tile[VEC][VEC]; /* [channel][pixel] */
    for (uint pi = 0; pi < VEC; ++pi) {
        real_t line[VEC];
        if (p0 + pi < hw) {
            PSTORE(VLOAD(rows + ((size_t)img * hw + p0 + pi) * CP + c0), line);
        } else {
            for (uint ci = 0; ci < VEC; ++ci) line[ci] = REAL_C(0.0);
        }
        for (uint ci = 0; ci < VEC; ++ci) tile[ci][pi] = line[ci];
    }
    for (uint ci = 0; ci < VEC && c0 + ci < c_out; ++ci) {
        __global real_t *dst = out + out_offset + ((size_t)img * c_out + c0 + ci) * hw + p0;
        for (uint pi = 0; pi < VEC && p0 + pi < hw; ++pi) dst[pi] = tile[ci][pi];
    }
}

/* cam (16 reals per (b, s)): P = K_src R K_ref^-1 row-major [0..8], q = K_src t [9..11], the
 * third row of R K_ref^-1 [12..14] and t_z [15]. ray = (P u, row3 . u) for u = (u, v, 1). */
inline void ray_terms(__global const real_t *cam, const real_t u, const real_t v, real_t *ray) {
#pragma OPENCL FP_CONTRACT OFF
    ray[0] = cam[0] * u + cam[1] * v + cam[2];
    ray[1] = cam[3] * u + cam[4] * v + cam[5];
    ray[2] = cam[6] * u + cam[7] * v + cam[8];
    ray[3] = cam[12] * u + cam[13] * v + cam[14];
}

/* The point at `depth` along the ray lands at (x, y) in index space (the centre of pixel j is
 * at j). Returns 1 for a valid sample: camera depth z > 1e-6 and at least one tap inside the
 * image with non-zero weight, i.e. x in (-1, w), y in (-1, h). NaN fails every comparison. */
inline int project(__global const real_t *cam, const real_t *ray, const real_t depth,
                   const int w, const int h, real_t *x, real_t *y) {
#pragma OPENCL FP_CONTRACT OFF
    const real_t z = depth * ray[3] + cam[15];
    const real_t pz = depth * ray[2] + cam[11];
    *x = (depth * ray[0] + cam[9]) / pz - REAL_C(0.5);
    *y = (depth * ray[1] + cam[10]) / pz - REAL_C(0.5);
    /* bitwise & keeps this branch-free, so loops over candidates vectorise */
    return (z > Z_MIN) & (*x > REAL_C(-1.0)) & (*x < (real_t)w) & (*y > REAL_C(-1.0))
        & (*y < (real_t)h);
}

/* Candidates per geometry chunk: project_chunk() is project() on CHUNK candidates at once in
 * explicit CHUNK-wide vectors (element for element the same IEEE operations, so the same bits as
 * the scalar project() that the tile pass uses); the channel work follows per valid sample. */
#ifndef CHUNK
#define CHUNK 16 /* the host passes 8 where the compiler has no 16-wide vectors (see runtime) */
#endif
typedef CAT(REAL_NAME, CHUNK) chunk_t;
typedef CAT(int, CHUNK) chunk_mask_t;
#ifdef REAL_IS_DOUBLE
#define CHUNK_MASK(m) CAT(convert_int, CHUNK)(m)
#else
#define CHUNK_MASK(m) (m)
#endif

inline void project_chunk(__global const real_t *cam, const real_t *ray, const real_t *dep,
                          const int w, const int h, real_t *xs, real_t *ys, int *ok) {
#pragma OPENCL FP_CONTRACT OFF
    const chunk_t depth = VEC_LOAD(chunk_t, CHUNK, 0, dep);
    const chunk_t z = depth * ray[3] + cam[15];
    const chunk_t pz = depth * ray[2] + cam[11];
    const chunk_t x = (depth * ray[0] + cam[9]) / pz - REAL_C(0.5);
    const chunk_t y = (depth * ray[1] + cam[10]) / pz - REAL_C(0.5);
    const chunk_mask_t valid = CHUNK_MASK((z > Z_MIN) & (x > REAL_C(-1.0)) & (x < (real_t)w)
                                          & (y > REAL_C(-1.0)) & (y < (real_t)h));
    VEC_STORE(chunk_t, CHUNK, x, 0, xs);
    VEC_STORE(chunk_t, CHUNK, y, 0, ys);
    VEC_STORE(chunk_mask_t, CHUNK, valid, 0, ok);
}

/* Taps of a valid sample: rows (x0,y0) (x0+1,y0) (x0,y0+1) (x0+1,y0+1) of the packed image
 * (hw = the zero row for a tap outside) and their bilinear weights. */
inline void bilinear_taps(const real_t x, const real_t y, const int w, const int h, int *x0,
                          int *y0, uint *row, real_t *wt) {
#pragma OPENCL FP_CONTRACT OFF
    /* floor by truncation, exact for a valid sample's x, y > -1, and cheaper than the builtin
     * on PoCL 3.0 and 3.1 (the forward at 6 views x 128 candidates: 143-147 -> 129 ms) */
    *x0 = x < 0 ? -1 : (int)x;
    *y0 = y < 0 ? -1 : (int)y;
    const real_t fx = x - (real_t)*x0, fy = y - (real_t)*y0;
    const int in_x0 = *x0 >= 0, in_x1 = *x0 + 1 < w, in_y0 = *y0 >= 0, in_y1 = *y0 + 1 < h;
    const uint zero_row = (uint)(w * h);
    const uint base = (uint)(*y0 * w + *x0); /* only used where the tap is inside */
    row[0] = (in_x0 && in_y0) ? base : zero_row;
    row[1] = (in_x1 && in_y0) ? base + 1 : zero_row;
    row[2] = (in_x0 && in_y1) ? base + (uint)w : zero_row;
    row[3] = (in_x1 && in_y1) ? base + (uint)w + 1 : zero_row;
    wt[0] = (REAL_C(1.0) - fx) * (REAL_C(1.0) - fy);
    wt[1] = fx * (REAL_C(1.0) - fy);
    wt[2] = (REAL_C(1.0) - fx) * fy;
    wt[3] = fx * fy;
}

/* Depth of candidate d at pixel p: depths is [B, D, hw] (pixel_step 1) or [B, D] (0). */
inline real_t depth_at(__global const real_t *depths, const uint b, const uint d, const uint D,
                       const uint p, const uint hw, const uint pixel_step) {
    const size_t plane = pixel_step ? (size_t)hw : 1;
    return depths[((size_t)b * D + d) * plane + (size_t)p * pixel_step];
}

/* r . row over the padded channels. */
inline real_t dot_row(const REALV *r, __global const real_t *row) {
    /* two accumulators halve the dependent FMA chain */
    REALV a0 = (REALV)(REAL_C(0.0)), a1 = (REALV)(REAL_C(0.0));
#pragma unroll
    for (int k = 0; k + 1 < NVEC; k += 2) {
        a0 += r[k] * VLOAD(row + k * VEC);
        a1 += r[k + 1] * VLOAD(row + (k + 1) * VEC);
    }
#if NVEC % 2
    a0 += r[NVEC - 1] * VLOAD(row + (NVEC - 1) * VEC);
#endif
    return hsum(a0 + a1);
}

/* Consecutive candidates of one pixel move along the epipolar line by a fraction of a pixel,
 * so they mostly share taps. Every kernel below keeps the previous sample's four taps per source
 * and does channel work once per distinct tap, not once per sample:
 *   forward: cost = sum_k w_k (r . src[tap_k]), each tap's dot product computed once;
 *   backward: the scalar weights of a tap are summed while consecutive samples keep hitting it,
 *             and one channel-wide multiply-add is done when it is left behind ("flushed"). */

/* One work-item per (b, p): its reference row stays in registers over all D x S samples. */
__kernel void cost_volume_forward(__global const real_t *ref, __global const real_t *src,
                                  __global const real_t *cams, __global const real_t *depths,
                                  const uint pixel_step, const uint B, const uint D,
                                  const int h, const int w, const real_t scale,
                                  __global real_t *cost, __global uint *valid_counts,
                                  __global uint *empty_counts) {
    /* 3D launch (x, y, b) */
    const uint px = get_global_id(0), py = get_global_id(1), b = get_global_id(2);
    if (px >= (uint)w || py >= (uint)h || b >= B) return;
    const uint hw = (uint)(h * w), p = py * (uint)w + px;
    const real_t u = (real_t)px + REAL_C(0.5);
    const real_t v = (real_t)py + REAL_C(0.5);
    REALV r[NVEC];
    __global const real_t *ref_row = ref + ((size_t)b * hw + p) * CP;
#pragma unroll
    for (int k = 0; k < NVEC; ++k) r[k] = VLOAD(ref_row + k * VEC);
    real_t ray[NUM_SOURCES][4];
    uint valid[NUM_SOURCES];
    uint seen_row[NUM_SOURCES][4]; /* the previous sample's taps and their dot products */
    real_t seen_dot[NUM_SOURCES][4];
    for (int s = 0; s < NUM_SOURCES; ++s) {
        ray_terms(cams + 16 * ((size_t)b * NUM_SOURCES + s), u, v, ray[s]);
        valid[s] = 0;
#pragma unroll
        for (int q = 0; q < 4; ++q) {
            seen_row[s][q] = hw;
            seen_dot[s][q] = REAL_C(0.0);
        }
    }
    uint empty = 0;
    for (uint d0 = 0; d0 < D; d0 += CHUNK) {
        const uint n = min((uint)CHUNK, D - d0);
        real_t dep[CHUNK], total[CHUNK];
        int any[CHUNK];
        for (int i = 0; i < CHUNK; ++i) {
            dep[i] = depth_at(depths, b, min(d0 + i, D - 1), D, p, hw, pixel_step);
            total[i] = REAL_C(0.0);
            any[i] = 0;
        }
        /* unrolled over sources and taps so the tap caches live in registers */
#pragma unroll
        for (int s = 0; s < NUM_SOURCES; ++s) {
            const size_t bs = (size_t)b * NUM_SOURCES + s;
            __global const real_t *cam = cams + 16 * bs;
            real_t xs[CHUNK], ys[CHUNK];
            int ok[CHUNK];
            project_chunk(cam, ray[s], dep, w, h, xs, ys, ok);
            __global const real_t *img = src + bs * (hw + 1) * CP;
            for (uint i = 0; i < n; ++i) {
                if (!ok[i]) continue;
                int x0, y0;
                uint row[4];
                real_t wt[4], dots[4];
                bilinear_taps(xs[i], ys[i], w, h, &x0, &y0, row, wt);
                any[i] = 1;
                valid[s] += 1;
#pragma unroll
                for (int q = 0; q < 4; ++q) {
                    real_t dq = REAL_C(0.0); /* the zero row's dot product */
                    int found = row[q] == hw;
#pragma unroll
                    for (int j = 0; j < 4; ++j) { /* selects, not branches */
                        const int match = seen_row[s][j] == row[q];
                        dq = match ? seen_dot[s][j] : dq;
                        found |= match;
                    }
                    if (!found) dq = dot_row(r, img + (size_t)row[q] * CP);
                    dots[q] = dq;
                }
#pragma unroll
                for (int q = 0; q < 4; ++q) {
                    seen_row[s][q] = row[q];
                    seen_dot[s][q] = dots[q];
                }
                total[i] += wt[0] * dots[0] + wt[1] * dots[1] + wt[2] * dots[2] + wt[3] * dots[3];
            }
        }
        for (uint i = 0; i < n; ++i) {
            cost[((size_t)b * D + d0 + i) * hw + p] = total[i] * scale;
            empty += !any[i];
        }
    }
    for (int s = 0; s < NUM_SOURCES; ++s)
        valid_counts[((size_t)b * NUM_SOURCES + s) * hw + p] = valid[s];
    empty_counts[(size_t)b * hw + p] = empty;
}

/* Pending scalar weights of up to four taps (slot free: tag == none). Before a new sample's
 * taps are added, the pending taps it does not share are flushed by the caller. */
typedef struct {
    uint tag[4];
    real_t coef[4];
} pending_t;

inline void pending_clear(pending_t *pd, const uint none) {
#pragma unroll
    for (int j = 0; j < 4; ++j) {
        pd->tag[j] = none;
        pd->coef[j] = REAL_C(0.0);
    }
}

/* Is pending slot j's tap among the new taps? */
inline int pending_kept(const pending_t *pd, const int j, const uint *tags) {
    return (pd->tag[j] == tags[0]) | (pd->tag[j] == tags[1]) | (pd->tag[j] == tags[2])
         | (pd->tag[j] == tags[3]);
}

/* Add weight c to tap `tag` (after the flush at most four distinct taps are pending). */
inline void pending_add(pending_t *pd, const uint tag, const real_t c, const uint none) {
#pragma unroll
    for (int j = 0; j < 4; ++j) {
        if (pd->tag[j] == tag) {
            pd->coef[j] += c;
            return;
        }
    }
#pragma unroll
    for (int j = 0; j < 4; ++j) {
        if (pd->tag[j] == none) {
            pd->tag[j] = tag;
            pd->coef[j] = c;
            return;
        }
    }
}

/* Tile of a sample's top-left tap (x0, y0 in [-1, w-1] x [-1, h-1]). */
inline uint tile_of(const int x0, const int y0, const uint tiles_x) {
    return (uint)((y0 + 1) / TILE) * tiles_x + (uint)((x0 + 1) / TILE);
}

/* Backward, part 1, for batch element b: grad_ref (a gather, rows [hw, CP]) and
 * the binning list. One work-item per reference pixel p = (y, x). offsets[s * hw + p] is the
 * exclusive scan of the forward's valid counts of this b; the samples of (s, p) go to
 * keys/samples[offsets .. + count) with key = s * tiles + tile and sample = the bit fields
 * y | x (x_bits) | d (d_bits), which sort like p * D + d. */
__kernel void cost_volume_backward_ref(__global const real_t *src, __global const real_t *cams,
                                       __global const real_t *depths, const uint pixel_step,
                                       const uint b, const uint D, const int h, const int w,
                                       const real_t scale,
                                       __global const real_t *grad_cost,
                                       __global const uint *counts, __global const uint *offsets,
                                       const uint tiles_x, const uint tiles, const uint x_bits,
                                       const uint d_bits, const int want_ref,
                                       __global real_t *grad_rows, __global ulong *keys,
                                       __global uint *samples, __global int *err) {
    /* 2D launch (x, y) */
    const uint px = get_global_id(0), py = get_global_id(1);
    if (px >= (uint)w || py >= (uint)h) return;
    const uint hw = (uint)(h * w), p = py * (uint)w + px;
    const real_t u = (real_t)px + REAL_C(0.5);
    const real_t v = (real_t)py + REAL_C(0.5);
    REALV acc[NVEC];
#pragma unroll
    for (int k = 0; k < NVEC; ++k) acc[k] = (REALV)(REAL_C(0.0));
    real_t ray[NUM_SOURCES][4];
    uint pos[NUM_SOURCES], end[NUM_SOURCES];
    pending_t pend[NUM_SOURCES]; /* tag = source row, none = hw (the zero row) */
    for (int s = 0; s < NUM_SOURCES; ++s) {
        ray_terms(cams + 16 * ((size_t)b * NUM_SOURCES + s), u, v, ray[s]);
        pos[s] = offsets[s * hw + p];
        end[s] = pos[s] + counts[((size_t)b * NUM_SOURCES + s) * hw + p];
        pending_clear(&pend[s], hw);
    }
    int mismatch = 0;
    for (uint d0 = 0; d0 < D; d0 += CHUNK) {
        const uint n = min((uint)CHUNK, D - d0);
        real_t dep[CHUNK], gs[CHUNK];
        for (int i = 0; i < CHUNK; ++i) {
            const uint d = min(d0 + i, D - 1);
            dep[i] = depth_at(depths, b, d, D, p, hw, pixel_step);
            gs[i] = grad_cost[((size_t)b * D + d) * hw + p] * scale;
        }
#pragma unroll
        for (int s = 0; s < NUM_SOURCES; ++s) {
            const size_t bs = (size_t)b * NUM_SOURCES + s;
            __global const real_t *cam = cams + 16 * bs;
            real_t xs[CHUNK], ys[CHUNK];
            int ok[CHUNK];
            project_chunk(cam, ray[s], dep, w, h, xs, ys, ok);
            __global const real_t *img = src + bs * (hw + 1) * CP;
            for (uint i = 0; i < n; ++i) {
                if (!ok[i]) continue;
                int x0, y0;
                uint row[4];
                real_t wt[4];
                bilinear_taps(xs[i], ys[i], w, h, &x0, &y0, row, wt);
                if (pos[s] < end[s]) {
                    keys[pos[s]] = (ulong)s * tiles + tile_of(x0, y0, tiles_x);
                    samples[pos[s]] = ((py << x_bits | px) << d_bits) | (d0 + i);
                    pos[s] += 1;
                } else {
                    mismatch = 1;
                }
                if (!want_ref) continue;
#pragma unroll
                for (int j = 0; j < 4; ++j) {
                    if (pend[s].tag[j] == hw || pending_kept(&pend[s], j, row)) continue;
                    __global const real_t *t = img + (size_t)pend[s].tag[j] * CP;
                    const real_t c = pend[s].coef[j];
#pragma unroll
                    for (int k = 0; k < NVEC; ++k) acc[k] += c * VLOAD(t + k * VEC);
                    pend[s].tag[j] = hw;
                }
#pragma unroll
                for (int q = 0; q < 4; ++q)
                    if (row[q] != hw) pending_add(&pend[s], row[q], gs[i] * wt[q], hw);
            }
        }
    }
    for (int s = 0; s < NUM_SOURCES; ++s) mismatch |= pos[s] != end[s];
    if (mismatch) err[0] = 1; /* benign race: the host only tests for non-zero */
    if (!want_ref) return;
    for (int s = 0; s < NUM_SOURCES; ++s) {
        __global const real_t *img = src + ((size_t)b * NUM_SOURCES + s) * (hw + 1) * CP;
#pragma unroll
        for (int j = 0; j < 4; ++j) {
            if (pend[s].tag[j] == hw) continue;
            __global const real_t *t = img + (size_t)pend[s].tag[j] * CP;
            const real_t c = pend[s].coef[j];
#pragma unroll
            for (int k = 0; k < NVEC; ++k) acc[k] += c * VLOAD(t + k * VEC);
        }
    }
    __global real_t *dst = grad_rows + (size_t)p * CP;
#pragma unroll
    for (int k = 0; k < NVEC; ++k) VSTORE(acc[k], dst + k * VEC);
}

/* starts[k] = first position of key k in the sorted keys (lower bound), k in [0, num_keys]. */
__kernel void cost_volume_segment_starts(__global const ulong *sorted_keys, const uint n,
                                         const uint num_keys, __global uint *starts) {
    const uint k = get_global_id(0);
    if (k > num_keys) return;
    uint lo = 0, hi = n;
    while (lo < hi) {
        const uint mid = lo + (hi - lo) / 2;
        if (sorted_keys[mid] < (ulong)k) lo = mid + 1; else hi = mid;
    }
    starts[k] = lo;
}

#define SLICE_SIDE (TILE + 1)

/* Backward, part 2: one work-item per key (s, tile) of batch element b accumulates
 * scale * grad_cost * weight * ref over its samples, in sorted order, into its own slice
 * partial[key] of (TILE+1)^2 taps x CP channels; slice tap (ly, lx) is source pixel
 * (ty*TILE - 1 + ly, tx*TILE - 1 + lx). */
__kernel void cost_volume_backward_src_tiles(__global const real_t *ref,
                                             __global const real_t *cams,
                                             __global const real_t *depths,
                                             const uint pixel_step, const uint b, const uint D,
                                             const int h, const int w, const real_t scale,
                                             __global const real_t *grad_cost,
                                             __global const uint *samples,
                                             __global const uint *starts, const uint tiles_x,
                                             const uint tiles, const uint x_bits,
                                             const uint d_bits, __global real_t *partial,
                                             __global int *err) {
    /* 3D launch (tile x, tile y, source) */
    const uint tx = get_global_id(0), ty = get_global_id(1), s = get_global_id(2);
    if (tx >= tiles_x || ty * tiles_x >= tiles || s >= NUM_SOURCES) return;
    const uint key = s * tiles + ty * tiles_x + tx;
    const int x_base = (int)tx * TILE - 1;
    const int y_base = (int)ty * TILE - 1;
    const uint hw = (uint)(h * w);
    __global real_t *slice = partial + (size_t)key * SLICE_SIDE * SLICE_SIDE * CP;
    for (uint i = 0; i < SLICE_SIDE * SLICE_SIDE * NVEC; ++i)
        VSTORE((REALV)(REAL_C(0.0)), slice + (size_t)i * VEC);
    __global const real_t *cam = cams + 16 * ((size_t)b * NUM_SOURCES + s);
    int bad = 0;
    /* Samples come sorted by (pixel, candidate) within the tile: weights of the current pixel
     * pile up per slice tap (tag = slice tap index, none = SLICE_SIDE^2) and are flushed as
     * coef * ref[pixel] when the pixel leaves a tap behind or the pixel changes. */
    const uint none = SLICE_SIDE * SLICE_SIDE;
    pending_t pend;
    pending_clear(&pend, none);
    uint current = 0xffffffffu;
    REALV r[NVEC];
    const uint end = starts[key + 1];
    for (uint i = starts[key]; i <= end; ++i) {
        uint p = 0xffffffffu, d = 0;
        uint tags[4] = {none, none, none, none};
        real_t wt[4] = {REAL_C(0.0), REAL_C(0.0), REAL_C(0.0), REAL_C(0.0)};
        int have = 0;
        if (i < end) {
            /* bit fields, not p * D + d: no integer division per sample */
            const uint sample = samples[i];
            d = sample & ((1u << d_bits) - 1u);
            const uint px = (sample >> d_bits) & ((1u << x_bits) - 1u);
            const uint py = sample >> (d_bits + x_bits);
            p = py * (uint)w + px;
            const real_t u = (real_t)px + REAL_C(0.5);
            const real_t v = (real_t)py + REAL_C(0.5);
            real_t ray[4], x, y;
            ray_terms(cam, u, v, ray);
            int x0, y0;
            uint row[4];
            if (project(cam, ray, depth_at(depths, b, d, D, p, hw, pixel_step), w, h, &x, &y)) {
                bilinear_taps(x, y, w, h, &x0, &y0, row, wt);
                const int ox = x0 - x_base, oy = y0 - y_base;
                if (ox >= 0 && ox < TILE && oy >= 0 && oy < TILE) {
                    have = 1;
#pragma unroll
                    for (int q = 0; q < 4; ++q)
                        if (row[q] != hw) /* taps outside the source image get nothing */
                            tags[q] = (uint)((oy + (q >> 1)) * SLICE_SIDE + ox + (q & 1));
                }
            }
            if (!have) {
                bad = 1;
                continue;
            }
        }
        /* flush what this sample does not continue (everything when the pixel changes) */
#pragma unroll
        for (int j = 0; j < 4; ++j) {
            if (pend.tag[j] == none || (p == current && pending_kept(&pend, j, tags))) continue;
            __global real_t *dst = slice + (size_t)pend.tag[j] * CP;
            const real_t c = pend.coef[j];
#pragma unroll
            for (int k = 0; k < NVEC; ++k) VSTORE(VLOAD(dst + k * VEC) + c * r[k], dst + k * VEC);
            pend.tag[j] = none;
        }
        if (i == end) break;
        if (p != current) {
            current = p;
            __global const real_t *ref_row = ref + ((size_t)b * hw + p) * CP;
#pragma unroll
            for (int k = 0; k < NVEC; ++k) r[k] = VLOAD(ref_row + k * VEC);
        }
        const real_t g = grad_cost[((size_t)b * D + d) * hw + p] * scale;
#pragma unroll
        for (int q = 0; q < 4; ++q)
            if (tags[q] != none) pending_add(&pend, tags[q], g * wt[q], none);
    }
    if (bad) err[0] = 1;
}

/* Backward, part 3: grad_src rows [S, hw, CP] of b = the sum, in a fixed order, of the slices
 * of the (at most 2 x 2) tiles whose region holds the pixel. One work-item per (pixel, s). */
__kernel void cost_volume_backward_src_gather(__global const real_t *partial, const int h,
                                              const int w, const uint tiles_x,
                                              const uint tiles_y, __global real_t *grad_rows) {
    /* 3D launch (x, y, source) */
    const uint px = get_global_id(0), py = get_global_id(1), s = get_global_id(2);
    if (px >= (uint)w || py >= (uint)h || s >= NUM_SOURCES) return;
    const uint hw = (uint)(h * w), p = py * (uint)w + px;
    const int x = (int)px, y = (int)py;
    REALV acc[NVEC];
#pragma unroll
    for (int k = 0; k < NVEC; ++k) acc[k] = (REALV)(REAL_C(0.0));
    /* Tile tx covers pixels [tx*TILE - 1, tx*TILE + TILE - 1]. */
    const int tx_hi = (x + 1) / TILE, ty_hi = (y + 1) / TILE;
    const int tx_lo = ((x + 1) % TILE == 0 && tx_hi > 0) ? tx_hi - 1 : tx_hi;
    const int ty_lo = ((y + 1) % TILE == 0 && ty_hi > 0) ? ty_hi - 1 : ty_hi;
    for (int ty = ty_lo; ty <= ty_hi; ++ty) {
        if (ty >= (int)tiles_y) continue;
        for (int tx = tx_lo; tx <= tx_hi; ++tx) {
            if (tx >= (int)tiles_x) continue;
            const size_t key = (size_t)s * tiles_x * tiles_y + (size_t)ty * tiles_x + tx;
            const int ly = y - (ty * TILE - 1), lx = x - (tx * TILE - 1);
            __global const real_t *row =
                partial + (key * SLICE_SIDE * SLICE_SIDE + (size_t)(ly * SLICE_SIDE + lx)) * CP;
#pragma unroll
            for (int k = 0; k < NVEC; ++k) acc[k] += VLOAD(row + k * VEC);
        }
    }
    __global real_t *dst = grad_rows + ((size_t)s * hw + p) * CP;
#pragma unroll
    for (int k = 0; k < NVEC; ++k) VSTORE(acc[k], dst + k * VEC);
}
