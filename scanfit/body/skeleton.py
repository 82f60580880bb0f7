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
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from scanfit.errors import ScanfitError

# Polar vectors mirror across x = 0 by negating x; rotation axes (pseudo-vectors) by negating
# y and z, so that the same angle on the mirrored axis gives the mirror-image motion.
_MIRROR_POINT = np.array([-1.0, 1.0, 1.0])
_MIRROR_AXIS = np.array([1.0, -1.0, -1.0])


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
    def from_assets(cls, assets) -> "Skeleton":
        """The skeleton of the MakeHuman base mesh (``assets``: :class:`MakeHumanAssets`)."""
        return cls.from_joint_centres(assets.joint_cube_centres())

    @classmethod
    def from_joint_centres(cls, centres: Mapping[str, np.ndarray]) -> "Skeleton":
        """Build the skeleton whose rest pose puts every joint at ``centres`` (cube name -> (3,) m).

        Axes and rest bones come from this geometry; left and right are made exact mirror
        images first (left := mean of left and mirrored right), as the DOFs are shared.
        """
        return _build(_symmetrised(centres))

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


# --- the hierarchy ----------------------------------------------------------------------------
# (name, parent, cube, kind, offset) for the mid-plane and left joints; right joints mirror the
# left ones. offset: (mode, bone DOF prefix) with mode 'length' (along the rest bone) or 'xyz'
# (three components); the prefix names the shared DOFs, so the shoulder's twist frames reuse
# the shoulder's offset. None: no offset (the root, whose translation is pose, and the forearm
# twist frames, which sit at the elbow).
_JOINTS = (
    ("root", None, "joint-pelvis", "root", None),
    ("waist", "root", "joint-spine-3", "ball", ("length", "waist")),
    ("back", "waist", "joint-spine-2", "ball", ("length", "back")),
    ("neck", "back", "joint-neck", "ball", ("length", "neck")),
    ("head", "neck", "joint-head", "ball", ("length", "head")),
    ("clavicle_l", "back", "joint-l-clavicle", "ball", ("xyz", "clavicle")),
    ("shoulder_l", "clavicle_l", "joint-l-shoulder", "shoulder", ("length", "shoulder")),
    ("shoulder_twist50_l", "clavicle_l", "joint-l-shoulder", "shoulder_twist", ("length", "shoulder")),
    ("shoulder_twist100_l", "clavicle_l", "joint-l-shoulder", "shoulder_twist", ("length", "shoulder")),
    ("elbow_l", "shoulder_twist100_l", "joint-l-elbow", "hinge", ("length", "elbow")),
    ("forearm_twist50_l", "elbow_l", "joint-l-elbow", "twist", None),
    ("forearm_twist100_l", "elbow_l", "joint-l-elbow", "twist", None),
    ("wrist_l", "forearm_twist100_l", "joint-l-hand", "ball", ("length", "wrist")),
    ("hip_l", "root", "joint-l-upper-leg", "ball", ("xyz", "hip")),
    ("knee_l", "hip_l", "joint-l-knee", "hinge", ("length", "knee")),
    ("ankle_l", "knee_l", "joint-l-ankle", "ball", ("length", "ankle")),
)
_TWIST_FRACTION = {"shoulder_twist50": 0.5, "shoulder_twist100": 1.0,
                   "forearm_twist50": 0.5, "forearm_twist100": 1.0}


def _side(name: str) -> str | None:
    return name[-1] if name.endswith(("_l", "_r")) else None


def _base(name: str) -> str:
    return name[:-2] if _side(name) else name


def _mirror_name(name: str) -> str:
    side = _side(name)
    return name if side is None else name[:-1] + ("r" if side == "l" else "l")


def _mirror_cube(cube: str) -> str:
    return cube.replace("joint-l-", "joint-r-")


