"""The rotation parametrisation of the skeleton's joints (§2.1, §2.2).

A joint's local rotation is a product of :class:`RotationFactor` s: a quaternion over 4 pose
DOFs (the rotation of the normalised quaternion ``(1 + d0, d1, d2, d3)``, so that q = 0 is the
identity), or a rotation about a fixed axis by ``scale`` times one DOF (a pose angle, or a bone
DOF for the carrying angles). A :class:`RotationTable` gathers the factors of several joints
into index tables, so that their rotations and derivatives over a batch of poses are a few
array operations.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np


@dataclass(frozen=True)
class RotationFactor:
    """One factor of a joint's local rotation.

    axis None: a quaternion offset over the 4 pose DOFs ``dofs``. Otherwise a rotation about the
    unit ``axis`` (3,) by ``scale * x[dofs[0]]`` radians, x being b if ``bone`` else q.
    """

    dofs: tuple[int, ...]
    axis: tuple[float, float, float] | None = None
    bone: bool = False
    scale: float = 1.0


def _skew(axis: np.ndarray) -> np.ndarray:
    x, y, z = axis
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def quaternion_offset(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation of the normalised quaternion (1 + d0, d1, d2, d3).

    d: (P, 4). Returns R (P, 3, 3) and dR/dd (P, 4, 3, 3), normalisation included.
    """
    q = d + np.array([1.0, 0.0, 0.0, 0.0])
    norm = np.linalg.norm(q, axis=1)
    u = q / norm[:, None]
    w, x, y, z = u.T
    r = np.stack([
        np.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1),
    ], -2)
    dr_du = 2 * np.stack([
        np.stack([np.stack([w, -z, y], -1), np.stack([z, w, -x], -1), np.stack([-y, x, w], -1)], -2),
        np.stack([np.stack([x, y, z], -1), np.stack([y, -x, -w], -1), np.stack([z, w, -x], -1)], -2),
        np.stack([np.stack([-y, x, w], -1), np.stack([x, y, z], -1), np.stack([-w, z, -y], -1)], -2),
        np.stack([np.stack([-z, -w, x], -1), np.stack([w, -z, y], -1), np.stack([x, y, z], -1)], -2),
    ], 1)
    # du/dq = (I - u u^T) / |q|: the derivative of the normalisation.
    du_dd = (np.eye(4) - u[:, :, None] * u[:, None, :]) / norm[:, None, None]
    return r, np.einsum("pkab,pkl->plab", dr_du, du_dd)


