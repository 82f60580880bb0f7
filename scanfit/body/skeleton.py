"""The articulated skeleton of Allen et al. 2006 (§2.1, §2.2, Fig. 1) and its forward kinematics.

The hierarchy is MakeHuman's ``game_engine`` rig without fingers and toes, re-parametrised the
way the paper does it. Every joint j has a world frame ``M_{q,b,j}`` (a 4x4 rigid transform,
metres) built as ``M_parent @ T(offset_j(b)) @ R_j(q, b)``:

- ``offset_j`` is the joint's translation from its parent, linear in the bone DOFs ``b``
  (a length along the rest bone direction, or x/y/z components for hips and clavicles);
- ``R_j`` is a product of rotation factors: a quaternion (4 pose DOFs, the rotation of the
  normalised quaternion ``(1 + d0, d1, d2, d3)``, so that q = 0 is the identity), or a
  rotation about a fixed axis by ``scale * dof`` where the DOF is a pose angle (elbow and
  knee flexion, shoulder elevation / abduction / twist, forearm twist) or a bone DOF (the
  carrying angles of elbows and knees, §2.1).

At the zero pose with the rest bones every rotation is the identity, so the dress frames are
pure translations to the MakeHuman joint cube centres. The shoulder is three Euler angles;
its twist drives two skinning frames, ``shoulder_twist50`` (half the twist) and
``shoulder_twist100`` (the full twist), siblings of the elevation/abduction frame
``shoulder``; the forearm twist likewise drives ``forearm_twist50`` and ``forearm_twist100``,
children of the elbow flexion frame (§2.2, Fig. 2a). Every joint is a skinning frame.

Left and right share their bone DOFs through mirrored axes, except the carrying angles
(§4.1.5). Axes: MakeHuman's, y up, the body faces +z, its left is +x.

The joints and their construction from the rest geometry are :mod:`scanfit.body.rig`; the
rotation factors and their batched evaluation :mod:`scanfit.body.rotations`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from scanfit.body.rig import skeleton_fields
from scanfit.body.rotations import RotationFactor, RotationTable
from scanfit.body.source import BodySource
from scanfit.errors import ScanfitError


@dataclass(frozen=True, eq=False)
class Skeleton:
    """The skeleton's structure, DOF tables and rest bones.

    joint_names: (J,) names, in topological order (a parent comes before its children).
    parents: (J,) parent index, -1 for the root.
    kinds: (J,) 'root', 'ball', 'shoulder', 'shoulder_twist', 'hinge' or 'twist'.
    joint_mirror: (J,) index of the mirror-image joint (itself on the mid-plane).
    cube_names: (J,) MakeHuman joint cube whose centre is the joint centre at rest.
    pose_dof_names: (Q,), bone_dof_names: (B,).
    pose_slices: (J,) the contiguous pose DOFs each joint reads (twist frames read the
        shoulder's three angles or the forearm twist angle they share).
    bone_dofs: (J,) indices of the bone DOFs each joint reads (shared left/right).
    offset_axes: (J,) arrays (len(offset_dofs[j]), 3): offset_j = offset_axes[j].T @ b[offset_dofs[j]].
    offset_dofs: (J,) bone DOF indices of each joint's offset.
    rotations: (J,) tuples of :class:`RotationFactor`, applied left to right.
    root_position: (3,) metres, the root's position at the zero pose (root translation is pose).
    rest_bone_values: (B,) the rest bones b̄ (metres, radians).
    """

    joint_names: tuple[str, ...]
    parents: tuple[int, ...]
    kinds: tuple[str, ...]
    joint_mirror: tuple[int, ...]
    cube_names: tuple[str, ...]
    pose_dof_names: tuple[str, ...]
    bone_dof_names: tuple[str, ...]
    pose_slices: tuple[slice, ...]
    bone_dofs: tuple[tuple[int, ...], ...]
    offset_axes: tuple[np.ndarray, ...]
    offset_dofs: tuple[tuple[int, ...], ...]
    rotations: tuple[tuple[RotationFactor, ...], ...]
    root_position: np.ndarray
    rest_bone_values: np.ndarray

    @property
    def skinning_frames(self) -> tuple[str, ...]:
        """Names of the skinning frames: every joint is one (columns of the weights s)."""
        return self.joint_names

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def n_pose_dofs(self) -> int:
        return len(self.pose_dof_names)

    @property
    def n_bone_dofs(self) -> int:
        return len(self.bone_dof_names)

    def index(self, joint: str) -> int:
        """Index of a joint by name."""
        return self.joint_names.index(joint)

    def rest_bones(self) -> np.ndarray:
        """(B,) float64 rest bones b̄: reproduce the MakeHuman joint centres, carrying angles 0."""
        return self.rest_bone_values.copy()

    def zero_pose(self) -> np.ndarray:
        """(Q,) float64 zeros: the dress pose q̄ (every rotation the identity, no root offset)."""
        return np.zeros(self.n_pose_dofs)

    @classmethod
    def from_assets(cls, assets: BodySource) -> "Skeleton":
        """The skeleton of the MakeHuman base mesh (``assets``: a :class:`BodySource`)."""
        return cls.from_joint_centres(assets.joint_cube_centres())

    @classmethod
    def from_joint_centres(cls, centres: Mapping[str, np.ndarray]) -> "Skeleton":
        """Build the skeleton whose rest pose puts every joint at ``centres`` (cube name -> (3,) m).

        Axes and rest bones come from this geometry; left and right are made exact mirror
        images first (left := mean of left and mirrored right), as the DOFs are shared.
        """
        return cls(**skeleton_fields(centres))

    def bones_from_joint_centres(self, centres: Mapping[str, np.ndarray],
                                 iterations: int = 20) -> np.ndarray:
        """(B,) bones b whose zero pose, up to a root translation, best fits ``centres``.

        centres: cube name -> (3,) metres (a subset is fine, e.g. a MakeHuman body with macro
        targets applied). Least squares over b and the root translation, Gauss-Newton because
        the carrying angles enter nonlinearly; starts from the rest bones.
        """
        rows = [j for j, c in enumerate(self.cube_names) if c in centres]
        if not rows:
            raise ScanfitError("bones_from_joint_centres: none of the skeleton's joint cubes given")
        target = np.stack([np.asarray(centres[self.cube_names[j]], float) for j in rows])
        translation = slice(0, 3)  # the root's translation DOFs come first
        b = self.rest_bones()
        q = self.zero_pose()[None]
        for _ in range(iterations):
            frames, dq, db = forward_kinematics_jacobian(self, q, b)
            residual = (frames[0, rows, :3, 3] - target).ravel()
            jac = np.concatenate([dq[0, rows, translation, :3, 3], db[0, rows, :, :3, 3]], axis=1)
            jac = jac.transpose(0, 2, 1).reshape(len(rows) * 3, -1)
            step = np.linalg.lstsq(jac, -residual, rcond=None)[0]
            q[0, translation] += step[:3]
            b = b + step[3:]
            if np.abs(step).max() < 1e-13:
                break
        return b


@dataclass(frozen=True, eq=False)
class _Layout:
    """A skeleton's tables for batched FK: every joint's :class:`RotationTable` (``rotations``),
    and what the frames and their derivatives need.

    Translations, T of them: ``shift_joint``, ``shift_column`` (of x = [q | b]) and the unit
    ``shift_axis`` (T, 3) along which the DOF moves the joint in its parent's frame (bone
    offsets, and the root's translation in the world). offsets (J, 3, B): offset_j =
    offsets[j] @ b. levels: (joints, parents) by tree depth, the root's level left out.

    Every motion g (the E rotation entries, then the T shifts; row E + T is a zero motion that
    pads) moves the world frames of its joint's subtree. ``joint_motions`` (J, D): the motions
    moving each joint, padded; ``pair_slot`` the flat (joint, slot) positions of the real
    ones, pose DOFs first (the first ``n_pose_pairs``), and ``pair_flat`` joint * n_columns +
    column of the derivative each is, in dq (pose DOFs) or db.
    """

    rotations: RotationTable
    shift_joint: np.ndarray
    shift_column: np.ndarray
    shift_axis: np.ndarray
    offsets: np.ndarray
    root: int
    parents: np.ndarray
    levels: tuple[tuple[np.ndarray, np.ndarray], ...]
    joint_motions: np.ndarray
    pair_slot: np.ndarray
    pair_flat: np.ndarray
    n_pose_pairs: int
    subsets: dict = field(default_factory=dict)     # joints -> their RotationTable

    @classmethod
    def of(cls, sk: Skeleton) -> "_Layout":
        n_j, n_q, n_b = sk.n_joints, sk.n_pose_dofs, sk.n_bone_dofs
        rotations = RotationTable.of(sk.rotations, n_q, tuple(range(n_j)))
        root = sk.kinds.index("root")
        shifts = [(root, a, np.eye(3)[a]) for a in range(3)]    # the root's translation DOFs come first
        offsets = np.zeros((n_j, 3, n_b))
        for j in range(n_j):
            for axis, k in zip(sk.offset_axes[j], sk.offset_dofs[j]):
                offsets[j, :, k] = axis
                shifts.append((j, n_q + k, axis))
        parents = np.asarray(sk.parents, dtype=np.int64)

        # Each motion moves its joint and every descendant.
        subtree = np.eye(n_j, dtype=bool)                       # subtree[a, j]: a is j or an ancestor
        for j in range(n_j):                                    # parents come first
            if parents[j] >= 0:
                subtree[:, j] |= subtree[:, parents[j]]
        motion_joint = np.concatenate([rotations.entry_joint, [s[0] for s in shifts]])
        motion_column = np.concatenate([rotations.entry_column, [s[1] for s in shifts]])
        moving = subtree[motion_joint].T                        # (J, motions)
        width = int(moving.sum(axis=1).max())
        joint_motions = np.full((n_j, width), len(motion_joint))
        for j in range(n_j):
            joint_motions[j, :moving[j].sum()] = np.flatnonzero(moving[j])
        pj, slot = np.nonzero(joint_motions < len(motion_joint))
        pc = motion_column[joint_motions[pj, slot]]
        order = np.argsort(pc >= n_q, kind="stable")
        pj, slot, pc = pj[order], slot[order], pc[order]
        is_pose = pc < n_q
        flat = np.where(is_pose, pj * n_q + pc, pj * n_b + (pc - n_q))
        # One derivative per (joint, DOF): a DOF shared by several joints (left and right
        # bones, sibling twist frames) moves disjoint subtrees, so no pair adds to another.
        if len(np.unique(flat[is_pose])) != is_pose.sum() or len(np.unique(flat[~is_pose])) != (~is_pose).sum():
            raise ScanfitError("skeleton: a DOF moves a joint through two of its ancestors")

        depth = np.zeros(n_j, dtype=np.int64)
        for j in range(n_j):
            depth[j] = depth[parents[j]] + 1 if parents[j] >= 0 else 0
        levels = tuple((np.flatnonzero(depth == d), parents[depth == d]) for d in range(1, depth.max() + 1))
        return cls(
            rotations=rotations,
            shift_joint=np.array([s[0] for s in shifts], dtype=np.int64),
            shift_column=np.array([s[1] for s in shifts], dtype=np.int64),
            shift_axis=np.array([s[2] for s in shifts], dtype=np.float64).reshape(-1, 3),
            offsets=offsets, root=root, parents=parents, levels=levels, joint_motions=joint_motions,
            pair_slot=pj * width + slot, pair_flat=flat, n_pose_pairs=int(is_pose.sum()))

    def rotations_of(self, skeleton: Skeleton, joints: tuple[int, ...]) -> RotationTable:
        """The :class:`RotationTable` of a subset of the joints, built once."""
        if joints not in self.subsets:
            self.subsets[joints] = RotationTable.of(skeleton.rotations, skeleton.n_pose_dofs, joints)
        return self.subsets[joints]


def fk_layout(skeleton: Skeleton) -> _Layout:
    """The skeleton's :class:`_Layout`, built once (kept on the frozen instance)."""
    layout = skeleton.__dict__.get("_fk_layout")
    if layout is None:
        layout = _Layout.of(skeleton)
        object.__setattr__(skeleton, "_fk_layout", layout)
    return layout


# --- forward kinematics -----------------------------------------------------------------------
def _fk(skeleton: Skeleton, q: np.ndarray, b: np.ndarray, derivatives: bool):
    q = np.asarray(q, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != skeleton.n_pose_dofs or b.shape != (skeleton.n_bone_dofs,):
        raise ScanfitError(f"forward kinematics: want q (P, {skeleton.n_pose_dofs}) and "
                           f"b ({skeleton.n_bone_dofs},), got {q.shape} and {b.shape}")
    lay = fk_layout(skeleton)
    n_p, n_j, n_q, n_b = len(q), skeleton.n_joints, skeleton.n_pose_dofs, skeleton.n_bone_dofs
    x = np.concatenate([q, np.broadcast_to(b, (n_p, n_b))], axis=1)
    rot, d_rot = lay.rotations.evaluate(x, derivatives)
    frames = np.zeros((n_p, n_j, 4, 4))
    frames[..., :3, :3] = rot
    frames[..., :3, 3] = lay.offsets @ b
    frames[:, lay.root, :3, 3] += skeleton.root_position + q[:, :3]
    frames[..., 3, 3] = 1.0
    parent_rot = rot.copy() if derivatives else None     # the parents' world rotations, below
    # Local frames made world frames in place, level by level (parents are done first).
    for joints, parents in lay.levels:
        frames[:, joints] = frames[:, parents] @ frames[:, joints]
    if not derivatives:
        return frames, None, None
    parent_rot[:] = np.eye(3)
    non_root = lay.parents >= 0
    parent_rot[:, non_root] = frames[:, lay.parents[non_root], :3, :3]
    # Every DOF moves its joint's subtree rigidly: dM_j = G M_j with G = dM_a M_a^-1 (a 4x4
    # with a zero last row) the motion of the joint a it acts on. A rotation factor gives
    # dM_a = [R_p dR, 0]; a translation along the parent's axis u gives dM_a = [0, R_p u].
    e_j = lay.rotations.entry_joint
    omega = parent_rot[:, e_j] @ d_rot @ np.swapaxes(frames[:, e_j, :3, :3], -1, -2)
    motion = np.zeros((n_p, len(e_j) + len(lay.shift_joint) + 1, 4, 4))      # the last one pads
    motion[:, :len(e_j), :3, :3] = omega
    motion[:, :len(e_j), :3, 3] = -(omega @ frames[:, :, :3, 3:][:, e_j])[..., 0]
    motion[:, len(e_j):-1, :3, 3] = (parent_rot[:, lay.shift_joint] @ lay.shift_axis[..., None])[..., 0]
    # All motions of a joint times its frame at once: (D 4, 4) @ (4, 4) products per joint.
    width = lay.joint_motions.shape[1]
    moved = (motion[:, lay.joint_motions].reshape(n_p, n_j, width * 4, 4) @ frames
             ).reshape(n_p, n_j * width, 4, 4)
    dq = np.zeros((n_p, n_j * n_q, 4, 4))
    db = np.zeros((n_p, n_j * n_b, 4, 4))
    split = lay.n_pose_pairs
    dq[:, lay.pair_flat[:split]] = moved[:, lay.pair_slot[:split]]
    db[:, lay.pair_flat[split:]] = moved[:, lay.pair_slot[split:]]
    return frames, dq.reshape(n_p, n_j, n_q, 4, 4), db.reshape(n_p, n_j, n_b, 4, 4)


def forward_kinematics(skeleton: Skeleton, q: np.ndarray, b: np.ndarray) -> np.ndarray:
    """World frames M_{q,b,j}.

    q: (P, Q) poses; b: (B,) bones. Returns (P, J, 4, 4) rigid transforms, metres.
    """
    return _fk(skeleton, q, b, derivatives=False)[0]


def forward_kinematics_jacobian(skeleton: Skeleton, q: np.ndarray, b: np.ndarray
                                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World frames and their analytic derivatives.

    q: (P, Q); b: (B,). Returns frames (P, J, 4, 4), dframes/dq (P, J, Q, 4, 4) and
    dframes/db (P, J, B, 4, 4) (dense; zero where a DOF is not an ancestor's).
    """
    return _fk(skeleton, q, b, derivatives=True)


def dof_support(skeleton: Skeleton) -> tuple[np.ndarray, np.ndarray]:
    """Which DOFs move each joint's world frame: (J, Q) and (J, B) bool, the joint's own and
    its ancestors'. The derivatives of :func:`forward_kinematics_jacobian` are zero elsewhere,
    so a Jacobian built on them may leave those entries out."""
    lay = fk_layout(skeleton)
    n_j, n_q, n_b = skeleton.n_joints, skeleton.n_pose_dofs, skeleton.n_bone_dofs
    pose, bone = np.zeros(n_j * n_q, dtype=bool), np.zeros(n_j * n_b, dtype=bool)
    pose[lay.pair_flat[:lay.n_pose_pairs]] = True
    bone[lay.pair_flat[lay.n_pose_pairs:]] = True
    return pose.reshape(n_j, n_q), bone.reshape(n_j, n_b)


def joint_centres(frames: np.ndarray) -> np.ndarray:
    """Joint centres (..., J, 3) metres: the origins of frames (..., J, 4, 4)."""
    return frames[..., :3, 3]


def rest_joint_centres(skeleton: Skeleton) -> np.ndarray:
    """(J, 3) joint centres, metres, at the dress pose with the rest bones."""
    return joint_centres(forward_kinematics(skeleton, skeleton.zero_pose()[None], skeleton.rest_bones()))[0]


def _pose_only(skeleton: Skeleton, q: np.ndarray) -> np.ndarray:
    """x = [q | 0] (P, Q + B): a pose with the bone DOFs (the carrying angles) at zero."""
    return np.concatenate([q, np.zeros((len(q), skeleton.n_bone_dofs))], axis=1)


def local_rotations(skeleton: Skeleton, q: np.ndarray) -> np.ndarray:
    """Each joint's rotation relative to its parent, (..., J, 3, 3), for poses q (..., Q).

    The carrying angles are left at zero: they do not change the distance between two poses
    (a hinge's relative rotation is conjugated by the same carrying rotation in both).
    """
    q = np.asarray(q, dtype=np.float64)
    flat = q.reshape(-1, q.shape[-1])
    rots = fk_layout(skeleton).rotations.evaluate(_pose_only(skeleton, flat), False)[0]
    return rots.reshape(q.shape[:-1] + (skeleton.n_joints, 3, 3))


def angles(skeleton: Skeleton, qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """Per-joint rotation distance between poses, radians in [0, pi], shape broadcast(...) + (J,).

    qa, qb: (..., Q), broadcast against each other (e.g. (P, 1, Q) against (K, Q) for the
    distances of P poses to K key angles). The distance is the angle of R_a^T R_b of each
    joint's rotation relative to its parent, so a shoulder's 100%-twist joint measures its
    whole three-angle rotation, its elevation/abduction joint only those two angles.
    """
    ra, rb = local_rotations(skeleton, qa), local_rotations(skeleton, qb)
    # 2 asin(|Ra - Rb|_F / sqrt 8) is the rotation angle, and accurate near 0 unlike acos.
    chord = np.linalg.norm(ra - rb, axis=(-2, -1)) / np.sqrt(8.0)
    return 2.0 * np.arcsin(np.clip(chord, 0.0, 1.0))


def local_rotation_jacobian(skeleton: Skeleton, q: np.ndarray, joint: int) -> tuple[np.ndarray, np.ndarray]:
    """One joint's rotation relative to its parent and its derivative wrt the pose.

    q: (P, Q) poses; joint: joint index. Returns R (P, 3, 3), as in :func:`local_rotations`
    (carrying angles at zero), and dR/dq (P, Q, 3, 3), zero outside the joint's pose DOFs.
    """
    q = np.asarray(q, dtype=np.float64)
    n_q = skeleton.n_pose_dofs
    table = fk_layout(skeleton).rotations_of(skeleton, (int(joint),))
    rot, d_entries = table.evaluate(_pose_only(skeleton, q), True)
    column = table.entry_column
    d_rot = np.zeros((len(q), n_q, 3, 3))
    pose = column < n_q
    d_rot[:, column[pose]] = d_entries[:, pose]
    return rot[:, 0], d_rot