def _symmetrised(centres: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    cubes = {cube for _, _, cube, _, _ in _JOINTS}
    needed = cubes | {_mirror_cube(c) for c in cubes}
    missing = sorted(needed - set(centres))
    if missing:
        raise ScanfitError(f"skeleton: joint centres missing for {', '.join(missing)}")
    out = {}
    for cube in cubes:
        c = np.asarray(centres[cube], dtype=np.float64)
        if "joint-l-" in cube:
            left = 0.5 * (c + _MIRROR_POINT * np.asarray(centres[_mirror_cube(cube)], float))
            out[cube], out[_mirror_cube(cube)] = left, _MIRROR_POINT * left
        else:
            out[cube] = np.array([0.0, c[1], c[2]])
    return out


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    if n < 1e-9:
        raise ScanfitError("skeleton: degenerate joint geometry (coincident joint centres)")
    return v / n


def _left_axes(c: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Fixed rotation axes of the left limbs, from the rest geometry."""
    shoulder, elbow, wrist = c["joint-l-shoulder"], c["joint-l-elbow"], c["joint-l-hand"]
    hip, knee, ankle = c["joint-l-upper-leg"], c["joint-l-knee"], c["joint-l-ankle"]
    humerus = _unit(elbow - shoulder)
    forearm = _unit(wrist - elbow)
    shank = _unit(ankle - knee)
    # The rest arm is bent (~45 degrees), so its plane is well defined; u x v makes a positive
    # angle bend the forearm away from the humeral direction, i.e. flex.
    elbow_flex = _unit(np.cross(humerus, forearm))
    # The rest leg is almost straight, so the knee axis is the body's lateral axis made
    # perpendicular to the shank; positive flexion swings the shank backwards (-z).
    lateral = np.array([1.0, 0.0, 0.0])
    knee_flex = _unit(lateral - lateral @ shank * shank)
    # Abduction swings the arm in the frontal plane (about the forward axis), elevation swings
    # it forwards (about the axis perpendicular to both); twist is about the humerus.
    forward = np.array([0.0, 0.0, 1.0])
    abduction = _unit(forward - forward @ humerus * humerus)
    return {
        "shoulder_elevation": _unit(np.cross(humerus, abduction)),
        "shoulder_abduction": abduction,
        "shoulder_twist": humerus,
        "elbow_flexion": elbow_flex,
        "elbow_carrying": _outward_carrying(elbow_flex, forearm),
        "forearm_twist": forearm,
        "knee_flexion": knee_flex,
        "knee_carrying": _outward_carrying(knee_flex, shank),
    }


def _outward_carrying(flexion: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """Left carrying axis, perpendicular to flexion and twist, signed so that a positive angle
    swings the distal segment away from the body (valgus, +x on the left)."""
    axis = _unit(np.cross(flexion, twist))
    # A rotation about f x t moves the twist axis towards -f.
    return axis if flexion[0] < 0 else -axis


class _DofTable:
    """Name -> index registry, so shared DOFs (left/right bones, twist angles) get one slot."""

    def __init__(self):
        self.names: list[str] = []

    def add(self, name: str) -> int:
        if name not in self.names:
            self.names.append(name)
        return self.names.index(name)


def _build(c: dict[str, np.ndarray]) -> Skeleton:
    axes_left = _left_axes(c)
    joints = list(_JOINTS) + [(_mirror_name(n), _mirror_name(p), _mirror_cube(cube), k, o)
                              for n, p, cube, k, o in _JOINTS if _side(n) == "l"]
    names = [j[0] for j in joints]
    order = _topological(names, [j[1] for j in joints])
    joints = [joints[i] for i in order]
    names = [j[0] for j in joints]

    pose, bone = _DofTable(), _DofTable()
    rest_bone: dict[int, float] = {}
    parents, kinds, mirrors, cubes = [], [], [], []
    pose_slices, bone_dofs, offset_axes, offset_dofs, rotations = [], [], [], [], []

    for name, parent, cube, kind, offset in joints:
        side = _side(name)
        flip = _MIRROR_AXIS if side == "r" else np.ones(3)

        def axis(key: str) -> tuple[float, float, float]:
            return tuple(axes_left[key] * flip)

        parents.append(-1 if parent is None else names.index(parent))
        kinds.append(kind)
        mirrors.append(names.index(_mirror_name(name)))
        cubes.append(cube)

        # Offsets are shared by DOF name between sides; x components flip on the right.
        axes_o, dofs_o = np.zeros((0, 3)), ()
        if offset is not None:
            mode, dof = offset
            rel = c[cube] - c[joints[parents[-1]][2]]
            if mode == "length":
                length = float(np.linalg.norm(rel))
                k = bone.add(f"{dof}.offset")
                rest_bone[k] = length
                axes_o, dofs_o = (rel / length)[None, :], (k,)
            else:
                sign = _MIRROR_POINT if side == "r" else np.ones(3)
                dofs_o = tuple(bone.add(f"{dof}.offset_{a}") for a in "xyz")
                rest_bone.update({k: float(rel[a] * sign[a]) for a, k in enumerate(dofs_o)})
                axes_o = np.diag(sign)

        translation = [pose.add(f"root.t{a}") for a in "xyz"] if kind == "root" else []
        if kind in ("root", "ball"):
            factors = (RotationFactor(tuple(pose.add(f"{name}.q{i}") for i in "wxyz")),)
        elif kind in ("shoulder", "shoulder_twist"):
            sh = "shoulder_" + side
            factors = (RotationFactor((pose.add(f"{sh}.elevation"),), axis("shoulder_elevation")),
                       RotationFactor((pose.add(f"{sh}.abduction"),), axis("shoulder_abduction")))
            if kind == "shoulder_twist":
                factors += (RotationFactor((pose.add(f"{sh}.twist"),), axis("shoulder_twist"),
                                           scale=_TWIST_FRACTION[_base(name)]),)
        elif kind == "hinge":
            part = _base(name)
            carry = bone.add(f"{name}.carrying")
            rest_bone[carry] = 0.0
            factors = (RotationFactor((pose.add(f"{name}.flexion"),), axis(f"{part}_flexion")),
                       RotationFactor((carry,), axis(f"{part}_carrying"), bone=True))
        else:  # forearm twist
            factors = (RotationFactor((pose.add(f"forearm_{side}.twist"),), axis("forearm_twist"),
                                      scale=_TWIST_FRACTION[_base(name)]),)

        reads = translation + [d for f in factors for d in f.dofs if not f.bone]
        pose_slices.append(slice(min(reads), max(reads) + 1))
        bone_dofs.append(tuple(sorted(set(dofs_o) | {d for f in factors if f.bone for d in f.dofs})))
        offset_axes.append(np.asarray(axes_o, dtype=np.float64).reshape(-1, 3))
        offset_dofs.append(tuple(dofs_o))
        rotations.append(factors)

    return Skeleton(
        joint_names=tuple(names), parents=tuple(parents), kinds=tuple(kinds),
        joint_mirror=tuple(mirrors), cube_names=tuple(cubes),
        pose_dof_names=tuple(pose.names), bone_dof_names=tuple(bone.names),
        pose_slices=tuple(pose_slices), bone_dofs=tuple(bone_dofs),
        offset_axes=tuple(offset_axes), offset_dofs=tuple(offset_dofs),
        rotations=tuple(rotations), root_position=c["joint-pelvis"].copy(),
        rest_bone_values=np.array([rest_bone[k] for k in range(len(bone.names))]),
    )


def _topological(names: list[str], parents: list[str | None]) -> list[int]:
    """Depth-first order from the root, children in the order they are listed."""
    children: dict[str | None, list[int]] = {}
    for i, p in enumerate(parents):
        children.setdefault(p, []).append(i)
    order, stack = [], list(reversed(children[None]))
    while stack:
        i = stack.pop()
        order.append(i)
        stack.extend(reversed(children.get(names[i], [])))
    return order


# --- rotations ------------------------------------------------------------------------------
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
class _Rotations:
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
    def of(cls, sk: Skeleton, joints: tuple[int, ...]) -> "_Rotations":
        n_q = sk.n_pose_dofs
        quats, axes, sources, entries = [], [], [], []
        for row_index, j in enumerate(joints):
            row = []
            for i, f in enumerate(sk.rotations[j]):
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


@dataclass(frozen=True, eq=False)
class _Layout:
    """A skeleton's tables for batched FK: every joint's :class:`_Rotations` (``rotations``),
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

    rotations: _Rotations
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
    subsets: dict = field(default_factory=dict)     # joints -> their _Rotations

    @classmethod
    def of(cls, sk: Skeleton) -> "_Layout":
        n_j, n_q, n_b = sk.n_joints, sk.n_pose_dofs, sk.n_bone_dofs
        rotations = _Rotations.of(sk, tuple(range(n_j)))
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

    def rotations_of(self, skeleton: Skeleton, joints: tuple[int, ...]) -> _Rotations:
        """The :class:`_Rotations` of a subset of the joints, built once."""
        if joints not in self.subsets:
            self.subsets[joints] = _Rotations.of(skeleton, joints)
        return self.subsets[joints]


def fk_layout(skeleton: Skeleton) -> _Layout:
    """The skeleton's :class:`_Layout`, built once (kept on the frozen instance)."""
    layout = skeleton.__dict__.get("_fk_layout")
    if layout is None:
        layout = _Layout.of(skeleton)
        object.__setattr__(skeleton, "_fk_layout", layout)
    return layout


def _local_rotations(table: _Rotations, x: np.ndarray, derivatives: bool):
    """The local rotations R (P, n, 3, 3) of the joints of ``table`` for DOFs x (P, Q + B) =
    [q | b] and, if ``derivatives``, their derivatives dR (P, E, 3, 3), one per table entry
    (else None)."""
    n_p = len(x)
    # Quaternions, then axis rotations (either may be absent from a subset of the joints).
    parts, d_parts = [np.broadcast_to(np.eye(3), (n_p, 1, 3, 3))], []
    if len(table.quat_dofs):
        quat, d_quat = quaternion_offset(x[:, table.quat_dofs].reshape(-1, 4))
        parts.append(quat.reshape(n_p, -1, 3, 3))
        d_parts.append(d_quat.reshape(n_p, -1, 3, 3))
    if len(table.axis_column):
        angle = table.axis_scale * x[:, table.axis_column]                    # (P, A)
        s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
        axis_rot = np.eye(3) + s * table.axis_skew + (1.0 - c) * table.axis_skew2
        parts.append(axis_rot)
        d_parts.append(table.axis_scale[:, None, None] * (table.axis_skew @ axis_rot))
    factors = np.concatenate(parts, axis=1)[:, table.factor_source]         # (P, n, F, 3, 3)
    n_f = factors.shape[2]
    # Products of the factors before and after each one: R = before_i F_i after_i.
    before = [factors[:, :, 0]]
    for i in range(1, n_f):
        before.append(before[-1] @ factors[:, :, i])
    rot = before[-1]
    if not derivatives:
        return rot, None
    d_stack = np.concatenate(d_parts, axis=1)
    if table.alone.all():
        return rot, d_stack[:, table.entry_source]
    d_rot = np.empty((n_p, len(table.entry_joint), 3, 3))
    d_rot[:, table.alone] = d_stack[:, table.entry_source[table.alone]]
    inner = ~table.alone
    after = [np.broadcast_to(np.eye(3), factors.shape[:2] + (3, 3))]
    for i in range(n_f - 1, 0, -1):
        after.append(factors[:, :, i] @ after[-1])
    before = np.stack([after[0]] + before[:-1], axis=2)                      # (P, n, F, 3, 3)
    after = np.stack(after[::-1], axis=2)
    j, f = table.entry_joint[inner], table.entry_factor[inner]
    d_rot[:, inner] = before[:, j, f] @ d_stack[:, table.entry_source[inner]] @ after[:, j, f]
    return rot, d_rot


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
    rot, d_rot = _local_rotations(lay.rotations, x, derivatives)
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
    rots = _local_rotations(fk_layout(skeleton).rotations, _pose_only(skeleton, flat), False)[0]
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
    rot, d_entries = _local_rotations(table, _pose_only(skeleton, q), True)
    column = table.entry_column
    d_rot = np.zeros((len(q), n_q, 3, 3))
    pose = column < n_q
    d_rot[:, column[pose]] = d_entries[:, pose]
    return rot[:, 0], d_rot
