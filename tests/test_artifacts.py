"""Artifact schema: round trip, atomic writes, and refusal of foreign or mismatched files."""
from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from scanfit.errors import ScanfitError
from scanfit.io.artifacts import atomic_output, read_artifact, write_artifact
from scanfit.io.schema import SCHEMAS, Schema
from scanfit.stages.cli import main

HASH = "a" * 64


@pytest.fixture
def toy_schema(monkeypatch):
    spec = Schema("toy", 3, {"data/x": "(N,) float64", "names": "(K,) str"}, "a test schema")
    monkeypatch.setitem(SCHEMAS, "toy", spec)
    return spec


def write_toy(path: Path, **kwargs) -> Path:
    return write_artifact(path, "toy", {"data/x": np.arange(5.0), "names": ["Rt. Acromion", "Crotch"]},
                          template_hash=HASH, parameters={"iterations": 7}, inputs={"scan.ply": "f" * 64},
                          **kwargs)


def test_round_trip(toy_schema, tmp_path: Path):
    art = read_artifact(write_toy(tmp_path / "t.h5", attributes={"energy": 1.5}), "toy", HASH)
    np.testing.assert_array_equal(art["data/x"], np.arange(5.0))
    assert list(art["names"]) == ["Rt. Acromion", "Crotch"]
    names = art.names("names")
    assert names == ("Rt. Acromion", "Crotch") and all(type(n) is str for n in names)
    assert art.parameters == {"iterations": 7}
    assert art.inputs == {"scan.ply": "f" * 64}
    assert art.attributes["energy"] == 1.5
    assert art.schema_version == 3 and art.template_hash == HASH and art.scanfit_version


def test_missing_required_dataset_is_not_written(toy_schema, tmp_path: Path):
    with pytest.raises(ValueError, match="names"):
        write_artifact(tmp_path / "t.h5", "toy", {"data/x": np.zeros(2)}, template_hash=HASH)
    assert list(tmp_path.iterdir()) == []


def test_interrupted_write_leaves_previous_file(toy_schema, tmp_path: Path):
    path = write_toy(tmp_path / "t.h5")
    before = path.read_bytes()
    with pytest.raises(KeyboardInterrupt):
        with atomic_output(path) as tmp:
            tmp.write_bytes(b"half")
            raise KeyboardInterrupt
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["t.h5"]


@pytest.mark.parametrize("expected, fragment", [("template", "is a 'toy' artifact, expected 'template'")])
def test_wrong_schema(toy_schema, tmp_path: Path, expected: str, fragment: str):
    path = write_toy(tmp_path / "t.h5")
    with pytest.raises(ScanfitError, match=fragment) as err:
        read_artifact(path, expected)
    assert str(path) in str(err.value)


def test_wrong_version(toy_schema, tmp_path: Path, monkeypatch):
    path = write_toy(tmp_path / "t.h5")
    monkeypatch.setitem(SCHEMAS, "toy", Schema("toy", 4, toy_schema.datasets))
    with pytest.raises(ScanfitError, match="schema version 3 is not the supported version 4"):
        read_artifact(path, "toy")


def test_wrong_template(toy_schema, tmp_path: Path):
    path = write_toy(tmp_path / "t.h5")
    with pytest.raises(ScanfitError, match="not the current template bbbbbbbbbbbb"):
        read_artifact(path, "toy", "b" * 64)


def test_truncated_file(toy_schema, tmp_path: Path):
    path = write_toy(tmp_path / "t.h5")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ScanfitError, match=r"t\.h5: (not a readable HDF5 file|damaged HDF5 data)"):
        read_artifact(path, "toy")


def test_foreign_hdf5(toy_schema, tmp_path: Path):
    path = tmp_path / "foreign.h5"
    with h5py.File(path, "w") as h5:
        h5["x"] = np.zeros(3)
    with pytest.raises(ScanfitError, match="foreign.h5: not a scanfit artifact"):
        read_artifact(path, "toy")


def test_not_hdf5_and_missing(toy_schema, tmp_path: Path):
    path = tmp_path / "notes.h5"
    path.write_text("hello")
    with pytest.raises(ScanfitError, match="notes.h5: not a readable HDF5 file"):
        read_artifact(path, "toy")
    with pytest.raises(ScanfitError, match="absent.h5: no such toy artifact"):
        read_artifact(tmp_path / "absent.h5", "toy")


def test_lacking_dataset_on_read(toy_schema, tmp_path: Path):
    path = write_toy(tmp_path / "t.h5")
    with h5py.File(path, "a") as h5:
        del h5["names"]
    with pytest.raises(ScanfitError, match="lacks datasets names"):
        read_artifact(path, "toy")


def test_schemas_command_lists_the_template_schema():
    result = CliRunner().invoke(main, ["schemas"])
    assert result.exit_code == 0
    assert "template (version 3)" in result.output and "mesh/vertices" in result.output


def test_atomic_output_gets_ordinary_permissions(tmp_path: Path):
    import os

    umask = os.umask(0o022)
    try:
        with atomic_output(tmp_path / "a.txt") as tmp:
            tmp.write_text("x")
    finally:
        os.umask(umask)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644
