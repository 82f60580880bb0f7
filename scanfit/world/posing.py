"""Ground-truth posing of the sample world: pose-dependent targets, then dual-quaternion skinning.

The ground-truth deformation model (deliberately *not* scanfit's own LBS + RBF correctives, so
that fitting the model to the simulated scans is not an inverse crime):

1. Rest shape: the subject's morphed HM08 mesh v⁰ (``identity.morph``), all 19158 vertices.
2. Pose-dependent, identity-correlated shape, added in rest space before skinning, each a
   MakeHuman local target t scaled by a smooth nonlinear activation of one joint angle times a
   function of the subject's macro parameters:

       v = v⁰ + Σ_k  a_k(θ_k) · g_k(identity) · t_k

   * biceps / upper-arm bulge: ``arms/{l,r}-upperarm-muscle-incr``, θ = elbow flexion,
     a = smoothstep(θ / 100°), g = 0.2 + BULGE_GAIN · muscle², so a muscular subject's arm
     bulges several times more than a thin one's (the correlation the paper models);
     with 0.8 of that gain ``arms/{l,r}-lowerarm-muscle-incr`` (the forearm muscles bunching);
   * calf compression at the knee: ``legs/{l,r}-lowerleg-muscle-incr``, θ = knee flexion,
     a = smoothstep(θ / 120°), g = 0.6 + muscle;
   * seated hip correction: ``buttocks/buttocks-volume-decr`` (the buttocks flatten on the
     seat), θ = mean hip flexion of both legs, a = smoothstep(θ / 90°), g = 0.5 + weight;
   * deltoid when the arm is raised: ``arms/{l,r}-upperarm-shoulder-muscle-incr``,
     θ = elevation of the upper arm above the rest, a = smoothstep(θ / 100°), g = 0.3 + muscle;
   * identity-dependent soft tissue (``soft_tissue.py``): smooth displacement fields along the
     rest normals whose size follows the subject's fat, muscle, sex and stature (flexor bulging
     and extensor flattening with elbow flexion, tissue pressed behind the bent knee, the seated
     thigh flattened and spread, buttocks flattened, belly, waist, groin and lower back with
     trunk flexion, the flanks with sideways bending, the chin with neck flexion, the elbow's
     flanks with deep elbow flexion, deltoid, latissimus, chest, shoulder blade, breasts, the
     back of the upper arm and the trapezius with raised arms, the sternocleidomastoid with the
     head turned, the pectorals and the breasts pressed together with the arms forward, the
     waist folding with the trunk turned, the breasts falling forward with it leaning), each an
     ease-out ramp
     of its angle times a peak displacement; recorded in the truth as ``soft_tissue/<field>``
     target weights (signed peak metres).
3. Skinning: dual-quaternion skinning (Kavan et al. 2007) of v with the MakeHuman weights of
   the subject's rig (``rig.py``: the ``default`` rig, not the model's ``game_engine``) posed by
   per-bone local rotations.
   DQS keeps volume at bent joints where LBS collapses, so even without step 2 an LBS model
   cannot reproduce these shapes exactly.
4. Placement: a rigid motion of the whole posed body (``scanner.py``).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial.transform import Rotation

from scanfit.io.assets import MakeHumanAssets
from scanfit.io.population import MacroIdentity, cached_target, morph
from scanfit.world.rig import Rig, forward_kinematics, rotvec_matrix, skinning_transforms
from scanfit.world.soft_tissue import SoftTissue, TissueFields, soft_tissue, soft_tissue_offsets, tissue_fields
from scanfit.world.tissue_shape import smoothstep

BULGE_GAIN = 2.2


@dataclass(frozen=True)
class Pose:
    """Per-bone local rotations: bone name -> rotation vector (3,) in the bone's rest frame, radians.

    Bones not named stay at rest. ``name`` labels the pose ("standing", "seated", "random-3"...).
    """

    name: str
    rotations: dict[str, np.ndarray]

    def local_matrices(self, rig: Rig) -> np.ndarray:
        """(B, 3, 3) local rotations in the rig's bone order."""
        rotvecs = np.zeros((len(rig.names), 3))
        for bone, rv in self.rotations.items():
            rotvecs[rig.index(bone)] = rv
        return rotvec_matrix(rotvecs)


def _angle_between(a: np.ndarray, b: np.ndarray) -> float:
    cos = np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.arccos(np.clip(cos, -1.0, 1.0)))


