"""The well-posed match figures on shapes whose answers are known in closed form: a sphere grown
and turned (an offset along the normal and a slide along the surface), a sphere with its cap
pressed flat (a hole the result did not fill), and barycentric landmarks; and the project copy
without the held-out landmarks."""
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from scanfit.bench import match as bench_match
from scanfit.bench.heldout import HELDOUT_LANDMARKS, heldout_project
from scanfit.bench.match import landmark_key
from scanfit.body.landmarks import Markers
from scanfit.io.inputs import read_markers, read_project

R = 0.1          # sphere radius, m
GROW = 0.003     # the result's offset along the normal, m
TURN = 0.04      # the result's turn about z, rad: a 4 mm slide at the equator
CAP = 0.8 * R    # the height above which the flattened result presses the sphere flat
NAMES = ("Sellion", "Substernale", "Nuchale")  # the first two are held out by default


@pytest.fixture(scope="module")
def sphere():
    return trimesh.creation.icosphere(subdivisions=4, radius=R)


def _truth_world(folder: Path, body: np.ndarray, markers: np.ndarray) -> Path:
    """A world folder holding one scan's truth: the body and its markers (``NAMES``)."""
    (folder / "truth" / "scans").mkdir(parents=True)
    with h5py.File(folder / "truth" / "scans" / "a.h5", "w") as h5:
        h5["hm08_body"] = body.astype(np.float32)
        h5["pose/angle_names"] = np.array([b"elbow_l", b"knee_r"])
        h5["pose/angles"] = np.zeros(2)
        h5["markers/names"] = np.array([n.encode() for n in NAMES])
        h5["markers/true"] = markers
    return folder


def _figures(tmp_path: Path, sphere, result: np.ndarray, true_markers: np.ndarray, template) -> dict:
    body = np.asarray(sphere.vertices)
    world = _truth_world(tmp_path, body, true_markers)
    truths = bench_match.TruthScans(world, np.asarray(sphere.faces), np.arange(len(body)))
    return bench_match.method_figures({"a": (result, np.ones(len(result)), 1.0, 1.0)}, truths, template)


def _template(sphere) -> SimpleNamespace:
    faces = np.asarray(sphere.faces)
    markers = Markers(NAMES, np.array([10, 500, 2000]), np.array([[0.2, 0.3, 0.5], [1 / 3, 1 / 3, 1 / 3],
                                                                    [0.6, 0.2, 0.2]]), faces)
    return SimpleNamespace(faces=faces, markers=markers)


