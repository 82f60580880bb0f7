"""Skeleton subspace deformation (linear blend skinning), eq. 1 of Allen et al. 2006:

    v_i = sum_j s_ij M_{q,b,j} M_{q̄,b,j}^{-1} v̄_i

with its analytic derivatives with respect to the dress vertices v̄, the weights s, the pose q
and the bones b (the dress frames M_{q̄,b} depend on b too). Weights are a scipy.sparse CSR
(V, J) matrix; every function is vectorised over vertices and over a batch of P poses.
Shapes: V vertices, M points, J joints, Q pose DOFs, B bone DOFs. Lengths in metres.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from scanfit.body.skeleton import Skeleton, forward_kinematics_jacobian


@dataclass(frozen=True, eq=False)
class Kinematics:
    """Frames of a batch of poses and of the dress pose, with their derivatives.

    frames (P, J, 4, 4), dframes_dq (P, J, Q, 4, 4), dframes_db (P, J, B, 4, 4);
    dress_frames (J, 4, 4) = M_{q̄,b}, ddress_db (J, B, 4, 4).
    """

    frames: np.ndarray
    dframes_dq: np.ndarray
    dframes_db: np.ndarray
    dress_frames: np.ndarray
    ddress_db: np.ndarray


def kinematics(skeleton: Skeleton, q: np.ndarray, b: np.ndarray) -> Kinematics:
    """FK and its Jacobians for poses q (P, Q) and the dress pose (all zeros), bones b (B,)."""
    frames, dq, db = forward_kinematics_jacobian(skeleton, q, b)
    dress, _, ddress = forward_kinematics_jacobian(skeleton, skeleton.zero_pose()[None], b)
    return Kinematics(frames, dq, db, dress[0], ddress[0])


def rigid_inverse(frames: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4): (R, t) -> (R^T, -R^T t)."""
    out = np.zeros_like(frames)
    rt = np.swapaxes(frames[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ab,...b->...a", rt, frames[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def _homogeneous(points: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 4) with a trailing 1."""
    return np.concatenate([points, np.ones((len(points), 1))], axis=1)


def _blend(weights: sp.csr_matrix, transforms: np.ndarray) -> np.ndarray:
    """Per-vertex blended transforms (P, V, 3, 4) = sum_j s_ij transforms[:, j, :3, :]."""
    n_p, n_j = transforms.shape[:2]
    flat = transforms[:, :, :3, :].transpose(1, 0, 2, 3).reshape(n_j, n_p * 12)
    return np.asarray(weights @ flat).reshape(-1, n_p, 3, 4).transpose(1, 0, 2, 3)


def lbs(dress: np.ndarray, weights: sp.csr_matrix, frames: np.ndarray,
        dress_frames: np.ndarray) -> np.ndarray:
    """Posed vertices (P, V, 3) from dress vertices (V, 3), weights (V, J), frames (P, J, 4, 4)
    and dress frames (J, 4, 4)."""
    blended = _blend(weights, frames @ rigid_inverse(dress_frames))
    return np.einsum("pvab,vb->pva", blended, _homogeneous(dress))


def lbs_vjp(dress: np.ndarray, weights: sp.csr_matrix, kin: Kinematics, grad_out: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Vector-Jacobian product of :func:`lbs` for the gradient of a scalar loss.

    dress (V, 3); weights (V, J) CSR; grad_out (P, V, 3) = dLoss/dv. Returns
    dLoss/ddress (V, 3), dLoss/dweights (nnz,) aligned with ``weights.data``,
    dLoss/dq (P, Q) and dLoss/db (B,) (through the posed and the dress frames).
    """
    weights = sp.csr_matrix(weights)
    n_p, n_v = grad_out.shape[:2]
    n_j = kin.dress_frames.shape[0]
    inv_dress = rigid_inverse(kin.dress_frames)
    transforms = kin.frames @ inv_dress                              # (P, J, 4, 4)
    blended = _blend(weights, transforms)                            # (P, V, 3, 4)
    g_dress = np.einsum("pvab,pva->vb", blended[..., :3], grad_out)

    # dLoss/d(transform_pj entry ab) summed over vertices is sum_i s_ij g_pi,a x̄_i,b.
    outer = grad_out[..., :, None] * _homogeneous(dress)[None, :, None, :]   # (P, V, 3, 4)
    outer_flat = outer.transpose(1, 0, 2, 3).reshape(n_v, n_p * 12)
    transforms_flat = transforms[:, :, :3, :].transpose(1, 0, 2, 3).reshape(n_j, n_p * 12)
    rows = np.repeat(np.arange(n_v), np.diff(weights.indptr))
    # Row-wise dots of (nnz, 12P) gathered rows would be large; a (V, J) product is cheap.
    g_weights = (outer_flat @ transforms_flat.T)[rows, weights.indices]

    g_transforms = np.zeros((n_p, n_j, 4, 4))
    g_transforms[:, :, :3, :] = np.asarray(weights.T @ outer_flat).reshape(n_j, n_p, 3, 4).transpose(1, 0, 2, 3)
    # T = M D^-1: dT = dM D^-1 - T dD D^-1.
    g_frames = g_transforms @ np.swapaxes(inv_dress, -1, -2)
    g_dress_frames = -np.einsum("pjba,pjbc->jac", transforms, g_frames)
    g_q = np.einsum("pjab,pjkab->pk", g_frames, kin.dframes_dq)
    g_b = (np.einsum("pjab,pjkab->k", g_frames, kin.dframes_db)
           + np.einsum("jab,jkab->k", g_dress_frames, kin.ddress_db))
    return g_dress, g_weights, g_q, g_b


def lbs_point_jacobian(points: np.ndarray, weights, kin: Kinematics
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Skinned positions of a few dress points and their Jacobians wrt q and b.

    points (M, 3) dress positions; weights (M, J) dense or sparse. Returns positions (P, M, 3),
    d/dq (P, M, 3, Q) and d/db (P, M, 3, B).
    """
    w = weights.toarray() if sp.issparse(weights) else np.asarray(weights)
    inv_dress = rigid_inverse(kin.dress_frames)
    local = np.einsum("jab,mb->mja", inv_dress, _homogeneous(points))        # (M, J, 4)
    transforms = kin.frames @ inv_dress
    positions = np.einsum("mj,pjab,mjb->pma", w, kin.frames[..., :3, :], local, optimize=True)
    d_q = np.einsum("mj,pjkab,mjb->pmak", w, kin.dframes_dq[..., :3, :], local, optimize=True)
    # d(M D^-1 x)/db = dM/db D^-1 x - M D^-1 (dD/db D^-1 x).
    moved = np.einsum("jkab,mjb->mjka", kin.ddress_db, local)                # (M, J, B, 4)
    d_b = (np.einsum("mj,pjkab,mjb->pmak", w, kin.dframes_db[..., :3, :], local, optimize=True)
           - np.einsum("mj,pjab,mjkb->pmak", w, transforms[..., :3, :], moved, optimize=True))
    return positions, d_q, d_b


def rigid_points(frames: np.ndarray, joint_index: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Points rigidly attached to joints: frames (P, J, 4, 4), joint_index (M,), local (M, 3)
    offsets in the joint frames. Returns (P, M, 3)."""
    f = frames[:, joint_index]
    return np.einsum("pmab,mb->pma", f[..., :3, :3], local) + f[..., :3, 3]


def rigid_points_jacobian(kin: Kinematics, joint_index: np.ndarray, local: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`rigid_points` and its Jacobians.

    Returns positions (P, M, 3), d/dq (P, M, 3, Q), d/db (P, M, 3, B) and d/dlocal (P, M, 3, 3)
    (point m depends only on its own offset, so that block is all there is).
    """
    h = _homogeneous(local)
    d_q = np.einsum("pmkab,mb->pmak", kin.dframes_dq[:, joint_index, :, :3, :], h)
    d_b = np.einsum("pmkab,mb->pmak", kin.dframes_db[:, joint_index, :, :3, :], h)
    return rigid_points(kin.frames, joint_index, local), d_q, d_b, kin.frames[:, joint_index, :3, :3]
