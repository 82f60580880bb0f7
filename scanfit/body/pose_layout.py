"""Precomputed layouts of the body model's real-time posing (§6), shared by every identity.

The key blend of eq. 2 as dense products over groups of vertices (:class:`BlendLayout`), the
keys' rotations for the RBF values as one product (:class:`RbfKeys`), and the skeleton's
rotation factors split into pose and bone factors for batched local rotations
(:class:`KinematicLayout`, :func:`rodrigues`), and the skinning weights in runs of vertices
(:class:`SkinRuns`).

Shapes: V vertices, J joints, D corrective joints, C keys, N offset rows. Radians.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from scanfit.body import correctives as cv
from scanfit.body.skeleton import Skeleton, fk_layout


@dataclass(frozen=True)
class BlendLayout:
    """Eq. 2's key blend as dense products over groups of vertices.

    Vertices are grouped by the set of corrective joints whose regions hold them; a group's
    offsets over the keys of those joints form a dense block (3 V_g, C_g), so the blend is one
    small matrix product per group over the 3N offset values. Groups whose merging adds fewer
    than :data:`MERGE_ENTRIES` zeros to the blocks are merged (a product call costs about as
    much as that many multiply-adds), which also makes the single-pose path cheaper. Each block
    has one more column, the group's dress v̄ against a constant RBF value of 1 (key index C),
    so the products give v̄ + sum_c omega_c k_c without a pass over (3V, P) to add v̄.
    order (V,): vertices sorted by group; starts (G + 1,)
    group boundaries in ``order``; key_concat: every group's key columns then C, one group after
    the other, group g's at key_starts[g]:key_starts[g + 1]; gathers: (G,) indices into the
    raveled (N, 3) offsets followed by one zero, giving each group's offset columns in
    (3 V_g, C_g) order.
    """

    order: np.ndarray
    starts: np.ndarray
    key_concat: np.ndarray
    key_starts: np.ndarray
    gathers: tuple[np.ndarray, ...]

    @classmethod
    def of(cls, corr: cv.Correctives, n_vertices: int) -> "BlendLayout":
        row_joint = corr.key_joint[corr.offset_key]
        cover = np.zeros((n_vertices, len(corr.joints)), dtype=bool)
        cover[corr.offset_vertex, row_joint] = True
        sets, group = np.unique(cover, axis=0, return_inverse=True)
        sets, group = merge_groups(sets, group.ravel(), np.bincount(row_joint, minlength=len(corr.joints)) > 0,
                                    corr.keys_per_joint() - 1)
        order = np.argsort(group, kind="stable")
        starts = np.searchsorted(group[order], np.arange(len(sets) + 1))
        row_of = np.full((n_vertices, corr.n_keys), -1, dtype=np.int64)
        row_of[corr.offset_vertex, corr.offset_key] = np.arange(corr.n_offsets)
        has_offsets = (row_of >= 0).any(axis=0)
        keys, gathers = [], []
        for g, joints in enumerate(sets):
            cols = np.flatnonzero(joints[corr.key_joint] & has_offsets)
            rows = row_of[order[starts[g]:starts[g + 1]]][:, cols]            # (V_g, C_g), -1: none
            index = 3 * rows[:, None, :] + np.arange(3)[None, :, None]
            keys.append(np.append(cols, corr.n_keys))
            gathers.append(np.where(rows[:, None, :] >= 0, index, 3 * corr.n_offsets).reshape(-1, len(cols)))
        key_starts = np.concatenate([[0], np.cumsum([len(k) for k in keys])])
        return cls(order, starts, np.concatenate(keys), key_starts, tuple(gathers))


MERGE_ENTRIES = 12_000


def merge_groups(sets: np.ndarray, group: np.ndarray, used: np.ndarray, keys: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Greedily merge vertex groups (sets (G, D) bool joint sets, group (V,) labels) while the
    cheapest merge adds fewer than MERGE_ENTRIES block entries; keys (D,) non-zero keys per
    joint, used (D,) joints with offsets. Returns the merged sets and labels."""
    sets = sets & used
    sizes = np.bincount(group, minlength=len(sets))
    label = np.arange(len(sets))
    while len(sets) > 1:
        own = 3 * sizes * (sets @ keys)
        union = sets[:, None, :] | sets[None, :, :]                        # (G, G, D)
        extra = 3 * (sizes[:, None] + sizes[None, :]) * (union @ keys) - own[:, None] - own[None, :]
        extra[np.tril_indices(len(sets))] = np.iinfo(np.int64).max
        a, b = np.unravel_index(np.argmin(extra), extra.shape)
        if extra[a, b] >= MERGE_ENTRIES:
            break
        sets[a], sizes[a] = union[a, b], sizes[a] + sizes[b]
        label[label == b] = a
        label[label > b] -= 1
        sets, sizes = np.delete(sets, b, axis=0), np.delete(sizes, b)
    return sets, label[group]


