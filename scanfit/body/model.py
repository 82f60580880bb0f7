"""The correlated body model of Allen et al. 2006 (§4.2, eq. 13) and its real-time posing (§6).

A character vector c = W x + c̄ (latent identity x, K dims) holds the dress shape v̄, the bone
DOFs b and the corrective offsets k of one person; the enveloping weights s, the skeleton and
the correctives' keys are shared by everyone. Posing an identity x at a pose q is eq. 2 (RBF
key blend of the offsets) followed by eq. 1 (linear blend skinning).

The real-time path (:class:`Identity`) precomputes everything that depends only on x: the dress
shape and the offsets rearranged as dense key-major blocks per vertex group
(:class:`scanfit.body.pose_layout.BlendLayout`), the dress frames' inverses, the joints'
bone-dependent translations and carrying rotations, and the weights as dense runs of vertices
over the few joints that move them (:class:`scanfit.body.pose_layout.SkinRuns`). Per block of
poses it then runs compiled loops (:mod:`scanfit.body.pose_kernels`): forward kinematics and
the RBF values of the keys pose by pose, then the key blend (v̄ included) and the skinning fused
run by run, every vertex's blended transform sum_j s_ij M_j D_j^-1 and its posed position
computed while the run's data is in the L1 cache. float32 arithmetic (``dtype``) is about 1.5x
faster at a sub-micrometre cost (see :mod:`scanfit.bench.pose`).

Shapes: V vertices, J skinning frames (= skeleton joints), Q pose DOFs, B bone DOFs, C keys,
N offset rows, K latent dimensions, L = 3V + B + 3N, P poses. Metres and radians.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp

from scanfit.body import correctives as cv
from scanfit.body import pose_kernels
from scanfit.body.pose_layout import BlendLayout, KinematicLayout, RbfKeys, SkinRuns, rodrigues
from scanfit.body.skeleton import Skeleton, forward_kinematics
from scanfit.body.skinning import rigid_inverse
from scanfit.errors import ScanfitError

# Poses posed together in a batch: the key blend's BLAS products and the skinning's inner loops
# run over this many poses (on the bench's 7000-vertex template 64 gave 12 000 meshes/s, 32
# 8 400, 128 13 000 within noise of 64 with twice the buffers).
POSE_BLOCK = 64
# Vertices per run of the one-pose blend and skinning, inside one vertex group of the key blend: long
# enough that the inner loops' start-up cost is small (128 was 25 % slower), short enough that
# the run's joints stay few (the dense weights narrow) and its work arrays in the L1 cache.
RUN_LENGTH = 512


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
    kg (NaN where unknown); template_hash: sha256 of the template mesh; subject_dress_poses
    (S, Q) radians: each training subject's dress pose, its standard scan's pose, where its
    correctives vanish (:func:`scanfit.body.correctives.recentring`; a NaN row or None: the
    shared zero keys).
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
    subject_dress_poses: np.ndarray | None = None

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
        if (self.subject_dress_poses is not None
                and self.subject_dress_poses.shape != (len(self.subject_ids), self.skeleton.n_pose_dofs)):
            raise ValueError("BodyModel: subject dress poses do not match the subjects and Q")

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

    def dress_pose(self, subject_id: str) -> np.ndarray | None:
        """(Q,) radians: a training subject's dress pose (its standard scan's pose), None if the
        model has none for it."""
        if self.subject_dress_poses is None:
            return None
        pose = self.subject_dress_poses[list(self.subject_ids).index(subject_id)]
        return pose.copy() if np.all(np.isfinite(pose)) else None

    def _latent(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if x.ndim not in (1, 2) or x.shape[-1] != self.n_latent:
            raise ScanfitError(f"model: identity x must have {self.n_latent} values, got shape {x.shape}")
        return x

    # --- posing ----------------------------------------------------------------------------
    def identity(self, x: np.ndarray, dtype=np.float64, dress_pose: np.ndarray | None = None) -> "Identity":
        """Everything that depends only on x (K,) and its dress pose (Q,) radians (the
        identity's standard pose, where its correctives vanish; None: the shared zero keys, as
        for an identity known only by x), for posing that identity many times."""
        dress, bones, offsets = self.character(self._latent(x).reshape(-1))
        recentring = None if dress_pose is None else cv.recentring(self.correctives, self.skeleton, dress_pose)
        return Identity.build(self, dress, bones, offsets, dtype, recentring)

    def subject_identity(self, subject_id: str, dtype=np.float64) -> "Identity":
        """:meth:`identity` of a training subject: its x and its stored dress pose."""
        return self.identity(self.subject(subject_id), dtype, self.dress_pose(subject_id))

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
    def _blend_layout(self) -> BlendLayout:
        return BlendLayout.of(self.correctives, self.n_vertices)

    @functools.cached_property
    def _kinematic_layout(self) -> KinematicLayout:
        return KinematicLayout.of(self.skeleton)

    @functools.cached_property
    def _rbf_keys(self) -> RbfKeys:
        return RbfKeys.of(self.correctives)

    @functools.cached_property
    def _skin_runs(self) -> SkinRuns:
        return SkinRuns.of(self.weights, self._blend_layout, RUN_LENGTH)


def _recentred_keys(keys: RbfKeys, recentring: np.ndarray) -> RbfKeys:
    """The keys (:class:`RbfKeys`) seen through recentrings C (D, 3, 3): <C R, K> = <R, C^T K>
    and |C R| = |R|, so the RBF of C R at key K is that of R at C^T K, and the linear part
    vec(C R) @ L = vec(R) @ (M_C^T L), M_C = C kron I the left product on row-major vec."""
    n_d = len(recentring)
    left = np.einsum("dac,bB->dabcB", recentring, np.eye(3)).reshape(n_d, 9, 9)      # vec(C R) = M vec(R)

    def through(matrix: np.ndarray) -> np.ndarray:
        return np.einsum("dij,dic->djc", left, matrix.reshape(n_d, 9, -1)).reshape(matrix.shape)

    return replace(keys, matrix=through(keys.matrix),
                   linear=None if keys.linear is None else through(keys.linear))


@dataclass(frozen=True, eq=False)
class Identity:
    """One identity x made ready for posing (the real-time path).

    dress (V, 3) v̄; bones (B,) b; offsets (N, 3) k; blocks every vertex group's offsets and
    dress, key-major (C_g + 1, 3, V_g), one after the other (flat, at the model's
    :attr:`SkinRuns.block_start`); translations (J, 3) each joint's offset from its parent
    (bone-dependent, the root's position included); carrying (nb, 3, 3) the bone rotation
    factors; inverse_dress (J, 4, 4) M_{q̄,b}^-1; run_weights the model's skinning runs'
    weights in ``dtype`` and grouped_weights its grouped CSR weights' values; key_rotations
    (C, 9), key_squares (C,), linear (9D, C) ((0, C) without a linear part) and constant
    (C,): the model's keys seen through the identity's recentring (:func:`_recentred_keys`,
    so the RBFs cost the same for every identity); dtype of the key blend and skinning
    arithmetic (float32 is about 1.5 times faster and half the memory; the pose benchmark
    reports its error). Posing works in buffers kept here, so an Identity
    must not pose from two threads at once.
    """

    model: BodyModel
    dress: np.ndarray
    bones: np.ndarray
    offsets: np.ndarray
    blocks: np.ndarray
    translations: np.ndarray
    carrying: np.ndarray
    inverse_dress: np.ndarray
    run_weights: np.ndarray
    grouped_weights: np.ndarray
    key_rotations: np.ndarray
    key_squares: np.ndarray
    linear: np.ndarray
    constant: np.ndarray
    dtype: type
    _scratch: dict = field(default_factory=dict, repr=False)

    @classmethod
    def build(cls, model: BodyModel, dress: np.ndarray, bones: np.ndarray, offsets: np.ndarray,
              dtype=np.float64, recentring: np.ndarray | None = None) -> "Identity":
        """recentring: (D, 3, 3) the identity's :func:`scanfit.body.correctives.recentring`
        (None: the shared zero keys)."""
        skel, kin, blend = model.skeleton, model._kinematic_layout, model._blend_layout
        flat = np.append(offsets.astype(dtype).ravel(), dtype(0))      # a zero for merged groups' padding
        grouped_dress = dress.astype(dtype)[blend.order]
        blocks = []
        for g, gather in enumerate(blend.gathers):                           # (3 V_g, C_g) -> (C_g + 1, 3, V_g)
            block = np.concatenate([flat[gather].reshape(-1, 3, gather.shape[1]),
                                    grouped_dress[blend.starts[g]:blend.starts[g + 1], :, None]], axis=2)
            blocks.append(block.transpose(2, 1, 0).ravel())
        translations = np.stack([skel.offset_axes[j].T @ bones[list(skel.offset_dofs[j])]
                                 for j in range(skel.n_joints)])
        translations[kin.root] += skel.root_position
        carrying = rodrigues(kin.bone_skew, kin.bone_skew2, kin.bone_scale * bones[kin.bone_dof])
        dress_frames = forward_kinematics(skel, skel.zero_pose()[None], bones)[0]
        keys = model._rbf_keys if recentring is None else _recentred_keys(model._rbf_keys, recentring)
        corr = model.correctives
        key_rotations = keys.matrix.reshape(len(corr.joints), 9, -1)[corr.key_joint, :, np.arange(corr.n_keys)]
        no_linear = keys.linear is None
        return cls(model, dress, bones, offsets, np.concatenate(blocks), translations, carrying,
                   rigid_inverse(dress_frames), model._skin_runs.weights.astype(dtype),
                   model._skin_runs.grouped_weights.astype(dtype),
                   np.ascontiguousarray(key_rotations), keys.squares,
                   np.zeros((0, corr.n_keys)) if no_linear else np.ascontiguousarray(keys.linear),
                   np.zeros(corr.n_keys) if no_linear else keys.constant, dtype)

    @functools.cached_property
    def group_blocks(self) -> tuple[np.ndarray, ...]:
        """Each vertex group's block as a (C_g + 1, 3 V_g) view of :attr:`blocks`."""
        runs = self.model._skin_runs
        keys = np.diff(self.model._blend_layout.key_starts)
        return tuple(self.blocks[b:b + 3 * k * n].reshape(k, 3 * n)
                     for b, k, n in zip(runs.block_start, keys, runs.group_length))

    def frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World frames M_{q,b} (P, J, 4, 4) of poses q (P, Q) and the RBF rotations (P, J, 3, 3)
        (each joint's rotation relative to its parent, carrying angles left out, as
        :func:`scanfit.body.skeleton.local_rotations`)."""
        kin = self.model._kinematic_layout
        q = np.ascontiguousarray(q, dtype=np.float64)
        n_j = self.model.skeleton.n_joints
        frames, rotations = np.empty((len(q), n_j, 4, 4)), np.empty((len(q), n_j, 3, 3))
        pose_kernels.world_frames(q, kin.entry_joint, kin.entry_kind, kin.entry_index, kin.quat_dofs, kin.axis_dof,
                                  kin.axis_scale, kin.axis_skew, kin.axis_skew2, kin.bone_of_joint, self.carrying,
                                  self.translations, kin.root, kin.walk_joint, kin.walk_parent, frames, rotations)
        return frames, rotations

    def rbf_weights(self, rbf_rot: np.ndarray) -> np.ndarray:
        """omega (P, C) of eq. 2 from the joints' RBF rotations (P, J, 3, 3), as
        :func:`scanfit.body.correctives.rbf_weights` (Gaussians and the linear part, recentred)."""
        corr = self.model.correctives
        omega = np.empty((len(rbf_rot), corr.n_keys))
        pose_kernels.rbf_values(np.ascontiguousarray(rbf_rot, dtype=np.float64), corr.joint_index, corr.key_joint,
                                self.key_rotations, self.key_squares, self.model._rbf_keys.scale,
                                np.ascontiguousarray(corr.interpolation), self.linear, self.constant, omega)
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
        for start in range(0, len(q), POSE_BLOCK):
            self._pose_block(q[start:start + POSE_BLOCK], out[start:start + POSE_BLOCK])
        return out

    def _terms(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For poses q (P, Q): the RBF values (P, C + 1) with a last 1 for v̄, and the skinning
        transforms' top 3 x 4 rows M_{q,b} M_{q̄,b}^-1 (P, J, 12), both float64."""
        frames, rotations = self.frames(q)
        omega = np.ones((len(q), self.model.correctives.n_keys + 1))
        omega[:, :-1] = self.rbf_weights(rotations)
        return omega, (frames @ self.inverse_dress)[:, :, :3, :].reshape(len(q), -1, 12)

    def _pose_one(self, q: np.ndarray) -> np.ndarray:
        """One pose q (1, Q): (V, 3), the blend and skinning fused over runs of vertices
        (:func:`scanfit.body.pose_kernels.blend_and_skin`)."""
        runs, buf = self.model._skin_runs, self._scratch
        if "blended" not in buf:
            buf.update(blended=np.empty((3, runs.longest), self.dtype),
                       blended_transform=np.empty((12, runs.longest), self.dtype))
        omega, transforms = self._terms(q)
        out = np.empty((self.model.n_vertices, 3), dtype=self.dtype)
        pose_kernels.blend_and_skin(omega[0].astype(self.dtype), transforms[0].astype(self.dtype), runs.group,
                                    runs.start, runs.length, runs.group_keys, runs.group_length, runs.block_start,
                                    self.blocks, runs.col_start, runs.cols, runs.weight_start, self.run_weights,
                                    runs.vertex, out, buf["blended"], buf["blended_transform"])
        return out

    def _pose_block(self, q: np.ndarray, out: np.ndarray) -> None:
        """Poses q (P, Q) into out (P, V, 3): the key blend as one BLAS product per vertex group
        (v̄ included), then the skinning vectorised over the poses
        (:func:`scanfit.body.pose_kernels.skin_poses`). The blended dress buffer is kept by
        pose count."""
        runs, layout, n_p = self.model._skin_runs, self.model._blend_layout, len(q)
        if n_p not in self._scratch:
            self._scratch[n_p] = np.empty(3 * self.model.n_vertices * n_p, self.dtype)
        blended = self._scratch[n_p]
        omega, transforms = self._terms(q)
        omega_g = np.ascontiguousarray(omega.T[layout.key_concat], dtype=self.dtype)     # every group's keys
        for g, block in enumerate(self.group_blocks):
            lo, hi = layout.starts[g], layout.starts[g + 1]
            np.matmul(block.T, omega_g[layout.key_starts[g]:layout.key_starts[g + 1]],
                      out=blended[3 * lo * n_p:3 * hi * n_p].reshape(3 * (hi - lo), n_p))
        pose_kernels.skin_poses(blended, layout.starts, runs.weight_rows, runs.weight_cols, self.grouped_weights,
                                np.ascontiguousarray(transforms.transpose(1, 2, 0), dtype=self.dtype), runs.vertex,
                                out, np.empty((13, n_p), self.dtype))
