/* Differentiable tiled Gaussian rasterizer (DESIGN.md, kernel family 4; gsplat 1.5 semantics).
 *
 * Pipeline (one call renders C cameras):
 *   project_forward      per (camera, Gaussian): world -> camera, near/far cull, 3D covariance
 *                        (quats + scales or a 6-vector), EWA with the Jacobian clamp, + eps2d,
 *                        conic, colour (SH degree 0-3 or given), opacity cull, tiles touched
 *                        (bounding box of the alpha >= 1/255 ellipse, then an exact
 *                        ellipse-vs-tile test)
 *   emit_pairs           one (camera, tile, depth) key per touched tile
 *   (radix sort, scan_sort.cl)
 *   pairs_finalize       Gaussian id per sorted pair + per-tile [start, end) ranges
 *   rasterize_forward    one work-group per tile, Gaussians staged in local memory, front to back
 *   rasterize_backward   back to front from each pixel's last contributor; per-(tile, Gaussian)
 *                        partial gradients written to that pair's slot (no float atomics)
 *   reduce_pair_grads    per (camera, Gaussian): fixed-order sum over its own pairs
 *   project_backward     per Gaussian: VJP through EWA and SH, summed over cameras in order
 *
 * A Gaussian contributes to a pixel iff alpha = min(0.999, o exp(-sigma)) >= 1/255: that set
 * does not depend on tiles, so every cull below is a conservative superset test and the image
 * is the same with or without it.
 *
 * Within a tile, LOCAL == 1 (CPU drivers) walks only each Gaussian's alpha box, row by row
 * (with ROW_SPANS: only the ellipse's span of each row), eight columns at a time in vector
 * types when TILE is a multiple of 8; LOCAL > 1 (GPUs) gives each work-item TILE^2 / LOCAL
 * pixels and reduces the per-pair gradients in local memory.
 *
 * Compile-time defines: CHANNELS (composited channels), DEPTH_CHANNEL (1 if the last channel is
 * the camera depth), TILE (tile side), LOCAL (work-items per tile group), BATCH (Gaussians staged
 * per round), ROW_SPANS (per-row ellipse spans, needs fp64), REAL_IS_DOUBLE.
 */
#include "common.h"

/* No fused multiply-add contraction: the kernels round like the torch reference, and forward
 * and backward take identical alpha decisions. */
#pragma OPENCL FP_CONTRACT OFF

#ifndef CHANNELS
#define CHANNELS 3
#endif
#ifndef DEPTH_CHANNEL
#define DEPTH_CHANNEL 0
#endif
#ifndef TILE
#define TILE 16
#endif
#ifndef LOCAL
#define LOCAL 1
#endif
#ifndef BATCH
#define BATCH 64
#endif

#define COLOR_DIM (CHANNELS - DEPTH_CHANNEL)
/* helpers of the per-pixel loops: some compilers (PoCL's) will not inline them on their own */
#define HOT __attribute__((always_inline))
#if defined(ROW_SPANS) && !defined(REAL_IS_DOUBLE)
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#endif
#define TILE_PIXELS (TILE * TILE)
/* Pixel (row, column) in a tile is computed as r = p / TILE, col = p - r * TILE, never with
 * `%`: LLVM fuses a div/rem pair with a `freeze` instruction that Oclgrind cannot simulate. */
#define PIX_PER_ITEM (TILE_PIXELS / LOCAL)
#define GRAD_STRIDE (6 + CHANNELS)
#define GEOM 9 /* staged per Gaussian: mean x, y, conic a, b, c, opacity, box x, y, threshold */ /* per pair: mean2d x, y, conic a, b, c, opacity, channels */

#define ALPHA_MIN (REAL_C(1.0) / REAL_C(255.0))
#define ALPHA_MAX REAL_C(0.999)
#define T_MIN REAL_C(1e-4)
/* Slack of the conservative culling tests (relative on the threshold of the quadratic form,
 * absolute in pixels): rounding in the per-pixel sigma must never leave a contributing pixel
 * outside a culled region. */
#define CULL_REL_SLACK REAL_C(1e-3)
#define CULL_ABS_SLACK REAL_C(1e-2)

/* Why a Gaussian does not reach the image (status per camera). */
#define STATUS_VISIBLE 0
#define STATUS_DEPTH 1      /* depth outside (near_plane, far_plane) */
#define STATUS_DEGENERATE 2 /* 2D covariance not positive definite or not finite */
#define STATUS_OPACITY 3    /* o < 1/255: alpha can never reach 1/255 */
#define STATUS_OFFSCREEN 4  /* touches no tile of the image */

#define SH_C0 REAL_C(0.28209479177387814)
#define SH_C1 REAL_C(0.4886025119029199)

