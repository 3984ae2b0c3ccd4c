/* Rasterizer stage 3, compositing (see rasterize.h): forward front to back, backward back to
 * front with a fixed-order per-(camera, Gaussian) sum of the per-pair gradients. */
#include "rasterize.h"

/* ---------------------------------------------------------------------------------------------
 * Compositing. Work-group = one tile of one camera, LOCAL work-items, PIX_PER_ITEM pixels each
 * (pixel p = lid + q * LOCAL). With LOCAL == 1 (CPU drivers) the single work-item walks only
 * the rows and columns of its tile that the Gaussian's alpha >= 1/255 box reaches.
 */

typedef struct {
    int x0, y0;   /* tile origin in pixels */
    int w, h;     /* tile pixels inside the image */
} tile_t;

/* Stage Gaussians [first, first + count) of the sorted pairs in local memory. */
inline void stage_batch(const uint first, const int count, const int lid,
                        __global const uint *sorted_gid, const uint n,
                        __global const real_t *means2d, __global const real_t *conics,
                        __global const real_t *opacities, __global const real_t *feats,
                        __global const real_t *extents, __local real_t *l_geom,
                        __local real_t *l_feat) {
    for (int j = lid; j < count; j += LOCAL) {
        const uint id = sorted_gid[first + j];
        __local real_t *gm = l_geom + GEOM * j;
        gm[0] = means2d[2 * id];
        gm[1] = means2d[2 * id + 1];
        gm[2] = conics[3 * id];
        gm[3] = conics[3 * id + 1];
        gm[4] = conics[3 * id + 2];
        gm[5] = opacities[id - (id / n) * n];
        gm[6] = extents[2 * id];
        gm[7] = extents[2 * id + 1];
        gm[8] = quad_threshold(gm[5]);
        for (int k = 0; k < CHANNELS; ++k) l_feat[CHANNELS * j + k] = feats[(size_t)id * CHANNELS + k];
    }
}

/* e^(-x) for the compositing loops. fp32: 2^n * 2^f with n = round(-x log2 e), |f| <= 1/2 and
 * a degree-7 Taylor polynomial (truncation 5e-9, below the float ulp); written inline so that
 * the pixel loops vectorise (the library exp is an opaque call there). fp64: the library exp. */
HOT inline real_t exp_neg(const real_t x) {
#ifdef REAL_IS_DOUBLE
    return exp(-x);
#else
    const float e = -x * 1.4426950408889634f;
    const float t = e > -126.0f ? e : -126.0f; /* fmax, inline */
    const float n = -(float)(int)(0.5f - t); /* round(t) for t <= 0.5 */
    const float f = (t - n) * 0.6931471805599453f;
    const float p = 1.0f + f * (1.0f + f * (0.5f + f * (1.6666667e-1f + f * (4.1666668e-2f
                    + f * (8.3333338e-3f + f * (1.3888889e-3f + f * 1.9841270e-4f))))));
    return p * as_float(((int)n + 127) << 23);
#endif
}

/* Columns [*lo, *hi] (tile-local, within [c0, c1]) of row offset dy where d^T G d can stay
 * <= thresh: the roots of a dx^2 + 2 b dy dx + (c dy^2 - thresh), solved in double so that
 * even ill-conditioned conics get exact spans, widened by 1e-3 px. Returns 0 if the row is
 * missed. */
#ifdef ROW_SPANS
HOT inline int row_span(const real_t mx, const real_t dy, __local const real_t *gm, const int x0,
                    const int c0, const int c1, int *lo, int *hi) {
    const double a = gm[2], b = (double)gm[3] * (double)dy;
    const double cq = (double)gm[4] * (double)dy * (double)dy - (double)gm[8];
    const double disc = b * b - a * cq;
    if (disc < 0) return 0;
    const double sq = sqrt(disc);
    /* pixel centre px = mx - dx */
    const double px_lo = (double)mx - (-b + sq) / a, px_hi = (double)mx - (-b - sq) / a;
    const double col_lo = ceil(px_lo - 0.5 - x0 - 1e-3), col_hi = floor(px_hi - 0.5 - x0 + 1e-3);
    *lo = col_lo > c0 ? (col_lo > c1 ? c1 + 1 : (int)col_lo) : c0;
    *hi = col_hi < c1 ? (col_hi < c0 ? c0 - 1 : (int)col_hi) : c1;
    return *lo <= *hi;
}
#endif

