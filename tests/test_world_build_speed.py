"""The world build's fast paths: parallel subjects, the scanner's shared level projection, the
vectorised dominant bone; each gives what the plain computation gives."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
import scipy.sparse as sp

from scanfit.workers import run_jobs, tick
from scanfit.world.build import Preset, build_world
from scanfit.world.posing import _dominant_bone
from scanfit.world.scanner import ScannerConfig, _level_projection, _pixel_row, view_centres

# Two subjects (two and one two-pose), coarse scans: a few seconds a build.
PAIR = Preset("pair", (2,), 1, replace(ScannerConfig(), edge_m=0.015, surface_samples_per_m2=100_000.0))


def _datasets(h5: h5py.File) -> dict[str, list]:
    names: list[str] = []
    h5.visititems(lambda name, item: names.append(name) if isinstance(item, h5py.Dataset) else None)
    return {name: h5[name][()].tolist() for name in names}


def _world_files(folder: Path) -> dict[str, bytes | dict]:
    """Every file of a world by relative path: bytes, or an HDF5 file's datasets and attributes
    (the summary without its timings and load)."""
    out = {}
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        rel = str(path.relative_to(folder))
        if path.suffix != ".h5":
            out[rel] = path.read_bytes().replace(folder.name.encode(), b"")
            continue
        with h5py.File(path, "r") as h5:
            attrs = {k: v for k, v in h5.attrs.items() if k != "summary"}
            out[rel] = {"attrs": repr(sorted(attrs.items())), **_datasets(h5)}
    return out


def test_a_world_built_by_two_workers_is_the_one_built_in_process(tmp_path):
    one = build_world(tmp_path / "one", PAIR, seed=5, progress=False, jobs=1)
    two = build_world(tmp_path / "two", PAIR, seed=5, progress=False, jobs=2)
    assert one["build_jobs"] == 1 and two["build_jobs"] == 2 and two["build_cpu_seconds"] > 0
    assert len(two["build_load_average"]) == 3
    assert {k: v for k, v in one.items() if not k.startswith("build_")} == \
        {k: v for k, v in two.items() if not k.startswith("build_")}
    files_one, files_two = _world_files(tmp_path / "one"), _world_files(tmp_path / "two")
    assert len(files_one) == 3 + 4 * 2 + 1 + 2 + 4 and files_one == files_two  # 4 scans, 2 subjects


def _scans(n: int) -> int:
    for _ in range(n):
        tick()
    return n


def _fails(n: int) -> int:
    raise ValueError(f"job {n} failed")


def _no_setup() -> None:
    pass


def test_worker_jobs_report_every_tick_and_a_failure():
    ticks = []
    assert run_jobs(_scans, [(3,), (1,), (2,)], 2, _no_setup, (), lambda: ticks.append(1)) == [3, 1, 2]
    assert len(ticks) == 6
    with pytest.raises(ValueError, match="job 7 failed"):
        run_jobs(_fails, [(7,)], 2, _no_setup, (), lambda: None)


def test_one_level_projection_per_head_is_every_heights_own_pinhole_projection():
    """The direct projection of each view (its own centre, forward, right and up) against the
    head's shared column and depth plus the height's row."""
    config = ScannerConfig()
    points = np.random.default_rng(1).uniform([-0.4, 0.0, -0.3], [0.4, 2.0, 0.3], (5000, 3))
    centres = view_centres(config)
    n_heads = len(config.azimuths_deg)
    for head in range(n_heads):
        u, depth, safe = _level_projection(points, centres[head], config.pixel_rad)
        for centre in centres[head::n_heads]:
            forward = np.array([-centre[0], 0.0, -centre[2]]) / np.hypot(centre[0], centre[2])
            right = np.cross(forward, [0.0, 1.0, 0.0])
            d = points - centre
            direct_depth = d @ forward
            assert np.array_equal(depth, direct_depth)
            assert np.array_equal(u, np.floor((d @ right) / direct_depth / config.pixel_rad))
            assert np.array_equal(_pixel_row(points[:, 1], centre[1], safe, config.pixel_rad),
                                  np.floor(d[:, 1] / direct_depth / config.pixel_rad))


def test_dominant_bone_is_scipys_argmax_with_ties_and_unsorted_rows():
    rng = np.random.default_rng(2)
    dense = np.ceil(rng.uniform(size=(60, 7)) * 3) / 3 * (rng.uniform(size=(60, 7)) < 0.5)
    dense[5] = 0.0                                                   # an empty row
    weights = sp.csr_matrix(dense)
    for row in range(weights.shape[0]):                              # storage order scrambled
        lo, hi = weights.indptr[row], weights.indptr[row + 1]
        perm = lo + rng.permutation(hi - lo)
        weights.indices[lo:hi], weights.data[lo:hi] = weights.indices[perm], weights.data[perm]
    weights.has_sorted_indices = False
    ties = sum(int((r == r.max()).sum() > 1) for r in dense if r.max() > 0)
    assert ties > 5
    assert np.array_equal(_dominant_bone(weights), np.asarray(weights.argmax(axis=1)).ravel())
