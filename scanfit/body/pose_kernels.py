"""Compiled loops of the real-time posing path (§6): forward kinematics, the RBF values of
eq. 2, the key blend with the skinning of eq. 1 fused for one pose, and the skinning of many
poses at once.

numpy's cost for one 7000-vertex pose is mostly per-call overhead on tiny arrays (27 joints'
frames, a dozen vertex groups) and passes over memory that does not stay in a core's cache;
these loops (numba, compiled once per dtype and cached on disk) do the kinematics in a few
microseconds and, for one pose, each vertex run's blend and skinning while its data is in the
L1 cache (vectorised over the run's vertices); for many poses the key blend is one BLAS
product per vertex group and the skinning runs vectorised over the poses. Inner loops run over
contiguous 1-D slices, which LLVM vectorises.

The layouts they read are built by :mod:`scanfit.body.pose_layout` and
:class:`scanfit.body.model.Identity`. Shapes: P poses, Q pose DOFs, J joints, D corrective
joints, C keys, V vertices. Metres and radians.
"""
from __future__ import annotations

import numpy as np
from numba import njit

_JIT = dict(cache=True, nogil=True)
_FAST = dict(_JIT, fastmath=True)


@njit(**_JIT)
def _product3(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]


@njit(**_JIT)
def _factor(q, kind, index, quat_dofs, axis_dof, axis_scale, axis_skew, axis_skew2, out) -> None:
    """One rotation factor of a joint into out (3, 3): the unit quaternion (1 + d0, d1, d2, d3)
    of pose DOFs quat_dofs[index] (kind 0), or the rotation I + sin K + (1 - cos) K^2 about
    axis ``index`` by axis_scale * q[axis_dof] (kind 1), as the skeleton defines them."""
    if kind == 0:
        w, x = 1.0 + q[quat_dofs[index, 0]], q[quat_dofs[index, 1]]
        y, z = q[quat_dofs[index, 2]], q[quat_dofs[index, 3]]
        n = 1.0 / np.sqrt(w * w + x * x + y * y + z * z)
        w, x, y, z = w * n, x * n, y * n, z * n
        out[0, 0], out[0, 1], out[0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)
        out[1, 0], out[1, 1], out[1, 2] = 2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)
        out[2, 0], out[2, 1], out[2, 2] = 2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)
    else:
        angle = axis_scale[index] * q[axis_dof[index]]
        s, c = np.sin(angle), 1.0 - np.cos(angle)
        for a in range(3):
            for b in range(3):
                out[a, b] = (1.0 if a == b else 0.0) + s * axis_skew[index, a, b] + c * axis_skew2[index, a, b]