/* Real SH basis (the 3DGS / gsplat convention) at a unit direction, degree <= 3. */
inline void sh_basis(const int degree, const real_t x, const real_t y, const real_t z,
                     real_t *b) {
    b[0] = SH_C0;
    if (degree < 1) return;
    b[1] = -SH_C1 * y;
    b[2] = SH_C1 * z;
    b[3] = -SH_C1 * x;
    if (degree < 2) return;
    const real_t xx = x * x, yy = y * y, zz = z * z;
    b[4] = REAL_C(1.0925484305920792) * x * y;
    b[5] = REAL_C(-1.0925484305920792) * y * z;
    b[6] = REAL_C(0.31539156525252005) * (REAL_C(2.0) * zz - xx - yy);
    b[7] = REAL_C(-1.0925484305920792) * x * z;
    b[8] = REAL_C(0.5462742152460626) * (xx - yy);
    if (degree < 3) return;
    b[9] = REAL_C(-0.5900435899266435) * y * (REAL_C(3.0) * xx - yy);
    b[10] = REAL_C(2.890611442640554) * x * y * z;
    b[11] = REAL_C(-0.4570457994644658) * y * (REAL_C(4.0) * zz - xx - yy);
    b[12] = REAL_C(0.3731763325901154) * z * (REAL_C(2.0) * zz - REAL_C(3.0) * xx - REAL_C(3.0) * yy);
    b[13] = REAL_C(-0.4570457994644658) * x * (REAL_C(4.0) * zz - xx - yy);
    b[14] = REAL_C(1.445305721320277) * z * (xx - yy);
    b[15] = REAL_C(-0.5900435899266435) * x * (xx - REAL_C(3.0) * yy);
}

/* d(basis)/d(x, y, z) contracted with w[k]: returns sum_k w[k] * grad b_k. */
inline void sh_basis_vjp(const int degree, const real_t x, const real_t y, const real_t z,
                         const real_t *w, real_t *gx, real_t *gy, real_t *gz) {
    real_t ax = 0, ay = 0, az = 0;
    if (degree >= 1) {
        ay += -SH_C1 * w[1];
        az += SH_C1 * w[2];
        ax += -SH_C1 * w[3];
    }
    if (degree >= 2) {
        const real_t c0 = REAL_C(1.0925484305920792), c2 = REAL_C(0.31539156525252005),
                     c4 = REAL_C(0.5462742152460626);
        ax += c0 * y * w[4];
        ay += c0 * x * w[4];
        ay += -c0 * z * w[5];
        az += -c0 * y * w[5];
        ax += c2 * REAL_C(-2.0) * x * w[6];
        ay += c2 * REAL_C(-2.0) * y * w[6];
        az += c2 * REAL_C(4.0) * z * w[6];
        ax += -c0 * z * w[7];
        az += -c0 * x * w[7];
        ax += c4 * REAL_C(2.0) * x * w[8];
        ay += c4 * REAL_C(-2.0) * y * w[8];
    }
    if (degree >= 3) {
        const real_t xx = x * x, yy = y * y, zz = z * z;
        const real_t k9 = REAL_C(-0.5900435899266435), k10 = REAL_C(2.890611442640554),
                     k11 = REAL_C(-0.4570457994644658), k12 = REAL_C(0.3731763325901154),
                     k14 = REAL_C(1.445305721320277);
        ax += k9 * REAL_C(6.0) * x * y * w[9];
        ay += k9 * (REAL_C(3.0) * xx - REAL_C(3.0) * yy) * w[9];
        ax += k10 * y * z * w[10];
        ay += k10 * x * z * w[10];
        az += k10 * x * y * w[10];
        ax += k11 * REAL_C(-2.0) * x * y * w[11];
        ay += k11 * (REAL_C(4.0) * zz - xx - REAL_C(3.0) * yy) * w[11];
        az += k11 * REAL_C(8.0) * y * z * w[11];
        ax += k12 * REAL_C(-6.0) * x * z * w[12];
        ay += k12 * REAL_C(-6.0) * y * z * w[12];
        az += k12 * (REAL_C(6.0) * zz - REAL_C(3.0) * xx - REAL_C(3.0) * yy) * w[12];
        ax += k11 * (REAL_C(4.0) * zz - REAL_C(3.0) * xx - yy) * w[13];
        ay += k11 * REAL_C(-2.0) * x * y * w[13];
        az += k11 * REAL_C(8.0) * x * z * w[13];
        ax += k14 * REAL_C(2.0) * x * z * w[14];
        ay += k14 * REAL_C(-2.0) * y * z * w[14];
        az += k14 * (xx - yy) * w[14];
        ax += k9 * (REAL_C(3.0) * xx - REAL_C(3.0) * yy) * w[15];
        ay += k9 * REAL_C(-6.0) * x * y * w[15];
    }
    *gx = ax;
    *gy = ay;
    *gz = az;
}

/* Rotation matrix (row-major) of the normalised quaternion (w, x, y, z). */
inline void quat_to_rotmat(const real_t w, const real_t x, const real_t y, const real_t z,
                           real_t *R) {
    R[0] = 1 - 2 * (y * y + z * z);
    R[1] = 2 * (x * y - w * z);
    R[2] = 2 * (x * z + w * y);
    R[3] = 2 * (x * y + w * z);
    R[4] = 1 - 2 * (x * x + z * z);
    R[5] = 2 * (y * z - w * x);
    R[6] = 2 * (x * z - w * y);
    R[7] = 2 * (y * z + w * x);
    R[8] = 1 - 2 * (x * x + y * y);
}

