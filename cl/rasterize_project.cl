/* Rasterizer stage 1, projection (see rasterize.h): forward per (camera, Gaussian), backward
 * per Gaussian over the cameras. */
#include "rasterize.h"

/* ---------------------------------------------------------------------------------------------
 * Forward
 */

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

/* ---------------------------------------------------------------------------------------------
 * Backward
 */

/* Per Gaussian: VJP of the projection and the SH colour, summed over the cameras in order.
 * grads[c, g] holds (v_mean2d x, y, v_conic a, b, c, v_opacity, v_channels) as the compositing
 * stage writes them; v_opacity is that stage's own gradient and is not read here. */
__kernel void project_backward(
    __global const real_t *means, __global const real_t *quats, __global const real_t *scales,
    __global const real_t *covars6, const int use_covars, __global const real_t *colors,
    const int sh_degree, const int sh_k, __global const real_t *viewmats,
    __global const real_t *Ks, const uint n, const uint n_cams, const int width,
    const int height, const real_t near_plane, const real_t far_plane, const real_t eps2d,
    __global const uchar *status, __global const real_t *grads,
    __global real_t *v_means, __global real_t *v_quats, __global real_t *v_scales,
    __global real_t *v_covars6, __global real_t *v_colors) {
    const uint g = get_global_id(0);
    if (g >= n) return;
    real_t vm[3] = {0, 0, 0};
    real_t vS[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0}; /* gradient wrt the world covariance */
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
