"""The correlated body model of Allen et al. 2006 (§4.2, eq. 13) and its real-time posing (§6).

A character vector c = W x + c̄ (latent identity x, K dims) holds the dress shape v̄, the bone
DOFs b and the corrective offsets k of one person; the enveloping weights s, the skeleton and
the correctives' keys are shared by everyone. Posing an identity x at a pose q is eq. 2 (RBF
key blend of the offsets) followed by eq. 1 (linear blend skinning).

The real-time path (:class:`Identity`) precomputes everything that depends only on x: the dress
shape, the per-key offset matrix (3V, C) as a sparse matrix, the dress frames' inverses, the
joints' bone-dependent translations and carrying rotations. Per pose it then computes the
joints' local rotations for all joints at once, forward kinematics one tree level at a time,
the few RBF values, the key blend (one sparse product) and the skinning (one sparse (V, J)
product with the stacked (J, 12) transforms), vectorised over a batch of poses.

Shapes: V vertices, J skinning frames (= skeleton joints), Q pose DOFs, B bone DOFs, C keys,
N offset rows, K latent dimensions, L = 3V + B + 3N, P poses. Metres and radians.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from . import correctives as cv
from .errors import ScanfitError
from .skeleton import Skeleton, forward_kinematics
from .skinning import rigid_inverse

# Poses skinned per block of the batch path: bounds the (V, 12 P) intermediate (7000 vertices:
# 64 poses -> 43 MB in float64) while keeping every numpy call long enough to amortise its
# overhead.
POSE_BLOCK = 64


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
    def _blend_layout(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """CSR structure of the (3V, C) key-offset matrix: indptr, indices and, for each stored
        value, its position in the raveled (N, 3) offsets (so an identity only permutes)."""
        corr = self.correctives
        rows = (3 * corr.offset_vertex[:, None] + np.arange(3)).ravel()
        cols = np.repeat(corr.offset_key, 3)
        order = np.lexsort((cols, rows))
        indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=3 * self.n_vertices))])
        return indptr, cols[order], order

    @functools.cached_property
    def _kinematic_layout(self) -> "_Kinematics":
        return _Kinematics.of(self.skeleton)

    # --- construction ----------------------------------------------------------------------
    @classmethod
    def from_character(cls, fit_model, char, faces: np.ndarray, joint_names: tuple[str, ...],
                       template_hash: str, variances=None, subject_id: str = "subject",
                       height: float = float("nan"), weight: float = float("nan")) -> "BodyModel":
        """A K = 0 model from a single-character fit: fit_model (:class:`scanfit.fit.Model`) and
        char (:class:`scanfit.fit.Character`); the character's poses are not part of the model.
        variances: :class:`scanfit.fit.Variances` or (4,) array (default the paper's initial
        values). The one subject has the empty latent."""
        from .fit import Variances, weight_matrix

        var = Variances() if variances is None else variances
        var = var.as_array() if isinstance(var, Variances) else np.asarray(var, dtype=np.float64)
        mean = np.concatenate([char.dress.ravel(), char.bones, char.offsets.ravel()]).astype(np.float64)
        return cls(fit_model.skeleton, np.asarray(faces, dtype=np.int64), weight_matrix(fit_model, char.weights),
                   tuple(joint_names), fit_model.correctives, mean, np.zeros((len(mean), 0)), 0, var,
                   (subject_id,), np.zeros((1, 0)), np.array([height], float), np.array([weight], float),
                   template_hash)


@dataclass(frozen=True)
class _Kinematics:
    """The skeleton's rotation factors gathered for vectorised evaluation.

    Every joint's local rotation is a product of at most ``slots`` factors; factor (joint,
    slot) is a quaternion offset, a pose-angle axis rotation, a bone (carrying) rotation or
    the identity. levels: joints grouped by tree depth, parents first.
    """

    slots: int
    quat_joint: np.ndarray
    quat_slot: np.ndarray
    quat_dofs: np.ndarray          # (nq, 4) pose DOFs
    axis_joint: np.ndarray
    axis_slot: np.ndarray
    axis_dof: np.ndarray
    axis_scale: np.ndarray
    axis_skew: np.ndarray          # (na, 3, 3) K of the axis, and K^2 below
    axis_skew2: np.ndarray
    bone_joint: np.ndarray
    bone_slot: np.ndarray
    bone_dof: np.ndarray
    bone_scale: np.ndarray
    bone_skew: np.ndarray
    bone_skew2: np.ndarray
    root: int
    levels: tuple[tuple[np.ndarray, np.ndarray], ...]   # (joints, their parents) per depth

    @classmethod
    def of(cls, skeleton: Skeleton) -> "_Kinematics":
        quat, axis, bone = [], [], []
        for j, factors in enumerate(skeleton.rotations):
            for s, f in enumerate(factors):
                if f.axis is None:
                    quat.append((j, s, f.dofs))
                else:
                    (bone if f.bone else axis).append((j, s, f.dofs[0], f.scale, np.asarray(f.axis, float)))

        def skew(rows):
            k = np.zeros((len(rows), 3, 3))
            for i, r in enumerate(rows):
                x, y, z = r[4]
                k[i] = [[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]]
            return k, k @ k

        depth = np.zeros(skeleton.n_joints, dtype=np.int64)
        for j, p in enumerate(skeleton.parents):
            depth[j] = depth[p] + 1 if p >= 0 else 0
        parents = np.asarray(skeleton.parents)
        levels = tuple((np.flatnonzero(depth == d), parents[depth == d]) for d in range(1, depth.max() + 1))
        ints = lambda rows, i: np.array([r[i] for r in rows], dtype=np.int64)  # noqa: E731
        floats = lambda rows, i: np.array([r[i] for r in rows], dtype=np.float64)  # noqa: E731
        a_k, a_k2 = skew(axis)
        b_k, b_k2 = skew(bone)
        return cls(max(len(f) for f in skeleton.rotations), ints(quat, 0), ints(quat, 1),
                   np.array([r[2] for r in quat], dtype=np.int64).reshape(-1, 4),
                   ints(axis, 0), ints(axis, 1), ints(axis, 2), floats(axis, 3), a_k, a_k2,
                   ints(bone, 0), ints(bone, 1), ints(bone, 2), floats(bone, 3), b_k, b_k2,
                   skeleton.kinds.index("root"), levels)


def _rodrigues(skew: np.ndarray, skew2: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotations (..., A, 3, 3) about axes with skew matrices (A, 3, 3) by angles (..., A):
    I + sin K + (1 - cos) K^2, the formula of the skeleton's axis rotations."""
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * skew + (1.0 - c) * skew2


