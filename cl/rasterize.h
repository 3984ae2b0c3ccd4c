/* Shared definitions of the rasterizer's three programs (docs/design.md, kernel family 4;
 * gsplat 1.5 semantics), one per stage, each stage's forward and backward in its own section:
 *
 *   rasterize_project.cl    stage 1, differentiable: per (camera, Gaussian) world -> camera,
 *                           near/far cull, 3D covariance (quats + scales or a 6-vector), EWA with
 *                           the Jacobian clamp, + eps2d, conic, colour (SH degree 0-3 or given),
 *                           opacity cull, tiles touched (bounding box of the alpha >= 1/255
 *                           ellipse, then an exact ellipse-vs-tile test); its backward is the VJP
 *                           through EWA and SH, summed over cameras in order
 *   rasterize_tiles.cl      stage 2, no gradient: one (camera, tile, depth) key per touched tile,
 *                           (radix sort, scan_sort.cl), Gaussian id per sorted pair + per-tile
 *                           [start, end) ranges
 *   rasterize_composite.cl  stage 3, differentiable: one work-group per tile, Gaussians staged in
 *                           local memory, front to back; the backward walks back to front from
 *                           each pixel's last contributor, writes per-(tile, Gaussian) partial
 *                           gradients to that pair's slot (no float atomics) and sums each
 *                           (camera, Gaussian)'s own pairs in a fixed order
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
#ifndef VOLSPLAT_RASTERIZE_H
#define VOLSPLAT_RASTERIZE_H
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

#endif
