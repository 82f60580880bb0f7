"""The benchmark: score every existing stage against a sample world's ground truth.

``run_bench`` builds (or reuses) a sample world, runs the stage sections in :data:`SECTIONS`
on it and returns one nested report, e.g. ``report["world"]["observed_fraction_mean"]``.
A later stage adds its figures by appending ``(name, function)`` to :data:`SECTIONS`; the
function gets the :class:`World` and returns a flat dict of figures (millimetres for lengths,
seconds for times, plain fractions otherwise).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .bench_fit import fit_section
from .bench_ik import ik_section
from .bench_match import match_section
from .bench_skin_init import skin_init_section
from .errors import ScanfitError
from .world.build import build_world, get_preset


@dataclass(frozen=True)
class World:
    """A built sample world: its folder, project config and truth folder."""

    folder: Path
    summary: dict

    @property
    def project(self) -> Path:
        return self.folder / "project.yaml"

    @property
    def truth(self) -> Path:
        return self.folder / "truth"


def read_world_summary(folder: Path) -> dict | None:
    """The build summary in ``folder/truth/world.h5``, or None if there is no complete world."""
    import h5py

    path = folder / "truth" / "world.h5"
    if not path.is_file() or not (folder / "project.yaml").is_file():
        return None
    with h5py.File(path, "r") as h5:
        return json.loads(h5.attrs["summary"])


def default_world_folder(preset: str, seed: int) -> Path:
    """Where ``bench`` keeps a reusable world when no ``--world`` is given."""
    from .assets import cache_dir

    return cache_dir() / "worlds" / f"{preset}-seed{seed}"


def obtain_world(preset: str, seed: int, folder: Path | None = None, progress: bool = True) -> World:
    """Reuse the world in ``folder`` if it was built with this preset and seed, else build it.

    A folder holding a different sample world is rebuilt; any other non-empty folder is refused.
    """
    get_preset(preset)
    folder = Path(folder) if folder is not None else default_world_folder(preset, seed)
    summary = read_world_summary(folder)
    if summary is not None and summary["preset"] == preset and summary["seed"] == seed:
        return World(folder, summary | {"reused": True})
    summary = build_world(folder, preset, seed=seed, force=summary is not None, progress=progress)
    return World(folder, summary | {"reused": False})


def world_section(world: World) -> dict:
    """Figures of the world itself: scans, observed fraction, marker noise, build time."""
    import h5py

    errors, missing, total = [], 0, 0
    for path in sorted((world.truth / "scans").glob("*.h5")):
        with h5py.File(path, "r") as h5:
            present = h5["markers/present"][()]
            errors.append(np.linalg.norm(h5["markers/measured"][()] - h5["markers/true"][()], axis=1)[present])
            missing += int((~present).sum())
            total += len(present)
    errors = np.concatenate(errors)
    s = world.summary
    return {"n_subjects": s["n_subjects"], "n_scans": s["n_scans"],
            "observed_fraction_mean": s["observed_fraction_mean"],
            "observed_fraction_min": s["observed_fraction_min"],
            "observed_fraction_max": s["observed_fraction_max"],
            "marker_noise_mm": float(np.sqrt(np.mean(errors**2)) * 1000),
            "marker_missing_fraction": missing / total,
            "build_seconds": s["build_seconds"], "reused": s["reused"]}


def check_section(world: World) -> dict:
    """``scanfit check`` on the world's project: every scan and marker file must read back."""
    from stages.check import run

    start = time.perf_counter()
    summary = run(world.project)
    return {"n_scans_valid": len(summary["scans"]), "seconds": time.perf_counter() - start}


SECTIONS: list[tuple[str, Callable[[World], dict]]] = [("world", world_section), ("check", check_section),
                                                     ("skin_init", skin_init_section), ("ik", ik_section),
                                                     ("match", match_section), ("fit", fit_section)]


def run_bench(preset: str = "small", seed: int = 0, world_folder: Path | None = None,
              progress: bool = True) -> dict:
    """Build or reuse a world, run every section, return the nested report."""
    world = obtain_world(preset, seed, world_folder, progress)
    report: dict = {"preset": preset, "seed": seed, "world_folder": str(world.folder)}
    for name, section in SECTIONS:
        try:
            report[name] = section(world)
        except ScanfitError as exc:
            report[name] = {"error": str(exc)}
    return report


def format_table(report: dict) -> str:
    """A two-column, human-readable table of every figure of the report."""
    rows = []
    for section, figures in report.items():
        if not isinstance(figures, dict):
            continue
        for key, value in figures.items():
            text = f"{value:.3f}" if isinstance(value, float) else str(value)
            rows.append((f"{section}.{key}", text))
    width = max(len(k) for k, _ in rows)
    header = f"scanfit bench — preset {report['preset']}, seed {report['seed']}"
    return "\n".join([header, "-" * len(header)] + [f"{k.ljust(width)}  {v}" for k, v in rows])
