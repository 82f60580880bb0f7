"""``scanfit template build``: the artifact round-trips into the same template, skeleton and regions."""
from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from scanfit.body.skeleton import forward_kinematics, joint_centres
from scanfit.io.artifacts import load_template
from scanfit.stages.cli import main


@pytest.fixture(scope="module")
def template_path(template_artifact: Path) -> Path:
    return template_artifact


def test_round_trip(template_path: Path):
    bundle = load_template(template_path)
    t = bundle.template
    assert 6000 <= t.n_vertices <= 8000
    assert len(t.markers.names) == 73
    with h5py.File(template_path) as h5:
        assert h5.attrs["template_hash"] == t.hash
        assert h5.attrs["schema"] == "template"
    s = bundle.skeleton
    rest = joint_centres(forward_kinematics(s, s.zero_pose()[None], s.rest_bones()))[0]
    with h5py.File(template_path) as h5:
        np.testing.assert_allclose(rest, h5["skeleton/joint_centres"][()], atol=1e-12)
    assert bundle.influence.shape == (t.n_vertices, len(bundle.influence_names))
    assert bundle.influence.any(axis=1).all()
    assert bundle.deformation.shape[0] == t.n_vertices


def test_altered_mesh_is_refused(template_path: Path, tmp_path: Path):
    altered = tmp_path / "altered.h5"
    altered.write_bytes(template_path.read_bytes())
    with h5py.File(altered, "a") as h5:
        h5["mesh/vertices"][0, 0] += 0.01
    from scanfit.errors import ScanfitError

    with pytest.raises(ScanfitError, match="does not match its recorded hash"):
        load_template(altered)


def test_info_command(template_path: Path):
    result = CliRunner().invoke(main, ["template", "info", str(template_path)])
    assert result.exit_code == 0, result.output
    assert "27 joints" in result.output and "73" in result.output
