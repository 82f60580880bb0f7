"""The HM08 body in its rest pose, with the geometric look-ups the landmark rules need.

Axes (MakeHuman's): metres, +y up, +z anterior (the body faces +z), +x the body's left.
"""
from __future__ import annotations

from functools import cached_property

import numpy as np
import trimesh

from scanfit.body.source import BodySource
from scanfit.body.template import triangulate_quads
from scanfit.errors import ScanfitError
from scanfit.geometry import mesh

UP = np.array([0.0, 1.0, 0.0])
ANTERIOR = np.array([0.0, 0.0, 1.0])
LEFT = np.array([1.0, 0.0, 0.0])


def unit(v: np.ndarray) -> np.ndarray:
    """v (3,) scaled to unit length."""
    return v / np.linalg.norm(v)


def perp(v: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Unit component of v orthogonal to the unit vector ``axis``."""
    return unit(v - np.dot(v, axis) * axis)


class HM08Body:
    """The HM08 body in its rest pose, with the look-ups the landmark rules need."""

    def __init__(self, assets: BodySource):
        self.vertices = assets.vertices
        self.faces = triangulate_quads(assets.vertices, assets.body_faces)
        self.on_body = np.zeros(len(self.vertices), dtype=bool)
        self.on_body[assets.body_vertices] = True
        self.joints = assets.joint_cube_centres()
        self.eye_radius = float(np.linalg.norm(
            self.vertices[assets.vertex_groups["helper-l-eye"]] - self.joints["joint-l-eye"],
            axis=1).mean())
        self._weights = assets.skinning_weights("game_engine")

    @property
    def bones(self) -> list[str]:
        return sorted(self._weights)

    @cached_property
    def mean_edge_length(self) -> np.ndarray:
        """(19158,) mean length (m) of the body edges at each vertex (0 off the body)."""
        e = mesh.edges(self.faces)
        length = np.linalg.norm(self.vertices[e[:, 0]] - self.vertices[e[:, 1]], axis=1)
        total = np.bincount(e.ravel(), np.repeat(length, 2), minlength=len(self.vertices))
        count = np.bincount(e.ravel(), minlength=len(self.vertices))
        return total / np.maximum(count, 1)

    @cached_property
    def trimesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    def j(self, name: str) -> np.ndarray:
        return self.joints["joint-" + name]

    def weight(self, *bones: str) -> np.ndarray:
        """(19158,) summed skinning weight of the given bones."""
        out = np.zeros(len(self.vertices))
        for bone in bones:
            idx, w = self._weights[bone]
            out[idx] += w
        return out

    def extreme(self, mask: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """The body vertex in ``mask`` (V,) bool farthest along ``direction`` (3,)."""
        idx = np.nonzero(mask & self.on_body)[0]
        if len(idx) == 0:
            raise ScanfitError("landmark rule selected no HM08 vertices")
        return self.vertices[idx[np.argmax(self.vertices[idx] @ direction)]]

    def near(self, centre: np.ndarray, radius: float) -> np.ndarray:
        return np.linalg.norm(self.vertices - centre, axis=1) < radius

    def band(self, centre: np.ndarray, axis: np.ndarray, lo: float, hi: float) -> np.ndarray:
        """Vertices whose coordinate along ``axis`` from ``centre`` lies in [lo, hi] (metres)."""
        t = (self.vertices - centre) @ axis
        return (t >= lo) & (t <= hi)

    def ray(self, origin: np.ndarray, direction: np.ndarray, last: bool = False) -> np.ndarray:
        """Nearest (or, with ``last``, farthest) surface hit of a ray from origin along direction."""
        loc, _, _ = self.trimesh.ray.intersects_location(
            origin[None], unit(direction)[None], multiple_hits=True)
        if len(loc) == 0:
            raise ScanfitError(f"landmark ray from {origin} misses the HM08 body")
        dist = (loc - origin) @ unit(direction)
        return loc[np.argmax(dist) if last else np.argmin(dist)]

    def profile(self, y: np.ndarray, side: float) -> np.ndarray:
        """(len(y), 3) outer midline profile points, front (side=+1) or back (side=-1), NaN if none.

        Rays in the mid-plane from outside the body keep only the outer skin (the closed mouth and
        nostrils are modelled inside the head on the mid-plane as well).
        """
        origins = np.stack([np.zeros_like(y), y, np.full_like(y, side * 2.0)], axis=1)
        dirs = np.tile([0.0, 0.0, -side], (len(y), 1))
        loc, ray_idx, _ = self.trimesh.ray.intersects_location(origins, dirs, multiple_hits=True)
        z = np.full(len(y), np.nan)
        order = np.argsort(side * loc[:, 2])  # innermost first, so the outermost write wins
        z[ray_idx[order]] = loc[order, 2]
        return np.stack([np.zeros_like(y), y, z], axis=1)