@dataclass(frozen=True, eq=False)
class RotationTable:
    """The rotation factors of n joints gathered into index tables, so that their local
    rotations are a few array operations over all poses and joints.

    DOFs are columns of x = [q (Q) | b (B)]. Factors: K quaternions over ``quat_dofs`` (K, 4)
    and A axis rotations by ``axis_scale`` (A,) times x[:, ``axis_column``] (A,) about axes
    with skew matrices ``axis_skew`` (A, 3, 3) (and their squares ``axis_skew2``). Factor i of
    joint j is row ``factor_source[j, i]`` (n, F) of the stack [identity, quaternions, axis
    rotations]; the identity pads joints with fewer than F factors.

    Derivatives, E of them, one per (joint, DOF): ``entry_joint`` (among the n),
    ``entry_factor`` (the factor's position in the joint's product), ``entry_source`` (a row
    of the stack [dR/dd_i of each quaternion (4K, i fastest), dR/dangle of each axis factor
    (A)]) and ``entry_column``; ``alone`` (E,) bool: the joint has that one factor, so the
    derivative is the factor's own.
    """

    quat_dofs: np.ndarray
    axis_column: np.ndarray
    axis_scale: np.ndarray
    axis_skew: np.ndarray
    axis_skew2: np.ndarray
    factor_source: np.ndarray
    entry_joint: np.ndarray
    entry_factor: np.ndarray
    entry_source: np.ndarray
    entry_column: np.ndarray
    alone: np.ndarray

    @classmethod
    def of(cls, rotations: Sequence[tuple[RotationFactor, ...]], n_q: int,
           joints: tuple[int, ...]) -> "RotationTable":
        """The table of ``joints``, given every joint's factors ``rotations`` (J,) and the
        number of pose DOFs Q."""
        quats, axes, sources, entries = [], [], [], []
        for row_index, j in enumerate(joints):
            row = []
            for i, f in enumerate(rotations[j]):
                if f.axis is None:
                    row.append(("quat", len(quats)))
                    entries += [(row_index, i, ("quat", 4 * len(quats) + c), d) for c, d in enumerate(f.dofs)]
                    quats.append(f.dofs)
                else:
                    column = n_q + f.dofs[0] if f.bone else f.dofs[0]
                    row.append(("axis", len(axes)))
                    entries.append((row_index, i, ("axis", len(axes)), column))
                    axes.append((column, f.scale, _skew(np.asarray(f.axis, dtype=np.float64))))
            sources.append(row)
        n_k = len(quats)
        # Stack rows: the identity, then the quaternions, then the axis rotations.
        stack_row = {"quat": 1, "axis": 1 + n_k}
        factor_source = np.zeros((len(joints), max(len(r) for r in sources)), dtype=np.int64)
        for j, row in enumerate(sources):
            factor_source[j, :len(row)] = [stack_row[kind] + k for kind, k in row]
        d_row = {"quat": 0, "axis": 4 * n_k}
        return cls(
            quat_dofs=np.array(quats, dtype=np.int64).reshape(-1, 4),
            axis_column=np.array([a[0] for a in axes], dtype=np.int64),
            axis_scale=np.array([a[1] for a in axes], dtype=np.float64),
            axis_skew=np.array([a[2] for a in axes]).reshape(-1, 3, 3),
            axis_skew2=np.array([a[2] @ a[2] for a in axes]).reshape(-1, 3, 3),
            factor_source=factor_source,
            entry_joint=np.array([e[0] for e in entries], dtype=np.int64),
            entry_factor=np.array([e[1] for e in entries], dtype=np.int64),
            entry_source=np.array([d_row[e[2][0]] + e[2][1] for e in entries], dtype=np.int64),
            entry_column=np.array([e[3] for e in entries], dtype=np.int64),
            alone=np.array([len(sources[e[0]]) == 1 for e in entries], dtype=bool))

    def evaluate(self, x: np.ndarray, derivatives: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """The local rotations R (P, n, 3, 3) of the table's joints for DOFs x (P, Q + B) =
        [q | b] and, if ``derivatives``, their derivatives dR (P, E, 3, 3), one per table entry
        (else None)."""
        n_p = len(x)
        # Quaternions, then axis rotations (either may be absent from a subset of the joints).
        parts, d_parts = [np.broadcast_to(np.eye(3), (n_p, 1, 3, 3))], []
        if len(self.quat_dofs):
            quat, d_quat = quaternion_offset(x[:, self.quat_dofs].reshape(-1, 4))
            parts.append(quat.reshape(n_p, -1, 3, 3))
            d_parts.append(d_quat.reshape(n_p, -1, 3, 3))
        if len(self.axis_column):
            angle = self.axis_scale * x[:, self.axis_column]                    # (P, A)
            s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
            axis_rot = np.eye(3) + s * self.axis_skew + (1.0 - c) * self.axis_skew2
            parts.append(axis_rot)
            d_parts.append(self.axis_scale[:, None, None] * (self.axis_skew @ axis_rot))
        factors = np.concatenate(parts, axis=1)[:, self.factor_source]         # (P, n, F, 3, 3)
        n_f = factors.shape[2]
        # Products of the factors before and after each one: R = before_i F_i after_i.
        before = [factors[:, :, 0]]
        for i in range(1, n_f):
            before.append(before[-1] @ factors[:, :, i])
        rot = before[-1]
        if not derivatives:
            return rot, None
        d_stack = np.concatenate(d_parts, axis=1)
        if self.alone.all():
            return rot, d_stack[:, self.entry_source]
        d_rot = np.empty((n_p, len(self.entry_joint), 3, 3))
        d_rot[:, self.alone] = d_stack[:, self.entry_source[self.alone]]
        inner = ~self.alone
        after = [np.broadcast_to(np.eye(3), factors.shape[:2] + (3, 3))]
        for i in range(n_f - 1, 0, -1):
            after.append(factors[:, :, i] @ after[-1])
        before = np.stack([after[0]] + before[:-1], axis=2)                      # (P, n, F, 3, 3)
        after = np.stack(after[::-1], axis=2)
        j, f = self.entry_joint[inner], self.entry_factor[inner]
        d_rot[:, inner] = before[:, j, f] @ d_stack[:, self.entry_source[inner]] @ after[:, j, f]
        return rot, d_rot

