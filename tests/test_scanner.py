"""The virtual scanner's density settings: named densities, remeshing to millimetre edges."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from scanfit.errors import ScanfitError
from scanfit.stages.cli import main
from scanfit.world.scanner import SCAN_DENSITIES, ScannerConfig, remesh, scanner_at_density


def _edges(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    return np.linalg.norm(vertices[faces] - vertices[np.roll(faces, 1, axis=1)], axis=2).ravel()


def test_named_density_sets_the_edge_and_keeps_the_smallest_island_area():
    base = ScannerConfig()
    dense = scanner_at_density(base, "scanner")
    assert dense.edge_m == SCAN_DENSITIES["scanner"] == 0.0023
    # The smallest kept island has the same area: faces scale with the inverse square of the edge.
    assert dense.min_island_faces * dense.edge_m ** 2 == pytest.approx(base.min_island_faces * base.edge_m ** 2,
                                                                       rel=0.01)
    assert scanner_at_density(base, "cm") == base
    with pytest.raises(ScanfitError, match="unknown scan density 'fine'.*scanner"):
        scanner_at_density(base, "fine")


def test_millimetre_remesh_reaches_its_edge_on_the_same_surface():
    """A sphere of 1.5 to 3 cm edges (coarser than the body's median) remeshed to the scanner
    density: edges near 2.3 mm, every vertex new and on the sphere to the chord's sagitta."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    vertices, faces = remesh(np.asarray(sphere.vertices), np.asarray(sphere.faces), SCAN_DENSITIES["scanner"])
    edges = _edges(vertices, faces)
    assert 0.8 * 0.0023 < np.median(edges) < 1.25 * 0.0023
    radius = np.linalg.norm(vertices, axis=1)
    coarse_sagitta = 0.1 - np.linalg.norm(np.asarray(sphere.vertices)[sphere.faces].mean(axis=1), axis=1).min()
    assert radius.max() < 0.1 + 1e-9 and radius.min() > 0.1 - coarse_sagitta
    assert len(vertices) > 15 * len(sphere.vertices)


def test_sample_build_refuses_an_unknown_density(tmp_path):
    result = CliRunner().invoke(main, ["sample", "build", str(tmp_path / "w"), "--scan-density", "fine"])
    assert result.exit_code == 2 and "--scan-density" in result.output
    assert not (tmp_path / "w").exists()
