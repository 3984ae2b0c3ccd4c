/* Rasterizer stage 2, tile intersection and sorting (see rasterize.h); no backward. The sort
 * between emit_pairs and pairs_finalize is scan_sort.cl's radix sort. */
#include "rasterize.h"

/* Keys of the touched tiles: (camera, tile) above 32 bits of depth (positive floats order as
 * their bit patterns), in the per-Gaussian slots given by the scan of tile_counts. */
__kernel void emit_pairs(__global const real_t *means2d, __global const real_t *conics,
                         __global const real_t *depths,
                         __global const real_t *opacities, __global const int *tile_rect,
                         __global const uint *offsets, __global const uint *tile_counts,
                         const uint n, const uint n_cams, const int width, const int height,
                         const int tiles_x, const int tiles_y, const int ellipse_test,
                         __global ulong *keys, __global uint *pair_gid) {
    const uint id = get_global_id(0);
    if (id >= n * n_cams || tile_counts[id] == 0) return;
    const uint cam = id / n, g = id - cam * n;
    const float depth = (float)depths[id];
    const ulong depth_bits = (ulong)as_uint(depth);
    const ulong cam_tiles = (ulong)cam * (ulong)(tiles_x * tiles_y);
    const real_t thresh = quad_threshold(opacities[g]);
    const real_t mx = means2d[2 * id], my = means2d[2 * id + 1];
    const real_t ca = conics[3 * id], cb = conics[3 * id + 1], cc = conics[3 * id + 2];
    uint out = offsets[id];
    const uint out_end = out + tile_counts[id]; /* never past this Gaussian's slots */
    for (int ty = tile_rect[4 * id + 1]; ty <= tile_rect[4 * id + 3]; ++ty)
        for (int tx = tile_rect[4 * id]; tx <= tile_rect[4 * id + 2]; ++tx) {
            if (ellipse_test && !tile_touched(tx, ty, mx, my, ca, cb, cc, thresh, width, height))
                continue;
            if (out >= out_end) return;
            keys[out] = ((cam_tiles + (ulong)(ty * tiles_x + tx)) << 32) | depth_bits;
            pair_gid[out] = id;
            ++out;
        }
}

/* Gaussian id of each sorted pair, and the [start, end) range of every (camera, tile). */
__kernel void pairs_finalize(__global const ulong *sorted_keys, __global const uint *order,
                             __global const uint *pair_gid, const uint n_pairs,
                             __global uint *sorted_gid, __global uint *tile_start,
                             __global uint *tile_end) {
    const uint s = get_global_id(0);
    if (s >= n_pairs) return;
    sorted_gid[s] = pair_gid[order[s]];
    const ulong tile = sorted_keys[s] >> 32;
    if (s == 0 || (sorted_keys[s - 1] >> 32) != tile) tile_start[tile] = s;
    if (s == n_pairs - 1 || (sorted_keys[s + 1] >> 32) != tile) tile_end[tile] = s + 1;
}