def _sagittal(rig: Rig, frames: np.ndarray, bone: str) -> float:
    """Forward angle of a bone seen in the pelvis's rest-aligned axes (0 = pointing down)."""
    pelvis = rig.index("pelvis")
    to_rest = rig.frames[pelvis] @ frames[pelvis, :3, :3].T
    d = to_rest @ frames[rig.index(bone), :3, 1]
    return float(np.arctan2(d[2], -d[1]))


def joint_angles(rig: Rig, local: np.ndarray) -> dict[str, float]:
    """Anatomical angles (radians) that drive the pose-dependent targets.

    Flexion of a hinge is the angle between the parent bone's and the child bone's posed
    directions minus that angle at rest, so it does not depend on which local axis the pose
    rotated about. Upper-arm elevation ``arm_raise`` is measured against the posed spine_03
    "up" direction. The trunk is measured at the chest, the bone the neck and the clavicles hang
    from (game_engine's spine_03, the default rig's spine01), so that either rig's whole spine
    counts: ``arm_forward_{l,r}`` is the upper arm's forward elevation in its axes beyond rest
    (:func:`_forward_swing`); ``spine_flex`` / ``spine_extend`` and ``spine_bend_{l,r}`` the
    chest's forward / backward and sideways lean in the pelvis's rest axes beyond their rest
    values, ``neck_flex`` / ``neck_extend`` the head's on the chest (the whole neck's bend, which
    the default rig spreads over three bones), ``neck_twist_{l,r}`` and ``spine_twist_{l,r}``
    the head's turn on the chest and the chest's on the pelvis towards that side (:func:`_turn`).
    """
    posed = forward_kinematics(rig, local)
    rest = rig.rest

    def direction(frames: np.ndarray, bone: str) -> np.ndarray:
        return frames[rig.index(bone), :3, 1]

    def bend(parent: str, child: str) -> float:
        now = _angle_between(direction(posed, parent), direction(posed, child))
        then = _angle_between(direction(rest, parent), direction(rest, child))
        return max(0.0, now - then)

    chest = rig.names[rig.parent[rig.index("neck_01")]]
    out = {}
    for s in ("l", "r"):
        out[f"elbow_{s}"] = bend(f"upperarm_{s}", f"lowerarm_{s}")
        out[f"knee_{s}"] = bend(f"thigh_{s}", f"calf_{s}")
        # Hip flexion: the thigh's forward swing in the sagittal plane of the pelvis.
        out[f"hip_{s}"] = max(0.0, _sagittal(rig, posed, f"thigh_{s}") - _sagittal(rig, rest, f"thigh_{s}"))
        up, up_rest = direction(posed, "spine_03"), direction(rest, "spine_03")
        arm = direction(posed, f"upperarm_{s}")
        arm_rest = direction(rest, f"upperarm_{s}")
        out[f"arm_raise_{s}"] = max(0.0, _angle_between(arm_rest, up_rest) - _angle_between(arm, up))
        forward = _forward_swing(rig, posed, f"upperarm_{s}", chest) - _forward_swing(rig, rest, f"upperarm_{s}", chest)
        out[f"arm_forward_{s}"] = max(0.0, forward)
    return out | _trunk_angles(rig, posed, chest)


def _trunk_angles(rig: Rig, posed: np.ndarray, chest: str) -> dict[str, float]:
    """The trunk's and the neck's driving angles (:func:`joint_angles`) of posed frames (B, 4, 4)."""
    rest = rig.rest
    lean, lean_rest = _lean(rig, posed, chest, "pelvis"), _lean(rig, rest, chest, "pelvis")
    neck, neck_rest = _lean(rig, posed, "head", chest), _lean(rig, rest, "head", chest)
    out = {"spine_flex": max(0.0, lean[0] - lean_rest[0]), "spine_extend": max(0.0, lean_rest[0] - lean[0]),
           "spine_bend_l": max(0.0, lean[1] - lean_rest[1]), "spine_bend_r": max(0.0, lean_rest[1] - lean[1]),
           "neck_flex": max(0.0, neck[0] - neck_rest[0]), "neck_extend": max(0.0, neck_rest[0] - neck[0])}
    for bone, base, key in (("head", chest, "neck_twist"), (chest, "pelvis", "spine_twist")):
        turn = _turn(rig, posed, bone, base)
        out[f"{key}_l"], out[f"{key}_r"] = max(0.0, turn), max(0.0, -turn)
    return out


def _turn(rig: Rig, frames: np.ndarray, bone: str, base: str) -> float:
    """Radians ``bone``'s forward direction (the body's +z at rest) has turned towards the body's
    left about the vertical, seen in the rest-aligned axes of ``base``: 0 at rest, the head's
    rotation on the chest or the chest's on the pelvis."""
    b, i = rig.index(base), rig.index(bone)
    forward = frames[i, :3, :3] @ rig.frames[i].T @ np.array([0.0, 0.0, 1.0])
    d = rig.frames[b] @ frames[b, :3, :3].T @ forward
    return float(np.arctan2(d[0], d[2]))