/* World covariance (symmetric 3x3, row-major) of Gaussian g from quats+scales or covars6. */
inline void world_covariance(const uint g, __global const real_t *quats,
                             __global const real_t *scales, __global const real_t *covars6,
                             const int use_covars, real_t *S) {
    if (use_covars) {
        __global const real_t *c6 = covars6 + 6 * g;
        S[0] = c6[0]; S[1] = c6[1]; S[2] = c6[2];
        S[3] = c6[1]; S[4] = c6[3]; S[5] = c6[4];
        S[6] = c6[2]; S[7] = c6[4]; S[8] = c6[5];
        return;
    }
    __global const real_t *q = quats + 4 * g;
    const real_t qn = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    const real_t inv = qn > 0 ? 1 / qn : 0;
    real_t R[9];
    quat_to_rotmat(q[0] * inv, q[1] * inv, q[2] * inv, q[3] * inv, R);
    const real_t s0 = scales[3 * g], s1 = scales[3 * g + 1], s2 = scales[3 * g + 2];
    real_t M[9]; /* M = R diag(s) */
    for (int i = 0; i < 3; ++i) {
        M[3 * i + 0] = R[3 * i + 0] * s0;
        M[3 * i + 1] = R[3 * i + 1] * s1;
        M[3 * i + 2] = R[3 * i + 2] * s2;
    }
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            S[3 * i + j] = M[3 * i] * M[3 * j] + M[3 * i + 1] * M[3 * j + 1] + M[3 * i + 2] * M[3 * j + 2];
}

/* Everything the forward needs about one Gaussian seen by one camera. */
typedef struct {
    real_t pc[3];    /* camera-space mean */
    real_t Sc[9];    /* camera-space covariance */
    real_t J[6];     /* 2x3 EWA Jacobian, row-major */
    int clamp_x, clamp_y; /* x/z or y/z clamped to the widened frustum */
    real_t tx, ty;        /* z * clamp(x / z), z * clamp(y / z) */
    real_t cov2d[3]; /* a, b, c after + eps2d */
    real_t conic[3];
    real_t mean2d[2];
    int status;
} projection_t;

inline void project_one(const uint g, __global const real_t *means, __global const real_t *quats,
                        __global const real_t *scales, __global const real_t *covars6,
                        const int use_covars, __global const real_t *viewmat,
                        __global const real_t *K, const int width, const int height,
                        const real_t near_plane, const real_t far_plane, const real_t eps2d,
                        projection_t *p) {
    const real_t mx = means[3 * g], my = means[3 * g + 1], mz = means[3 * g + 2];
    for (int i = 0; i < 3; ++i)
        p->pc[i] = viewmat[4 * i] * mx + viewmat[4 * i + 1] * my + viewmat[4 * i + 2] * mz + viewmat[4 * i + 3];
    const real_t x = p->pc[0], y = p->pc[1], z = p->pc[2];
    p->status = STATUS_VISIBLE;
    if (!(z > near_plane && z < far_plane)) {
        p->status = STATUS_DEPTH;
        return;
    }
    real_t S[9];
    world_covariance(g, quats, scales, covars6, use_covars, S);
    real_t RS[9]; /* R S, then Sc = R S R^T */
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            RS[3 * i + j] = viewmat[4 * i] * S[j] + viewmat[4 * i + 1] * S[3 + j] + viewmat[4 * i + 2] * S[6 + j];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            p->Sc[3 * i + j] = RS[3 * i] * viewmat[4 * j] + RS[3 * i + 1] * viewmat[4 * j + 1] + RS[3 * i + 2] * viewmat[4 * j + 2];

    const real_t fx = K[0], cx = K[2], fy = K[4], cy = K[5];
    /* gsplat's clamp: x/z and y/z limited to the frustum widened by 30% of its half-extent. */
    const real_t tan_fovx = REAL_C(0.5) * width / fx, tan_fovy = REAL_C(0.5) * height / fy;
    const real_t lim_x_pos = (width - cx) / fx + REAL_C(0.3) * tan_fovx;
    const real_t lim_x_neg = cx / fx + REAL_C(0.3) * tan_fovx;
    const real_t lim_y_pos = (height - cy) / fy + REAL_C(0.3) * tan_fovy;
    const real_t lim_y_neg = cy / fy + REAL_C(0.3) * tan_fovy;
    const real_t rz = 1 / z, rz2 = rz * rz;
    const real_t ux = x * rz, uy = y * rz;
    p->clamp_x = !(ux <= lim_x_pos && ux >= -lim_x_neg);
    p->clamp_y = !(uy <= lim_y_pos && uy >= -lim_y_neg);
    const real_t tx = z * fmin(lim_x_pos, fmax(-lim_x_neg, ux));
    const real_t ty = z * fmin(lim_y_pos, fmax(-lim_y_neg, uy));
    p->tx = tx;
    p->ty = ty;
    p->J[0] = fx * rz; p->J[1] = 0; p->J[2] = -fx * tx * rz2;
    p->J[3] = 0; p->J[4] = fy * rz; p->J[5] = -fy * ty * rz2;
    /* cov2d = J Sc J^T */
    real_t JS[6];
    for (int i = 0; i < 2; ++i)
        for (int j = 0; j < 3; ++j)
            JS[3 * i + j] = p->J[3 * i] * p->Sc[j] + p->J[3 * i + 1] * p->Sc[3 + j] + p->J[3 * i + 2] * p->Sc[6 + j];
    const real_t a = JS[0] * p->J[0] + JS[1] * p->J[1] + JS[2] * p->J[2] + eps2d;
    const real_t b = JS[0] * p->J[3] + JS[1] * p->J[4] + JS[2] * p->J[5];
    const real_t c = JS[3] * p->J[3] + JS[4] * p->J[4] + JS[5] * p->J[5] + eps2d;
    p->cov2d[0] = a; p->cov2d[1] = b; p->cov2d[2] = c;
    const real_t det = a * c - b * b;
    if (!(det > 0) || !isfinite(det)) {
        p->status = STATUS_DEGENERATE;
        return;
    }
    const real_t idet = 1 / det;
    p->conic[0] = c * idet;
    p->conic[1] = -b * idet;
    p->conic[2] = a * idet;
    p->mean2d[0] = fx * x * rz + cx;
    p->mean2d[1] = fy * y * rz + cy;
    if (!isfinite(p->conic[0]) || !isfinite(p->conic[1]) || !isfinite(p->conic[2]))
        p->status = STATUS_DEGENERATE;
}