def _on_faces(vertices: np.ndarray, faces: np.ndarray, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    return np.einsum("mk,mkd->md", bary, vertices[faces[face]])


def _rms_mm(values) -> float:
    return 1000 * float(np.sqrt(np.mean(np.square(values))))


def test_a_grown_turned_sphere_splits_into_its_normal_offset_and_its_slide(tmp_path, sphere):
    truth = np.asarray(sphere.vertices)
    result = (1 + GROW / R) * truth @ Rotation.from_rotvec([0, 0, TURN]).as_matrix().T
    template = _template(sphere)
    # The true markers sit 2 mm off the sphere along z, so each held-out error is known exactly.
    true_markers = _on_faces(truth, template.faces, template.markers.face, template.markers.bary) + [0, 0, 0.002]
    figures = _figures(tmp_path, sphere, result, true_markers, template)
    # The exact sphere's normals are radial: split the error against them.
    error = result - truth
    radial = truth / np.linalg.norm(truth, axis=1, keepdims=True)
    along = (error * radial).sum(axis=1)
    across = np.linalg.norm(error - along[:, None] * radial, axis=1)
    assert figures["normal_rms_mm"] == pytest.approx(_rms_mm(along), rel=1e-2)
    assert figures["corr_rms_mm_normal"] == figures["normal_rms_mm"]
    assert figures["corr_rms_mm_tangential"] == pytest.approx(_rms_mm(across), rel=1e-2)
    assert _rms_mm(across) > 2.0   # the slide is there to be seen, a few mm
    assert figures["corr_rms_mm"] ** 2 == pytest.approx(figures["normal_rms_mm"] ** 2
                                                         + figures["corr_rms_mm_tangential"] ** 2, rel=1e-9)
    # Every result vertex is GROW outside the sphere, every point of the sphere GROW inside the
    # result; the facets' sag (under 0.1 mm at this resolution) is all that differs.
    assert figures["surface_rms_mm_truth"] == pytest.approx(1000 * GROW, abs=0.15)
    assert figures["coverage_rms_mm_truth"] == pytest.approx(1000 * GROW, abs=0.15)
    placed = _on_faces(result, template.faces, template.markers.face, template.markers.bary)
    held = [NAMES.index(n) for n in NAMES if n in HELDOUT_LANDMARKS]
    assert held == [0, 1]
    expected = _rms_mm(np.linalg.norm(placed[held] - true_markers[held], axis=1))
    assert figures["heldout_landmark_rms_mm"] == pytest.approx(expected, rel=1e-9)
    by_name = figures["heldout_landmark_rms_mm_by_name"]
    assert set(by_name) == {landmark_key(NAMES[k]) for k in held}
    for k in held:
        assert by_name[landmark_key(NAMES[k])] == pytest.approx(
            1000 * np.linalg.norm(placed[k] - true_markers[k]), rel=1e-9)


def test_a_flattened_cap_counts_in_coverage_as_the_missing_part_of_the_sphere(tmp_path, sphere):
    truth = np.asarray(sphere.vertices)
    result = truth.copy()
    result[:, 2] = np.minimum(result[:, 2], CAP)
    template = _template(sphere)
    markers = _on_faces(truth, template.faces, template.markers.face, template.markers.bary)
    figures = _figures(tmp_path, sphere, result, markers, template)
    # Archimedes: height is uniform over a sphere's area, so the true surface's points above the
    # cap, each (z - CAP) from the flat result, give a mean square of (R - CAP)^3 / (6 R).
    assert figures["coverage_rms_mm_truth"] == pytest.approx(1000 * np.sqrt((R - CAP) ** 3 / (6 * R)), rel=0.05)
    # A pressed vertex is R - |p| inside the sphere.
    assert figures["surface_rms_mm_truth"] == pytest.approx(_rms_mm(R - np.linalg.norm(result, axis=1)), abs=0.1)
    radial = truth / R
    assert figures["normal_rms_mm"] == pytest.approx(_rms_mm(((result - truth) * radial).sum(axis=1)), rel=1e-2)


def test_heldout_project_drops_only_the_withheld_rows(tmp_path):
    world = tmp_path / "world"
    (world / "s0").mkdir(parents=True)
    (world / "s0" / "a.ply").write_text("mesh")
    rows = {"Sellion": (0.1, 1.5, 0.0), "Rt. Axilla, Post.": (0.2, 1.2, -0.1), "Nuchale": (0.0, 1.4, 0.1)}
    (world / "s0" / "a.csv").write_text("name,x,y,z\n" + "".join(f'"{n}",{x},{y},{z}\n' for n, (x, y, z) in rows.items()))
    (world / "project.yaml").write_text(
        "scanfit_project: 1\nname: t\nunits: m\nsubjects:\n- id: s0\n  height_m: 1.7\n  standard_scan: a\n"
        "  scans:\n  - id: a\n    mesh: s0/a.ply\n    markers: s0/a.csv\n")
    path = heldout_project(world / "project.yaml", tmp_path / "held", withheld=("Sellion", "Rt. Axilla, Post."))
    project = read_project(path)
    (subject,) = project.subjects
    assert subject.height_m == 1.7 and subject.standard_scan == "a"
    entry = subject.scans[0]
    assert entry.mesh == (world / "s0" / "a.ply").resolve()
    kept = read_markers(entry.markers, project.marker_names)
    assert list(kept) == ["Nuchale"]
    np.testing.assert_array_equal(kept["Nuchale"], rows["Nuchale"])
    # A second call leaves the current copy as it is.
    stamp = entry.markers.stat().st_mtime_ns
    heldout_project(world / "project.yaml", tmp_path / "held", withheld=("Sellion", "Rt. Axilla, Post."))
    assert entry.markers.stat().st_mtime_ns == stamp


def test_landmark_keys_have_no_dots_or_spaces():
    assert landmark_key("Lt. 10th Rib") == "lt_10th_rib"
    assert landmark_key("Rt. Axilla, Post.") == "rt_axilla_post"
    assert len({landmark_key(n) for n in HELDOUT_LANDMARKS}) == len(HELDOUT_LANDMARKS)
