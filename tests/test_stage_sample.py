"""``scanfit sample build`` and ``scanfit bench``: bad arguments fail early with one clear line."""
from __future__ import annotations

from click.testing import CliRunner

from scanfit.stages.cli import main


def _run(*args: str):
    return CliRunner().invoke(main, list(args))


def test_existing_non_empty_folder_needs_force(tmp_path):
    (tmp_path / "keep.txt").write_text("precious")
    result = _run("sample", "build", str(tmp_path), "--preset", "small")
    assert result.exit_code == 2
    assert "not empty" in result.output and "--force" in result.output
    assert (tmp_path / "keep.txt").read_text() == "precious"


def test_folder_that_is_a_file_is_refused(tmp_path):
    target = tmp_path / "file"
    target.write_text("x")
    result = _run("sample", "build", str(target))
    assert result.exit_code == 2 and "is a file" in result.output


def test_unknown_preset_lists_the_known_ones(tmp_path):
    result = _run("sample", "build", str(tmp_path / "w"), "--preset", "huge")
    assert result.exit_code == 2
    assert "unknown preset 'huge'" in result.output and "small" in result.output and "paper" in result.output
    assert not (tmp_path / "w").exists()


def test_negative_seed_is_refused(tmp_path):
    result = _run("sample", "build", str(tmp_path / "w"), "--seed", "-1")
    assert result.exit_code == 2 and "--seed" in result.output


def test_bench_unknown_preset(tmp_path):
    result = _run("bench", "--preset", "huge", "--out", str(tmp_path / "r.json"))
    assert result.exit_code == 2 and "unknown preset" in result.output
    assert not (tmp_path / "r.json").exists()


def test_force_empties_the_folder(tmp_path):
    from scanfit.world.build import prepare_directory

    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "a.ply").write_text("x")
    (tmp_path / "b.txt").write_text("y")
    prepare_directory(tmp_path, force=True)
    assert list(tmp_path.iterdir()) == []


def test_bench_unknown_section(tmp_path):
    result = _run("bench", "--only", "nosuch", "--out", str(tmp_path / "r.json"))
    assert result.exit_code == 2 and "unknown bench section(s) nosuch" in result.output
    assert not (tmp_path / "r.json").exists()


def test_bench_keeps_the_sections_done_before_one_crashes(tmp_path, monkeypatch):
    import json

    from scanfit.bench import suite

    def broken(world):
        raise RuntimeError("section bug")

    monkeypatch.setattr(suite, "obtain_world", lambda *a, **k: suite.World(tmp_path / "w", {}))
    monkeypatch.setattr(suite, "section_function",
                        lambda name: {"world": lambda w: {"n": 1}, "check": broken}.get(name))
    out = tmp_path / "r.json"
    result = _run("bench", "--out", str(out))
    assert result.exit_code != 0 and isinstance(result.exception, RuntimeError)
    saved = json.loads(out.read_text())
    assert saved["world"] == {"n": 1} and saved["complete"] is False and "check" not in saved
    monkeypatch.setattr(suite, "section_function", lambda name: {"world": lambda w: {"n": 2}}.get(name))
    assert _run("bench", "--out", str(out)).exit_code == 0
    saved = json.loads(out.read_text())
    assert saved["world"] == {"n": 2} and saved["complete"] is True


def test_bench_refuses_a_named_world_folder_holding_another_world(tmp_path):
    import json

    import h5py

    from scanfit.world.build import TRUTH_FORMAT

    world = tmp_path / "w"
    (world / "truth").mkdir(parents=True)
    (world / "project.yaml").write_text("scans: []\n")
    with h5py.File(world / "truth" / "world.h5", "w") as h5:
        h5.attrs["summary"] = json.dumps({"preset": "small", "seed": 0})
        h5.attrs["schema_version"] = TRUTH_FORMAT - 1
    kept = world / "work" / "bench" / "report.json"
    kept.parent.mkdir(parents=True)
    kept.write_text("{}")
    for seed in ("0", "1"):     # an older truth format, then also another seed
        result = _run("bench", "--preset", "small", "--seed", seed, "--world", str(world),
                      "--out", str(tmp_path / "r.json"))
        assert result.exit_code == 2
        line = result.output.strip()
        assert "\n" not in line and str(world) in line and "seed 0" in line and "--force" in line
    assert kept.read_text() == "{}" and (world / "truth" / "world.h5").is_file()
    assert not (tmp_path / "r.json").exists()
