"""``scanfit ik``: the skeletons artifact, and a scan with too few markers skipped by name."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import yaml
from click.testing import CliRunner
from conftest import write_markers, write_scan

from scanfit.body.skeleton import forward_kinematics
from scanfit.body.skinning import rigid_points
from scanfit.io.artifacts import load_template, read_artifact
from scanfit.learning.marker_model import rest_offsets
from scanfit.stages.cli import main


def make_project(folder: Path, template_path: Path) -> Path:
    """One subject: the template's own markers in the dress pose and with bent elbows, and a
    third scan with only ten markers."""
    bundle = load_template(template_path)
    sk, names = bundle.skeleton, bundle.template.markers.names
    joint = bundle.markers.marker_joint
    local = rest_offsets(sk, joint, bundle.template.markers.positions(bundle.template.vertices))
    q = np.zeros((2, sk.n_pose_dofs))
    q[:, 0] = 0.1
    q[1, [sk.pose_dof_names.index(f"elbow_{s}.flexion") for s in "lr"]] = 0.6
    markers = rigid_points(forward_kinematics(sk, q, sk.rest_bones()), joint, local)
    (folder / "s00").mkdir()
    scans = []
    for k, scan_id in enumerate(("s00_standing", "s00_bent", "s00_sparse")):
        write_scan(folder / "s00" / f"{scan_id}.ply")
        rows = markers[min(k, 1)][: 10 if scan_id == "s00_sparse" else None]
        write_markers(folder / "s00" / f"{scan_id}.markers.csv", dict(zip(names, map(tuple, rows))))
        scans.append({"id": scan_id, "mesh": f"s00/{scan_id}.ply", "markers": f"s00/{scan_id}.markers.csv"})
    path = folder / "project.yaml"
    path.write_text(yaml.safe_dump({"scanfit_project": 1, "name": "ik", "units": "m",
                                    "subjects": [{"id": "s00", "standard_scan": "s00_standing", "scans": scans}]}))
    return path


def test_ik_writes_skeletons_and_skips_sparse_scan(tmp_path: Path, template_artifact: Path):
    project = make_project(tmp_path, template_artifact)
    out = tmp_path / "skeletons.h5"
    result = CliRunner().invoke(main, ["ik", str(project), "--template", str(template_artifact), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "s00_sparse.markers.csv: only 10 markers" in result.output and "skipped" in result.output
    art = read_artifact(out, "skeletons")
    assert list(art["scans/ids"]) == ["s00_standing", "s00_bent"]
    assert art.attributes["skipped"] == '["s00_sparse"]'
    assert art["scans/standard"].tolist() == [True, False]
    assert np.nanmax(np.linalg.norm(art["scans/marker_residuals"], axis=2)) < 0.02
    # The acromion is the shoulder girdle's, not the upper arm's (whose skin weights cover it).
    names, joints = list(art["marker_names"]), list(art["joint_names"])
    assert [joints[art["marker_joint"][names.index(f"{side}. Acromion")]] for side in ("Lt", "Rt")] == \
        ["clavicle_l", "clavicle_r"]


def test_ik_refuses_unknown_subject(tmp_path: Path, template_artifact: Path):
    project = make_project(tmp_path, template_artifact)
    result = CliRunner().invoke(main, ["ik", str(project), "--template", str(template_artifact),
                                       "--out", str(tmp_path / "x.h5"), "--subject", "nobody"])
    assert result.exit_code == 2 and "no subject nobody" in result.output
    assert not (tmp_path / "x.h5").exists()


def test_ik_fits_subjects_side_by_side_to_the_same_skeletons(tmp_path: Path, template_artifact: Path):
    project = make_project(tmp_path, template_artifact)
    # A second subject: the first one's markers, shifted and scaled (another stature).
    config = yaml.safe_load(project.read_text())
    (tmp_path / "s01").mkdir()
    second = []
    for scan in config["subjects"][0]["scans"]:
        scan_id = scan["id"].replace("s00", "s01")
        write_scan(tmp_path / "s01" / f"{scan_id}.ply")
        with open(tmp_path / scan["markers"], newline="") as fh:
            rows = list(csv.reader(fh))[1:]
        markers = {name: (1.05 * float(x) + 0.2, 1.05 * float(y), 1.05 * float(z)) for name, x, y, z in rows}
        write_markers(tmp_path / "s01" / f"{scan_id}.markers.csv", markers)
        second.append({"id": scan_id, "mesh": f"s01/{scan_id}.ply", "markers": f"s01/{scan_id}.markers.csv"})
    config["subjects"].append({"id": "s01", "standard_scan": "s01_standing", "scans": second})
    project.write_text(yaml.safe_dump(config))
    arrays = {}
    for jobs in (1, 2):
        out = tmp_path / f"skeletons{jobs}.h5"
        result = CliRunner().invoke(main, ["ik", str(project), "--template", str(template_artifact),
                                           "--out", str(out), "--jobs", str(jobs)])
        assert result.exit_code == 0, result.output
        assert "ik: 2 subjects, 4 scans (2 skipped)" in result.output
        art = read_artifact(out, "skeletons")
        arrays[jobs] = {name: art[name] for name in ("subjects/bones", "scans/poses", "scans/marker_residuals")}
    for name, value in arrays[1].items():
        np.testing.assert_allclose(arrays[2][name], value, rtol=0, atol=1e-12, err_msg=name)
    assert np.abs(arrays[1]["subjects/bones"][0] - arrays[1]["subjects/bones"][1]).max() > 0.01  # two people