def _quaternions(d: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) of the normalised quaternions (1 + d0, d1, d2, d3), d (..., 4)."""
    u = d + np.array([1.0, 0.0, 0.0, 0.0])
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(u, -1, 0)
    return np.stack([
        np.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1),
    ], -2)


@dataclass(frozen=True, eq=False)
class Identity:
    """One identity x made ready for posing (the real-time path).

    dress (V, 3) v̄; bones (B,) b; offsets (N, 3) k; blend (3V, C) CSR: column c holds key c's
    offsets at rows 3 v + axis; translations (J, 3) each joint's offset from its parent
    (bone-dependent); carrying (nb, 3, 3) the bone rotation factors; inverse_dress (J, 4, 4)
    M_{q̄,b}^-1; skin (V, J) the model's weights in ``dtype``; dtype of the key blend and skinning arithmetic (float32 roughly halves the
    time and memory; the error is reported by the pose benchmark).
    """

    model: BodyModel
    dress: np.ndarray
    bones: np.ndarray
    offsets: np.ndarray
    blend: sp.csr_matrix
    translations: np.ndarray
    carrying: np.ndarray
    inverse_dress: np.ndarray
    skin: sp.csr_matrix
    dtype: type

    @classmethod
    def build(cls, model: BodyModel, dress: np.ndarray, bones: np.ndarray, offsets: np.ndarray,
              dtype=np.float64) -> "Identity":
        skel, layout = model.skeleton, model._kinematic_layout
        indptr, indices, order = model._blend_layout
        blend = sp.csr_matrix((offsets.ravel()[order].astype(dtype), indices, indptr),
                              shape=(3 * model.n_vertices, model.correctives.n_keys))
        translations = np.stack([skel.offset_axes[j].T @ bones[list(skel.offset_dofs[j])]
                                 for j in range(skel.n_joints)])
        translations[layout.root] += skel.root_position
        carrying = _rodrigues(layout.bone_skew, layout.bone_skew2, layout.bone_scale * bones[layout.bone_dof])
        dress_frames = forward_kinematics(skel, skel.zero_pose()[None], bones)[0]
        return cls(model, dress, bones, offsets, blend, translations, carrying,
                   rigid_inverse(dress_frames), model.weights.astype(dtype), dtype)

    def local_rotations(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each joint's rotation relative to its parent for poses q (P, Q): with the carrying
        angles (P, J, 3, 3) for the kinematics, and without them (P, J, 3, 3) for the RBFs (as
        :func:`scanfit.skeleton.local_rotations`)."""
        lay = self.model._kinematic_layout
        n_p, n_j = len(q), self.model.skeleton.n_joints
        factors = np.broadcast_to(np.eye(3), (n_p, n_j, lay.slots, 3, 3)).copy()
        factors[:, lay.quat_joint, lay.quat_slot] = _quaternions(q[:, lay.quat_dofs])
        factors[:, lay.axis_joint, lay.axis_slot] = _rodrigues(lay.axis_skew, lay.axis_skew2,
                                                               lay.axis_scale * q[:, lay.axis_dof])
        pose_only = functools.reduce(np.matmul, np.moveaxis(factors, 2, 0))
        if not len(lay.bone_joint):
            return pose_only, pose_only
        factors[:, lay.bone_joint, lay.bone_slot] = self.carrying
        return functools.reduce(np.matmul, np.moveaxis(factors, 2, 0)), pose_only

    def frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World frames M_{q,b} (P, J, 4, 4) of poses q (P, Q) and the RBF rotations (P, J, 3, 3)."""
        lay = self.model._kinematic_layout
        rot, rbf_rot = self.local_rotations(q)
        local = np.zeros(rot.shape[:2] + (4, 4))
        local[..., :3, :3] = rot
        local[..., :3, 3] = self.translations
        local[:, lay.root, :3, 3] += q[:, :3]
        local[..., 3, 3] = 1.0
        frames = local  # updated in place level by level: a joint's local frame is read before it is overwritten
        for joints, parents in lay.levels:
            frames[:, joints] = frames[:, parents] @ local[:, joints]
        return frames, rbf_rot

    def rbf_weights(self, rbf_rot: np.ndarray) -> np.ndarray:
        """omega (P, C) of eq. 2 from the joints' RBF rotations (P, J, 3, 3)."""
        corr = self.model.correctives
        rot = rbf_rot[:, corr.joint_index[corr.key_joint]]                  # (P, C, 3, 3)
        sq = ((rot - corr.key_rotations) ** 2).sum(axis=(-2, -1))
        return np.exp(-sq / (2.0 * corr.width[corr.key_joint] ** 2)) @ corr.interpolation

    def pose(self, q: np.ndarray) -> np.ndarray:
        """Posed vertices (V, 3) for q (Q,), (P, V, 3) for q (P, Q), metres, in ``dtype``."""
        q = np.asarray(q, dtype=np.float64)
        n_q = self.model.skeleton.n_pose_dofs
        if q.shape[-1:] != (n_q,) or q.ndim not in (1, 2):
            raise ScanfitError(f"pose: q must have {n_q} values per pose, got shape {q.shape}")
        single = q.ndim == 1
        q = np.atleast_2d(q)
        out = np.empty((len(q), self.model.n_vertices, 3), dtype=self.dtype)
        for start in range(0, len(q), POSE_BLOCK):
            out[start:start + POSE_BLOCK] = self._pose_block(q[start:start + POSE_BLOCK])
        return out[0] if single else out

    def _pose_block(self, q: np.ndarray) -> np.ndarray:
        n_p, n_v = len(q), self.model.n_vertices
        frames, rbf_rot = self.frames(q)
        omega = self.rbf_weights(rbf_rot).astype(self.dtype)
        # Eq. 2: corrected dress (V, 3, P), vertex-major so the skinning below is elementwise.
        dress = (self.blend @ omega.T).reshape(n_v, 3, n_p) + self.dress.astype(self.dtype)[:, :, None]
        # Eq. 1: blended transforms sum_j s_ij M_j D_j^-1, (V, 3, 4, P).
        transforms = (frames @ self.inverse_dress)[:, :, :3, :].astype(self.dtype)
        blended = (self.skin @ transforms.transpose(1, 2, 3, 0).reshape(-1, 12 * n_p)
                   ).reshape(n_v, 3, 4, n_p)
        posed = blended[:, :, 3] + blended[:, :, 0] * dress[:, None, 0]
        posed += blended[:, :, 1] * dress[:, None, 1]
        posed += blended[:, :, 2] * dress[:, None, 2]
        return posed.transpose(2, 0, 1)