/* One-work-item path, TILE a multiple of 8: eight columns at a time in OpenCL vector types
 * (CPU drivers map them to SIMD registers). Per lane the arithmetic is the scalar path's.
 * The host sets WIDE_VECTORS=0 where the compiler lacks 8-wide vectors of real_t (double8 on
 * a CPU driver without AVX-512 aborts its LLVM; see runtime). */
#ifndef WIDE_VECTORS
#define WIDE_VECTORS 1
#endif
#if LOCAL == 1 && (TILE % 8) == 0 && WIDE_VECTORS
#define VEC_PATH 1
#ifdef REAL_IS_DOUBLE
typedef double8 realv_t;
typedef long8 rmask_t;
#define TO_IMASK(m) convert_int8(m)
#define TO_RMASK(m) convert_long8(m)
#define VLOAD(p) VEC_LOAD(realv_t, 8, 0, p)
#define VSTORE(v, p) VEC_STORE(realv_t, 8, v, 0, p)
#else
typedef float8 realv_t;
typedef int8 rmask_t;
#define TO_IMASK(m) (m)
#define TO_RMASK(m) (m)
#define VLOAD(p) VEC_LOAD(realv_t, 8, 0, p)
#define VSTORE(v, p) VEC_STORE(realv_t, 8, v, 0, p)
#endif
#define LANE_I ((int8)(0, 1, 2, 3, 4, 5, 6, 7))
#define ILOAD(p) VEC_LOAD(int8, 8, 0, p)
#define ISTORE(v, p) VEC_STORE(int8, 8, v, 0, p)
/* fmin(ALPHA_MAX, a), inline (a NaN gives ALPHA_MAX, as fmin does) */
#define VMIN_ALPHA(a) SELECT((realv_t)(ALPHA_MAX), a, (a) < (realv_t)(ALPHA_MAX))
#ifdef REAL_IS_DOUBLE
#define convert_realv convert_double8
#else
#define convert_realv convert_float8
#endif

HOT inline realv_t exp_negv(const realv_t x) {
#ifdef REAL_IS_DOUBLE
    return exp(-x);
#else
    const float8 e = -x * 1.4426950408889634f;
    const float8 t = SELECT((float8)(-126.0f), e, e > (float8)(-126.0f)); /* fmax, inline */
    const float8 n = -convert_float8(convert_int8(0.5f - t));
    const float8 f = (t - n) * 0.6931471805599453f;
    const float8 p = 1.0f + f * (1.0f + f * (0.5f + f * (1.6666667e-1f + f * (4.1666668e-2f
                     + f * (8.3333338e-3f + f * (1.3888889e-3f + f * 1.9841270e-4f))))));
    return p * as_float8((convert_int8(n) + 127) << 23);
#endif
}

/* lane sums in a fixed order */
HOT inline real_t hsum(const realv_t v) {
    return ((v.s0 + v.s1) + (v.s2 + v.s3)) + ((v.s4 + v.s5) + (v.s6 + v.s7));
}
HOT inline int hsum_int(const int8 v) {
    return ((v.s0 + v.s1) + (v.s2 + v.s3)) + ((v.s4 + v.s5) + (v.s6 + v.s7));
}
#endif

/* Column / row span [lo, hi] of the tile reached by the Gaussian's box (tile-local indices). */
HOT inline void box_span(const real_t m, const real_t e, const int origin, const int size, int *lo,
                     int *hi) {
    *lo = clamp_to_int(ceil(m - e - REAL_C(0.5)) - origin, 0, size);
    *hi = clamp_to_int(floor(m + e - REAL_C(0.5)) - origin, -1, size - 1);
}

inline real_t gaussian_sigma(__local const real_t *gm, const real_t px, const real_t py,
                             real_t *dx, real_t *dy) {
    *dx = gm[0] - px;
    *dy = gm[1] - py;
    return REAL_C(0.5) * (gm[2] * *dx * *dx + gm[4] * *dy * *dy) + gm[3] * *dx * *dy;
}

