"""Per-joint vertex regions of Allen et al. 2006, derived from MakeHuman's game_engine weights.

- Influence regions (Fig. 2a, §4.1.2): the maximum extent of each skinning frame's weight.
  A joint's region is where its MakeHuman bone(s) weigh more than a small threshold, dilated a
  few edge rings. The upper arm's weight is split along the humerus into the shoulder's
  elevation/abduction and 50 %-twist region (upper half) and the 100 %-twist region (lower
  half); the forearm's likewise into elbow flexion and 50 % twist (upper) and 100 % twist.
- Pose-deformation regions (Fig. 2c, §2.3): where a joint's corrective offsets k may be
  non-zero; the union of the influence regions of the joint and its neighbours.

Both are mirror-symmetric (a region is OR-ed with its mirror joint's mirrored region) and every
vertex lies in at least one influence region.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from scanfit.body.skeleton import Skeleton, rest_joint_centres
from scanfit.body.source import BodySource
from scanfit.errors import ScanfitError
from scanfit.geometry import mesh

# Skeleton joint (without side) -> MakeHuman bones ("{s}" = side). Bones not listed (fingers,
# toes, Root) join the nearest listed ancestor in the rig.
_SOURCE_BONES = {
    "root": ("pelvis", "spine_01"),
    "waist": ("spine_02",),
    "back": ("spine_03",),
    "neck": ("neck_01",),
    "head": ("head",),
    "clavicle": ("clavicle_{s}",),
    "shoulder": ("upperarm_{s}",),
    "shoulder_twist50": ("upperarm_{s}",),
    "shoulder_twist100": ("upperarm_{s}",),
    "elbow": ("lowerarm_{s}",),
    "forearm_twist50": ("lowerarm_{s}",),
    "forearm_twist100": ("lowerarm_{s}",),
    "wrist": ("hand_{s}",),
    "hip": ("thigh_{s}",),
    "knee": ("calf_{s}",),
    "ankle": ("foot_{s}",),
}
# Joints whose bone weight is split along a segment (start joint, end joint): True keeps the
# half nearer the start (t < 1/2 of the way), False the far half.
_SPLIT = {
    "shoulder": ("shoulder", "elbow", True),
    "shoulder_twist50": ("shoulder", "elbow", True),
    "shoulder_twist100": ("shoulder", "elbow", False),
    "elbow": ("elbow", "wrist", True),
    "forearm_twist50": ("elbow", "wrist", True),
    "forearm_twist100": ("elbow", "wrist", False),
}
# Joints carrying pose-dependent correctives, in the order of Fig. 2c: neck, clavicle, shoulder
# (its 100 %-twist joint measures the whole three-angle rotation), elbow flexion, elbow twist,
# spine, waist, hip, knee.
CORRECTIVE_JOINTS = (
    "neck", "clavicle_l", "clavicle_r", "shoulder_twist100_l", "shoulder_twist100_r",
    "elbow_l", "elbow_r", "forearm_twist100_l", "forearm_twist100_r",
    "back", "waist", "hip_l", "hip_r", "knee_l", "knee_r",
)


def _split_name(joint: str) -> tuple[str, str]:
    """'elbow_l' -> ('elbow', 'l'); 'neck' -> ('neck', '')."""
    return (joint[:-2], joint[-1]) if joint.endswith(("_l", "_r")) else (joint, "")


def _source_bones(joint: str) -> list[str]:
    base, side = _split_name(joint)
    return [bone.format(s=side) for bone in _SOURCE_BONES[base]]


def joint_weights(source_vertex: np.ndarray, skeleton: Skeleton, assets: BodySource) -> np.ndarray:
    """MakeHuman's game_engine weights summed per skeleton joint, on template vertices.

    source_vertex: (V,) HM08 index of each template vertex. Returns (V, J) float64; a bone
    shared by split joints (the upper arm, the forearm) is given in full to each of them.
    """
    rig = assets.rig("game_engine")
    listed = {bone for joint in skeleton.joint_names for bone in _source_bones(joint)}
    per_bone = {bone: np.zeros(len(assets.vertices)) for bone in listed}
    for bone, (idx, w) in assets.skinning_weights("game_engine").items():
        # Fingers, toes and Root join their nearest listed ancestor.
        while bone and bone not in listed:
            bone = rig[bone].get("parent") or ""
        if bone:
            np.add.at(per_bone[bone], idx, w)
    hm = np.stack([sum(per_bone[bone] for bone in _source_bones(joint))
                   for joint in skeleton.joint_names], axis=1)
    return hm[source_vertex]


def _split_masks(vertices: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """(V, J) bool: True where a split joint keeps a vertex (everywhere for other joints)."""
    centres = rest_joint_centres(skeleton)
    keep = np.ones((len(vertices), skeleton.n_joints), dtype=bool)
    for j, name in enumerate(skeleton.joint_names):
        base, side = _split_name(name)
        if base not in _SPLIT:
            continue
        start, end, near = _SPLIT[base]
        suffix = f"_{side}"
        a, b = centres[skeleton.index(start + suffix)], centres[skeleton.index(end + suffix)]
        t = (vertices - a) @ (b - a) / ((b - a) @ (b - a))
        keep[:, j] = (t < 0.5) if near else (t >= 0.5)
    return keep


def split_joint_weights(vertices: np.ndarray, source_vertex: np.ndarray, skeleton: Skeleton,
                        assets: BodySource) -> np.ndarray:
    """(V, J) float64 MakeHuman weights per joint, the upper arm and forearm cut at mid-bone.

    :func:`joint_weights` with each twist chain's bone weight kept only on its own half
    (:func:`_split_masks`): what the influence regions and the markers' joints are read from.
    """
    return joint_weights(source_vertex, skeleton, assets) * _split_masks(vertices, skeleton)


def template_mirror(source_vertex: np.ndarray, assets: BodySource) -> np.ndarray:
    """(V,) template vertex mirroring each template vertex, from the HM08 mirror table."""
    index = np.full(len(assets.vertices), -1, dtype=np.int64)
    index[source_vertex] = np.arange(len(source_vertex))
    mirror = index[assets.mirror[source_vertex]]
    if np.any(mirror < 0):
        raise ScanfitError("regions: the template's vertices are not closed under the HM08 mirror")
    return mirror


def _dilate(adjacency: sp.csr_matrix, masks: np.ndarray, rings: int) -> np.ndarray:
    """Grow every column of a (V, K) bool mask by ``rings`` edge rings at once."""
    out = masks.copy()
    for _ in range(rings):
        out |= np.asarray(adjacency @ out.astype(np.float64)) > 0
    return out


def _symmetrised(masks: np.ndarray, mirror: np.ndarray, joint_mirror) -> np.ndarray:
    """OR each joint's mask with its mirror joint's mask seen through the vertex mirror."""
    return masks | masks[mirror][:, list(joint_mirror)]


def influence_regions(vertices: np.ndarray, faces: np.ndarray, source_vertex: np.ndarray,
                      skeleton: Skeleton, assets: BodySource, threshold: float = 0.02, rings: int = 2
                      ) -> tuple[np.ndarray, list[str]]:
    """Kinematic influence regions of Fig. 2a, one per skinning frame (= skeleton joint).

    vertices (V, 3) metres in the rest pose; faces (F, 3); source_vertex (V,) HM08 indices;
    threshold: MakeHuman weight above which a vertex is in; rings: dilation in edge rings.
    Returns (V, J) bool and the J joint names.
    """
    weights = split_joint_weights(vertices, source_vertex, skeleton, assets)
    masks = weights > threshold
    masks = _dilate(mesh.adjacency(faces, len(vertices)), masks, rings)
    # A vertex below the threshold everywhere goes to the joint it is weighted most to.
    uncovered = ~masks.any(axis=1)
    masks[uncovered, np.argmax(weights[uncovered], axis=1)] = True
    masks = _symmetrised(masks, template_mirror(source_vertex, assets), skeleton.joint_mirror)
    return masks, list(skeleton.joint_names)


def _neighbours(skeleton: Skeleton, centres: np.ndarray, j: int) -> list[int]:
    """j, its parent, children, and siblings at the same centre (the other twist frames)."""
    p = skeleton.parents[j]
    out = [j] + ([p] if p >= 0 else [])
    for k, pk in enumerate(skeleton.parents):
        if pk == j or (pk == p and k != j and np.allclose(centres[k], centres[j])):
            out.append(k)
    return out


def deformation_regions(influence: np.ndarray, skeleton: Skeleton,
                        joints: tuple[str, ...] = CORRECTIVE_JOINTS) -> tuple[np.ndarray, list[str]]:
    """Pose-deformation regions of Fig. 2c: where each corrective joint's offsets may live.

    influence: (V, J) bool from :func:`influence_regions`. Returns (V, K) bool, the union of
    the influence regions of each joint in ``joints`` and its neighbours, and the K names.
    """
    centres = rest_joint_centres(skeleton)
    cols = [influence[:, _neighbours(skeleton, centres, skeleton.index(name))].any(axis=1)
            for name in joints]
    return np.stack(cols, axis=1), list(joints)