@dataclass(frozen=True)
class RbfKeys:
    """The correctives' keys for the RBF values as one product: matrix (9D, C) key c's
    rotation (raveled) in the rows of its joint, zeros elsewhere; squares (C,) ||K_c||^2;
    scale (C,) -1 / (2 w^2) of the key's joint; the linear part as vec(R) @ linear + constant,
    linear (9D, C) and constant (C,) (None without one)."""

    matrix: np.ndarray
    squares: np.ndarray
    scale: np.ndarray
    linear: np.ndarray | None
    constant: np.ndarray | None

    @classmethod
    def of(cls, corr: cv.Correctives) -> "RbfKeys":
        flat = corr.key_rotations.reshape(-1, 9)
        matrix = np.zeros((len(corr.joints), 9, corr.n_keys))
        matrix[corr.key_joint, :, np.arange(corr.n_keys)] = flat
        linear = constant = None
        if corr.linear is not None:
            # [1, vec(R - I)] @ L = vec(R) @ L[1:] + (L[0] - vec(I) @ L[1:]).
            linear = corr.linear[1:]
            constant = corr.linear[0] - np.tile(np.eye(3).ravel(), len(corr.joints)) @ linear
        return cls(matrix.reshape(-1, corr.n_keys), (flat * flat).sum(axis=1),
                   -1.0 / (2.0 * corr.width[corr.key_joint] ** 2), linear, constant)


@dataclass(frozen=True)
class KinematicLayout:
    """The skeleton's rotation factors (:class:`scanfit.body.rotations.RotationTable`) as the
    compiled kinematics (:func:`scanfit.body.pose_kernels.world_frames`) reads them: the pose
    factors in slot order, entry_joint, entry_kind (0 a quaternion, 1 an axis) and entry_index
    (S,) (a joint's local rotation is the product of its entries in this order), then the
    bone factors (carrying angles, applied last), which depend on the identity only and which
    the RBFs ignore: bone_of_joint (J,) each joint's bone factor or -1. walk_joint and
    walk_parent (J,): the joints with parents first, and their parents (-1 for the root).
    """

    entry_joint: np.ndarray
    entry_kind: np.ndarray
    entry_index: np.ndarray
    quat_dofs: np.ndarray          # (nq, 4) pose DOFs
    axis_dof: np.ndarray
    axis_scale: np.ndarray
    axis_skew: np.ndarray          # (na, 3, 3) K of each axis, and K^2 below
    axis_skew2: np.ndarray
    bone_of_joint: np.ndarray
    bone_dof: np.ndarray
    bone_scale: np.ndarray
    bone_skew: np.ndarray
    bone_skew2: np.ndarray
    root: int
    walk_joint: np.ndarray
    walk_parent: np.ndarray

    @classmethod
    def of(cls, skeleton: Skeleton) -> "KinematicLayout":
        layout = fk_layout(skeleton)
        rot, n_q = layout.rotations, skeleton.n_pose_dofs
        n_k = len(rot.quat_dofs)
        joint, slot = np.nonzero(rot.factor_source)              # source 0 is the identity padding
        source = rot.factor_source[joint, slot]
        quat = source <= n_k
        axis = np.where(quat, 0, source - 1 - n_k)
        bone = ~quat & (rot.axis_column[axis] >= n_q)
        pose_axis = ~quat & ~bone
        last = np.count_nonzero(rot.factor_source, axis=1)[joint] - 1
        if np.any(bone & (slot != last)):
            j = joint[bone & (slot != last)][0]
            raise ValueError(f"skeleton joint {skeleton.joint_names[j]}: a bone rotation factor must come last")
        pose = ~bone
        kind = np.where(quat, 0, 1)[pose]
        index = np.where(quat, np.cumsum(quat) - 1, np.cumsum(pose_axis) - 1)[pose]
        order = np.lexsort((joint[pose], slot[pose]))
        a, b = axis[pose_axis], axis[bone]
        bone_of_joint = np.full(skeleton.n_joints, -1, dtype=np.int64)
        bone_of_joint[joint[bone]] = np.arange(np.count_nonzero(bone))
        walk = [layout.root] + [int(j) for joints, _ in layout.levels for j in joints]
        return cls(joint[pose][order], kind[order], index[order], rot.quat_dofs[source[quat] - 1],
                   rot.axis_column[a], rot.axis_scale[a], rot.axis_skew[a], rot.axis_skew2[a], bone_of_joint,
                   rot.axis_column[b] - n_q, rot.axis_scale[b], rot.axis_skew[b], rot.axis_skew2[b],
                   layout.root, np.array(walk, dtype=np.int64), layout.parents[walk].astype(np.int64))


