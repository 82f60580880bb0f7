"""Template matching (Allen 2003): closest points, the affine solve, holes, refused markers."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from scanfit.errors import ScanfitError
from scanfit.geometry import mesh
from scanfit.learning import match_init
from scanfit.learning import matching as mt

NM = 40
SHAPE = np.array([0.25, 0.85, 0.15])  # a person-sized ellipsoid, metres


def ellipsoid(subdivisions: int) -> trimesh.Trimesh:
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    return trimesh.Trimesh(sphere.vertices * SHAPE + [0.0, 0.85, 0.0], sphere.faces, process=False)


def warp(points: np.ndarray, bend: float) -> np.ndarray:
    """A bend of ``bend`` metres and a taper, then a rigid motion: what the match must recover."""
    p = points.copy()
    p[:, 0] += bend * np.sin(2.5 * p[:, 1])
    p[:, 2] *= 1.0 + 3 * bend * (p[:, 1] - 0.85)
    return p @ Rotation.from_rotvec([0.05, 0.8, -0.03]).as_matrix().T + [0.1, 0.02, -0.05]


@pytest.fixture(scope="module", params=[0.0, 0.03], ids=["rigid", "bent"])
def case(request):
    """Template (642 vertices), its moved (and bent) finer copy with a hole as the scan, NM markers."""
    bend = request.param
    template = ellipsoid(3)
    fine = ellipsoid(4)
    centre = np.array([0.0, 0.85, 0.15])  # front of the belly
    near_hole = np.linalg.norm(fine.vertices - centre, axis=1) < 0.12
    keep = ~near_hole[fine.faces].any(axis=1)
    scan = trimesh.Trimesh(warp(fine.vertices, bend), fine.faces[keep], process=False)
    scan.remove_unreferenced_vertices()
    rng = np.random.default_rng(1)
    marker_face = rng.choice(len(template.faces), NM, replace=False)
    marker_bary = rng.dirichlet(np.ones(3), NM)
    truth = warp(template.vertices, bend)
    markers = mesh.points_from_barycentric(truth, template.faces, marker_face, marker_bary)
    hole = np.linalg.norm(template.vertices - centre, axis=1) < 0.10
    surface = mt.ScanSurface(scan.vertices, scan.faces, np.full(len(scan.vertices), 0.8))
    initial = match_init.standard_initialisation(
        template.vertices, mesh.points_from_barycentric(template.vertices, template.faces, marker_face, marker_bary),
        markers)
    result = mt.match(initial, template.faces, marker_face, marker_bary, surface, markers)
    return dict(bend=bend, template=template, scan=scan, surface=surface, truth=truth, hole=hole, markers=markers,
                marker_face=marker_face, marker_bary=marker_bary, result=result)


def test_closest_points_agree_with_trimesh(case):
    scan = case["scan"]
    rng = np.random.default_rng(0)
    queries = scan.vertices[rng.choice(len(scan.vertices), 300)] + rng.normal(0, 0.01, (300, 3))
    corr = case["surface"].closest(queries)
    _, distance, _ = trimesh.proximity.closest_point(scan, queries)
    np.testing.assert_allclose(np.linalg.norm(corr.points - queries, axis=1), distance, atol=1e-4)
    np.testing.assert_allclose(corr.confidence, 0.8)


def test_closest_on_triangles_regions():
    a, b, c = np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    points = np.array([[0.2, 0.2, 0.5], [-1, -1, 0], [2, -0.1, 0], [0.5, -1, 0], [1, 1, 0], [-1, 0.5, 0]])
    tri = [np.broadcast_to(x, points.shape) for x in (a, b, c)]
    bary = mt.closest_on_triangles(points, *tri)
    expected = [[0.6, 0.2, 0.2], [1, 0, 0], [0, 1, 0], [0.5, 0.5, 0], [0, 0.5, 0.5], [0.5, 0, 0.5]]
    np.testing.assert_allclose(bary, expected, atol=1e-12)


def test_points_over_the_hole_meet_the_rim(case):
    corr = case["surface"].closest(case["truth"])
    assert corr.on_rim[case["hole"]].all()
    assert corr.on_rim[~case["hole"]].mean() < 0.05


def test_match_recovers_the_correspondences(case):
    result, truth = case["result"], case["truth"]
    error = np.linalg.norm(result.vertices - truth, axis=1)
    # A rigid motion is recovered exactly up to the markers; a bend leaves some sliding along
    # the surface between the markers (the data term only pulls across it).
    assert np.sqrt(np.mean(error[~case["hole"]] ** 2)) < (0.001 if case["bend"] == 0 else 0.006)
    assert result.energies["data_rms_m"] < 0.001
    assert result.energies["markers_rms_m"] < 0.003


def test_hole_vertices_are_carried_smoothly_with_zero_confidence(case):
    result, truth, hole = case["result"], case["truth"], case["hole"]
    assert hole.sum() > 5
    assert np.all(result.confidence[hole] == 0)
    assert np.mean(result.confidence[~hole] > 0) > 0.95
    np.testing.assert_allclose(result.confidence[result.confidence > 0], 0.8)
    # No data there: the smoothness term carries the surface across the hole, close to the
    # true (unscanned) surface and as smooth as it.
    fine = ellipsoid(4)
    whole = mt.ScanSurface(warp(fine.vertices, case["bend"]), fine.faces, np.ones(len(fine.vertices)))
    gap = np.linalg.norm(whole.closest(result.vertices[hole]).points - result.vertices[hole], axis=1)
    assert gap.max() < 0.002
    assert np.linalg.norm(result.vertices[hole] - truth[hole], axis=1).max() < 0.01
    umbrella = mesh.umbrella(case["template"].faces)
    curvature = lambda v: np.linalg.norm(umbrella @ v, axis=1)[hole]  # noqa: E731
    assert curvature(result.vertices).max() < 1.5 * curvature(truth).max()


def test_markers_off_the_scan_or_too_few_are_refused(case):
    template = case["template"]
    args = (template.vertices, template.faces, case["marker_face"], case["marker_bary"], case["surface"])
    with pytest.raises(ScanfitError, match="do not overlap"):
        mt.match(*args, case["markers"] + [1.0, 0.0, 0.0])
    few = case["markers"].copy()
    few[3:] = np.nan
    with pytest.raises(ScanfitError, match="only 3 markers"):
        mt.match(*args, few)


def test_marker_warp_meets_the_markers_smoothly_and_moves_rigidly_with_them():
    template = ellipsoid(3)
    v, f = template.vertices, template.faces
    rng = np.random.default_rng(3)
    marker_face = rng.choice(len(f), NM, replace=False)
    marker_bary = rng.dirichlet(np.ones(3), NM)
    on_template = mesh.points_from_barycentric(v, f, marker_face, marker_bary)
    # A translation of every marker (one absent) is a constant offset: no bending at all.
    moved = on_template + [0.02, -0.01, 0.03]
    moved[5] = np.nan
    np.testing.assert_allclose(mt.marker_warp(v, f, marker_face, marker_bary, moved), v + [0.02, -0.01, 0.03],
                               atol=1e-8)
    # One marker pulled 2 cm: the template follows it closely there, and the offset fades
    # smoothly (no cone: the vertices next to the marker move about as much as its corners).
    # The other markers, kept where they are, are only those far from it.
    pulled = on_template.copy()
    pulled[0] += [0.0, 0.0, 0.02]
    pulled[np.linalg.norm(on_template - on_template[0], axis=1) < 0.3] = np.nan
    pulled[0] = on_template[0] + [0.0, 0.0, 0.02]
    kept = np.isfinite(pulled).all(axis=1)
    assert kept.sum() > 10
    warped = mt.marker_warp(v, f, marker_face, marker_bary, pulled)
    offsets = np.linalg.norm(warped - v, axis=1)
    reached = mesh.points_from_barycentric(warped, f, marker_face, marker_bary)
    assert np.linalg.norm(reached[kept] - pulled[kept], axis=1).max() < 0.004
    corners = f[marker_face[0]]
    ring = np.setdiff1d(np.flatnonzero(np.asarray(mesh.adjacency(f)[corners].sum(axis=0)).ravel()), corners)
    assert offsets[ring].min() > 0.5 * offsets[corners].max()
    far = np.linalg.norm(v - on_template[0], axis=1) > 0.5
    # A thin plate fades rather than stops: far away (> 0.5 m) a little of the pull is left.
    assert np.median(offsets[far]) < 0.002 and offsets[far].max() < 0.006


def test_scan_rim_is_the_edges_one_face_uses():
    """ScanSurface's rim (per face edge and per vertex) is exactly mesh.boundary_edges, on a
    sphere with holes cut out of it."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    centres = v[f].mean(axis=1)
    f = f[(np.linalg.norm(centres - v[0], axis=1) > 0.03) & (np.linalg.norm(centres - v[-1], axis=1) > 0.02)]
    surface = mt.ScanSurface(v, f, np.ones(len(v)))
    rim = mesh.boundary_edges(f)
    assert len(rim) > 20
    corners = np.stack([f, np.roll(f, -1, axis=1)], axis=2)[surface.rim_edge]
    assert {tuple(sorted(e)) for e in corners} == {tuple(e) for e in rim}
    expected = np.zeros(len(v), dtype=bool)
    expected[rim.ravel()] = True
    np.testing.assert_array_equal(surface.rim_vertex, expected)


def test_bending_energy_is_the_thin_plate_integral_of_a_spherical_harmonic():
    # On a sphere of radius r, Delta z = -2 z / r^2, so the integral of (Delta z)^2 is
    # 4 / r^4 * (4 pi r^4 / 3) = 16 pi / 3 for every r: metric, so the same on a fine and a coarse mesh.
    for subdivisions, radius in ((3, 1.0), (4, 0.3)):
        sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
        z = sphere.vertices[:, 2]
        energy = match_init.bending_energy(sphere.vertices, sphere.faces)
        assert z @ energy @ z == pytest.approx(16 * np.pi / 3, rel=0.03)
        # Constant offsets cost nothing.
        assert np.abs(energy @ np.ones(len(z))).max() < 1e-6 * np.abs(energy).max()
