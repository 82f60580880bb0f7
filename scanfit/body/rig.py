"""The joints of the skeleton (§2.1, Fig. 1) and its construction from the rest geometry.

The hierarchy is MakeHuman's ``game_engine`` rig without fingers and toes. Each joint's bone
offset is linear in the bone DOFs (a length along the rest bone direction, or x/y/z components
for hips and clavicles), and its rotation is a product of :class:`RotationFactor` s by kind:
the root and ball joints a quaternion; the shoulder three Euler angles, its twist driving the
sibling frames ``shoulder_twist50`` (half the twist) and ``shoulder_twist100`` (the full
twist); hinges (elbow, knee) a flexion angle and a carrying angle (a bone DOF, §2.1); the
forearm twist frames a fraction of one twist angle (§2.2, Fig. 2a). Fixed axes come from the
rest geometry of the left limbs; the right side mirrors them.

Left and right share their bone DOFs through mirrored axes, except the carrying angles
(§4.1.5). Axes: MakeHuman's, y up, the body faces +z, its left is +x.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from scanfit.body.rotations import RotationFactor
from scanfit.errors import ScanfitError

# Polar vectors mirror across x = 0 by negating x; rotation axes (pseudo-vectors) by negating
# y and z, so that the same angle on the mirrored axis gives the mirror-image motion.
_MIRROR_POINT = np.array([-1.0, 1.0, 1.0])
_MIRROR_AXIS = np.array([1.0, -1.0, -1.0])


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
    knee, ankle = c["joint-l-knee"], c["joint-l-ankle"]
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


_Joint = tuple  # (name, parent, cube, kind, offset), as in _JOINTS


def _ordered_joints() -> list[_Joint]:
    """Every joint, the right ones mirrored from the left, in topological order."""
    joints = list(_JOINTS) + [(_mirror_name(n), _mirror_name(p), _mirror_cube(cube), k, o)
                              for n, p, cube, k, o in _JOINTS if _side(n) == "l"]
    order = _topological([j[0] for j in joints], [j[1] for j in joints])
    return [joints[i] for i in order]


def _offset(offset: tuple[str, str] | None, rel: np.ndarray | None, side: str | None,
            bone: _DofTable, rest_bone: dict[int, float]) -> tuple[np.ndarray, tuple[int, ...]]:
    """A joint's offset axes (n, 3) and bone DOFs (n,), registering the DOFs and their rest
    values; rel (3,) is the joint's rest position relative to its parent, metres.

    Offsets are shared by DOF name between sides; x components flip on the right.
    """
    if offset is None:
        return np.zeros((0, 3)), ()
    mode, dof = offset
    if mode == "length":
        length = float(np.linalg.norm(rel))
        k = bone.add(f"{dof}.offset")
        rest_bone[k] = length
        return (rel / length)[None, :], (k,)
    sign = _MIRROR_POINT if side == "r" else np.ones(3)
    dofs = tuple(bone.add(f"{dof}.offset_{a}") for a in "xyz")
    rest_bone.update({k: float(rel[a] * sign[a]) for a, k in enumerate(dofs)})
    return np.diag(sign), dofs


def _factors(name: str, kind: str, axes: dict[str, tuple[float, float, float]], pose: _DofTable,
             bone: _DofTable, rest_bone: dict[int, float]) -> tuple[RotationFactor, ...]:
    """A joint's rotation factors by kind, registering their DOFs; axes: the joint's side's."""
    side = _side(name)
    if kind in ("root", "ball"):
        return (RotationFactor(tuple(pose.add(f"{name}.q{i}") for i in "wxyz")),)
    if kind in ("shoulder", "shoulder_twist"):
        sh = "shoulder_" + side
        factors = (RotationFactor((pose.add(f"{sh}.elevation"),), axes["shoulder_elevation"]),
                   RotationFactor((pose.add(f"{sh}.abduction"),), axes["shoulder_abduction"]))
        if kind == "shoulder_twist":
            factors += (RotationFactor((pose.add(f"{sh}.twist"),), axes["shoulder_twist"],
                                       scale=_TWIST_FRACTION[_base(name)]),)
        return factors
    if kind == "hinge":
        part = _base(name)
        carry = bone.add(f"{name}.carrying")
        rest_bone[carry] = 0.0
        return (RotationFactor((pose.add(f"{name}.flexion"),), axes[f"{part}_flexion"]),
                RotationFactor((carry,), axes[f"{part}_carrying"], bone=True))
    # forearm twist
    return (RotationFactor((pose.add(f"forearm_{side}.twist"),), axes["forearm_twist"],
                           scale=_TWIST_FRACTION[_base(name)]),)


def skeleton_fields(centres: Mapping[str, np.ndarray]) -> dict[str, object]:
    """The fields of the :class:`~scanfit.body.skeleton.Skeleton` whose rest pose puts every
    joint at ``centres`` (cube name -> (3,) metres), left and right made exact mirror images
    first (left := mean of left and mirrored right), as the DOFs are shared."""
    c = _symmetrised(centres)
    axes_left = _left_axes(c)
    joints = _ordered_joints()
    names = [j[0] for j in joints]
    pose, bone = _DofTable(), _DofTable()
    rest_bone: dict[int, float] = {}
    parents, kinds, mirrors, cubes = [], [], [], []
    pose_slices, bone_dofs, offset_axes, offset_dofs, rotations = [], [], [], [], []
    for name, parent, cube, kind, offset in joints:
        side = _side(name)
        parents.append(-1 if parent is None else names.index(parent))
        kinds.append(kind)
        mirrors.append(names.index(_mirror_name(name)))
        cubes.append(cube)
        rel = None if parent is None else c[cube] - c[joints[parents[-1]][2]]
        axes_o, dofs_o = _offset(offset, rel, side, bone, rest_bone)
        translation = [pose.add(f"root.t{a}") for a in "xyz"] if kind == "root" else []
        flip = _MIRROR_AXIS if side == "r" else np.ones(3)
        axes = {key: tuple(axis * flip) for key, axis in axes_left.items()}
        factors = _factors(name, kind, axes, pose, bone, rest_bone)
        reads = translation + [d for f in factors for d in f.dofs if not f.bone]
        pose_slices.append(slice(min(reads), max(reads) + 1))
        bone_dofs.append(tuple(sorted(set(dofs_o) | {d for f in factors if f.bone for d in f.dofs})))
        offset_axes.append(np.asarray(axes_o, dtype=np.float64).reshape(-1, 3))
        offset_dofs.append(tuple(dofs_o))
        rotations.append(factors)
    return dict(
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

