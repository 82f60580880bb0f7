"""scanfit.geometry.mesh on small synthetic meshes."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from scanfit.geometry import mesh


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=2)
    return np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64)


def grid(n: int = 5):
    """An n x n vertex planar grid in z = 0, two triangles per cell."""
    ij = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2)
    vertices = np.column_stack([ij.astype(float), np.zeros(len(ij))])
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return vertices, faces


def test_adjacency_is_symmetric_binary_and_matches_edges(sphere):
    v, f = sphere
    adj = mesh.adjacency(f)
    assert adj.shape == (len(v), len(v))
    assert (adj != adj.T).nnz == 0
    assert set(np.unique(adj.data)) == {1.0}
    assert adj.nnz == 2 * len(mesh.edges(f))
    assert adj.diagonal().sum() == 0


def test_umbrella_is_mean_of_neighbours_minus_self():
    v, f = grid(5)
    u = mesh.umbrella(f)
    np.testing.assert_allclose(u @ np.ones(len(v)), 0.0, atol=1e-12)
    centre = 12  # interior vertex of a regular planar grid: neighbours average to itself
    np.testing.assert_allclose((u @ v)[centre], 0.0, atol=1e-12)
    corner_neighbours = mesh.adjacency(f)[0].indices
    np.testing.assert_allclose((u @ v)[0], v[corner_neighbours].mean(0) - v[0])


def test_umbrella_zero_row_for_isolated_vertex():
    v, f = grid(3)
    u = mesh.umbrella(f, n_vertices=len(v) + 1)
    assert u[len(v)].nnz == 0


def test_components_and_manifold_checks(sphere):
    v, f = sphere
    assert mesh.connected_components(f)[0] == 1
    assert mesh.is_manifold(f)
    assert len(mesh.boundary_edges(f)) == 0
    two = np.concatenate([f, f + len(v)])
    assert mesh.connected_components(two)[0] == 2
    # Two fans sharing only their apex: edge-manifold but not vertex-manifold.
    bowtie = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [0, 4, 5], [0, 5, 6], [0, 6, 4]])
    assert mesh.is_edge_manifold(bowtie) and not mesh.is_vertex_manifold(bowtie)
    fin = np.concatenate([f, [[f[0, 0], f[0, 1], len(v)]]])  # a third face on one edge
    assert not mesh.is_edge_manifold(fin)


def test_boundary_loops_of_a_grid():
    _, f = grid(5)
    loops = mesh.boundary_loops(f)
    assert len(loops) == 1 and len(loops[0]) == 16


def test_dilate_grows_by_rings():
    v, f = grid(7)
    mask = np.zeros(len(v), bool)
    mask[24] = True  # the centre
    assert mesh.dilate(f, mask, 0).sum() == 1
    one = mesh.dilate(f, mask, 1)
    assert one.sum() == 1 + mesh.degrees(mesh.adjacency(f))[24]
    assert mesh.dilate(f, mask, 2).sum() > one.sum()
    assert mesh.dilate(f, mask, 10).all()


def test_points_from_barycentric_and_closest_points(sphere):
    v, f = sphere
    rng = np.random.default_rng(0)
    face = rng.integers(0, len(f), 20)
    bary = rng.dirichlet(np.ones(3), 20)
    pts = mesh.points_from_barycentric(v, f, face, bary)
    np.testing.assert_allclose(mesh.points_from_barycentric(v, f, [3], [[1.0, 0, 0]]), v[f[3, :1]])
    closest, tri, b = mesh.closest_points(v, f, pts * 1.05)
    assert b.min() >= 0 and np.allclose(b.sum(1), 1)
    np.testing.assert_allclose(mesh.points_from_barycentric(v, f, tri, b), closest, atol=1e-12)
    assert np.linalg.norm(closest - pts, axis=1).max() < 0.06


def test_normals_point_outward_on_a_sphere(sphere):
    v, f = sphere
    n = mesh.vertex_normals(v, f)
    assert (np.einsum("ij,ij->i", n, v) > 0.99).all()
    assert np.isclose(mesh.face_areas(v, f).sum(), trimesh.Trimesh(v, f).area)


def test_angles_and_aspect_of_equilateral():
    v = np.array([[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0]])
    f = np.array([[0, 1, 2]])
    np.testing.assert_allclose(mesh.triangle_angles(v, f), np.pi / 3)
    np.testing.assert_allclose(mesh.aspect_ratios(v, f), 1.0)


def test_flips_remove_a_sliver_pair_and_keep_the_surface():
    # A flat rhombus split along its long diagonal: two thin triangles; the flip fixes them.
    v = np.array([[-1.0, 0, 0], [1.0, 0, 0], [0, 0.2, 0], [0, -0.2, 0],
                  [-2.0, 1, 0], [2.0, 1, 0], [2.0, -1, 0], [-2.0, -1, 0]])
    f = np.array([[0, 1, 2], [1, 0, 3], [0, 2, 4], [2, 1, 5], [1, 3, 6], [3, 0, 7],
                  [4, 2, 5], [7, 6, 3]])
    before = mesh.triangle_angles(v, f).min()
    g = mesh.improve_by_flips(v, f)
    assert mesh.triangle_angles(v, g).min() > before
    assert np.isclose(mesh.face_areas(v, g).sum(), mesh.face_areas(v, f).sum())
    assert mesh.is_manifold(g)
    protected = np.zeros(len(v), bool)
    protected[[2, 3]] = True
    np.testing.assert_array_equal(mesh.improve_by_flips(v, f, protect=protected), f)