/* Threshold on d^T conic d (= 2 sigma) below which alpha can reach 1/255, with slack. */
inline real_t quad_threshold(const real_t opacity) {
    const real_t t = fmax(REAL_C(2.0) * log(REAL_C(255.0) * opacity), REAL_C(0.0));
    return t * (1 + CULL_REL_SLACK) + CULL_ABS_SLACK;
}

/* Smallest d^T G d over the offsets d in [x0, x1] x [y0, y1] (G = [[a, b], [b, c]] positive
 * definite): 0 if the rectangle holds the origin, else the least of the four edge minima. */
inline real_t rect_min_quadratic(const real_t a, const real_t b, const real_t c, const real_t x0,
                                 const real_t x1, const real_t y0, const real_t y1) {
    if (x0 <= 0 && x1 >= 0 && y0 <= 0 && y1 >= 0) return 0;
    real_t best = REAL_MAX;
    const real_t xs[2] = {x0, x1}, ys[2] = {y0, y1};
    for (int e = 0; e < 2; ++e) {
        const real_t X = xs[e];
        const real_t yv = fmin(y1, fmax(y0, -b * X / c));
        best = fmin(best, a * X * X + 2 * b * X * yv + c * yv * yv);
        const real_t Y = ys[e];
        const real_t xv = fmin(x1, fmax(x0, -b * Y / a));
        best = fmin(best, a * xv * xv + 2 * b * xv * Y + c * Y * Y);
    }
    return best;
}

/* Does the alpha >= 1/255 ellipse reach a pixel centre of tile (tx, ty)? project_forward
 * (counting) and emit_pairs (writing) both call this, so they agree on every pair. */
inline int tile_touched(const int tx, const int ty, const real_t mx, const real_t my,
                        const real_t ca, const real_t cb, const real_t cc, const real_t thresh,
                        const int width, const int height) {
    /* pixel centres of the tile, clipped to the image, as offsets from the mean */
    const real_t x0 = (real_t)(tx * TILE) + REAL_C(0.5) - mx - CULL_ABS_SLACK;
    const real_t x1 = (real_t)(min((tx + 1) * TILE, width) - 1) + REAL_C(0.5) - mx + CULL_ABS_SLACK;
    const real_t y0 = (real_t)(ty * TILE) + REAL_C(0.5) - my - CULL_ABS_SLACK;
    const real_t y1 = (real_t)(min((ty + 1) * TILE, height) - 1) + REAL_C(0.5) - my + CULL_ABS_SLACK;
    return rect_min_quadratic(ca, cb, cc, x0, x1, y0, y1) <= thresh;
}

/* Clamp a float coordinate into [lo, hi] before the integer conversion (no UB on huge values). */
HOT inline int clamp_to_int(const real_t v, const int lo, const int hi) {
    if (!(v >= (real_t)lo)) return lo; /* also catches NaN */
    if (v >= (real_t)hi) return hi;
    return (int)v;
}

