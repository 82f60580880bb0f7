"""Building the template M from the HM08 body (§1.2): decimation, symmetry, landmarks.

Construction (deterministic, well under a second of decimation):

1. triangulate the body quads along their shorter diagonal;
2. keep the body's right half (faces with every vertex at x <= 0; HM08 is exactly symmetric
   and its mid-plane x == 0 is a seam of edges, so the half is a disc whose rim is the
   mid-plane profile);
3. decimate that half with quadric edge collapse, vertices kept in place
   (``optimalplacement=False``) and the rim preserved, so the mid-plane stays on x == 0;
4. flip edges where that removes slivers without changing the surface;
5. mirror the half through HM08's mirror table and weld along the rim;
6. place the 73 CAESAR landmarks (:mod:`scanfit.body.landmark_placement`).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.spatial import cKDTree

from scanfit.body.landmark_placement import place_landmarks
from scanfit.body.source import BodySource
from scanfit.body.template import Template, check_template, triangulate_quads
from scanfit.errors import ScanfitError
from scanfit.geometry import mesh


def _canonical_faces(faces: np.ndarray) -> np.ndarray:
    """Rotate each face to start at its smallest index (winding kept), then sort the rows."""
    f = np.asarray(faces, dtype=np.int64)
    shift = np.argmin(f, axis=1)
    idx = (shift[:, None] + np.arange(3)[None, :]) % 3
    f = np.take_along_axis(f, idx, axis=1)
    return f[np.lexsort(f.T[::-1])]


def _decimated_half(assets: BodySource, target_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """HM08 indices (H,) of the kept right-half vertices and half faces (Fh, 3) in HM08 indices."""
    import pymeshlab

    v = assets.vertices
    tri = triangulate_quads(v, assets.body_faces)
    half = tri[(v[tri, 0] <= 0).all(axis=1)]
    used = np.unique(half)
    local = np.full(len(v), -1, dtype=np.int64)
    local[used] = np.arange(len(used))
    rim = mesh.boundary_loops(local[half])
    if len(rim) != 1 or not np.all(v[used[rim[0]], 0] == 0):
        raise ScanfitError("HM08 body: its right half is not a disc bounded by the mid-plane")
    n_rim = len(rim[0])
    # The full mesh has V = 2 H - n_rim vertices; a triangulated disc with H vertices, n_rim of
    # them on its rim, has 2 H - n_rim - 2 faces (Euler characteristic 1).
    h = (target_vertices + n_rim + 1) // 2
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(v[used], local[half]))
    ms.meshing_decimation_quadric_edge_collapse(
        targetfacenum=2 * h - n_rim - 2, qualitythr=0.6, preserveboundary=True,
        preservenormal=True, preservetopology=True, optimalplacement=False,
        planarquadric=True, planarweight=0.01, autoclean=True)
    out = ms.current_mesh()
    dv, df = out.vertex_matrix(), out.face_matrix().astype(np.int64)
    # Vertices were not moved, so each must coincide exactly with one HM08 half vertex.
    dist, nearest = cKDTree(v[used]).query(dv)
    if dist.max() > 0:
        raise ScanfitError("pymeshlab moved vertices despite optimalplacement=False")
    src = used[nearest]
    if len(np.unique(src)) != len(src):
        raise ScanfitError("decimation produced coincident vertices")
    return src, src[df]


def build_template(assets: BodySource, target_vertices: int = 7000) -> Template:
    """Build the symmetric template from the HM08 body, landmarks included.

    ``target_vertices`` is met to within a few vertices. Raises :class:`ScanfitError` if the
    result is not a single closed manifold with an exact mirror symmetry.
    """
    v = assets.vertices
    hm_mirror = assets.mirror
    src_half, half_faces = _decimated_half(assets, target_vertices)
    on_plane = np.zeros(len(v), dtype=bool)
    on_plane[src_half[v[src_half, 0] == 0]] = True
    half_faces = mesh.improve_by_flips(v, half_faces, protect=on_plane)

    source = np.unique(np.concatenate([src_half, hm_mirror[src_half]]))
    index = np.full(len(v), -1, dtype=np.int64)
    index[source] = np.arange(len(source))
    mirror = index[hm_mirror[source]]
    f_half = index[half_faces]
    faces = _canonical_faces(np.concatenate([f_half, mirror[f_half][:, ::-1]]))
    template = Template(vertices=v[source].copy(), faces=faces, mirror=mirror, source_vertex=source)
    check_template(template)
    return replace(template, markers=place_landmarks(template, assets))
