"""``scanfit match``: per-scan artifacts, failures reported while the others go on, resume."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from scanfit import matching
from scanfit.artifacts import load_template, load_weights, read_artifact
from scanfit.errors import ScanfitError
from stages import match as stage
from stages.cli import main

# Two closest-point rounds: enough to test the mechanics, fast enough for a unit test.
FAST = matching.MatchSettings(schedule=(matching.Stage(0.0, 1.0, 10.0, 0.0, 1),
                                        matching.Stage(1.0, 0.1, 1.0, 0.05, 2)))
MOTION = (Rotation.from_rotvec([0.0, 0.7, 0.02]).as_matrix(), np.array([0.05, 0.0, -0.08]))


def _write_markers(path: Path, names, positions) -> None:
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["name", "x", "y", "z"])
        writer.writerows([name, *xyz] for name, xyz in zip(names, positions))


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> dict:
    """A small template and weights, and a project of three scans of the moved template:
    ``good``, ``nomarkers`` (a marker file without rows) and ``offside`` (markers 0.5 m off)."""
    from stages import skin_init, template

    folder = tmp_path_factory.mktemp("match")
    template_path, weights_path = folder / "template.h5", folder / "weights.h5"
    template.run(template_path, target_vertices=1500)
    skin_init.run(template_path, weights_path)
    bundle = load_template(template_path)
    t = bundle.template
    rot, shift = MOTION
    moved = t.vertices @ rot.T + shift
    markers = t.markers.positions(moved)
    (folder / "s00").mkdir()
    scans = []
    for scan_id, marker_rows in (("good", markers), ("nomarkers", markers[:0]), ("offside", markers + [0.5, 0, 0])):
        mesh_path = folder / "s00" / f"{scan_id}.ply"
        mesh_path.write_bytes(trimesh.exchange.ply.export_ply(trimesh.Trimesh(moved, t.faces, process=False)))
        _write_markers(folder / "s00" / f"{scan_id}.markers.csv", t.markers.names, marker_rows)
        scans.append({"id": scan_id, "mesh": f"s00/{scan_id}.ply", "markers": f"s00/{scan_id}.markers.csv"})
    config = {"scanfit_project": 1, "name": "match", "units": "m",
              "subjects": [{"id": "s00", "standard_scan": "good", "scans": scans}]}
    (folder / "project.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    return {"folder": folder, "project": folder / "project.yaml", "template": template_path,
            "weights": weights_path, "bundle": bundle, "moved": moved}


def test_failures_are_reported_and_the_good_scan_is_matched(built, tmp_path: Path):
    summary = stage.run(built["project"], built["template"], tmp_path, "standard", settings=FAST, progress=False)
    assert summary["matched"] == ["good"]
    assert set(summary["failed"]) == {"nomarkers", "offside"}
    assert "no markers" in summary["failed"]["nomarkers"]
    assert "do not overlap" in summary["failed"]["offside"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["good.h5"]
    art = read_artifact(tmp_path / "good.h5", "matched", template_hash=built["bundle"].hash)
    assert art.attributes["init"] == "standard" and art.attributes["energy_matched_fraction"] > 0.9
    error = np.linalg.norm(art["vertices"] - built["moved"], axis=1)
    assert np.sqrt(np.mean(error ** 2)) < 0.005
    assert np.mean(art["confidence"] > 0) > 0.9


def test_a_finished_scan_is_skipped_until_an_input_changes(built, tmp_path: Path):
    run = lambda: stage.run(built["project"], built["template"], tmp_path, "standard",  # noqa: E731
                            scan_ids=("good",), settings=FAST, progress=False)
    assert run()["matched"] == ["good"]
    before = (tmp_path / "good.h5").stat().st_mtime_ns
    assert run()["skipped"] == ["good"]
    assert (tmp_path / "good.h5").stat().st_mtime_ns == before
    markers = built["folder"] / "s00" / "good.markers.csv"
    original = markers.read_text()
    try:
        markers.write_text(original + "\n")  # the same markers, other bytes
        assert run()["matched"] == ["good"]
    finally:
        markers.write_text(original)


def test_the_command_fails_listing_the_failed_scans(built, tmp_path: Path):
    result = CliRunner().invoke(main, ["match", str(built["project"]), "--template", str(built["template"]),
                                       "--init", "standard", "--scan", "nomarkers", "--scan", "offside",
                                       "--out-dir", str(tmp_path / "matched")])
    assert result.exit_code == 2
    assert "scan nomarkers failed" in result.output and "scan offside failed" in result.output
    assert "2 of 2 scans failed" in result.output
    assert not (tmp_path / "matched").exists() or not any((tmp_path / "matched").iterdir())


def test_skinned_initialisation_at_the_rest_pose_is_the_template(built):
    bundle = built["bundle"]
    weights = load_weights(built["weights"], bundle)
    skeleton = bundle.skeleton
    posed = matching.skinned_initialisation(bundle.template.vertices, weights, skeleton,
                                            skeleton.zero_pose(), skeleton.rest_bones())
    np.testing.assert_allclose(posed, bundle.template.vertices, atol=1e-12)
    entries, known = stage.scan_entries(built["project"], None)
    with pytest.raises(ScanfitError, match="no IK pose"):
        stage.match_scan(entries[0], known, bundle, "skinned", weights, None, FAST)


def test_skinned_needs_weights_and_skeletons(built, tmp_path: Path):
    with pytest.raises(ScanfitError, match="needs --weights"):
        stage.run(built["project"], built["template"], tmp_path, "skinned", progress=False)
