"""Pose library of the sample world, within human joint limits.

Poses are written as anatomical joint angles (degrees, relative to MakeHuman's rest pose, which
has the arms ~45° down and the elbows ~45° bent) and turned into per-bone local rotations of
the subject's rig (:class:`posing.Pose`). An anatomical rotation is expressed in the body's
rest axes (x to the body's left, y up, z forward) and carried along by the parent bone:
local = F_bᵀ · R_anat · F_b for the bone's rest frame F_b. Left-side angles mirror to the
right by reflecting the rotation across x = 0. Elbow flexion turns about the rig's own elbow
hinge (the lower-arm bone's local X axis), twists about the bone's own axis (local Y).

The library names its segments by ``game_engine`` bones (plus ``spine``, the whole trunk's
bend), and :data:`CHAINS` expresses each segment on the bones of the posed rig: a share of the
segment's body-axis rotations, of its twists (local Y) and of its hinge flexion (local X) per
bone. On the ``default`` rig the trunk's bend and twist spread evenly over its four vertebra
bones (spine04 .. spine01; game_engine: spine_01 .. spine_03), the neck's over neck01 .. neck03,
and a limb's twist is split half and half between its proximal bone and its twist bone
(upperarm01 / upperarm02 and so on), the way the rig's weights expect; so the same angles give
the same pose on either rig, up to the rigs' own joint placement and bone axes.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from scanfit.world.posing import Pose
from scanfit.world.rig import Rig

# Anatomical angle -> (low, high) degrees relative to the rest pose; "_s" angles exist per side.
JOINT_LIMITS: dict[str, tuple[float, float]] = {
    "spine_flex": (-15.0, 30.0),  # bending forward, split over spine_01..03
    "spine_bend": (-15.0, 15.0),  # leaning to the left
    "spine_twist": (-25.0, 25.0),
    "neck_flex": (-25.0, 35.0),
    "neck_twist": (-40.0, 40.0),
    "clavicle_raise_s": (-5.0, 15.0),
    "shoulder_raise_s": (-25.0, 125.0),  # abduction in the frontal plane; +45 is horizontal
    "shoulder_flex_s": (-30.0, 90.0),  # arm forward
    "shoulder_twist_s": (-45.0, 45.0),
    "elbow_flex_s": (-35.0, 95.0),  # -35 is nearly straight, +95 fully flexed (~140° in all)
    "forearm_twist_s": (-40.0, 40.0),
    "wrist_flex_s": (-40.0, 40.0),
    "hip_flex_s": (-15.0, 100.0),  # thigh forward
    "hip_abduct_s": (-10.0, 35.0),
    "hip_twist_s": (-25.0, 25.0),
    "knee_flex_s": (0.0, 130.0),
    "ankle_flex_s": (-20.0, 25.0),  # toes up
}

_X, _Y, _Z = np.eye(3)

# rig -> segment -> ((bone, share of the body-axis rotations, of the twists about local Y, of
# the hinge about local X), ...) in parent-to-child order; a segment not listed is one bone of
# its own name with the whole of every rotation.
_Share = tuple[str, float, float, float]


def _default_chains() -> dict[str, tuple[_Share, ...]]:
    out: dict[str, tuple[_Share, ...]] = {
        "spine": tuple((b, 0.25, 0.25, 0.25) for b in ("spine04", "spine03", "spine02", "spine01")),
        "neck_01": tuple((b, 1 / 3, 1 / 3, 1 / 3) for b in ("neck01", "neck02", "neck03")),
    }
    for s, side in (("l", "L"), ("r", "R")):
        for segment, first, twist in (("upperarm", "upperarm01", "upperarm02"),
                                      ("lowerarm", "lowerarm01", "lowerarm02"),
                                      ("thigh", "upperleg01", "upperleg02")):
            out[f"{segment}_{s}"] = ((f"{first}.{side}", 1.0, 0.5, 1.0), (f"{twist}.{side}", 0.0, 0.5, 0.0))
        for segment, bone in (("clavicle", "clavicle"), ("hand", "wrist"), ("calf", "lowerleg01"),
                              ("foot", "foot")):
            out[f"{segment}_{s}"] = ((f"{bone}.{side}", 1.0, 1.0, 1.0),)
    return out


CHAINS: dict[str, dict[str, tuple[_Share, ...]]] = {
    "game_engine": {"spine": tuple((b, 1 / 3, 1 / 3, 1 / 3) for b in ("spine_01", "spine_02", "spine_03"))},
    "default": _default_chains(),
}


def _limits(angle: str) -> tuple[float, float]:
    key = angle[:-2] + "_s" if angle.endswith(("_l", "_r")) else angle
    return JOINT_LIMITS[key]


def _anatomical_rotations(a: dict[str, float]) -> dict[str, list[tuple[str, np.ndarray, float]]]:
    """Segment (a game_engine bone, or ``spine``) -> ordered (frame, axis, radians) rotations.

    frame is "body" (rest body axes) or "local" (the bone's own axes).
    """
    def get(name: str) -> float:
        return np.radians(a.get(name, 0.0))

    out: dict[str, list[tuple[str, np.ndarray, float]]] = {}
    out["spine"] = [("body", _X, get("spine_flex")), ("body", -_Z, get("spine_bend")),
                    ("local", _Y, get("spine_twist"))]
    out["neck_01"] = [("body", _X, get("neck_flex")), ("local", _Y, get("neck_twist"))]
    for s in ("l", "r"):
        out[f"clavicle_{s}"] = [("body", _Z, get(f"clavicle_raise_{s}"))]
        out[f"upperarm_{s}"] = [("body", _Z, get(f"shoulder_raise_{s}")),
                                ("body", -_X, get(f"shoulder_flex_{s}")),
                                ("local", _Y, get(f"shoulder_twist_{s}"))]
        out[f"lowerarm_{s}"] = [("local", _X, get(f"elbow_flex_{s}")),
                                ("local", _Y, get(f"forearm_twist_{s}"))]
        out[f"hand_{s}"] = [("local", _X, get(f"wrist_flex_{s}"))]
        out[f"thigh_{s}"] = [("body", -_X, get(f"hip_flex_{s}")), ("body", _Z, get(f"hip_abduct_{s}")),
                             ("local", _Y, get(f"hip_twist_{s}"))]
        out[f"calf_{s}"] = [("body", _X, get(f"knee_flex_{s}"))]
        out[f"foot_{s}"] = [("body", -_X, get(f"ankle_flex_{s}"))]
    return out


def _bone_rotation(frame: np.ndarray, right: bool, steps, shares: tuple[float, float, float]) -> np.ndarray:
    """(3, 3) local rotation of one bone of rest frame ``frame`` (3, 3) given its segment's
    (frame, axis, radians) ``steps`` and its (body, twist, hinge) ``shares`` of them."""
    mirror = np.diag([-1.0, 1.0, 1.0])
    local = np.eye(3)
    for kind, axis, angle in steps:
        share = shares[0] if kind == "body" else shares[1] if axis[1] else shares[2]
        if angle == 0 or share == 0:
            continue
        if kind == "body":
            # A left-side body-axis rotation, reflected for the right: R' = M R M.
            body = Rotation.from_rotvec(axis * angle * share).as_matrix()
            if right:
                body = mirror @ body @ mirror
            step = frame.T @ body @ frame
        else:
            # Left and right frames are mirror images with X flipped (MPFB's rolls), so a
            # local rotation mirrors to rotvec (x, -y, -z).
            rv = axis * angle * share * (np.array([1.0, -1.0, -1.0]) if right else 1.0)
            step = Rotation.from_rotvec(rv).as_matrix()
        local = local @ step
    return local


def anatomical_pose(rig: Rig, name: str, angles: dict[str, float]) -> Pose:
    """A :class:`Pose` from anatomical angles (degrees; keys of JOINT_LIMITS, ``_s`` -> ``_l``/``_r``),
    on the bones of ``rig`` (through :data:`CHAINS`).

    Angles outside JOINT_LIMITS are clipped to them. Right-side angles are given as if for the
    left side (e.g. positive shoulder_raise_r raises the right arm too).
    """
    clipped = {k: float(np.clip(v, *_limits(k))) for k, v in angles.items()}
    chains = CHAINS[rig.rig]
    rotations = {}
    for segment, steps in _anatomical_rotations(clipped).items():
        right = segment.endswith("_r")
        for bone, *shares in chains.get(segment, ((segment, 1.0, 1.0, 1.0),)):
            local = _bone_rotation(rig.frames[rig.index(bone)], right, steps, tuple(shares))
            rv = Rotation.from_matrix(local).as_rotvec()
            if np.linalg.norm(rv) > 0:
                rotations[rig.names[rig.index(bone)]] = rv
    return Pose(name, rotations)


def _jitter(rng: np.random.Generator, degrees: float, names: tuple[str, ...]) -> dict[str, float]:
    return {n: float(rng.normal(0.0, degrees)) for n in names}


_BOTH = ("l", "r")


def standing(rig: Rig, rng: np.random.Generator) -> Pose:
    """CAESAR-like standing A-pose: arms straight, ~25° from the body, feet apart; ±2° jitter."""
    a = {}
    for s in _BOTH:
        a |= {f"shoulder_raise_{s}": -15.0, f"elbow_flex_{s}": -30.0, f"hip_abduct_{s}": 4.0,
              f"forearm_twist_{s}": 0.0}
    a = {k: v + rng.normal(0.0, 2.0) for k, v in a.items()}
    return anatomical_pose(rig, "standing", a)


def seated(rig: Rig, rng: np.random.Generator) -> Pose:
    """Seated on a stool: hips and knees at ~90°, hands resting towards the thighs; ±3° jitter."""
    a = {"spine_flex": 8.0}
    for s in _BOTH:
        a |= {f"hip_flex_{s}": 88.0, f"knee_flex_{s}": 88.0, f"hip_abduct_{s}": 6.0,
              f"shoulder_raise_{s}": -20.0, f"shoulder_flex_{s}": 25.0, f"elbow_flex_{s}": 35.0}
    a = {k: v + rng.normal(0.0, 3.0) for k, v in a.items()}
    return anatomical_pose(rig, "seated", a)


def random_pose(rig: Rig, rng: np.random.Generator, name: str, kind: str = "any") -> Pose:
    """A varied pose within JOINT_LIMITS.

    kind: "any" (every angle Beta(2, 2)-distributed over its range, legs kept near standing so
    the body does not float), "bent-elbows" (both elbows flexed 80-95° beyond rest, i.e.
    125-140° in all), or "raised-arms" (both arms raised 95-125° beyond rest, above the head).
    """
    a: dict[str, float] = {}
    for key, (lo, hi) in JOINT_LIMITS.items():
        names = (key[:-2] + "_l", key[:-2] + "_r") if key.endswith("_s") else (key,)
        for n in names:
            span = (lo, hi)
            if key.startswith(("hip_", "knee_", "ankle_")):
                # Standing scans: keep the legs on the ground.
                span = {"hip_flex_s": (-10.0, 30.0), "knee_flex_s": (0.0, 30.0)}.get(key, (lo * 0.5, hi * 0.5))
            a[n] = span[0] + (span[1] - span[0]) * float(rng.beta(2.0, 2.0))
    if kind == "bent-elbows":
        for s in _BOTH:
            a[f"elbow_flex_{s}"] = float(rng.uniform(80.0, 95.0))
            a[f"shoulder_raise_{s}"] = float(rng.uniform(-10.0, 40.0))
    elif kind == "raised-arms":
        for s in _BOTH:
            a[f"shoulder_raise_{s}"] = float(rng.uniform(95.0, 125.0))
            a[f"shoulder_flex_{s}"] = float(rng.uniform(-10.0, 20.0))
    elif kind != "any":
        raise ValueError(f"unknown pose kind {kind!r}")
    return anatomical_pose(rig, name, a)


def pose_series(rig: Rig, rng: np.random.Generator, n_poses: int) -> list[Pose]:
    """The poses of one subject: standing, seated, then bent elbows, raised arms and random ones."""
    poses = [standing(rig, rng), seated(rig, rng)]
    kinds = ["bent-elbows", "raised-arms"]
    for i in range(2, n_poses):
        kind = kinds[i - 2] if i - 2 < len(kinds) else ("bent-elbows" if i % 5 == 0 else "any")
        poses.append(random_pose(rig, rng, f"pose{i:02d}-{kind}", kind))
    return poses[:n_poses]