def _forward_swing(rig: Rig, frames: np.ndarray, bone: str, base: str) -> float:
    """Elevation (radians) of ``bone``'s direction towards the front, asin of its forward
    component in the rest-aligned axes of ``base`` (the chest): the arm's flexion at the
    shoulder, whatever its abduction."""
    b = rig.index(base)
    d = rig.frames[b] @ frames[b, :3, :3].T @ frames[rig.index(bone), :3, 1]
    return float(np.arcsin(np.clip(d[2], -1.0, 1.0)))


def _lean(rig: Rig, frames: np.ndarray, bone: str, base: str) -> tuple[float, float]:
    """Forward and leftward lean (radians; 0, 0 = straight up) of an upward bone, seen in the
    rest-aligned axes of ``base`` (the pelvis for the trunk, the chest for the neck)."""
    b = rig.index(base)
    d = rig.frames[b] @ frames[b, :3, :3].T @ frames[rig.index(bone), :3, 1]
    return float(np.arctan2(d[2], d[1])), float(np.arctan2(d[0], d[1]))


_FIELDS_CACHE: dict[tuple[int, str], TissueFields] = {}


def _cached_fields(assets: MakeHumanAssets, rest_vertices: np.ndarray, tissue: SoftTissue) -> TissueFields:
    """:func:`tissue_fields` of a rest mesh and build, kept for the last few: a world poses each
    subject several times, and the fields depend on its rest mesh and soft tissue only."""
    key = (id(assets), hashlib.sha1(np.ascontiguousarray(rest_vertices).tobytes() + repr(tissue).encode()).hexdigest())
    if key not in _FIELDS_CACHE:
        if len(_FIELDS_CACHE) >= 4:
            _FIELDS_CACHE.pop(next(iter(_FIELDS_CACHE)))
        _FIELDS_CACHE[key] = tissue_fields(assets, rest_vertices, tissue)
    return _FIELDS_CACHE[key]


def pose_dependent_offsets(assets: MakeHumanAssets, identity: MacroIdentity, angles: dict[str, float],
                           rest_vertices: np.ndarray | None = None, fields: TissueFields | None = None
                           ) -> tuple[np.ndarray, dict[str, float]]:
    """Rest-space offsets (19158, 3), metres, of the pose-dependent targets (module doc, step 2).

    rest_vertices (19158, 3): the subject's rest mesh (default: ``morph(identity)``), where the
    soft-tissue fields live; fields: those fields precomputed on it for this identity
    (``tissue_fields(assets, rest_vertices, soft_tissue(identity))``).
    Returns the offsets and the weight given to each target (for the truth files; the
    soft-tissue fields' as ``soft_tissue/<name>``, in signed peak metres).
    """
    m, w = identity.muscle, identity.weight
    bulge = 0.2 + BULGE_GAIN * m**2
    weights: dict[str, float] = {}
    for s in ("l", "r"):
        elbow = float(smoothstep(angles[f"elbow_{s}"] / np.radians(100)))
        weights[f"arms/{s}-upperarm-muscle-incr"] = elbow * bulge
        weights[f"arms/{s}-lowerarm-muscle-incr"] = 0.8 * elbow * bulge
        weights[f"legs/{s}-lowerleg-muscle-incr"] = float(smoothstep(angles[f"knee_{s}"] / np.radians(120))) * (0.6 + m)
        weights[f"arms/{s}-upperarm-shoulder-muscle-incr"] = (
            float(smoothstep(angles[f"arm_raise_{s}"] / np.radians(100))) * (0.3 + m))
    hips = 0.5 * (angles["hip_l"] + angles["hip_r"])
    weights["buttocks/buttocks-volume-decr"] = float(smoothstep(hips / np.radians(90))) * (0.5 + w)
    offsets = np.zeros((len(assets.vertices), 3))
    for path, weight in weights.items():
        if weight > 0:
            target = cached_target(assets, path)
            np.add.at(offsets, target.indices, weight * target.offsets)
    build = soft_tissue(identity)
    if fields is None:
        fields = _cached_fields(assets, morph(assets, identity) if rest_vertices is None else rest_vertices, build)
    tissue, tissue_weights = soft_tissue_offsets(fields, build, angles)
    weights |= {f"soft_tissue/{name}": w for name, w in tissue_weights.items()}
    return offsets + tissue, weights


