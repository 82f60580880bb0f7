"""The correlated body model of Allen et al. 2006 (§4.2, eq. 13) and its real-time posing (§6).

A character vector c = W x + c̄ (latent identity x, K dims) holds the dress shape v̄, the bone
DOFs b and the corrective offsets k of one person; the enveloping weights s, the skeleton and
the correctives' keys are shared by everyone. Posing an identity x at a pose q is eq. 2 (RBF
key blend of the offsets) followed by eq. 1 (linear blend skinning).

The real-time path (:class:`Identity`) precomputes everything that depends only on x: the dress
shape and the offsets rearranged as dense per-vertex-group blocks (:class:`_BlendLayout`), the
dress frames' inverses, the joints' bone-dependent translations and carrying rotations, and the
weights as dense runs of vertices over the few joints that move them (:class:`_SkinChunk`). Per
block of poses it then computes every joint's local rotation at once, forward kinematics one
tree level at a time, the RBF values of the keys (one product with the keys' rotations), the key
blend (one small dense product per vertex group, v̄ included) and the skinning: per run of
vertices, every vertex's blended transform sum_j s_ij M_j D_j^-1 as one batched dense product
and 12 multiply-adds per vertex and pose over arrays contiguous over the run and the poses.
float32 arithmetic (``dtype``) roughly halves the time at a sub-micrometre cost (see
:mod:`scanfit.bench.pose`).

Shapes: V vertices, J skinning frames (= skeleton joints), Q pose DOFs, B bone DOFs, C keys,
N offset rows, K latent dimensions, L = 3V + B + 3N, P poses. Metres and radians.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from scanfit.body import correctives as cv
from scanfit.body.rotations import quaternion_offset
from scanfit.body.skeleton import Skeleton, fk_layout, forward_kinematics
from scanfit.body.skinning import rigid_inverse
from scanfit.errors import ScanfitError

# Poses whose kinematics and RBF values are computed together (numpy overhead amortised, the
# (P, C, 3, 3) key rotations still small), and poses per block of the key blend and skinning:
# the block's (3, V, P) blended dress (2.7 MB in float32) stays in the CPU cache with its work.
KINEMATICS_BLOCK = 256
POSE_BLOCK = 32
# Vertices skinned per run of the batch path: few joints per run (the dense weights stay
# narrow) and its (12, n, P) blended transforms (3 MB in float32 at 64 poses) in the L2 cache.
VERTEX_CHUNK = 256


@dataclass(frozen=True, eq=False)
class BodyModel:
    """The generative model c = W x + c̄ and the shared structure needed to pose it.

    skeleton: the template's dress-pose :class:`Skeleton`; faces (F, 3) int64; weights (V, J)
    CSR enveloping weights s; joint_names (J,) the skinning frames (the template's
    influence_names, equal to the skeleton's joints); correctives: keys, RBF interpolation and
    offset layout; mean (L,) c̄ laid out as [v̄ (V, 3) raveled | b (B,) | k (N, 3) raveled];
    components (L, K) W in the same units; offset_components: leading columns of W whose
    offset rows may be non-zero; variances (4,) sigma_v^2, sigma_b^2, sigma_s^2, sigma_k^2;
    subject_ids (S,), subject_latents (S, K), subject_height (S,) metres, subject_weight (S,)
    kg (NaN where unknown); template_hash: sha256 of the template mesh.
    """

    skeleton: Skeleton
    faces: np.ndarray
    weights: sp.csr_matrix
    joint_names: tuple[str, ...]
    correctives: cv.Correctives
    mean: np.ndarray
    components: np.ndarray
    offset_components: int
    variances: np.ndarray
    subject_ids: tuple[str, ...]
    subject_latents: np.ndarray
    subject_height: np.ndarray
    subject_weight: np.ndarray
    template_hash: str

    def __post_init__(self):
        n_v, n_b, n_n = self.n_vertices, self.skeleton.n_bone_dofs, self.correctives.n_offsets
        length = 3 * n_v + n_b + 3 * n_n
        if self.joint_names != self.skeleton.joint_names:
            raise ValueError("BodyModel: skinning frames differ from the skeleton's joints")
        if self.mean.shape != (length,) or self.components.ndim != 2 or self.components.shape[0] != length:
            raise ValueError(f"BodyModel: mean {self.mean.shape} / components {self.components.shape} "
                             f"do not match L = 3V + B + 3N = {length}")
        if self.subject_latents.shape != (len(self.subject_ids), self.n_latent):
            raise ValueError("BodyModel: subject latents do not match the subjects and K")
        if not 0 <= self.offset_components <= self.n_latent:
            raise ValueError("BodyModel: offset_components outside 0..K")

    # --- sizes and layout ----------------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        return self.weights.shape[0]

    @property
    def n_latent(self) -> int:
        return self.components.shape[1]

    def split(self, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Character vectors c (..., L) -> dress (..., V, 3), bones (..., B), offsets (..., N, 3)."""
        n_v, n_b = self.n_vertices, self.skeleton.n_bone_dofs
        lead = c.shape[:-1]
        return (c[..., :3 * n_v].reshape(lead + (n_v, 3)), c[..., 3 * n_v:3 * n_v + n_b],
                c[..., 3 * n_v + n_b:].reshape(lead + (-1, 3)))

    def character(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """c = W x + c̄ split into dress (…, V, 3) metres, bones (…, B), offsets (…, N, 3) metres,
        for x (K,) or (P, K)."""
        x = self._latent(x)
        return self.split(x @ self.components.T + self.mean)

    def subject(self, subject_id: str) -> np.ndarray:
        """(K,) latent x of a training subject by id."""
        if subject_id not in self.subject_ids:
            raise ScanfitError(f"model: no subject {subject_id!r} (have {', '.join(self.subject_ids)})")
        return self.subject_latents[self.subject_ids.index(subject_id)].copy()

    def _latent(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if x.ndim not in (1, 2) or x.shape[-1] != self.n_latent:
            raise ScanfitError(f"model: identity x must have {self.n_latent} values, got shape {x.shape}")
        return x

    # --- posing ----------------------------------------------------------------------------
    def identity(self, x: np.ndarray, dtype=np.float64) -> "Identity":
        """Everything that depends only on x (K,), for posing that identity many times."""
        dress, bones, offsets = self.character(self._latent(x).reshape(-1))
        return Identity.build(self, dress, bones, offsets, dtype)

    def pose(self, x: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Posed vertices, metres: (V, 3) for x (K,) and q (Q,); (P, V, 3) for q (P, Q) (with x
        (K,) shared, or x (P, K) one identity per pose)."""
        x = self._latent(x)
        q = np.asarray(q, dtype=np.float64)
        if x.ndim == 1:
            return self.identity(x).pose(q)
        if q.ndim != 2 or len(q) != len(x):
            raise ScanfitError(f"model: {len(x)} identities need q of shape ({len(x)}, Q), got {q.shape}")
        return np.stack([self.identity(xi).pose(qi) for xi, qi in zip(x, q)])

    @functools.cached_property
    def _blend_layout(self) -> "_BlendLayout":
        return _BlendLayout.of(self.correctives, self.n_vertices)

    @functools.cached_property
    def _kinematic_layout(self) -> "_Kinematics":
        return _Kinematics.of(self.skeleton)

    @functools.cached_property
    def _rbf_keys(self) -> "_RbfKeys":
        return _RbfKeys.of(self.correctives)

    # --- construction ----------------------------------------------------------------------
    @classmethod
    def from_character(cls, fit_model, char, faces: np.ndarray, joint_names: tuple[str, ...],
                       template_hash: str, variances=None, subject_id: str = "subject",
                       height: float = float("nan"), weight: float = float("nan")) -> "BodyModel":
        """A K = 0 model from a single-character fit: fit_model (:class:`scanfit.learning.fit.Model`) and
        char (:class:`scanfit.learning.fit.Character`); the character's poses are not part of the model.
        variances: :class:`scanfit.learning.fit.Variances` or (4,) array (default the paper's initial
        values). The one subject has the empty latent."""
        from scanfit.learning.fit import Variances, weight_matrix

        var = Variances() if variances is None else variances
        var = var.as_array() if isinstance(var, Variances) else np.asarray(var, dtype=np.float64)
        mean = np.concatenate([char.dress.ravel(), char.bones, char.offsets.ravel()]).astype(np.float64)
        return cls(fit_model.skeleton, np.asarray(faces, dtype=np.int64), weight_matrix(fit_model, char.weights),
                   tuple(joint_names), fit_model.correctives, mean, np.zeros((len(mean), 0)), 0, var,
                   (subject_id,), np.zeros((1, 0)), np.array([height], float), np.array([weight], float),
                   template_hash)


@dataclass(frozen=True)
class _BlendLayout:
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
    def of(cls, corr: cv.Correctives, n_vertices: int) -> "_BlendLayout":
        row_joint = corr.key_joint[corr.offset_key]
        cover = np.zeros((n_vertices, len(corr.joints)), dtype=bool)
        cover[corr.offset_vertex, row_joint] = True
        sets, group = np.unique(cover, axis=0, return_inverse=True)
        sets, group = _merge_groups(sets, group.ravel(), np.bincount(row_joint, minlength=len(corr.joints)) > 0,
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


def _merge_groups(sets: np.ndarray, group: np.ndarray, used: np.ndarray, keys: np.ndarray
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
class _RbfKeys:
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
    def of(cls, corr: cv.Correctives) -> "_RbfKeys":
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
class _Kinematics:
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
    def of(cls, skeleton: Skeleton) -> "_Kinematics":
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


def _rodrigues(skew: np.ndarray, skew2: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotations (..., A, 3, 3) about axes with skew matrices (A, 3, 3) by angles (..., A):
    I + sin K + (1 - cos) K^2, the formula of the skeleton's axis rotations."""
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * skew + (1.0 - c) * skew2


def _quaternion_map() -> np.ndarray:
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


_QUAT = _quaternion_map()


def _quaternions(d: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) of the normalised quaternions (1 + d0, d1, d2, d3), d (..., 4)."""
    u = d + np.array([1.0, 0.0, 0.0, 0.0])
    u /= np.sqrt((u * u).sum(axis=-1, keepdims=True))
    return ((u[..., :, None] * u[..., None, :]).reshape(u.shape[:-1] + (16,)) @ _QUAT).reshape(u.shape[:-1] + (3, 3))


@dataclass(frozen=True)
class _SkinChunk:
    """A run of vertices lo:hi (n = hi - lo) of the batch skinning with the joints that move
    them: cols (k,) and their weights (n, k), dense (k is 5 to 15 of the template's 27 joints,
    so a dense product costs little more than a sparse one and runs as BLAS)."""

    lo: int
    hi: int
    cols: np.ndarray
    weights: np.ndarray


@dataclass(frozen=True, eq=False)
class Identity:
    """One identity x made ready for posing (the real-time path).

    dress (V, 3) v̄; bones (B,) b; offsets (N, 3) k; blocks (G,) each vertex group's offsets
    and dress, coordinate-major (3, V_g, C_g + 1) (see :class:`_BlendLayout`); translations (J, 3) each joint's
    offset from its parent (bone-dependent); carrying (nb, 3, 3) the bone rotation factors;
    inverse_dress (J, 4, 4) M_{q̄,b}^-1; skin_t (J, V) the model's weights, dense and
    transposed, for one pose; skin_chunks the weights in runs of :data:`VERTEX_CHUNK` vertices
    for batches (:class:`_SkinChunk`); dtype of the key blend and skinning arithmetic (float32
    roughly halves time and memory; the pose benchmark reports its error). The one-pose path
    works in buffers kept here, so an Identity must not pose from two threads at once.
    """

    model: BodyModel
    dress: np.ndarray
    bones: np.ndarray
    offsets: np.ndarray
    blocks: tuple[np.ndarray, ...]
    translations: np.ndarray
    carrying: np.ndarray
    inverse_dress: np.ndarray
    skin_t: np.ndarray
    skin_chunks: tuple[_SkinChunk, ...]
    dtype: type
    _scratch: dict = field(default_factory=dict, repr=False)

    @classmethod
    def build(cls, model: BodyModel, dress: np.ndarray, bones: np.ndarray, offsets: np.ndarray,
              dtype=np.float64) -> "Identity":
        skel, kin, blend = model.skeleton, model._kinematic_layout, model._blend_layout
        flat = np.append(offsets.astype(dtype).ravel(), dtype(0))      # a zero for merged groups' padding
        grouped_dress = dress.astype(dtype)[blend.order]
        blocks = []
        for g, gather in enumerate(blend.gathers):                           # (3 V_g, C_g) -> (3, V_g, C_g + 1)
            block = np.concatenate([flat[gather].reshape(-1, 3, gather.shape[1]),
                                    grouped_dress[blend.starts[g]:blend.starts[g + 1], :, None]], axis=2)
            blocks.append(np.ascontiguousarray(block.transpose(1, 0, 2)))
        translations = np.stack([skel.offset_axes[j].T @ bones[list(skel.offset_dofs[j])]
                                 for j in range(skel.n_joints)])
        translations[kin.root] += skel.root_position
        carrying = _rodrigues(kin.bone_skew, kin.bone_skew2, kin.bone_scale * bones[kin.bone_dof])
        dress_frames = forward_kinematics(skel, skel.zero_pose()[None], bones)[0]
        skin = model.weights.astype(dtype).tocsr()
        chunks = []
        for lo in range(0, model.n_vertices, VERTEX_CHUNK):
            rows = skin[lo:lo + VERTEX_CHUNK]
            cols = np.unique(rows.indices)
            chunks.append(_SkinChunk(lo, lo + rows.shape[0], cols, rows[:, cols].toarray()))
        return cls(model, dress, bones, offsets, tuple(blocks), translations, carrying, rigid_inverse(dress_frames),
                   np.ascontiguousarray(skin.T.toarray()), tuple(chunks), dtype)

    def local_rotations(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each joint's rotation relative to its parent for poses q (P, Q): with the carrying
        angles (P, J, 3, 3) for the kinematics, and without them (P, J, 3, 3) for the RBFs (as
        :func:`scanfit.body.skeleton.local_rotations`)."""
        kin = self.model._kinematic_layout
        n_p, n_j = len(q), self.model.skeleton.n_joints
        factors = np.empty((n_p, kin.slots, n_j, 3, 3))
        factors[:] = np.eye(3)
        factors[:, kin.quat_slot, kin.quat_joint] = _quaternions(q[:, kin.quat_dofs])
        factors[:, kin.axis_slot, kin.axis_joint] = _rodrigues(kin.axis_skew, kin.axis_skew2,
                                                               kin.axis_scale * q[:, kin.axis_dof])
        pose_only = functools.reduce(np.matmul, np.moveaxis(factors, 1, 0))
        full = pose_only.copy()
        full[:, kin.bone_joint] = pose_only[:, kin.bone_joint] @ self.carrying
        return full, pose_only

    def frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World frames M_{q,b} (P, J, 4, 4) of poses q (P, Q) and the RBF rotations (P, J, 3, 3)."""
        kin = self.model._kinematic_layout
        rot, rbf_rot = self.local_rotations(q)
        frames = np.zeros(rot.shape[:2] + (4, 4))
        frames[..., :3, :3] = rot
        frames[..., :3, 3] = self.translations
        frames[:, kin.root, :3, 3] += q[:, :3]
        frames[..., 3, 3] = 1.0
        # Local frames made world frames in place, level by level (parents are done first).
        for joints, parents in kin.levels:
            frames[:, joints] = np.take(frames, parents, axis=1) @ np.take(frames, joints, axis=1)
        return frames, rbf_rot

    def rbf_weights(self, rbf_rot: np.ndarray) -> np.ndarray:
        """omega (P, C) of eq. 2 from the joints' RBF rotations (P, J, 3, 3), as
        :func:`scanfit.body.correctives.rbf_weights` (Gaussians and the linear part)."""
        corr, keys = self.model.correctives, self.model._rbf_keys
        rot = np.take(rbf_rot, corr.joint_index, axis=1).reshape(len(rbf_rot), -1)     # (P, 9D)
        # ||R - K||^2 = ||R||^2 + ||K||^2 - 2 <R, K>: the inner products of every key with its
        # joint's rotation are one (P, 9D) x (9D, C) product instead of (P, C, 3, 3) arrays.
        sq = np.take((rot * rot).reshape(len(rot), -1, 9).sum(axis=-1), corr.key_joint, axis=1)
        sq += keys.squares
        sq -= 2.0 * (rot @ keys.matrix)
        omega = np.exp(sq * keys.scale) @ corr.interpolation
        if keys.linear is not None:
            omega += rot @ keys.linear + keys.constant
        return omega

    def pose(self, q: np.ndarray) -> np.ndarray:
        """Posed vertices (V, 3) for q (Q,), (P, V, 3) for q (P, Q), metres, in ``dtype``."""
        q = np.asarray(q, dtype=np.float64)
        n_q = self.model.skeleton.n_pose_dofs
        if q.shape[-1:] != (n_q,) or q.ndim not in (1, 2):
            raise ScanfitError(f"pose: q must have {n_q} values per pose, got shape {q.shape}")
        if q.ndim == 1:
            return self._pose_one(q[None])
        out = np.empty((len(q), self.model.n_vertices, 3), dtype=self.dtype)
        buffers: dict = {}
        for start in range(0, len(q), KINEMATICS_BLOCK):
            omega, entries = self._pose_terms(q[start:start + KINEMATICS_BLOCK])
            for lo in range(0, len(omega[0]), POSE_BLOCK):
                hi = lo + POSE_BLOCK
                self._pose_block(omega[:, lo:hi], np.ascontiguousarray(entries[:, :, lo:hi]),
                                 out[start + lo:start + hi], buffers)
        return out

    def _pose_terms(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For poses q (P, Q): the RBF values (C + 1, P) with a last row of ones for v̄ (see
        :class:`_BlendLayout`), and the entries (12, J, P) of the skinning transforms
        M_{q,b} M_{q̄,b}^-1 (rows of the top 3 x 4), both in ``dtype``."""
        frames, rbf_rot = self.frames(q)
        omega = np.ones((self.model.correctives.n_keys + 1, len(q)), dtype=self.dtype)
        omega[:-1] = self.rbf_weights(rbf_rot).T
        transforms = (frames @ self.inverse_dress)[:, :, :3, :]             # (P, J, 3, 4)
        return omega, np.ascontiguousarray(transforms.transpose(2, 3, 1, 0), dtype=self.dtype).reshape(12, -1, len(q))

    def _blend(self, omega: np.ndarray, blended: np.ndarray) -> None:
        """Eq. 2 for RBF values omega (C + 1, P) into blended (3, V, P), coordinate-major in
        the layout's grouped vertex order, v̄ included."""
        layout = self.model._blend_layout
        omega_g = np.take(omega, layout.key_concat, axis=0)                 # every group's keys, one gather
        for g, block in enumerate(self.blocks):
            np.matmul(block, omega_g[layout.key_starts[g]:layout.key_starts[g + 1]],
                      out=blended[:, layout.starts[g]:layout.starts[g + 1]])

    def _pose_one(self, q: np.ndarray) -> np.ndarray:
        """One pose q (1, Q): (V, 3). Eq. 1 as the 12 entries of every vertex's blended
        transform sum_j s_ij M_j D_j^-1, one dense (12, J) x (J, V) product, then 12
        multiply-adds per vertex over contiguous (3, V) arrays; buffers are reused between calls."""
        n_v, layout = self.model.n_vertices, self.model._blend_layout
        buf = self._scratch
        if not buf:
            buf |= {"blended": np.empty((3, n_v, 1), self.dtype), "dress": np.empty((3, n_v), self.dtype),
                    "blended_t": np.empty((12, n_v), self.dtype), "term": np.empty((3, n_v), self.dtype),
                    "posed": np.empty((3, n_v), self.dtype)}
        omega, entries = self._pose_terms(q)
        self._blend(omega, buf["blended"])
        t = np.matmul(entries[:, :, 0], self.skin_t, out=buf["blended_t"])
        dress, term, posed = buf["dress"], buf["term"], buf["posed"]
        # mode="clip" (the indices are a permutation, always in range): with the default
        # "raise", numpy gathers into a temporary and copies it into ``out``.
        np.take(buf["blended"].reshape(3, n_v), layout.inverse, axis=1, out=dress, mode="clip")
        t4 = t.reshape(3, 4, n_v)
        np.multiply(t4[:, 0], dress[0], out=posed)
        for b in (1, 2):
            posed += np.multiply(t4[:, b], dress[b], out=term)
        out = np.empty((n_v, 3), dtype=self.dtype)
        np.add(posed, t4[:, 3], out=out.T)                                  # the last pass writes (V, 3)
        return out

    def _pose_block(self, omega: np.ndarray, entries: np.ndarray, out: np.ndarray, buffers: dict) -> None:
        """Poses with RBF values omega (C + 1, P) and transform entries (12, J, P) (see
        :meth:`_pose_terms`) into out (P, V, 3). Eq. 1 over runs of vertices small enough for
        the CPU cache: the run's blended transforms (12, n, P) are one batched dense product of
        its weights with its joints' transform entries, then 12 multiply-adds per vertex and
        pose over arrays contiguous over the run and the poses. buffers: work arrays by pose
        count (the blended dress) and by run length and pose count, reused between calls."""
        n_p, n_v, layout = omega.shape[1], self.model.n_vertices, self.model._blend_layout

        def work(n: int) -> tuple[np.ndarray, ...]:
            if (n, n_p) not in buffers:
                buffers[n, n_p] = tuple(np.empty(shape, self.dtype) for shape in
                                        ((3, n, n_p), (12, n, n_p), (3, n, n_p), (3, n, n_p)))
            return buffers[n, n_p]

        if n_p not in buffers:
            buffers[n_p] = np.empty((3, n_v, n_p), self.dtype)
        blended = buffers[n_p]
        self._blend(omega, blended)
        for c in self.skin_chunks:
            dress, t, term, posed = work(c.hi - c.lo)
            np.take(blended, layout.inverse[c.lo:c.hi], axis=1, out=dress, mode="clip")   # see _pose_one
            t4 = np.matmul(c.weights, entries[:, c.cols], out=t).reshape(3, 4, -1, n_p)
            np.multiply(t4[:, 0], dress[0], out=posed)
            for b in (1, 2):
                posed += np.multiply(t4[:, b], dress[b], out=term)
            posed += t4[:, 3]
            # Written one coordinate at a time: numpy's transposing copy is 2-3x slower whole.
            for a in range(3):
                out[:, c.lo:c.hi, a] = posed[a].T
