"""Well-posed error figures of a deformed template against a true body surface.

The dense correspondence error of a matched template vertex mixes two things: how far the
vertex is off the body (along the surface normal: a scan fit can see it) and where along the
surface it slid (tangential: only the markers and smoothness can place it). These helpers
split it, and measure the two surface distances the truth allows, both ways:

- :func:`normal_tangential`: the correspondence error's component along the true surface's
  normal at the true point, and the tangential remainder;
- :func:`distances_to_surface`: from points to a triangle mesh (trimesh's exact closest points);
- :func:`coverage_distances`: from points sampled evenly by area on the true surface to the
  result's mesh, so that a part of the body the result does not reach (a scan hole it did not
  fill, a limb left short) counts however many template vertices sit elsewhere;
- :func:`landmark_errors`: the result's barycentric markers against the true ones by name.

All lengths in metres.
"""
from __future__ import annotations

import numpy as np
import trimesh

# Points on the true surface per scan for the coverage figure: about one per 1 cm^2 of an adult
# body (1.6-2.0 m^2), finer than the template's 7000 vertices.
COVERAGE_SAMPLES = 20_000


def true_normals(body: np.ndarray, triangles: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """(V, 3) unit normals of the true body (vertices (H, 3) on ``triangles`` (T, 3)) at its
    vertices ``rows`` (V,): trimesh's vertex normals (the incident faces' normals weighted by
    their corner angles)."""
    surface = trimesh.Trimesh(np.asarray(body, dtype=np.float64), np.asarray(triangles), process=False)
    return np.asarray(surface.vertex_normals)[np.asarray(rows)]


def normal_tangential(points: np.ndarray, truth: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The correspondence errors ``points - truth`` (both (V, 3)) split against unit ``normals``
    (V, 3): the signed normal components (V,) and the tangential lengths (V,)."""
    error = np.asarray(points, dtype=np.float64) - truth
    along = np.einsum("vi,vi->v", error, normals)
    return along, np.linalg.norm(error - along[:, None] * normals, axis=1)


def distances_to_surface(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(K,) distances from ``points`` (K, 3) to the mesh (``vertices`` (N, 3), ``faces`` (F, 3))."""
    surface = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces), process=False)
    return np.asarray(trimesh.proximity.closest_point(surface, np.asarray(points, dtype=np.float64))[1])


def surface_samples(vertices: np.ndarray, faces: np.ndarray, n: int = COVERAGE_SAMPLES, seed: int = 0) -> np.ndarray:
    """(n, 3) points drawn uniformly by area on the mesh (``vertices`` (N, 3), ``faces`` (F, 3)),
    the same for the same mesh and ``seed``."""
    surface = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces), process=False)
    return np.asarray(trimesh.sample.sample_surface(surface, int(n), seed=seed)[0])


def coverage_distances(samples: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n,) distances from points ``samples`` (n, 3) on the true surface to the result's mesh
    (``vertices`` (V, 3) on the template's ``faces``)."""
    return distances_to_surface(samples, vertices, faces)


def landmark_errors(markers, vertices: np.ndarray, true_names: tuple[str, ...], true_positions: np.ndarray,
                    names: tuple[str, ...]) -> np.ndarray:
    """(L,) distances for the landmarks ``names`` between their positions on the result
    (:class:`scanfit.body.landmarks.Markers` ``markers`` at ``vertices`` (V, 3)) and the true
    positions (``true_positions`` (M, 3) in the order of ``true_names``); a name missing from
    either side is left out."""
    placed = dict(zip(markers.names, markers.positions(vertices)))
    truth = dict(zip(true_names, np.asarray(true_positions, dtype=np.float64)))
    both = [n for n in names if n in placed and n in truth and np.isfinite(truth[n]).all()]
    return np.array([np.linalg.norm(placed[n] - truth[n]) for n in both])
