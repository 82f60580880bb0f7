"""``scanfit skin-init``: a readable weights artifact; foreign inputs refused with nothing written."""
from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from scanfit.errors import ScanfitError
from scanfit.io.artifacts import load_template, load_weights
from scanfit.stages.cli import main


@pytest.fixture(scope="module")
def built(tmp_path_factory, template_artifact: Path) -> tuple[Path, Path]:
    template, weights = template_artifact, tmp_path_factory.mktemp("skin") / "weights.h5"
    runner = CliRunner()
    result = runner.invoke(main, ["skin-init", "--template", str(template), "--out", str(weights)])
    assert result.exit_code == 0, result.output
    assert "outside regions 0.0e+00" in result.output
    return template, weights


def test_writes_a_readable_weights_artifact(built):
    template, weights = built
    bundle = load_template(template)
    w = load_weights(weights, bundle)
    assert w.shape == (bundle.template.n_vertices, len(bundle.influence_names))
    np.testing.assert_allclose(np.asarray(w.sum(axis=1)).ravel(), 1.0, atol=1e-9)
    assert np.all(w.toarray()[~bundle.influence] == 0)
    with h5py.File(weights) as h5:
        assert h5.attrs["schema"] == "weights" and h5.attrs["template_hash"] == bundle.hash
        assert h5.attrs["max_sum_error"] < 1e-9 and h5.attrs["seconds"] > 0


@pytest.mark.parametrize("kind", ["not_hdf5", "weights_artifact"])
def test_refuses_a_foreign_template_input_and_writes_nothing(built, tmp_path: Path, kind: str):
    _, weights = built
    foreign = tmp_path / "foreign.h5"
    if kind == "not_hdf5":
        foreign.write_text("not an artifact\n")
    else:
        foreign.write_bytes(weights.read_bytes())
    out = tmp_path / "out.h5"
    result = CliRunner().invoke(main, ["skin-init", "--template", str(foreign), "--out", str(out)])
    assert result.exit_code == 2
    message = result.output.strip()
    assert message.startswith("scanfit: error:") and "\n" not in message
    assert not out.exists() and list(tmp_path.iterdir()) == [foreign]


def test_weights_of_another_template_are_refused(built, tmp_path: Path):
    template, weights = built
    other = tmp_path / "other.h5"
    other.write_bytes(weights.read_bytes())
    with h5py.File(other, "a") as h5:
        h5.attrs["template_hash"] = "0" * 64
    with pytest.raises(ScanfitError, match="made for template 000000000000"):
        load_weights(other, load_template(template))
