"""Input readers and ``scanfit check``: good input reads, each bad input fails clearly, writes nothing."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import MARKERS, write_markers, write_scan

from scanfit.body.landmarks import CAESAR_LANDMARKS
from scanfit.errors import ScanfitError
from scanfit.io.inputs import read_markers, read_project, read_scan
from scanfit.stages.cli import main


def run_check(project: Path, out: Path):
    return CliRunner().invoke(main, ["check", str(project), "--out", str(out)])


def assert_refused(project: Path, tmp_path: Path, *fragments: str) -> None:
    """`scanfit check` exits non-zero with a one-line message holding every fragment, writes nothing."""
    out = tmp_path / "summary.json"
    result = run_check(project, out)
    assert result.exit_code == 2, result.output
    message = result.output.strip()
    assert message.count("\n") == 0, message
    for fragment in fragments:
        assert fragment in message
    assert not out.exists()
    assert not list(tmp_path.glob(".summary.json.*"))


def test_valid_project_reads_and_summary_is_written(tiny_project: Path, tmp_path: Path):
    project = read_project(tiny_project)
    assert [s.id for s in project.subjects] == ["s00"]
    assert project.subjects[0].standard_scan == "s00_standing"
    scan = read_scan(project.subjects[0].scans[0].mesh)
    assert scan.confidence.min() == pytest.approx(0.2, abs=1e-6)
    assert scan.confidence.max() == pytest.approx(1.0, abs=1e-6)
    markers = read_markers(project.subjects[0].scans[0].markers, project.marker_names)
    np.testing.assert_allclose(markers["Rt. Acromion"], MARKERS["Rt. Acromion"])
    out = tmp_path / "summary.json"
    result = run_check(tiny_project, out)
    assert result.exit_code == 0, result.output
    assert out.exists() and "s00_seated" in out.read_text()


def test_marker_name_with_comma_round_trips(tmp_path: Path):
    path = tmp_path / "m.csv"
    write_markers(path, {"Rt. Axilla, Ant.": (0.1, 1.3, 0.05)})
    assert "Rt. Axilla, Ant." in read_markers(path, CAESAR_LANDMARKS)


def test_missing_mesh(tiny_project: Path, tmp_path: Path):
    (tiny_project.parent / "s00" / "s00_seated.ply").unlink()
    assert_refused(tiny_project, tmp_path, "project.yaml", "s00_seated.ply", "does not exist")


def test_empty_mesh(tiny_project: Path, tmp_path: Path):
    (tiny_project.parent / "s00" / "s00_seated.ply").write_bytes(b"")
    assert_refused(tiny_project, tmp_path, "s00_seated.ply", "empty")


def test_unreadable_mesh(tiny_project: Path, tmp_path: Path):
    (tiny_project.parent / "s00" / "s00_seated.ply").write_bytes(b"ply\nthis is not a mesh\x00\x01")
    assert_refused(tiny_project, tmp_path, "s00_seated.ply", "cannot read scan mesh")


def test_nan_coordinates(tiny_project: Path, tmp_path: Path):
    path = tiny_project.parent / "s00" / "s00_seated.ply"
    mesh = write_scan(path, confidence=False)
    mesh.vertices[3] = np.nan
    path.write_bytes(mesh.export(file_type="ply"))
    assert_refused(tiny_project, tmp_path, "s00_seated.ply", "NaN")


def test_scan_in_millimetres(tiny_project: Path, tmp_path: Path):
    write_scan(tiny_project.parent / "s00" / "s00_seated.ply", scale=1000.0)
    assert_refused(tiny_project, tmp_path, "s00_seated.ply", "millimetres")


def test_unknown_marker_name(tiny_project: Path, tmp_path: Path):
    write_markers(tiny_project.parent / "s00" / "s00_seated.markers.csv", {**MARKERS, "Rt. Elbow Tip": (0, 1, 0)})
    assert_refused(tiny_project, tmp_path, "s00_seated.markers.csv", "unknown marker name 'Rt. Elbow Tip'")


def test_duplicated_marker(tiny_project: Path, tmp_path: Path):
    path = tiny_project.parent / "s00" / "s00_seated.markers.csv"
    write_markers(path, MARKERS)
    with open(path, "a") as fh:
        fh.write("Sellion,0.0,1.61,0.1\n")
    assert_refused(tiny_project, tmp_path, "s00_seated.markers.csv", "'Sellion' appears twice")


def test_markers_in_millimetres(tmp_path: Path):
    path = tmp_path / "m.csv"
    write_markers(path, {name: tuple(1000 * np.array(xyz)) for name, xyz in MARKERS.items()})
    with pytest.raises(ScanfitError, match="millimetres"):
        read_markers(path, CAESAR_LANDMARKS)


def test_project_with_unknown_standard_scan(tiny_project: Path, tmp_path: Path):
    text = tiny_project.read_text().replace("standard_scan: s00_standing", "standard_scan: s00_lying")
    tiny_project.write_text(text)
    assert_refused(tiny_project, tmp_path, "project.yaml", "s00_lying")


def test_project_extra_markers_are_accepted(tiny_project: Path):
    text = tiny_project.read_text().replace("extra: []", "extra: [Rt. Elbow Tip]")
    tiny_project.write_text(text)
    path = tiny_project.parent / "s00" / "s00_seated.markers.csv"
    write_markers(path, {**MARKERS, "Rt. Elbow Tip": (0.3, 1.1, 0.0)})
    project = read_project(tiny_project)
    assert "Rt. Elbow Tip" in read_markers(path, project.marker_names)
