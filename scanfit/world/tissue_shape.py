"""Smooth building blocks of the sample world's soft-tissue fields (:mod:`scanfit.world.soft_tissue`):
the activation curves, the bump along a segment, and rest normals smoothed across creases."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from scanfit.geometry import mesh
from scanfit.geometry.mesh import vertex_normals
from scanfit.io.assets import MakeHumanAssets


def smoothstep(x: np.ndarray | float) -> np.ndarray:
    """0 below 0, 1 above 1, 3x² - 2x³ between: a C¹ activation."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def ramp(x: np.ndarray | float) -> np.ndarray:
    """0 below 0, 1 above 1, 1 - (1 - x)² between: the fields' activation (module doc)."""
    x = np.clip(x, 0.0, 1.0)
    return 1.0 - (1.0 - x) ** 2


def bump(t: np.ndarray, centre: float, half_width: float) -> np.ndarray:
    """Flat-topped bump: 1 within ``half_width`` / 2 of ``centre``, 0 beyond ``half_width``, a
    smoothstep between (C¹): soft tissue moves over a whole stretch of a segment, not at a point."""
    return smoothstep(2.0 * (half_width - np.abs(t - centre)) / half_width)


def smoothed_normals(vertices: np.ndarray, triangles: np.ndarray, iterations: int = 10) -> np.ndarray:
    """(N, 3) unit vertex normals averaged over their neighbours ``iterations`` times: soft tissue
    moves along the surface's broad direction, so a crease (the gluteal cleft, a skin fold)
    is not pinched by normals that flip across it."""
    normals = vertex_normals(vertices, triangles)
    adjacency = mesh.adjacency(triangles, len(vertices))
    mean = sp.diags(1.0 / np.maximum(np.asarray(adjacency.sum(axis=1)).ravel(), 1.0)) @ adjacency
    for _ in range(iterations):
        normals = 0.5 * normals + 0.5 * (mean @ normals)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return normals


def quad_triangles(assets: MakeHumanAssets) -> np.ndarray:
    """(T, 3) triangles of the HM08 body (its quads split), for the rest normals."""
    quads = assets.body_faces
    return np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
