"""``scanfit ik``: the skeletons artifact, and a scan with too few markers skipped by name."""
from __future__ import annotations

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
