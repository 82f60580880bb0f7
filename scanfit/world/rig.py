"""The simulator's own skeleton: MakeHuman's ``game_engine`` rig fitted to a subject's mesh.

Bone heads and tails sit at the joint-cube centres (or vertex means, for ``Root``) of the
subject's morphed HM08 mesh, so every identity carries its own true bones. Each bone's rest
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

from dataclasses import dataclass

import numpy as np

from scanfit.io.assets import MakeHumanAssets

# MakeHuman (x, y, z) -> Blender (x, -z, y), and back.
_MH_TO_BLENDER = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
_BLENDER_TO_MH = _MH_TO_BLENDER.T


@dataclass(frozen=True)
class Rig:
    """A posable skeleton of B bones in topological order (parents before children).

    names (B,) str; parent (B,) int64 (-1 for the root); head, tail (B, 3) metres;
    frames (B, 3, 3): columns are the bone's local X, Y (head -> tail), Z axes, MakeHuman axes;
    head_joint / tail_joint (B,) the joint-cube names the ends sit at ('' for vertex means).
    """

    names: tuple[str, ...]
    parent: np.ndarray
    head: np.ndarray
    tail: np.ndarray
    frames: np.ndarray
    head_joint: tuple[str, ...]
    tail_joint: tuple[str, ...]

    def index(self, name: str) -> int:
        return self.names.index(name)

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


def _end_position(spec: dict, cubes: dict[str, np.ndarray], vertices: np.ndarray) -> tuple[np.ndarray, str]:
    if spec["strategy"] == "CUBE":
        return cubes[spec["cube_name"]], spec["cube_name"]
    return vertices[np.asarray(spec["vertex_indices"])].mean(axis=0), ""


def build_rig(assets: MakeHumanAssets, vertices: np.ndarray) -> Rig:
    """Fit the game-engine rig to a subject's (19158, 3) morphed rest vertices (metres)."""
    spec = assets.rig("game_engine")
    cubes = assets.joint_cube_centres(vertices)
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
               tuple(hj), tuple(tj))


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
