"""The simulator's own skeleton: a MakeHuman rig the model does not use, fitted to a subject's mesh.

The truth is posed with MakeHuman's ``default`` rig (:data:`TRUTH_RIG`), not the
``game_engine`` rig the model's skeleton (:mod:`scanfit.body.rig`) is built from. Of the rigs
the asset wheel ships (``default``, ``cmu_mb``, ``mixamo``, ``game_engine``) it is the most
anatomical: five lumbar/thoracic spine bones instead of three, a three-bone neck, a scapula
bone between clavicle and shoulder, separate pelvis bones to each hip, and split upper arms,
forearms, thighs and shins (twist bones) with their own skinning weights, so the truth's bone
axes, spine bend and twist distribution differ from the model's.

Bone heads and tails sit at the joint-cube centres (or vertex means) of the subject's morphed
HM08 mesh, so every identity carries its own true bones. Since every MakeHuman rig places its
joints from the same joint cubes, each subject's joint centres are also moved relative to its
surface by a per-subject offset (:func:`draw_joint_offsets`) before the bones are built. Each bone's rest
frame follows Blender's bone convention, which is how MPFB defines the rig: the local Y axis
runs from head to tail, and X / Z come from the minimal rotation of Blender's Y axis onto the
bone, turned about it by the bone's ``roll``. Frames are computed in Blender's axes (z up,
the body faces -y) and returned in MakeHuman's (y up, the body faces +z).

Posing is by per-bone local rotations R_b (3, 3), applied in the bone's rest frame:
    G_b = G_parent(b) · (A_parent(b)^-1 · A_b) · [R_b, 0; 0, 1],     G_root = A_root · [R_root, 0]
where A_b is the 4 x 4 rest frame (rotation | head). The skinning transform of a bone is
S_b = G_b · A_b^-1 (identity at rest).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scanfit.io.assets import MakeHumanAssets

# MakeHuman (x, y, z) -> Blender (x, -z, y), and back.
_MH_TO_BLENDER = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
_BLENDER_TO_MH = _MH_TO_BLENDER.T

TRUTH_RIG = "default"

# The game_engine bone each segment of the pose library and of the pose-dependent targets is
# named by (scanfit.world.poses, scanfit.world.posing), and the bone of the default rig whose
# rest frame and direction stand for it: the vertebra or pelvis bone between the same joint
# cubes; of a split limb, the half that meets the elbow or knee (upperarm02 and lowerarm01,
# upperleg02 and lowerleg01), so that the angle between the two is the hinge's flexion.
_DEFAULT_ALIASES = {"Root": "root", "pelvis": "spine05", "spine_01": "spine04", "spine_02": "spine03",
                    "spine_03": "spine02", "neck_01": "neck01", "head": "head"}
for _s, _S in (("l", "L"), ("r", "R")):
    _DEFAULT_ALIASES |= {f"clavicle_{_s}": f"clavicle.{_S}", f"upperarm_{_s}": f"upperarm02.{_S}",
                         f"lowerarm_{_s}": f"lowerarm01.{_S}", f"hand_{_s}": f"wrist.{_S}",
                         f"thigh_{_s}": f"upperleg02.{_S}", f"calf_{_s}": f"lowerleg01.{_S}",
                         f"foot_{_s}": f"foot.{_S}"}
ALIASES: dict[str, dict[str, str]] = {"game_engine": {}, "default": _DEFAULT_ALIASES}

# Per-axis standard deviation (metres) of each joint centre's person-to-person offset from
# where the joint cubes put it, i.e. of where a real joint lies relative to a surface-based
# prediction. 3-D RMS = sqrt(3) * sigma.
# * hip: regression predictions of the hip joint centre err by 1-3 cm (Leardini et al. 1999,
#   J Biomech 32:99, mean 25-30 mm for the classic regressions; Harrington et al. 2007,
#   J Biomech 40:595, 14 mm mean for the best regression on MRI): sigma 10 mm, 3-D RMS 17 mm;
# * glenohumeral centre: regression errors of 1-2 cm (Campbell et al. 2009, J Biomech
#   42:1527): sigma 8 mm, 3-D RMS 14 mm;
# * knee and elbow axes: landmark-based axis location errs by a few mm to 1-2 cm (Della Croce
#   et al. 2005, Gait Posture 21:226, landmark misplacement up to ~2.5 cm): sigma 5 mm;
# * ankle and wrist (malleoli and styloids are palpable close to the joint): sigma 3 mm;
# * clavicle, scapula, spine and neck, whose cubes stand for vertebral and sterno-clavicular
#   joints deep under the skin: sigma 4 mm.
JOINT_OFFSET_SIGMA_M: dict[str, float] = {
    "upper-leg": 0.010, "shoulder": 0.008, "knee": 0.005, "elbow": 0.005, "ankle": 0.003,
    "hand": 0.003, "clavicle": 0.004, "scapula": 0.004,
    "spine-1": 0.004, "spine-2": 0.004, "spine-3": 0.004, "spine-4": 0.004, "neck": 0.004,
}
# Correlation of the left and right offsets: a shared (mirrored) part, e.g. a wider pelvis than
# the surface suggests, plus an independent part per side (prediction errors are reported per
# side, and bilateral skeletal asymmetry is real but smaller than the prediction error).
OFFSET_SIDE_CORRELATION = 0.5


@dataclass(frozen=True)
class Rig:
    """A posable skeleton of B bones in topological order (parents before children).

    names (B,) str; parent (B,) int64 (-1 for the root); head, tail (B, 3) metres;
    frames (B, 3, 3): columns are the bone's local X, Y (head -> tail), Z axes, MakeHuman axes;
    head_joint / tail_joint (B,) the joint-cube names the ends sit at ('' for vertex means);
    rig: the MakeHuman rig's name; aliases: game_engine bone name -> this rig's bone standing
    for it (:meth:`index` resolves them, so code naming game_engine segments works on any rig).
    """

    names: tuple[str, ...]
    parent: np.ndarray
    head: np.ndarray
    tail: np.ndarray
    frames: np.ndarray
    head_joint: tuple[str, ...]
    tail_joint: tuple[str, ...]
    rig: str = "game_engine"
    aliases: dict[str, str] = field(default_factory=dict, compare=False, hash=False)

    def index(self, name: str) -> int:
        """Position of bone ``name`` (this rig's name, or a game_engine alias of it)."""
        if name in self.names:
            return self.names.index(name)
        if name in self.aliases:
            return self.names.index(self.aliases[name])
        raise KeyError(f"rig {self.rig!r} has no bone {name!r}")

    @property
    def rest(self) -> np.ndarray:
        """(B, 4, 4) rest frames A_b."""
        out = np.tile(np.eye(4), (len(self.names), 1, 1))
        out[:, :3, :3] = self.frames
        out[:, :3, 3] = self.head
        return out


def axis_angle_matrix(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) about unit ``axis`` (..., 3) by ``angle`` (...) radians."""
    axis = np.asarray(axis, dtype=np.float64)
    angle = np.asarray(angle, dtype=np.float64)[..., None, None]
    k = np.zeros(axis.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -axis[..., 2], axis[..., 1], -axis[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def rotvec_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3) (axis times angle, radians)."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    angle = np.linalg.norm(rotvec, axis=-1)
    axis = rotvec / np.where(angle > 1e-12, angle, 1.0)[..., None]
    return axis_angle_matrix(axis, angle)


def blender_bone_frame(head: np.ndarray, tail: np.ndarray, roll: float) -> np.ndarray:
    """(3, 3) rest frame of a Blender bone (Blender axes): Blender's ``vec_roll_to_mat3``."""
    y = tail - head
    y = y / np.linalg.norm(y)
    e_y = np.array([0.0, 1.0, 0.0])
    cross = np.cross(e_y, y)
    s, c = np.linalg.norm(cross), float(e_y @ y)
    if s < 1e-9:
        # Blender's special case: a bone along -Y is Y turned half a turn about Z.
        base = np.eye(3) if c > 0 else np.diag([-1.0, -1.0, 1.0])
    else:
        base = axis_angle_matrix(cross / s, np.arctan2(s, c))
    return axis_angle_matrix(y, roll) @ base


# Bones of each rig whose ends are true joint centres: the trunk and limbs, no fingers, toes or face.
_DETAIL_PREFIXES = ("thumb", "index", "middle", "ring", "pinky", "ball")
_DEFAULT_BODY = ("root", "spine05", "spine04", "spine03", "spine02", "spine01", "neck01", "neck02",
                 "neck03", "head") + tuple(
    f"{b}.{s}" for s in "LR" for b in ("clavicle", "shoulder01", "upperarm01", "upperarm02", "lowerarm01",
                                      "lowerarm02", "wrist", "pelvis", "upperleg01", "upperleg02",
                                      "lowerleg01", "lowerleg02", "foot"))


def body_bones(rig: Rig) -> tuple[str, ...]:
    """The bones of ``rig`` whose ends are recorded as true joint centres (trunk and limbs)."""
    if rig.rig == "default":
        return _DEFAULT_BODY
    return tuple(n for n in rig.names if not n.startswith(_DETAIL_PREFIXES))


def _end_position(spec: dict, cubes: dict[str, np.ndarray], vertices: np.ndarray) -> tuple[np.ndarray, str]:
    if spec["strategy"] == "CUBE":
        return cubes[spec["cube_name"]], spec["cube_name"]
    if spec["strategy"] == "VERTEX":
        return vertices[int(spec["vertex_index"])].copy(), ""
    return vertices[np.asarray(spec["vertex_indices"])].mean(axis=0), ""


def draw_joint_offsets(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Joint-cube name -> (3,) offset (metres, MakeHuman axes) of one subject's true joint centre.

    Each joint of :data:`JOINT_OFFSET_SIGMA_M` gets an isotropic Gaussian offset; a sided joint
    (``joint-l-*`` / ``joint-r-*``) mixes a mirrored shared part and its own part with
    correlation :data:`OFFSET_SIDE_CORRELATION`; mid-plane joints move only in the mid-plane
    (y, z), as the spine and neck stay in it.
    """
    shared_w, own_w = np.sqrt(OFFSET_SIDE_CORRELATION), np.sqrt(1.0 - OFFSET_SIDE_CORRELATION)
    out: dict[str, np.ndarray] = {}
    for joint, sigma in JOINT_OFFSET_SIGMA_M.items():
        shared = rng.normal(0.0, sigma, 3)
        left, right = rng.normal(0.0, sigma, 3), rng.normal(0.0, sigma, 3)
        if joint in ("clavicle", "scapula", "shoulder", "elbow", "hand", "upper-leg", "knee", "ankle"):
            out[f"joint-l-{joint}"] = shared_w * shared + own_w * left
            out[f"joint-r-{joint}"] = shared_w * shared * np.array([-1.0, 1.0, 1.0]) + own_w * right
        else:
            out[f"joint-{joint}"] = shared * np.array([0.0, 1.0, 1.0])
    return out


def build_rig(assets: MakeHumanAssets, vertices: np.ndarray, rig: str = TRUTH_RIG,
              joint_offsets: dict[str, np.ndarray] | None = None) -> Rig:
    """Fit MakeHuman rig ``rig`` to a subject's (19158, 3) morphed rest vertices (metres).

    joint_offsets: joint-cube name -> (3,) metres added to that cube's centre before the bones
    are placed (:func:`draw_joint_offsets`), moving every bone end at that cube.
    """
    if rig not in ALIASES:
        raise ValueError(f"unknown rig {rig!r}; choose one of {', '.join(ALIASES)}")
    spec = assets.rig(rig)
    cubes = dict(assets.joint_cube_centres(vertices))
    for cube, offset in (joint_offsets or {}).items():
        cubes[cube] = cubes[cube] + offset
    order: list[str] = []
    pending = dict(spec)
    while pending:
        for name in sorted(pending):
            parent = pending[name]["parent"]
            if parent == "" or parent in order:
                order.append(name)
                del pending[name]
    heads, tails, frames, hj, tj = [], [], [], [], []
    for name in order:
        head, head_cube = _end_position(spec[name]["head"], cubes, vertices)
        tail, tail_cube = _end_position(spec[name]["tail"], cubes, vertices)
        frame_bl = blender_bone_frame(_MH_TO_BLENDER @ head, _MH_TO_BLENDER @ tail, spec[name]["roll"])
        frames.append(_BLENDER_TO_MH @ frame_bl)
        heads.append(head)
        tails.append(tail)
        hj.append(head_cube)
        tj.append(tail_cube)
    parent = np.array([order.index(spec[n]["parent"]) if spec[n]["parent"] else -1 for n in order])
    return Rig(tuple(order), parent, np.asarray(heads), np.asarray(tails), np.asarray(frames),
               tuple(hj), tuple(tj), rig, ALIASES[rig])


def forward_kinematics(rig: Rig, local: np.ndarray) -> np.ndarray:
    """Posed global frames G (B, 4, 4) for local rotations ``local`` (B, 3, 3) (see module doc)."""
    rest = rig.rest
    inv_rest = np.linalg.inv(rest)
    posed = np.empty_like(rest)
    for b, p in enumerate(rig.parent):
        rot = np.eye(4)
        rot[:3, :3] = local[b]
        posed[b] = (rest[b] if p < 0 else posed[p] @ inv_rest[p] @ rest[b]) @ rot
    return posed


def skinning_transforms(rig: Rig, local: np.ndarray) -> np.ndarray:
    """(B, 4, 4) S_b = G_b · A_b^-1: maps rest-space points to posed space for bone b."""
    return forward_kinematics(rig, local) @ np.linalg.inv(rig.rest)