__kernel void project_forward(
    __global const real_t *means, __global const real_t *quats, __global const real_t *scales,
    __global const real_t *covars6, const int use_covars, __global const real_t *opacities,
    __global const real_t *colors, const int sh_degree, const int sh_k,
    __global const real_t *viewmats, __global const real_t *Ks, const uint n, const uint n_cams,
    const int width, const int height, const real_t near_plane, const real_t far_plane,
    const real_t eps2d, const int tiles_x, const int tiles_y, const int ellipse_test,
    __global real_t *means2d, __global real_t *conics, __global real_t *depths,
    __global real_t *feats, __global real_t *extents, __global int *tile_rect, __global uint *tile_counts,
    __global uint *bbox_counts, __global uchar *status) {
    const uint id = get_global_id(0);
    if (id >= n * n_cams) return;
    const uint cam = id / n, g = id - cam * n;
    __global const real_t *viewmat = viewmats + 16 * cam;
    projection_t p;
    project_one(g, means, quats, scales, covars6, use_covars, viewmat, Ks + 9 * cam, width,
                height, near_plane, far_plane, eps2d, &p);
    const real_t opacity = opacities[g];
    int st = p.status;
    if (st == STATUS_VISIBLE && !(opacity >= ALPHA_MIN)) st = STATUS_OPACITY;
    int rect[4] = {0, 0, -1, -1};
    uint count = 0, bbox = 0;
    real_t ex = 0, ey = 0;
    if (st == STATUS_VISIBLE) {
        const real_t thresh = quad_threshold(opacity);
        /* extent of {d : d^T conic d <= thresh} along x and y */
        ex = sqrt(thresh * p.cov2d[0]) + CULL_ABS_SLACK;
        ey = sqrt(thresh * p.cov2d[2]) + CULL_ABS_SLACK;
        /* tiles whose pixel centres (k + 0.5) reach [mean - e, mean + e] */
        const real_t tscale = REAL_C(1.0) / TILE;
        rect[0] = clamp_to_int(floor((p.mean2d[0] - ex - REAL_C(0.5)) * tscale), -1, tiles_x);
        rect[2] = clamp_to_int(floor((p.mean2d[0] + ex - REAL_C(0.5)) * tscale), -1, tiles_x);
        rect[1] = clamp_to_int(floor((p.mean2d[1] - ey - REAL_C(0.5)) * tscale), -1, tiles_y);
        rect[3] = clamp_to_int(floor((p.mean2d[1] + ey - REAL_C(0.5)) * tscale), -1, tiles_y);
        /* a pixel left of the first centre rounds to tile -1: clip to the image */
        rect[0] = max(rect[0], 0); rect[1] = max(rect[1], 0);
        rect[2] = min(rect[2], tiles_x - 1); rect[3] = min(rect[3], tiles_y - 1);
        if (rect[0] > rect[2] || rect[1] > rect[3]) {
            st = STATUS_OFFSCREEN;
        } else {
            bbox = (uint)(rect[2] - rect[0] + 1) * (uint)(rect[3] - rect[1] + 1);
            if (ellipse_test) {
                for (int ty = rect[1]; ty <= rect[3]; ++ty)
                    for (int tx = rect[0]; tx <= rect[2]; ++tx)
                        count += tile_touched(tx, ty, p.mean2d[0], p.mean2d[1], p.conic[0],
                                              p.conic[1], p.conic[2], thresh, width, height);
            } else {
                count = bbox;
            }
            if (count == 0) st = STATUS_OFFSCREEN;
        }
    }
    if (st != STATUS_VISIBLE) {
        rect[0] = 0; rect[1] = 0; rect[2] = -1; rect[3] = -1;
        count = 0;
        bbox = 0;
        ex = 0;
        ey = 0;
    }
    status[id] = (uchar)st;
    tile_counts[id] = count;
    bbox_counts[id] = bbox;
    for (int k = 0; k < 4; ++k) tile_rect[4 * id + k] = rect[k];
    extents[2 * id] = ex;
    extents[2 * id + 1] = ey;
    means2d[2 * id] = st == STATUS_VISIBLE ? p.mean2d[0] : 0;
    means2d[2 * id + 1] = st == STATUS_VISIBLE ? p.mean2d[1] : 0;
    for (int k = 0; k < 3; ++k) conics[3 * id + k] = st == STATUS_VISIBLE ? p.conic[k] : 0;
    depths[id] = p.pc[2];

    __global real_t *f = feats + (size_t)id * CHANNELS;
#if DEPTH_CHANNEL
    f[CHANNELS - 1] = p.pc[2];
#endif
    if (COLOR_DIM == 0) return;
    if (sh_degree < 0) {
        for (int k = 0; k < COLOR_DIM; ++k) f[k] = colors[(size_t)g * COLOR_DIM + k];
        return;
    }
    /* SH colour for the direction camera centre -> mean, then + 0.5 clamped at 0 (gsplat) */
    real_t dir[3];
    for (int i = 0; i < 3; ++i) {
        /* campos = -R^T t */
        const real_t campos = -(viewmat[i] * viewmat[3] + viewmat[4 + i] * viewmat[7] + viewmat[8 + i] * viewmat[11]);
        dir[i] = means[3 * g + i] - campos;
    }
    const real_t len = sqrt(dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]);
    const real_t il = len > 0 ? 1 / len : 0;
    real_t basis[16];
    sh_basis(sh_degree, dir[0] * il, dir[1] * il, dir[2] * il, basis);
    const int nb = (sh_degree + 1) * (sh_degree + 1);
    for (int k = 0; k < 3; ++k) {
        real_t v = 0;
        for (int j = 0; j < nb; ++j) v += basis[j] * colors[((size_t)g * sh_k + j) * 3 + k];
        f[k] = fmax(v + REAL_C(0.5), REAL_C(0.0));
    }
}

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
    const float t = fmax(-x * 1.4426950408889634f, -126.0f);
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
#define VLOAD(p) vload8(0, (p))
#define VSTORE(v, p) vstore8((v), 0, (p))
#else
typedef float8 realv_t;
typedef int8 rmask_t;
#define TO_IMASK(m) (m)
#define TO_RMASK(m) (m)
#define VLOAD(p) vload8(0, (p))
#define VSTORE(v, p) vstore8((v), 0, (p))
#endif
#define LANE_I ((int8)(0, 1, 2, 3, 4, 5, 6, 7))
#ifdef REAL_IS_DOUBLE
#define convert_realv convert_double8
#else
#define convert_realv convert_float8
#endif

