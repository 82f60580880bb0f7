"""Shared fixtures: a tiny valid project on disk, for the input and stage tests."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml

MARKERS = {"Sellion": (0.0, 1.6, 0.1), "Rt. Acromion": (-0.2, 1.4, 0.0), "Lt. Acromion": (0.2, 1.4, 0.0),
           "Crotch": (0.0, 0.85, 0.0), "Waist, Preferred, Post.": (0.0, 1.05, -0.12)}


def write_scan(path: Path, scale: float = 1.0, confidence: bool = True) -> trimesh.Trimesh:
    """A person-sized ellipsoid scan (1.7 m tall) as PLY with a per-vertex confidence property."""
    mesh = trimesh.creation.icosphere(subdivisions=3)
    mesh.vertices = mesh.vertices * np.array([0.25, 0.85, 0.15]) * scale + np.array([0, 0.85, 0]) * scale
    if confidence:
        mesh.vertex_attributes["confidence"] = np.linspace(0.2, 1.0, len(mesh.vertices)).astype(np.float32)
    path.write_bytes(trimesh.exchange.ply.export_ply(mesh, include_attributes=confidence))
    return mesh


def write_markers(path: Path, markers: dict[str, tuple[float, float, float]]) -> None:
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["name", "x", "y", "z"])
        for name, xyz in markers.items():
            writer.writerow([name, *xyz])


@pytest.fixture
def tiny_project(tmp_path: Path) -> Path:
    """A one-subject, two-scan project; returns the path of its project.yaml."""
    (tmp_path / "s00").mkdir()
    scans = []
    for scan_id in ("s00_standing", "s00_seated"):
        write_scan(tmp_path / "s00" / f"{scan_id}.ply")
        write_markers(tmp_path / "s00" / f"{scan_id}.markers.csv", MARKERS)
        scans.append({"id": scan_id, "mesh": f"s00/{scan_id}.ply", "markers": f"s00/{scan_id}.markers.csv"})
    config = {"scanfit_project": 1, "name": "tiny", "units": "m", "markers": {"extra": []},
              "subjects": [{"id": "s00", "height_m": 1.7, "weight_kg": 70.0,
                            "standard_scan": "s00_standing", "scans": scans}]}
    path = tmp_path / "project.yaml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


@pytest.fixture(scope="session")
def template_artifact(tmp_path_factory) -> Path:
    """A template artifact built once per test session by ``scanfit template build``."""
    from click.testing import CliRunner

    from scanfit.stages.cli import main

    out = tmp_path_factory.mktemp("template") / "template.h5"
    result = CliRunner().invoke(main, ["template", "build", "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture(scope="session")
def template_bundle(template_artifact: Path):
    """The session's template artifact loaded back (:class:`scanfit.io.artifacts.TemplateBundle`)."""
    from scanfit.io.artifacts import load_template

    return load_template(template_artifact)
