"""The template mesh built from HM08: size, symmetry, topology, quality, reproducibility."""
from __future__ import annotations

import time

import numpy as np
import pytest

from scanfit.body.template import Template, quality_report
from scanfit.body.template_build import build_template
from scanfit.geometry import mesh
from scanfit.io.assets import default_assets


@pytest.fixture(scope="module")
def assets():
    return default_assets()


@pytest.fixture(scope="module")
def built(assets):
    start = time.perf_counter()
    template = build_template(assets)
    return template, time.perf_counter() - start


@pytest.fixture(scope="module")
def template(built) -> Template:
    return built[0]


def test_size_and_types(template):
    assert 6000 <= template.n_vertices <= 8000
    assert abs(template.n_vertices - 7000) <= 10
    assert template.vertices.dtype == np.float64 and template.vertices.shape == (template.n_vertices, 3)
    for arr in (template.faces, template.mirror, template.source_vertex):
        assert arr.dtype == np.int64
    assert template.faces.shape[1] == 3 and template.faces.min() == 0
    assert template.faces.max() == template.n_vertices - 1


def test_build_is_fast(built):
    assert built[1] < 30.0


def test_vertices_are_hm08_vertices(template, assets):
    np.testing.assert_array_equal(template.vertices, assets.vertices[template.source_vertex])
    assert len(np.unique(template.source_vertex)) == template.n_vertices
    assert np.isin(template.source_vertex, assets.body_vertices).all()


def test_mirror_is_an_involution_matching_positions(template, assets):
    m = template.mirror
    np.testing.assert_array_equal(m[m], np.arange(template.n_vertices))
    assert np.abs(template.vertices[m] * [-1, 1, 1] - template.vertices).max() < 1e-3
    np.testing.assert_array_equal(template.source_vertex[m], assets.mirror[template.source_vertex])
    fixed = m == np.arange(template.n_vertices)
    assert (template.vertices[fixed, 0] == 0).all()
    assert (template.vertices[~fixed, 0] != 0).all()


def test_faces_map_onto_faces(template):
    fm = template.face_mirror
    assert (fm >= 0).all()
    np.testing.assert_array_equal(fm[fm], np.arange(len(template.faces)))
    mirrored = template.mirror[template.faces][:, ::-1]
    np.testing.assert_array_equal(np.sort(mirrored, 1), np.sort(template.faces[fm], 1))


def test_one_closed_manifold_outward(template):
    f = template.faces
    assert mesh.connected_components(f, template.n_vertices)[0] == 1
    assert mesh.is_manifold(f)
    assert len(mesh.boundary_edges(f)) == 0  # HM08's body group has no openings
    tm = template.trimesh
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.euler_number == 2
    assert 0.05 < tm.volume < 0.06  # m^3, outward normals


def test_triangle_quality(template):
    q = quality_report(template)
    assert q["min_angle_deg"] > 5.0
    assert q["p1_min_angle_deg"] > 10.0
    assert q["max_aspect"] < 15.0


def test_hash_is_stable_and_sensitive(template, assets):
    again = build_template(assets)
    assert again.hash == template.hash
    np.testing.assert_array_equal(again.faces, template.faces)
    assert len(template.hash) == 64
    moved = template.vertices.copy()
    moved[0, 0] += 1e-6
    other = Template(moved, template.faces.copy(), template.mirror.copy(), template.source_vertex.copy())
    assert other.hash != template.hash


def test_derived_properties(template):
    assert template.adjacency.shape == (template.n_vertices,) * 2
    np.testing.assert_allclose(template.umbrella @ np.ones(template.n_vertices), 0, atol=1e-12)
    n = template.vertex_normals
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)
    # Normals are mirror images too.
    np.testing.assert_allclose(n[template.mirror] * [-1, 1, 1], n, atol=1e-9)
    with pytest.raises(ValueError):
        template.vertices[0, 0] = 1.0


# --- the IK prior's training bodies: drawn apart from the sample world ----------------------------

def test_training_bodies_come_from_their_own_uniform_generator(assets, template):
    from scanfit.io.population import morph, sample_identity, sample_training_identity, training_bodies, training_rng

    joints = ("joint-l-upper-leg", "joint-r-knee", "joint-neck")
    landmarks, centres = training_bodies(assets, template, joints, 3, seed=11)
    # Recompute the first bodies on the full mesh from the training generator itself.
    rng = training_rng(11)
    m = template.markers
    corners = template.source_vertex[m.mesh_faces[m.face]]
    for n in range(3):
        body = morph(assets, sample_training_identity(rng))
        cubes = assets.joint_cube_centres(body)
        assert np.allclose(centres[n], [cubes[j] for j in joints], atol=1e-9)
        assert np.allclose(landmarks[n], np.einsum("mk,mka->ma", m.bary, body[corners]), atol=1e-9)
    # Not the world's generator: the world draws subject k from child k of SeedSequence(seed).
    world_first = sample_identity(np.random.default_rng(np.random.SeedSequence(11).spawn(1)[0]))
    assert sample_training_identity(training_rng(11)) != world_first
    # Wider than the world's adults: flat over the macro ranges (std of U(0.02, 0.98) = 0.277
    # against the world's 0.17 for muscle and weight).
    rng = training_rng(0)
    drawn = [sample_training_identity(rng) for _ in range(2000)]
    world_rng = np.random.default_rng(0)
    world = [sample_identity(world_rng) for _ in range(2000)]
    for key in ("muscle", "weight", "height"):
        train = np.array([getattr(i, key) for i in drawn])
        assert np.std(train) == pytest.approx(0.96 / np.sqrt(12), rel=0.05)
        assert np.std(train) > 1.4 * np.std([getattr(i, key) for i in world])
        assert train.min() < 0.05 and train.max() > 0.95