HOT inline realv_t exp_negv(const realv_t x) {
#ifdef REAL_IS_DOUBLE
    return exp(-x);
#else
    const float8 t = fmax(-x * 1.4426950408889634f, -126.0f);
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
                    const realv_t alpha = fmin((realv_t)(ALPHA_MAX), op * exp_negv(sigma));
                    const int8 donev = vload8(0, done + q0);
                    const int8 live = inspan & ~donev;
                    const int8 ok = live & TO_IMASK(sigma >= 0) & TO_IMASK(alpha >= ALPHA_MIN);
                    const realv_t Tv = VLOAD(T + q0);
                    const realv_t next_T = Tv * (1 - alpha);
                    const int8 halt = ok & TO_IMASK(next_T <= T_MIN); /* not composited */
                    const int8 use = ok & ~halt;
                    const rmask_t use_r = TO_RMASK(use);
                    const realv_t w = select((realv_t)(0), alpha * Tv, use_r);
                    for (int k = 0; k < CHANNELS; ++k)
                        VSTORE(VLOAD(acc + k * PIX_PER_ITEM + q0) + w * gf[k], acc + k * PIX_PER_ITEM + q0);
                    VSTORE(select(Tv, next_T, use_r), T + q0);
                    vstore8(select(vload8(0, last + q0), (int8)(s), use), 0, last + q0);
                    vstore8(donev | halt, 0, done + q0);
                    vstore8(vload8(0, stop + q0) | halt, 0, stop + q0);
                    vstore8(vload8(0, evals + q0) - live, 0, evals + q0); /* live lanes are -1 */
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
                    const real_t alpha = fmin(ALPHA_MAX, op * exp_neg(sigma));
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
                    const realv_t alpha = fmin((realv_t)(ALPHA_MAX), op * vis);
                    const int8 ok = inspan & ((int8)(s) <= vload8(0, last + q0))
                                    & TO_IMASK(sigma >= 0) & TO_IMASK(alpha >= ALPHA_MIN);
                    const rmask_t ok_r = TO_RMASK(ok);
                    const realv_t ra = 1 / (1 - alpha);
                    const realv_t Tq = select(VLOAD(T + q0), VLOAD(T + q0) * ra, ok_r);
                    VSTORE(Tq, T + q0);
                    const realv_t fac = alpha * Tq;
                    realv_t v_alpha = (realv_t)(0);
                    for (int k = 0; k < CHANNELS; ++k) {
                        const realv_t vo = VLOAD(v_out + k * PIX_PER_ITEM + q0);
                        const realv_t bq = VLOAD(buf + k * PIX_PER_ITEM + q0);
                        gv[6 + k] += select((realv_t)(0), fac * vo, ok_r);
                        v_alpha += (gf[k] * Tq - bq * ra) * vo;
                        VSTORE(select(bq, bq + gf[k] * fac, ok_r), buf + k * PIX_PER_ITEM + q0);
                    }
                    v_alpha += VLOAD(T_final + q0) * ra * (VLOAD(v_a_out + q0) - VLOAD(bg_dot + q0));
                    const rmask_t un_r = TO_RMASK(ok & TO_IMASK(op * vis <= ALPHA_MAX));
                    const realv_t v_sigma = select((realv_t)(0), -op * vis * v_alpha, un_r);
                    gv[0] += v_sigma * (gm[2] * dx + gm[3] * dy);
                    gv[1] += v_sigma * (gm[3] * dx + gm[4] * dy);
                    gv[2] += REAL_C(0.5) * v_sigma * dx * dx;
                    gv[3] += v_sigma * dx * dy;
                    gv[4] += REAL_C(0.5) * v_sigma * dy * dy;
                    gv[5] += select((realv_t)(0), vis * v_alpha, un_r);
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
                    const real_t alpha = fmin(ALPHA_MAX, op * vis);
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

/* Per Gaussian: VJP of the projection and the SH colour, summed over the cameras in order.
 * grads[c, g] holds (v_mean2d x, y, v_conic a, b, c, v_opacity, v_channels). */
__kernel void project_backward(
    __global const real_t *means, __global const real_t *quats, __global const real_t *scales,
    __global const real_t *covars6, const int use_covars, __global const real_t *colors,
    const int sh_degree, const int sh_k, __global const real_t *viewmats,
    __global const real_t *Ks, const uint n, const uint n_cams, const int width,
    const int height, const real_t near_plane, const real_t far_plane, const real_t eps2d,
    __global const uchar *status, __global const real_t *grads,
    __global real_t *v_means, __global real_t *v_quats, __global real_t *v_scales,
    __global real_t *v_covars6, __global real_t *v_opacities, __global real_t *v_colors) {
    const uint g = get_global_id(0);
    if (g >= n) return;
    real_t vm[3] = {0, 0, 0};
    real_t vS[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0}; /* gradient wrt the world covariance */
    real_t v_op = 0;
    const int nb = sh_degree >= 0 ? (sh_degree + 1) * (sh_degree + 1) : 0;
    const int ncol = sh_degree >= 0 ? sh_k * 3 : COLOR_DIM;
    for (int k = 0; k < ncol; ++k) v_colors[(size_t)g * ncol + k] = 0;

    for (uint cam = 0; cam < n_cams; ++cam) {
        const uint id = cam * n + g;
        if (status[id] != STATUS_VISIBLE) continue;
        __global const real_t *gr = grads + (size_t)id * GRAD_STRIDE;
        __global const real_t *viewmat = viewmats + 16 * cam;
        __global const real_t *K = Ks + 9 * cam;
        projection_t p;
        project_one(g, means, quats, scales, covars6, use_covars, viewmat, K, width, height,
                    near_plane, far_plane, eps2d, &p);
        v_op += gr[5];
        const real_t fx = K[0], fy = K[4];
        const real_t x = p.pc[0], y = p.pc[1], z = p.pc[2];
        const real_t rz = 1 / z, rz2 = rz * rz, rz3 = rz2 * rz;
        real_t vpc[3] = {0, 0, 0};
        /* mean2d = (fx x / z + cx, fy y / z + cy) */
        vpc[0] += fx * rz * gr[0];
        vpc[1] += fy * rz * gr[1];
        vpc[2] += -(fx * x * gr[0] + fy * y * gr[1]) * rz2;
#if DEPTH_CHANNEL
        vpc[2] += gr[6 + CHANNELS - 1];
#endif
        /* conic = inverse(cov2d): V = -G Vg G with Vg the symmetric gradient of G */
        const real_t ga = p.conic[0], gb = p.conic[1], gc = p.conic[2];
        const real_t va = gr[2], vb = REAL_C(0.5) * gr[3], vc = gr[4];
        /* M = Vg G */
        const real_t m00 = va * ga + vb * gb, m01 = va * gb + vb * gc;
        const real_t m10 = vb * ga + vc * gb, m11 = vb * gb + vc * gc;
        const real_t V00 = -(ga * m00 + gb * m10), V01 = -(ga * m01 + gb * m11);
        const real_t V11 = -(gb * m01 + gc * m11);
        const real_t V[4] = {V00, V01, V01, V11};
        /* cov2d = J Sc J^T: vSc = J^T V J, vJ = 2 V J Sc */
        real_t VJ[6];
        for (int i = 0; i < 2; ++i)
            for (int j = 0; j < 3; ++j)
                VJ[3 * i + j] = V[2 * i] * p.J[j] + V[2 * i + 1] * p.J[3 + j];
        real_t vSc[9];
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j)
                vSc[3 * i + j] = p.J[i] * VJ[j] + p.J[3 + i] * VJ[3 + j];
        real_t vJ[6];
        for (int i = 0; i < 2; ++i)
            for (int j = 0; j < 3; ++j)
                vJ[3 * i + j] = 2 * (VJ[3 * i] * p.Sc[j] + VJ[3 * i + 1] * p.Sc[3 + j] + VJ[3 * i + 2] * p.Sc[6 + j]);
        /* J = [[fx/z, 0, -fx tx/z^2], [0, fy/z, -fy ty/z^2]], tx = x unless clamped */
        vpc[2] += -fx * rz2 * vJ[0] - fy * rz2 * vJ[4];
        if (p.clamp_x) { /* J02 = -fx u / z with u = tx / z held at the limit */
            vpc[2] += fx * (p.tx * rz) * rz2 * vJ[2];
        } else {
            vpc[0] += -fx * rz2 * vJ[2];
            vpc[2] += 2 * fx * x * rz3 * vJ[2];
        }
        if (p.clamp_y) {
            vpc[2] += fy * (p.ty * rz) * rz2 * vJ[5];
        } else {
            vpc[1] += -fy * rz2 * vJ[5];
            vpc[2] += 2 * fy * y * rz3 * vJ[5];
        }
        /* Sc = R S R^T: vS += R^T vSc R;  pc = R m + t: vm += R^T vpc */
        real_t RtV[9];
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j)
                RtV[3 * i + j] = viewmat[i] * vSc[j] + viewmat[4 + i] * vSc[3 + j] + viewmat[8 + i] * vSc[6 + j];
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j)
                vS[3 * i + j] += RtV[3 * i] * viewmat[j] + RtV[3 * i + 1] * viewmat[4 + j] + RtV[3 * i + 2] * viewmat[8 + j];
        for (int i = 0; i < 3; ++i)
            vm[i] += viewmat[i] * vpc[0] + viewmat[4 + i] * vpc[1] + viewmat[8 + i] * vpc[2];

        if (COLOR_DIM == 0) continue;
        if (sh_degree < 0) {
            for (int k = 0; k < COLOR_DIM; ++k) v_colors[(size_t)g * COLOR_DIM + k] += gr[6 + k];
            continue;
        }
        real_t dir[3];
        for (int i = 0; i < 3; ++i) {
            const real_t campos = -(viewmat[i] * viewmat[3] + viewmat[4 + i] * viewmat[7] + viewmat[8 + i] * viewmat[11]);
            dir[i] = means[3 * g + i] - campos;
        }
        const real_t len = sqrt(dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]);
        const real_t il = len > 0 ? 1 / len : 0;
        const real_t ux = dir[0] * il, uy = dir[1] * il, uz = dir[2] * il;
        real_t basis[16];
        sh_basis(sh_degree, ux, uy, uz, basis);
        real_t w[16];
        for (int j = 0; j < nb; ++j) w[j] = 0;
        for (int k = 0; k < 3; ++k) {
            /* colour = max(raw + 0.5, 0): the gradient passes where raw + 0.5 >= 0 (torch) */
            real_t raw = 0;
            for (int j = 0; j < nb; ++j) raw += basis[j] * colors[((size_t)g * sh_k + j) * 3 + k];
            const real_t vcol = (raw + REAL_C(0.5) >= 0) ? gr[6 + k] : 0;
            for (int j = 0; j < nb; ++j) {
                v_colors[((size_t)g * sh_k + j) * 3 + k] += basis[j] * vcol;
                w[j] += colors[((size_t)g * sh_k + j) * 3 + k] * vcol;
            }
        }
        if (sh_degree >= 1) {
            real_t gx, gy, gz;
            sh_basis_vjp(sh_degree, ux, uy, uz, w, &gx, &gy, &gz);
            /* through the normalisation u = d / |d| */
            const real_t dot = gx * ux + gy * uy + gz * uz;
            vm[0] += (gx - dot * ux) * il;
            vm[1] += (gy - dot * uy) * il;
            vm[2] += (gz - dot * uz) * il;
        }
    }

    for (int i = 0; i < 3; ++i) v_means[3 * g + i] = vm[i];
    v_opacities[g] = v_op;
    if (use_covars) {
        v_covars6[6 * g + 0] = vS[0];
        v_covars6[6 * g + 1] = vS[1] + vS[3];
        v_covars6[6 * g + 2] = vS[2] + vS[6];
        v_covars6[6 * g + 3] = vS[4];
        v_covars6[6 * g + 4] = vS[5] + vS[7];
        v_covars6[6 * g + 5] = vS[8];
        return;
    }
    /* S = M M^T, M = R diag(s): vM = (vS + vS^T) M */
    __global const real_t *q = quats + 4 * g;
    const real_t qn = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    const real_t inv = qn > 0 ? 1 / qn : 0;
    const real_t w = q[0] * inv, x = q[1] * inv, y = q[2] * inv, z = q[3] * inv;
    real_t R[9];
    quat_to_rotmat(w, x, y, z, R);
    const real_t s[3] = {scales[3 * g], scales[3 * g + 1], scales[3 * g + 2]};
    real_t vR[9];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
            /* vM_ij = sum_k (vS_ik + vS_ki) M_kj, M_kj = R_kj s_j */
            real_t acc = 0;
            for (int k = 0; k < 3; ++k) acc += (vS[3 * i + k] + vS[3 * k + i]) * R[3 * k + j];
            vR[3 * i + j] = acc * s[j] * s[j]; /* vM_ij s_j with the s_j of M folded in */
        }
    for (int j = 0; j < 3; ++j) {
        /* v_s_j = sum_i vM_ij R_ij */
        real_t acc = 0;
        for (int i = 0; i < 3; ++i) {
            real_t vMij = 0;
            for (int k = 0; k < 3; ++k) vMij += (vS[3 * i + k] + vS[3 * k + i]) * R[3 * k + j];
            acc += vMij * s[j] * R[3 * i + j];
        }
        v_scales[3 * g + j] = acc;
    }
    /* vR_ij = vM_ij s_j (already in vR); rotation matrix -> unit quaternion */
    const real_t vw = 2 * (x * (vR[7] - vR[5]) + y * (vR[2] - vR[6]) + z * (vR[3] - vR[1]));
    const real_t vx = 2 * (-2 * x * (vR[4] + vR[8]) + y * (vR[3] + vR[1]) + z * (vR[6] + vR[2]) + w * (vR[7] - vR[5]));
    const real_t vy = 2 * (x * (vR[3] + vR[1]) - 2 * y * (vR[0] + vR[8]) + z * (vR[7] + vR[5]) + w * (vR[2] - vR[6]));
    const real_t vz = 2 * (x * (vR[6] + vR[2]) + y * (vR[7] + vR[5]) - 2 * z * (vR[0] + vR[4]) + w * (vR[3] - vR[1]));
    /* through the normalisation */
    const real_t dq = vw * w + vx * x + vy * y + vz * z;
    v_quats[4 * g + 0] = (vw - dq * w) * inv;
    v_quats[4 * g + 1] = (vx - dq * x) * inv;
    v_quats[4 * g + 2] = (vy - dq * y) * inv;
    v_quats[4 * g + 3] = (vz - dq * z) * inv;
}