def weight_matrix(assets: MakeHumanAssets, rig: Rig) -> sp.csr_matrix:
    """(19158, B) sparse skinning weights of ``rig.rig`` in the rig's bone order, rows summing to 1
    where weighted."""
    rows, cols, vals = [], [], []
    for bone, (idx, w) in assets.skinning_weights(rig.rig).items():
        rows.append(idx)
        cols.append(np.full(len(idx), rig.index(bone)))
        vals.append(w)
    mat = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                        shape=(len(assets.vertices), len(rig.names)))
    total = np.asarray(mat.sum(axis=1)).ravel()
    return sp.diags(np.where(total > 0, 1.0 / np.where(total > 0, total, 1), 0.0)) @ mat


def _quat_from_matrix(m: np.ndarray) -> np.ndarray:
    """Unit quaternions (B, 4) as (w, x, y, z) of rotation matrices (B, 3, 3)."""
    xyzw = Rotation.from_matrix(m).as_quat()
    return np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def _dominant_bone(weights: sp.csr_matrix) -> np.ndarray:
    """(N,) int64 column of each row's largest weight in (N, B) ``weights`` (rows of duplicate-free
    positive weights), the lowest column among equals, 0 for an empty row: what
    ``weights.argmax(axis=1)`` gives, without its loop over rows in Python (ten times faster)."""
    counts = np.diff(weights.indptr)
    rows = np.repeat(np.arange(weights.shape[0]), counts)
    order = np.lexsort((weights.indices, -weights.data, rows))
    pivot = np.zeros(weights.shape[0], dtype=np.int64)
    filled = counts > 0
    pivot[filled] = weights.indices[order[weights.indptr[:-1][filled]]]
    return pivot


def dual_quaternion_skinning(vertices: np.ndarray, weights: sp.csr_matrix,
                             transforms: np.ndarray) -> np.ndarray:
    """Posed vertices (N, 3) by DQS of rest ``vertices`` (N, 3) with ``weights`` (N, B), ``transforms`` (B, 4, 4).

    Each bone's rigid transform becomes a unit dual quaternion (q, ε); per vertex they are
    blended with the weights after flipping each q into the hemisphere of the vertex's
    dominant bone (antipodality), normalised by |q|, and applied as a rigid motion.
    Vertices without weights are left where they are.
    """
    q = _quat_from_matrix(transforms[:, :3, :3])
    t = np.concatenate([np.zeros((len(q), 1)), transforms[:, :3, 3]], axis=1)
    d = 0.5 * _quat_mul(t, q)
    coo = weights.tocoo()
    pivot = _dominant_bone(weights)
    sign = np.sign(np.einsum("ij,ij->i", q[coo.col], q[pivot[coo.row]]))
    signed = sp.csr_matrix((coo.data * np.where(sign == 0, 1, sign), (coo.row, coo.col)), shape=weights.shape)
    qb = signed @ q
    db = signed @ d
    norm = np.linalg.norm(qb, axis=1)
    weighted = norm > 1e-12
    qb[weighted] /= norm[weighted, None]
    db[weighted] /= norm[weighted, None]
    w, vec = qb[:, :1], qb[:, 1:]
    p = vertices
    # Rotate p by unit q: p + 2w(v×p) + 2 v×(v×p); translation 2 (d · q*) vector part.
    rotated = p + 2 * w * np.cross(vec, p) + 2 * np.cross(vec, np.cross(vec, p))
    conj = qb * np.array([1.0, -1, -1, -1])
    trans = 2 * _quat_mul(db, conj)[:, 1:]
    out = rotated + trans
    out[~weighted] = vertices[~weighted]
    return out


@dataclass(frozen=True)
class PosedBody:
    """A subject posed in the ground-truth model, before placement.

    vertices (19158, 3) metres; transforms (B, 4, 4) skinning transforms; angles: the driving
    joint angles (radians); target_weights: weight of each pose-dependent target.
    """

    vertices: np.ndarray
    transforms: np.ndarray
    angles: dict[str, float]
    target_weights: dict[str, float]


def pose_body(assets: MakeHumanAssets, identity: MacroIdentity, rest_vertices: np.ndarray, rig: Rig,
              weights: sp.csr_matrix, pose: Pose) -> PosedBody:
    """Apply the ground-truth deformation model (module doc) to one subject in one pose."""
    local = pose.local_matrices(rig)
    angles = joint_angles(rig, local)
    offsets, target_weights = pose_dependent_offsets(assets, identity, angles, rest_vertices)
    transforms = skinning_transforms(rig, local)
    posed = dual_quaternion_skinning(rest_vertices + offsets, weights, transforms)
    return PosedBody(posed, transforms, angles, target_weights)
