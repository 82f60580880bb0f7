"""The 73 CAESAR landmarks: their names, mirror pairs, and :class:`Markers` on a mesh surface.

The placement of the landmarks on the template is :mod:`scanfit.body.landmark_placement` (from
the geometric rules of :mod:`scanfit.body.landmark_rules`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scanfit.errors import ScanfitError
from scanfit.geometry import mesh

CAESAR_LANDMARKS: tuple[str, ...] = (
    "Sellion", "Rt. Infraorbitale", "Lt. Infraorbitale", "Supramenton", "Rt. Tragion",
    "Rt. Gonion", "Lt. Tragion", "Lt. Gonion", "Nuchale", "Rt. Clavicale", "Suprasternale",
    "Lt. Clavicale", "Rt. Thelion/Bustpoint", "Lt. Thelion/Bustpoint", "Substernale",
    "Rt. 10th Rib", "Rt. ASIS", "Lt. 10th Rib", "Lt. ASIS", "Rt. Iliocristale",
    "Rt. Trochanterion", "Lt. Iliocristale", "Lt. Trochanterion", "Cervicale",
    "10th Rib Midspine", "Rt. PSIS", "Lt. PSIS", "Waist, Preferred, Post.", "Rt. Acromion",
    "Rt. Axilla, Ant.", "Rt. Radial Styloid", "Rt. Axilla, Post.", "Rt. Olecranon",
    "Rt. Humeral Lateral Epicn", "Rt. Humeral Medial Epicn", "Rt. Radiale",
    "Rt. Metacarpal-Phal. II", "Rt. Dactylion", "Rt. Ulnar Styloid", "Rt. Metacarpal-Phal. V",
    "Lt. Acromion", "Lt. Axilla, Ant.", "Lt. Radial Styloid", "Lt. Axilla, Post.",
    "Lt. Olecranon", "Lt. Humeral Lateral Epicn", "Lt. Humeral Medial Epicn", "Lt. Radiale",
    "Lt. Metacarpal-Phal. II", "Lt. Dactylion", "Lt. Ulnar Styloid", "Lt. Metacarpal-Phal. V",
    "Rt. Knee Crease", "Rt. Femoral Lateral Epicn", "Rt. Femoral Medial Epicn",
    "Rt. Metatarsal-Phal. V", "Rt. Lateral Malleolus", "Rt. Medial Malleolus", "Rt. Sphyrion",
    "Rt. Metatarsal-Phal. I", "Rt. Calcaneous, Post.", "Rt. Digit II", "Lt. Knee Crease",
    "Lt. Femoral Lateral Epicn", "Lt. Femoral Medial Epicn", "Lt. Metatarsal-Phal. V",
    "Lt. Lateral Malleolus", "Lt. Medial Malleolus", "Lt. Sphyrion", "Lt. Metatarsal-Phal. I",
    "Lt. Calcaneous, Post.", "Lt. Digit II", "Crotch",
)


def mirror_name(name: str) -> str:
    """``Rt. X`` <-> ``Lt. X``; midline names map to themselves."""
    if name.startswith("Rt. "):
        return "Lt. " + name[4:]
    if name.startswith("Lt. "):
        return "Rt. " + name[4:]
    return name


def mirror_indices(names: tuple[str, ...] = CAESAR_LANDMARKS) -> np.ndarray:
    """(M,) int64: position in ``names`` of each name's mirror partner (itself on the midline)."""
    where = {n: i for i, n in enumerate(names)}
    try:
        return np.array([where[mirror_name(n)] for n in names], dtype=np.int64)
    except KeyError as exc:
        raise ScanfitError(f"landmark {exc.args[0]!r} has no mirror partner in the set") from exc


@dataclass(frozen=True, eq=False)
class Markers:
    """Named points on a mesh surface.

    names: (M,) landmark names; face: (M,) int64 face indices; bary: (M, 3) float64 barycentric
    weights (each row >= 0, summing to 1) of the face's three corners; mesh_faces: (F, 3) int64
    faces of the mesh the markers live on (the template's), so that any deformation of it given
    by its vertices alone places the markers.
    """

    names: tuple[str, ...]
    face: np.ndarray
    bary: np.ndarray
    mesh_faces: np.ndarray

    def __post_init__(self):
        if len(self.names) != len(self.face) or self.bary.shape != (len(self.face), 3):
            raise ScanfitError("markers: names, face and bary lengths differ")
        for arr in (self.face, self.bary, self.mesh_faces):
            arr.setflags(write=False)

    def positions(self, vertices: np.ndarray) -> np.ndarray:
        """(M, 3) marker positions given the (V, 3) vertices of the (deformed) template."""
        return mesh.points_from_barycentric(vertices, self.mesh_faces, self.face, self.bary)

    def index(self, name: str) -> int:
        """Row of ``name``."""
        try:
            return self.names.index(name)
        except ValueError as exc:
            raise ScanfitError(f"unknown marker {name!r}") from exc