__kernel void rasterize_forward(
    __global const uint *tile_start, __global const uint *tile_end,
    __global const uint *sorted_gid, __global const real_t *means2d,
    __global const real_t *conics, __global const real_t *opacities,
    __global const real_t *feats, __global const real_t *extents,
    __global const real_t *backgrounds, const int has_bg, const uint n, const int width,
    const int height, const int tiles_x, const int tiles_y, __global real_t *out_feats,
    __global real_t *out_T, __global int *last_index, __global int *n_evals,
    __global uchar *stopped) {
    __local real_t l_geom[GEOM * BATCH];
    __local real_t l_feat[CHANNELS * BATCH];
    __local int l_active[LOCAL];
    const int lid = get_local_id(0);
    const int tx = get_group_id(0), ty = get_group_id(1), cam = get_group_id(2);
    if (tx >= tiles_x || ty >= tiles_y) return; /* uniform over the group */
    tile_t tile;
    tile.x0 = tx * TILE;
    tile.y0 = ty * TILE;
    tile.w = min(TILE, width - tile.x0);
    tile.h = min(TILE, height - tile.y0);
    const uint tile_id = (uint)cam * (uint)(tiles_x * tiles_y) + (uint)(ty * tiles_x + tx);
    const uint start = tile_start[tile_id];
    const uint end = max(start, tile_end[tile_id]);

    real_t T[PIX_PER_ITEM];
    real_t acc[PIX_PER_ITEM * CHANNELS];
    int last[PIX_PER_ITEM], evals[PIX_PER_ITEM];
    int done[PIX_PER_ITEM], stop[PIX_PER_ITEM]; /* 0 or -1 (vector-mask convention) */
    int active = 0;
    for (int q = 0; q < PIX_PER_ITEM; ++q) {
        const int p = lid + q * LOCAL;
        const int inside = (p - (p / TILE) * TILE) < tile.w && (p / TILE) < tile.h;
        T[q] = 1;
        for (int k = 0; k < CHANNELS; ++k) acc[k * PIX_PER_ITEM + q] = 0;
        last[q] = -1;
        evals[q] = 0;
        done[q] = inside ? 0 : -1;
        stop[q] = 0;
        active += inside;
    }

    for (uint first = start; first < end; first += BATCH) {
        const int count = (int)min((uint)BATCH, end - first);
        barrier(CLK_LOCAL_MEM_FENCE);
        stage_batch(first, count, lid, sorted_gid, n, means2d, conics, opacities, feats, extents,
                    l_geom, l_feat);
        /* group-wide count of pixels still compositing: stop the tile when none is */
        l_active[lid] = active;
        barrier(CLK_LOCAL_MEM_FENCE);
        for (int stride = LOCAL / 2; stride > 0; stride >>= 1) {
            if (lid < stride) l_active[lid] += l_active[lid + stride];
            barrier(CLK_LOCAL_MEM_FENCE);
        }
        if (l_active[0] == 0) break;
        for (int j = 0; j < count; ++j) {
            __local const real_t *gm = l_geom + GEOM * j;
            __local const real_t *gf = l_feat + CHANNELS * j;
            const real_t op = gm[5];
            const int s = (int)(first + j);
#ifdef VEC_PATH
            if (active == 0) break;
            int c0, c1, r0, r1;
            box_span(gm[0], gm[6], tile.x0, tile.w, &c0, &c1);
            box_span(gm[1], gm[7], tile.y0, tile.h, &r0, &r1);
            for (int r = r0; r <= r1; ++r) {
                int cl = c0, ch = c1;
                const real_t dy = gm[1] - ((real_t)(tile.y0 + r) + REAL_C(0.5));
#ifdef ROW_SPANS
                if (!row_span(gm[0], dy, gm, tile.x0, c0, c1, &cl, &ch)) continue;
#endif
                for (int cb = cl & ~7; cb <= ch; cb += 8) {
                    const int q0 = r * TILE + cb;
                    const int8 colv = (int8)(cb) + LANE_I;
                    const int8 inspan = (colv >= (int8)(cl)) & (colv <= (int8)(ch));
                    const realv_t px = convert_realv(colv + (int8)(tile.x0)) + REAL_C(0.5);
                    const realv_t dx = (realv_t)(gm[0]) - px;
                    const realv_t sigma = REAL_C(0.5) * (gm[2] * dx * dx + gm[4] * dy * dy) + gm[3] * dx * dy;
                    const realv_t a0 = op * exp_negv(sigma);
                    const realv_t alpha = VMIN_ALPHA(a0);
                    const int8 donev = ILOAD(done + q0);
                    const int8 live = inspan & ~donev;
                    const int8 ok = live & TO_IMASK(sigma >= 0) & TO_IMASK(alpha >= ALPHA_MIN);
                    const realv_t Tv = VLOAD(T + q0);
                    const realv_t next_T = Tv * (1 - alpha);
                    const int8 halt = ok & TO_IMASK(next_T <= T_MIN); /* not composited */
                    const int8 use = ok & ~halt;
                    const rmask_t use_r = TO_RMASK(use);
                    const realv_t w = SELECT((realv_t)(0), alpha * Tv, use_r);
                    for (int k = 0; k < CHANNELS; ++k)
                        VSTORE(VLOAD(acc + k * PIX_PER_ITEM + q0) + w * gf[k], acc + k * PIX_PER_ITEM + q0);
                    VSTORE(SELECT(Tv, next_T, use_r), T + q0);
                    ISTORE(SELECT(ILOAD(last + q0), (int8)(s), use), last + q0);
                    ISTORE(donev | halt, done + q0);
                    ISTORE(ILOAD(stop + q0) | halt, stop + q0);
                    ISTORE(ILOAD(evals + q0) - live, evals + q0); /* live lanes are -1 */
                    active += hsum_int(halt);
                }
            }
#else
#if LOCAL == 1
            if (active == 0) break;
            int c0, c1, r0, r1;
            box_span(gm[0], gm[6], tile.x0, tile.w, &c0, &c1);
            box_span(gm[1], gm[7], tile.y0, tile.h, &r0, &r1);
            for (int r = r0; r <= r1; ++r) {
                int cl = c0, ch = c1;
#ifdef ROW_SPANS
                if (!row_span(gm[0], gm[1] - ((real_t)(tile.y0 + r) + REAL_C(0.5)), gm, tile.x0,
                              c0, c1, &cl, &ch))
                    continue;
#endif
                for (int col = cl; col <= ch; ++col) {
                    const int q = r * TILE + col;
#else
            for (int q = 0; q < PIX_PER_ITEM; ++q) {
                {
                    const int p = lid + q * LOCAL;
                    const int r = p / TILE, col = p - r * TILE;
#endif
                    if (done[q]) continue;
                    real_t dx, dy;
                    const real_t sigma = gaussian_sigma(gm, (real_t)(tile.x0 + col) + REAL_C(0.5),
                                                        (real_t)(tile.y0 + r) + REAL_C(0.5), &dx, &dy);
                    evals[q] += 1;
                    if (sigma < 0) continue;
                    const real_t a0 = op * exp_neg(sigma);
                    const real_t alpha = a0 < ALPHA_MAX ? a0 : ALPHA_MAX;
                    if (alpha < ALPHA_MIN) continue;
                    const real_t next_T = T[q] * (1 - alpha);
                    if (next_T <= T_MIN) { /* this Gaussian is not composited */
                        done[q] = -1;
                        stop[q] = -1;
                        active -= 1;
                        continue;
                    }
                    const real_t w = alpha * T[q];
                    for (int k = 0; k < CHANNELS; ++k) acc[k * PIX_PER_ITEM + q] += w * gf[k];
                    T[q] = next_T;
                    last[q] = s;
                }
            }
#endif /* VEC_PATH */
        }
    }

    for (int q = 0; q < PIX_PER_ITEM; ++q) {
        const int p = lid + q * LOCAL;
        const int r = p / TILE, col = p - r * TILE;
        if (col >= tile.w || r >= tile.h) continue;
        const size_t pix = ((size_t)cam * height + (size_t)(tile.y0 + r)) * width + (size_t)(tile.x0 + col);
        for (int k = 0; k < CHANNELS; ++k) {
            real_t v = acc[k * PIX_PER_ITEM + q];
            if (has_bg && k < COLOR_DIM) v += T[q] * backgrounds[cam * CHANNELS + k];
            out_feats[pix * CHANNELS + k] = v;
        }
        out_T[pix] = T[q];
        last_index[pix] = last[q];
        n_evals[pix] = evals[q];
        stopped[pix] = stop[q] != 0;
    }
}

/* Back to front over the tile's pairs from the largest last contributor down. Each pixel
 * divides its transmittance back and keeps the colour composited behind it (gsplat's scheme).
 * Every pair's partial gradient goes to its unsorted slot order[s]: one writer per slot. */
__kernel void rasterize_backward(
    __global const uint *tile_start, __global const uint *tile_end,
    __global const uint *sorted_gid, __global const uint *order,
    __global const real_t *means2d, __global const real_t *conics,
    __global const real_t *opacities, __global const real_t *feats,
    __global const real_t *extents, __global const real_t *backgrounds, const int has_bg,
    const uint n, const int width, const int height, const int tiles_x, const int tiles_y,
    __global const real_t *out_T, __global const int *last_index,
    __global const real_t *grad_feats, __global const real_t *grad_alpha,
    __global real_t *pair_grads) {
    __local real_t l_geom[GEOM * BATCH];
    __local real_t l_feat[CHANNELS * BATCH];
#if LOCAL > 1
    __local real_t l_red[LOCAL * GRAD_STRIDE];
    __local int l_last[LOCAL];
#endif
    const int lid = get_local_id(0);
    const int tx = get_group_id(0), ty = get_group_id(1), cam = get_group_id(2);
    if (tx >= tiles_x || ty >= tiles_y) return;
    tile_t tile;
    tile.x0 = tx * TILE;
    tile.y0 = ty * TILE;
    tile.w = min(TILE, width - tile.x0);
    tile.h = min(TILE, height - tile.y0);
    const uint tile_id = (uint)cam * (uint)(tiles_x * tiles_y) + (uint)(ty * tiles_x + tx);
    const uint start = tile_start[tile_id];
    const uint end = max(start, tile_end[tile_id]);

    real_t T[PIX_PER_ITEM], T_final[PIX_PER_ITEM], v_a_out[PIX_PER_ITEM], bg_dot[PIX_PER_ITEM];
    real_t buf[PIX_PER_ITEM * CHANNELS], v_out[PIX_PER_ITEM * CHANNELS];
    int last[PIX_PER_ITEM];
    int max_last = -1;
    for (int q = 0; q < PIX_PER_ITEM; ++q) {
        const int p = lid + q * LOCAL;
        const int r = p / TILE, col = p - r * TILE;
        const int inside = col < tile.w && r < tile.h;
        const size_t pix = ((size_t)cam * height + (size_t)(tile.y0 + min(r, tile.h - 1))) * width
                           + (size_t)(tile.x0 + min(col, tile.w - 1));
        last[q] = inside ? last_index[pix] : -1;
        max_last = max(max_last, last[q]);
        T_final[q] = inside ? out_T[pix] : 1;
        T[q] = T_final[q];
        v_a_out[q] = inside ? grad_alpha[pix] : 0;
        real_t dot = 0;
        for (int k = 0; k < CHANNELS; ++k) {
            const real_t v = inside ? grad_feats[pix * CHANNELS + k] : 0;
            v_out[k * PIX_PER_ITEM + q] = v;
            buf[k * PIX_PER_ITEM + q] = 0;
            if (has_bg && k < COLOR_DIM) dot += v * backgrounds[cam * CHANNELS + k];
        }
        bg_dot[q] = dot;
    }
#if LOCAL > 1
    l_last[lid] = max_last;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int stride = LOCAL / 2; stride > 0; stride >>= 1) {
        if (lid < stride) l_last[lid] = max(l_last[lid], l_last[lid + stride]);
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    max_last = l_last[0];
#endif
    /* pairs behind every pixel's last contributor received no gradient (slots pre-zeroed) */
    const uint stop_at = max_last < 0 ? start : min(end, (uint)max_last + 1);

    for (uint batch_end = stop_at; batch_end > start;) {
        const int count = (int)min((uint)BATCH, batch_end - start);
        const uint first = batch_end - count;
        barrier(CLK_LOCAL_MEM_FENCE);
        stage_batch(first, count, lid, sorted_gid, n, means2d, conics, opacities, feats, extents,
                    l_geom, l_feat);
        barrier(CLK_LOCAL_MEM_FENCE);
        for (int j = count - 1; j >= 0; --j) {
            __local const real_t *gm = l_geom + GEOM * j;
            __local const real_t *gf = l_feat + CHANNELS * j;
            const real_t op = gm[5];
            const int s = (int)(first + j);
            real_t g[GRAD_STRIDE];
            for (int k = 0; k < GRAD_STRIDE; ++k) g[k] = 0;
#ifdef VEC_PATH
            int c0, c1, r0, r1;
            box_span(gm[0], gm[6], tile.x0, tile.w, &c0, &c1);
            box_span(gm[1], gm[7], tile.y0, tile.h, &r0, &r1);
            realv_t gv[GRAD_STRIDE];
            for (int k = 0; k < GRAD_STRIDE; ++k) gv[k] = (realv_t)(0);
            for (int r = r0; r <= r1; ++r) {
                int cl = c0, ch = c1;
                const real_t dy = gm[1] - ((real_t)(tile.y0 + r) + REAL_C(0.5));
#ifdef ROW_SPANS
                if (!row_span(gm[0], dy, gm, tile.x0, c0, c1, &cl, &ch)) continue;
#endif
                for (int cb = cl & ~7; cb <= ch; cb += 8) {
                    const int q0 = r * TILE + cb;
                    const int8 colv = (int8)(cb) + LANE_I;
                    const int8 inspan = (colv >= (int8)(cl)) & (colv <= (int8)(ch));
                    const realv_t px = convert_realv(colv + (int8)(tile.x0)) + REAL_C(0.5);
                    const realv_t dx = (realv_t)(gm[0]) - px;
                    const realv_t sigma = REAL_C(0.5) * (gm[2] * dx * dx + gm[4] * dy * dy) + gm[3] * dx * dy;
                    const realv_t vis = exp_negv(sigma);
                    const realv_t a0 = op * vis;
                    const realv_t alpha = VMIN_ALPHA(a0);
                    const int8 ok = inspan & ((int8)(s) <= ILOAD(last + q0))
                                    & TO_IMASK(sigma >= 0) & TO_IMASK(alpha >= ALPHA_MIN);
                    const rmask_t ok_r = TO_RMASK(ok);
                    const realv_t ra = 1 / (1 - alpha);
                    const realv_t Tq = SELECT(VLOAD(T + q0), VLOAD(T + q0) * ra, ok_r);
                    VSTORE(Tq, T + q0);
                    const realv_t fac = alpha * Tq;
                    realv_t v_alpha = (realv_t)(0);
                    for (int k = 0; k < CHANNELS; ++k) {
                        const realv_t vo = VLOAD(v_out + k * PIX_PER_ITEM + q0);
                        const realv_t bq = VLOAD(buf + k * PIX_PER_ITEM + q0);
                        gv[6 + k] += SELECT((realv_t)(0), fac * vo, ok_r);
                        v_alpha += (gf[k] * Tq - bq * ra) * vo;
                        VSTORE(SELECT(bq, bq + gf[k] * fac, ok_r), buf + k * PIX_PER_ITEM + q0);
                    }
                    v_alpha += VLOAD(T_final + q0) * ra * (VLOAD(v_a_out + q0) - VLOAD(bg_dot + q0));
                    const rmask_t un_r = TO_RMASK(ok & TO_IMASK(op * vis <= ALPHA_MAX));
                    const realv_t v_sigma = SELECT((realv_t)(0), -op * vis * v_alpha, un_r);
                    gv[0] += v_sigma * (gm[2] * dx + gm[3] * dy);
                    gv[1] += v_sigma * (gm[3] * dx + gm[4] * dy);
                    gv[2] += REAL_C(0.5) * v_sigma * dx * dx;
                    gv[3] += v_sigma * dx * dy;
                    gv[4] += REAL_C(0.5) * v_sigma * dy * dy;
                    gv[5] += SELECT((realv_t)(0), vis * v_alpha, un_r);
                }
            }
            for (int k = 0; k < GRAD_STRIDE; ++k) g[k] = hsum(gv[k]);
#else
#if LOCAL == 1
            int c0, c1, r0, r1;
            box_span(gm[0], gm[6], tile.x0, tile.w, &c0, &c1);
            box_span(gm[1], gm[7], tile.y0, tile.h, &r0, &r1);
            for (int r = r0; r <= r1; ++r) {
                int cl = c0, ch = c1;
#ifdef ROW_SPANS
                if (!row_span(gm[0], gm[1] - ((real_t)(tile.y0 + r) + REAL_C(0.5)), gm, tile.x0,
                              c0, c1, &cl, &ch))
                    continue;
#endif
                for (int col = cl; col <= ch; ++col) {
                    const int q = r * TILE + col;
#else
            for (int q = 0; q < PIX_PER_ITEM; ++q) {
                {
                    const int p = lid + q * LOCAL;
                    const int r = p / TILE, col = p - r * TILE;
#endif
                    if (s > last[q]) continue;
                    real_t dx, dy;
                    const real_t sigma = gaussian_sigma(gm, (real_t)(tile.x0 + col) + REAL_C(0.5),
                                                        (real_t)(tile.y0 + r) + REAL_C(0.5), &dx, &dy);
                    if (sigma < 0) continue;
                    const real_t vis = exp_neg(sigma);
                    const real_t a0 = op * vis;
                    const real_t alpha = a0 < ALPHA_MAX ? a0 : ALPHA_MAX;
                    if (alpha < ALPHA_MIN) continue;
                    const real_t ra = 1 / (1 - alpha);
                    T[q] *= ra;
                    const real_t fac = alpha * T[q];
                    real_t v_alpha = 0;
                    for (int k = 0; k < CHANNELS; ++k) {
                        const real_t vo = v_out[k * PIX_PER_ITEM + q];
                        g[6 + k] += fac * vo;
                        v_alpha += (gf[k] * T[q] - buf[k * PIX_PER_ITEM + q] * ra) * vo;
                        buf[k * PIX_PER_ITEM + q] += gf[k] * fac;
                    }
                    v_alpha += T_final[q] * ra * (v_a_out[q] - bg_dot[q]);
                    if (op * vis <= ALPHA_MAX) {
                        const real_t v_sigma = -op * vis * v_alpha;
                        g[0] += v_sigma * (gm[2] * dx + gm[3] * dy);
                        g[1] += v_sigma * (gm[3] * dx + gm[4] * dy);
                        g[2] += REAL_C(0.5) * v_sigma * dx * dx;
                        g[3] += v_sigma * dx * dy;
                        g[4] += REAL_C(0.5) * v_sigma * dy * dy;
                        g[5] += vis * v_alpha;
                    }
                }
            }
#endif /* VEC_PATH */
#if LOCAL > 1
            for (int k = 0; k < GRAD_STRIDE; ++k) l_red[k * LOCAL + lid] = g[k];
            barrier(CLK_LOCAL_MEM_FENCE);
            for (int stride = LOCAL / 2; stride > 0; stride >>= 1) {
                if (lid < stride)
                    for (int k = 0; k < GRAD_STRIDE; ++k)
                        l_red[k * LOCAL + lid] += l_red[k * LOCAL + lid + stride];
                barrier(CLK_LOCAL_MEM_FENCE);
            }
            if (lid == 0)
                for (int k = 0; k < GRAD_STRIDE; ++k) g[k] = l_red[k * LOCAL];
            barrier(CLK_LOCAL_MEM_FENCE);
#endif
            if (lid == 0) {
                __global real_t *dst = pair_grads + (size_t)order[s] * GRAD_STRIDE;
                for (int k = 0; k < GRAD_STRIDE; ++k) dst[k] = g[k];
            }
        }
        batch_end = first;
    }
}

/* Per (camera, Gaussian): sum its pairs' partial gradients, which sit contiguously in emission
 * (tile) order, so the sum has a fixed order. */
__kernel void reduce_pair_grads(__global const real_t *pair_grads, __global const uint *offsets,
                                __global const uint *tile_counts, const uint total,
                                __global real_t *grads) {
    const uint id = get_global_id(0);
    if (id >= total) return;
    real_t g[GRAD_STRIDE];
    for (int k = 0; k < GRAD_STRIDE; ++k) g[k] = 0;
    const uint first = offsets[id], count = tile_counts[id];
    for (uint u = first; u < first + count; ++u)
        for (int k = 0; k < GRAD_STRIDE; ++k) g[k] += pair_grads[(size_t)u * GRAD_STRIDE + k];
    for (int k = 0; k < GRAD_STRIDE; ++k) grads[(size_t)id * GRAD_STRIDE + k] = g[k];
}