@njit(**_JIT)
def world_frames(q, entry_joint, entry_kind, entry_index, quat_dofs, axis_dof, axis_scale, axis_skew,
                 axis_skew2, bone_of_joint, carrying, translations, root, walk_joint, walk_parent,
                 frames, pose_rotations) -> None:
    """World frames M_{q,b} of poses q (P, Q) into frames (P, J, 4, 4), and each joint's
    rotation relative to its parent without the carrying angles into pose_rotations
    (P, J, 3, 3) (what the RBFs see).

    entry_joint, entry_kind, entry_index (S,): the pose rotation factors in slot order (a
    joint's local rotation is the product of its entries in this order; kind 0 a quaternion
    of quat_dofs (nq, 4), kind 1 an axis of axis_dof, axis_scale (na,), axis_skew and
    axis_skew2 (na, 3, 3)); bone_of_joint (J,) the joint's carrying rotation in carrying
    (nb, 3, 3), applied last, or -1; translations (J, 3) each joint's offset from its parent
    (the root's position included; q[:3] is added to it); walk_joint, walk_parent (J,) the
    joints with parents first, and their parents (-1 for the root)."""
    n_j = translations.shape[0]
    factor, local = np.empty((3, 3)), np.empty((3, 3))
    for p in range(q.shape[0]):
        rot = pose_rotations[p]
        for j in range(n_j):
            for a in range(3):
                for b in range(3):
                    rot[j, a, b] = 1.0 if a == b else 0.0
        for e in range(entry_joint.shape[0]):
            j = entry_joint[e]
            _factor(q[p], entry_kind[e], entry_index[e], quat_dofs, axis_dof, axis_scale, axis_skew, axis_skew2,
                    factor)
            _product3(rot[j], factor, local)
            rot[j] = local
        out = frames[p]
        for w in range(walk_joint.shape[0]):
            j, parent = walk_joint[w], walk_parent[w]
            if bone_of_joint[j] >= 0:
                _product3(rot[j], carrying[bone_of_joint[j]], local)
            else:
                local[:] = rot[j]
            t0, t1, t2 = translations[j, 0], translations[j, 1], translations[j, 2]
            if j == root:
                t0, t1, t2 = t0 + q[p, 0], t1 + q[p, 1], t2 + q[p, 2]
            for a in range(3):
                if parent < 0:
                    for c in range(3):
                        out[j, a, c] = local[a, c]
                    out[j, a, 3] = (t0, t1, t2)[a]
                else:
                    for c in range(3):
                        out[j, a, c] = (out[parent, a, 0] * local[0, c] + out[parent, a, 1] * local[1, c]
                                        + out[parent, a, 2] * local[2, c])
                    out[j, a, 3] = (out[parent, a, 0] * t0 + out[parent, a, 1] * t1 + out[parent, a, 2] * t2
                                    + out[parent, a, 3])
            out[j, 3, 0], out[j, 3, 1], out[j, 3, 2], out[j, 3, 3] = 0.0, 0.0, 0.0, 1.0


