"""The canonical template mesh M: a symmetric ~7000-vertex decimation of the HM08 body.

The paper (§1.2) fits one template of about 7000 vertices to every scan. Ours is made from the
MakeHuman HM08 ``body`` group so that everything MakeHuman knows per vertex (skinning weights,
morph targets, the simulator's ground truth) transfers to the template by plain indexing:
every template vertex *is* an HM08 vertex (``source_vertex``), at exactly its rest position.

Its construction is :func:`scanfit.body.template_build.build_template`.

Axes and units are MakeHuman's (see :mod:`scanfit.body.source`): metres, y up, the body faces +z,
the body's left is +x.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp
import trimesh

from scanfit.body.landmarks import Markers
from scanfit.errors import ScanfitError
from scanfit.geometry import mesh

HASH_ROUNDING = 1e-9  # metres; the hash is over positions rounded to this


@dataclass(frozen=True, eq=False)
class Template:
    """The template mesh.

    vertices: (V, 3) float64 metres, rest pose, MakeHuman axes.
    faces: (F, 3) int64, counter-clockwise seen from outside.
    mirror: (V,) int64, vertex mirrored across x = 0 (itself on the mid-plane); involution.
    source_vertex: (V,) int64 HM08 vertex index of each template vertex.
    markers: the 73 CAESAR landmarks on the surface (None only while being built).
    """

    vertices: np.ndarray
    faces: np.ndarray
    mirror: np.ndarray
    source_vertex: np.ndarray
    markers: Markers | None = field(default=None)

    def __post_init__(self):
        for name in ("vertices", "faces", "mirror", "source_vertex"):
            getattr(self, name).setflags(write=False)

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @cached_property
    def hash(self) -> str:
        """sha256 hex over vertices (rounded to 1e-9 m, as int64) and faces (int64), shapes included."""
        digest = hashlib.sha256()
        q = np.round(self.vertices / HASH_ROUNDING).astype("<i8")
        digest.update(np.asarray(q.shape, "<i8").tobytes())
        digest.update(q.tobytes())
        f = self.faces.astype("<i8")
        digest.update(np.asarray(f.shape, "<i8").tobytes())
        digest.update(f.tobytes())
        return digest.hexdigest()

    @cached_property
    def adjacency(self) -> sp.csr_matrix:
        """(V, V) CSR vertex adjacency (see :func:`scanfit.geometry.mesh.adjacency`)."""
        return mesh.adjacency(self.faces, self.n_vertices)

    @cached_property
    def umbrella(self) -> sp.csr_matrix:
        """(V, V) CSR uniform Laplacian U (see :func:`scanfit.geometry.mesh.umbrella`)."""
        return mesh.umbrella(self.faces, self.n_vertices)

    @cached_property
    def vertex_normals(self) -> np.ndarray:
        """(V, 3) unit outward rest-pose normals."""
        return mesh.vertex_normals(self.vertices, self.faces)

    @cached_property
    def face_mirror(self) -> np.ndarray:
        """(F,) int64: the face that is the mirror image of each face; involution."""
        return _face_mirror(self.faces, self.mirror)

    @cached_property
    def trimesh(self) -> trimesh.Trimesh:
        """A read-only trimesh view of the rest pose (not re-processed: indices are kept)."""
        return trimesh.Trimesh(self.vertices, self.faces, process=False, validate=False)


def triangulate_quads(vertices: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """(2Q, 3) int64 triangles from (Q, 4) quads, split along the shorter diagonal.

    The shorter diagonal gives the fatter pair of triangles; orientation is kept.
    """
    q = np.asarray(quads, dtype=np.int64)
    v = np.asarray(vertices, dtype=np.float64)
    d02 = np.linalg.norm(v[q[:, 0]] - v[q[:, 2]], axis=1)
    d13 = np.linalg.norm(v[q[:, 1]] - v[q[:, 3]], axis=1)
    split02 = np.stack([q[:, [0, 1, 2]], q[:, [0, 2, 3]]], axis=1)
    split13 = np.stack([q[:, [0, 1, 3]], q[:, [1, 2, 3]]], axis=1)
    return np.where((d02 <= d13)[:, None, None], split02, split13).reshape(-1, 3)


def _face_mirror(faces: np.ndarray, mirror: np.ndarray) -> np.ndarray:
    """(F,) index of the mirror face of each face, -1 where there is none."""
    f = np.asarray(faces, dtype=np.int64)
    n = int(f.max()) + 1

    def key(rows):
        # A face is identified by its rotation that starts at its smallest index.
        shift = np.argmin(rows, axis=1)
        r = np.take_along_axis(rows, (shift[:, None] + np.arange(3)[None, :]) % 3, axis=1)
        return (r[:, 0] * n + r[:, 1]) * n + r[:, 2]

    k_faces = key(f)
    k_mirr = key(mirror[f][:, ::-1])  # mirroring reverses the winding
    order = np.argsort(k_faces)
    out = order[np.minimum(np.searchsorted(k_faces[order], k_mirr), len(f) - 1)]
    return np.where(k_faces[out] == k_mirr, out, -1).astype(np.int64)


def check_template(template: Template) -> None:
    """Raise :class:`ScanfitError` unless the template is one closed manifold with exact symmetry."""
    t = template
    problems = []
    if not np.array_equal(t.mirror[t.mirror], np.arange(t.n_vertices)):
        problems.append("mirror map is not an involution")
    if np.abs(t.vertices[t.mirror] * [-1, 1, 1] - t.vertices).max() > 1e-9:
        problems.append("mirrored vertices do not coincide")
    if (t.face_mirror < 0).any():
        problems.append("some faces have no mirror face")
    if mesh.connected_components(t.faces, t.n_vertices)[0] != 1:
        problems.append("not a single connected component")
    if not mesh.is_manifold(t.faces):
        problems.append("not manifold")
    if len(mesh.boundary_edges(t.faces)):
        problems.append("has boundary edges")
    if (mesh.face_areas(t.vertices, t.faces) <= 0).any():
        problems.append("has degenerate faces")
    if problems:
        raise ScanfitError("template construction failed: " + "; ".join(problems))


def quality_report(template: Template) -> dict[str, float]:
    """Triangle-quality figures: min / 1st-percentile / median smallest angle (degrees), aspect."""
    smallest = np.degrees(mesh.triangle_angles(template.vertices, template.faces).min(axis=1))
    aspect = mesh.aspect_ratios(template.vertices, template.faces)
    return {
        "vertices": template.n_vertices,
        "faces": len(template.faces),
        "min_angle_deg": float(smallest.min()),
        "p1_min_angle_deg": float(np.percentile(smallest, 1)),
        "median_min_angle_deg": float(np.median(smallest)),
        "faces_below_10_deg": int((smallest < 10).sum()),
        "max_aspect": float(aspect.max()),
        "p99_aspect": float(np.percentile(aspect, 99)),
    }
