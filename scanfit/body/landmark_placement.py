"""The 73 CAESAR landmarks placed on the template surface, exactly left-right symmetric.

Each midline and left-side landmark is found on the full-resolution HM08 body by its rule
(:mod:`scanfit.body.landmark_rules`) and projected onto the template surface: midline ones are
snapped onto the template's mid-plane, left ones to the closest surface point, and right-side
ones are the exact mirror images of the left ones through the template's mirror map.
"""
from __future__ import annotations

import numpy as np

from scanfit.body.landmark_rules import hm08_landmarks
from scanfit.body.landmarks import CAESAR_LANDMARKS, Markers, mirror_indices, mirror_name
from scanfit.body.source import BodySource
from scanfit.body.template import Template
from scanfit.geometry import mesh


def _snap_to_midplane(template: Template, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest points on the template's mid-plane edges (x = 0), as (face, bary) per point."""
    on_plane = template.mirror == np.arange(template.n_vertices)
    f = template.faces
    face_idx, corner = [], []
    for k in range(3):
        both = on_plane[f[:, k]] & on_plane[f[:, (k + 1) % 3]]
        face_idx.append(np.nonzero(both)[0])
        corner.append(np.full(both.sum(), k))
    face_idx, corner = np.concatenate(face_idx), np.concatenate(corner)
    a = template.vertices[f[face_idx, corner]]
    b = template.vertices[f[face_idx, (corner + 1) % 3]]
    ab = b - a
    t = np.clip(np.einsum("pij,ij->pi", points[:, None, :] - a[None], ab) / np.einsum("ij,ij->i", ab, ab),
                0.0, 1.0)
    dist = np.linalg.norm(a[None] + t[..., None] * ab[None] - points[:, None, :], axis=2)
    best = np.argmin(dist, axis=1)
    bary = np.zeros((len(points), 3))
    rows = np.arange(len(points))
    bary[rows, corner[best]] = 1.0 - t[rows, best]
    bary[rows, (corner[best] + 1) % 3] = t[rows, best]
    return face_idx[best], bary


def mirror_markers(template: Template, face: np.ndarray, bary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mirror images (face (M,), bary (M, 3)) of surface points through the template's mirror."""
    g = template.face_mirror[face]
    src = template.mirror[template.faces[face]]  # (M, 3): where each original corner goes
    tgt = template.faces[g]
    # Corner k of the mirror face is the image of the original corner j with src[j] == tgt[k].
    match = tgt[:, :, None] == src[:, None, :]
    return g, np.einsum("mkj,mj->mk", match.astype(np.float64), bary)


def place_landmarks(template: Template, assets: BodySource) -> Markers:
    """All 73 CAESAR landmarks on the template surface, exactly left-right symmetric."""
    points = hm08_landmarks(assets)
    names = CAESAR_LANDMARKS
    face = np.zeros(len(names), dtype=np.int64)
    bary = np.zeros((len(names), 3))
    mid = [i for i, n in enumerate(names) if mirror_name(n) == n]
    left = [i for i, n in enumerate(names) if n.startswith("Lt. ")]
    face[mid], bary[mid] = _snap_to_midplane(template, np.array([points[names[i]] for i in mid]))
    _, face[left], bary[left] = mesh.closest_points(
        template.vertices, template.faces, np.array([points[names[i]] for i in left]))
    right = mirror_indices(names)[left]
    face[right], bary[right] = mirror_markers(template, face[left], bary[left])
    return Markers(names=names, face=face, bary=bary, mesh_faces=np.asarray(template.faces))
