"""Precomputed layouts of the body model's real-time posing (§6), shared by every identity.

The key blend of eq. 2 as dense products over groups of vertices (:class:`BlendLayout`), the
keys' rotations for the RBF values as one product (:class:`RbfKeys`), and the skeleton's
rotation factors split into pose and bone factors for batched local rotations
(:class:`KinematicLayout`, :func:`rodrigues`, :func:`quaternion_rotations`).

Shapes: V vertices, J joints, D corrective joints, C keys, N offset rows. Radians.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scanfit.body import correctives as cv
from scanfit.body.rotations import quaternion_offset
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
    order (V,): vertices sorted by group; inverse (V,) its inverse permutation; starts (G + 1,)
    group boundaries in ``order``; key_concat: every group's key columns then C, one group after
    the other, group g's at key_starts[g]:key_starts[g + 1]; gathers: (G,) indices into the
    raveled (N, 3) offsets followed by one zero, giving each group's offset columns in
    (3 V_g, C_g) order.
    """

    order: np.ndarray
    inverse: np.ndarray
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
        return cls(order, np.argsort(order), starts, np.concatenate(keys), key_starts, tuple(gathers))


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
    """The skeleton's rotation factors (:class:`scanfit.body.rotations.RotationTable`) split for the
    real-time path: the pose factors, gathered per (slot, joint) so that a batch of local
    rotations is a product over ``slots``, and the bone factors (carrying angles), which
    depend on the identity only and which the RBFs ignore. levels: (joints, their parents) by
    tree depth, as the skeleton's FK walks them.
    """

    slots: int
    quat_joint: np.ndarray
    quat_slot: np.ndarray
    quat_dofs: np.ndarray          # (nq, 4) pose DOFs
    axis_joint: np.ndarray
    axis_slot: np.ndarray
    axis_dof: np.ndarray
    axis_scale: np.ndarray
    axis_skew: np.ndarray          # (na, 3, 3) K of each axis, and K^2 below
    axis_skew2: np.ndarray
    bone_joint: np.ndarray
    bone_dof: np.ndarray
    bone_scale: np.ndarray
    bone_skew: np.ndarray
    bone_skew2: np.ndarray
    root: int
    levels: tuple[tuple[np.ndarray, np.ndarray], ...]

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
        a, b = axis[pose_axis], axis[bone]
        return cls(int(np.bincount(joint[~bone], minlength=skeleton.n_joints).max()),
                   joint[quat], slot[quat], rot.quat_dofs[source[quat] - 1],
                   joint[pose_axis], slot[pose_axis], rot.axis_column[a], rot.axis_scale[a],
                   rot.axis_skew[a], rot.axis_skew2[a],
                   joint[bone], rot.axis_column[b] - n_q, rot.axis_scale[b], rot.axis_skew[b], rot.axis_skew2[b],
                   layout.root, layout.levels)


def rodrigues(skew: np.ndarray, skew2: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotations (..., A, 3, 3) about axes with skew matrices (A, 3, 3) by angles (..., A):
    I + sin K + (1 - cos) K^2, the formula of the skeleton's axis rotations."""
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * skew + (1.0 - c) * skew2


def quaternion_map() -> np.ndarray:
    """(16, 9) M with R(u) = (u u^T).ravel() @ M for unit quaternions u: the skeleton's own
    rotation of a quaternion is a quadratic form in u, recovered here by polarisation (its
    entries are 0 and +-1), so that a batch of rotations is one matrix product."""
    d = np.eye(4) - np.array([1.0, 0.0, 0.0, 0.0])
    pairs = [(k, l) for k in range(4) for l in range(4)]
    mixed = np.stack([(np.eye(4)[k] + np.eye(4)[l]) / np.sqrt(2.0) - [1.0, 0, 0, 0] for k, l in pairs])
    single = quaternion_offset(d)[0]
    polar = quaternion_offset(mixed)[0].reshape(4, 4, 3, 3) - 0.5 * (single[:, None] + single[None, :])
    m = np.where(np.eye(4, dtype=bool)[:, :, None, None], single[:, None], polar)
    return np.rint(m).reshape(16, 9)


QUATERNION_MAP = quaternion_map()


def quaternion_rotations(d: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) of the normalised quaternions (1 + d0, d1, d2, d3), d (..., 4)."""
    u = d + np.array([1.0, 0.0, 0.0, 0.0])
    u /= np.sqrt((u * u).sum(axis=-1, keepdims=True))
    return ((u[..., :, None] * u[..., None, :]).reshape(u.shape[:-1] + (16,)) @ QUATERNION_MAP).reshape(u.shape[:-1] + (3, 3))