@njit(**_FAST)
def rbf_values(pose_rotations, joint_index, key_joint, key_rotations, squares, scale, interpolation, linear,
               constant, omega) -> None:
    """omega (P, C) of eq. 2 from pose_rotations (P, J, 3, 3): Gaussians exp(scale_c
    ||R_d - K_c||^2) of each key c of joint d = key_joint[c] (key_rotations (C, 9) raveled,
    squares (C,) their squared norms, R_d = pose_rotations[:, joint_index[d]]), times the
    interpolation matrix (C, C), plus the linear part vec(R) @ linear + constant (linear
    (9D, C), constant (C,); a (0, C) linear: none)."""
    n_c, n_d = key_joint.shape[0], joint_index.shape[0]
    gauss = np.empty(n_c)
    for p in range(pose_rotations.shape[0]):
        rot, out = pose_rotations[p], omega[p]
        for c in range(n_c):
            r = rot[joint_index[key_joint[c]]]
            inner, norm = 0.0, 0.0
            for a in range(3):
                for b in range(3):
                    inner += r[a, b] * key_rotations[c, 3 * a + b]
                    norm += r[a, b] * r[a, b]
            gauss[c] = np.exp((norm + squares[c] - 2.0 * inner) * scale[c])
        out[:] = 0.0
        for c in range(n_c):
            g, row = gauss[c], interpolation[c]
            for k in range(n_c):
                out[k] += g * row[k]
        if linear.shape[0] == 0:
            continue
        for k in range(n_c):
            out[k] += constant[k]
        for d in range(n_d):
            r = rot[joint_index[d]]
            for m in range(9):
                v, row = r[m // 3, m % 3], linear[9 * d + m]
                for k in range(n_c):
                    out[k] += v * row[k]


@njit(**_FAST)
def blend_and_skin(omega, transforms, run_group, run_start, run_length, group_keys, group_length,
                   block_start, blocks, col_start, cols, weight_start, weights, vertex, out, blended,
                   blended_transform) -> None:
    """Eq. 2 then eq. 1 for one pose with RBF values omega (C + 1,) (the last 1, the dress's)
    and skinning transforms (J, 12) (the top 3 x 4 of M_{q,b} M_{q̄,b}^-1, row-major), into
    out (V, 3), run of vertices by run of vertices, vectorised over each run's vertices.

    Run r covers vertices run_start[r] : run_start[r] + run_length[r] of its group
    g = run_group[r] (positions inside the group); the group's keys are group_keys[g]
    (C_g + 1,) padded with -1, its offsets and dress the key-major block
    blocks[block_start[g]:] (C_g + 1, 3, group_length[g]); the run's joints are
    cols[col_start[r]:col_start[r + 1]] with weights[weight_start[r]:] (k, n) dense; vertex
    (V,) the mesh vertex of each position, runs in order. blended (3, n) and
    blended_transform (12, n) are work arrays of the longest run."""
    position = 0
    for r in range(run_group.shape[0]):
        g, lo, n = run_group[r], run_start[r], run_length[r]
        size, base = group_length[g], block_start[g]
        k0, n_k = col_start[r], col_start[r + 1] - col_start[r]
        w0 = weight_start[r]
        for a in range(3):
            acc = blended[a, :n]
            acc[:] = 0.0
            c = 0
            while c < group_keys.shape[1] and group_keys[g, c] >= 0:
                o = omega[group_keys[g, c]]
                column = blocks[base + (3 * c + a) * size + lo: base + (3 * c + a) * size + lo + n]
                for i in range(n):
                    acc[i] += o * column[i]
                c += 1
        for m in range(12):
            acc = blended_transform[m, :n]
            acc[:] = 0.0
            for jj in range(n_k):
                s = transforms[cols[k0 + jj], m]
                column = weights[w0 + jj * n: w0 + (jj + 1) * n]
                for i in range(n):
                    acc[i] += s * column[i]
        x, y, z = blended[0, :n], blended[1, :n], blended[2, :n]
        t = blended_transform
        # Posed coordinates over contiguous rows (vectorised), into the transform rows 0, 4
        # and 8 no longer needed, then scattered to the mesh's vertex order.
        for a in range(3):
            t_a0, t_a1, t_a2, t_a3 = t[4 * a, :n], t[4 * a + 1, :n], t[4 * a + 2, :n], t[4 * a + 3, :n]
            for i in range(n):
                t_a0[i] = t_a0[i] * x[i] + t_a1[i] * y[i] + t_a2[i] * z[i] + t_a3[i]
        for i in range(n):
            v = vertex[position + i]
            out[v, 0], out[v, 1], out[v, 2] = t[0, i], t[4, i], t[8, i]
        position += n


@njit(**_FAST)
def skin_poses(blended, group_start, weight_rows, weight_cols, weights, transforms, vertex, out, work) -> None:
    """Eq. 1 for P poses at once, vectorised over the poses: the blended dress (eq. 2's output,
    v̄ included) blended, flat, group g's (3, V_g, P) at 3 P group_start[g]; weights in the
    grouped vertex order as CSR (weight_rows (V + 1,), weight_cols, weights); transforms
    (J, 12, P) the skinning transforms' top 3 x 4 rows, pose last; vertex (V,) the mesh vertex
    of each grouped position; into out (P, V, 3). work (13, P)."""
    n_p = transforms.shape[2]
    for g in range(group_start.shape[0] - 1):
        g0, n_g = group_start[g], group_start[g + 1] - group_start[g]
        base = 3 * g0 * n_p
        for i in range(n_g):
            position = g0 + i
            for m in range(12):
                work[m, :] = 0.0
            for e in range(weight_rows[position], weight_rows[position + 1]):
                j, w = weight_cols[e], weights[e]
                for m in range(12):
                    t, source = work[m], transforms[j, m]
                    for p in range(n_p):
                        t[p] += w * source[p]
            x = blended[base + i * n_p: base + (i + 1) * n_p]
            y = blended[base + (n_g + i) * n_p: base + (n_g + i + 1) * n_p]
            z = blended[base + (2 * n_g + i) * n_p: base + (2 * n_g + i + 1) * n_p]
            v, posed = vertex[position], work[12]
            for a in range(3):
                t0, t1, t2, t3 = work[4 * a], work[4 * a + 1], work[4 * a + 2], work[4 * a + 3]
                for p in range(n_p):
                    posed[p] = t0[p] * x[p] + t1[p] * y[p] + t2[p] * z[p] + t3[p]
                for p in range(n_p):
                    out[p, v, a] = posed[p]