@dataclass(frozen=True)
class SkinRuns:
    """Runs of vertices for the compiled key blend and skinning
    (:func:`scanfit.body.pose_kernels.blend_and_skin`), in the key blend's grouped vertex order
    (:class:`BlendLayout`), none crossing a group: run r is positions start[r] :
    start[r] + length[r] of group group[r], its joints cols[col_start[r]:col_start[r + 1]]
    with their weights (k, n) dense at weights[weight_start[r]:] (k is a few of the
    template's joints, so dense costs little more than sparse and runs vectorised); vertex
    (V,) the mesh vertex at each grouped position; group_keys (G, max C_g + 1) each group's
    key columns (:attr:`BlendLayout.key_concat`) padded with -1, group_length (G,) its
    vertices and block_start (G,) where its key-major block (C_g + 1, 3, V_g) starts in an
    identity's flat blocks; longest the longest run. weight_rows (V + 1,), weight_cols and
    grouped_weights: the same weights as CSR rows in the grouped order (for many poses at once).
    """

    group: np.ndarray
    start: np.ndarray
    length: np.ndarray
    col_start: np.ndarray
    cols: np.ndarray
    weight_start: np.ndarray
    weights: np.ndarray
    vertex: np.ndarray
    group_keys: np.ndarray
    group_length: np.ndarray
    block_start: np.ndarray
    longest: int
    weight_rows: np.ndarray
    weight_cols: np.ndarray
    grouped_weights: np.ndarray

    @classmethod
    def of(cls, weights: sp.csr_matrix, layout: BlendLayout, length: int) -> "SkinRuns":
        """(V, J) CSR weights in runs of at most ``length`` vertices."""
        grouped = weights.tocsr()[layout.order]
        group, start, n, cols, dense = [], [], [], [], []
        for g in range(len(layout.starts) - 1):
            for lo in range(layout.starts[g], layout.starts[g + 1], length):
                rows = grouped[lo:min(lo + length, layout.starts[g + 1])]
                used = np.unique(rows.indices)
                group.append(g)
                start.append(lo - layout.starts[g])
                n.append(rows.shape[0])
                cols.append(used)
                dense.append(rows[:, used].toarray().T.ravel())
        group_length = np.diff(layout.starts)
        keys = np.diff(layout.key_starts)
        group_keys = np.full((len(keys), keys.max()), -1, dtype=np.int64)
        for g, (lo, hi) in enumerate(zip(layout.key_starts[:-1], layout.key_starts[1:])):
            group_keys[g, :hi - lo] = layout.key_concat[lo:hi]
        return cls(np.array(group, dtype=np.int64), np.array(start, dtype=np.int64), np.array(n, dtype=np.int64),
                   _starts([len(c) for c in cols]), np.concatenate(cols).astype(np.int64),
                   _starts([len(d) for d in dense]), np.concatenate(dense), layout.order.astype(np.int64),
                   group_keys, group_length.astype(np.int64),
                   _starts(3 * keys * group_length)[:-1], int(max(n)),
                   grouped.indptr.astype(np.int64), grouped.indices.astype(np.int64), grouped.data)


def _starts(sizes: list[int] | np.ndarray) -> np.ndarray:
    """(len + 1,) int64 offsets of consecutive pieces of the given sizes."""
    return np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)


def rodrigues(skew: np.ndarray, skew2: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotations (..., A, 3, 3) about axes with skew matrices (A, 3, 3) by angles (..., A):
    I + sin K + (1 - cos) K^2, the formula of the skeleton's axis rotations."""
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * skew + (1.0 - c) * skew2
