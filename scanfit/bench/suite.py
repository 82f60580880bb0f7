"""The benchmark: score every existing stage against a sample world's ground truth.

``run_bench`` builds (or reuses) a sample world, runs the sections named in :data:`SECTIONS`
on it, in that order, and returns one nested report, e.g. ``report["world"]["observed_fraction_mean"]``.
A stage's section is the function ``<name>_section`` of the module ``scanfit.bench.<name>``
(``world`` and ``check`` live here); it gets the :class:`World` and returns a dict of figures
(millimetres for lengths, seconds for times, plain fractions otherwise; a nested dict for a
dotted key such as ``ppca.novel_pose_rms_mm.ours``). A section whose module does not exist yet
is left out of the report, so each stage adds its figures without editing this file.
"""
from __future__ import annotations

import importlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scanfit.bench.world import identity_pose_dependent_figures, soft_tissue_picture
from scanfit.errors import ScanfitError
from scanfit.io.artifacts import atomic_output
from scanfit.io.assets import cache_dir
from scanfit.pipeline.check import run as run_check
from scanfit.world.build import TRUTH_FORMAT, build_world, get_preset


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

    @property
    def bench(self) -> Path:
        """Where the bench sections keep the artifacts they make and reuse."""
        return self.folder / "work" / "bench"


def read_world_summary(folder: Path) -> dict | None:
    """The build summary in ``folder/truth/world.h5``, or None if there is no complete world."""
    import h5py

    path = folder / "truth" / "world.h5"
    if not path.is_file() or not (folder / "project.yaml").is_file():
        return None
    with h5py.File(path, "r") as h5:
        # A world written in an older truth format (e.g. posed by another rig) is another world.
        return json.loads(h5.attrs["summary"]) | {"truth_format": int(h5.attrs.get("schema_version", 0))}


def default_world_folder(preset: str, seed: int) -> Path:
    """Where ``bench`` keeps a reusable world when no ``--world`` is given."""
    return cache_dir() / "worlds" / f"{preset}-seed{seed}"


def obtain_world(preset: str, seed: int, folder: Path | None = None, progress: bool = True) -> World:
    """Reuse the world in ``folder`` if it was built with this preset and seed, else build it.

    The default folder (``folder`` None, under the user cache) is rebuilt when it holds an
    outdated world. A folder the caller names is never replaced: one holding another world
    (another preset, seed or truth format) is refused, because rebuilding it would delete the
    bench outputs and anything else kept there; so is any other non-empty folder.
    """
    get_preset(preset)
    given = folder is not None
    folder = Path(folder) if given else default_world_folder(preset, seed)
    summary = read_world_summary(folder)
    if (summary is not None and summary["preset"] == preset and summary["seed"] == seed
            and summary["truth_format"] == TRUTH_FORMAT):
        return World(folder, summary | {"reused": True})
    if given and summary is not None:
        raise ScanfitError(
            f"{folder}: holds the sample world {summary['preset']!r} seed {summary['seed']} in truth format "
            f"{summary['truth_format']}, not {preset!r} seed {seed} in format {TRUTH_FORMAT}; name another "
            f"--world folder, or rebuild this one with 'scanfit sample build {folder} --preset {preset} "
            f"--seed {seed} --force'")
    summary = build_world(folder, preset, seed=seed, force=summary is not None, progress=progress)
    return World(folder, summary | {"reused": False})


def world_section(world: World) -> dict:
    """Figures of the world itself: the rig posing its truth, scans, observed fraction, marker
    noise, build time."""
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
    return {"rig": s["rig"], "n_subjects": s["n_subjects"], "n_scans": s["n_scans"],
            "observed_fraction_mean": s["observed_fraction_mean"],
            "observed_fraction_min": s["observed_fraction_min"],
            "observed_fraction_max": s["observed_fraction_max"],
            "marker_noise_mm": float(np.sqrt(np.mean(errors**2)) * 1000),
            "marker_missing_fraction": missing / total,
            "build_seconds": s["build_seconds"], "reused": s["reused"],
            # The truth's identity-dependent soft tissue (scanfit.bench.world).
            **identity_pose_dependent_figures(world.folder),
            "soft_tissue_picture": str(soft_tissue_picture(world.folder, world.bench / "soft_tissue.png"))}


def check_section(world: World) -> dict:
    """``scanfit check`` on the world's project: every scan and marker file must read back."""
    start = time.perf_counter()
    summary = run_check(world.project)
    return {"n_scans_valid": len(summary["scans"]), "seconds": time.perf_counter() - start}


SECTIONS: tuple[str, ...] = ("world", "check", "skin_init", "ik", "match", "fit", "ppca", "pose", "export", "trend", "oracle", "perf")


def section_function(name: str) -> Callable[[World], dict] | None:
    """The section ``name``'s function, or None if no ``scanfit.bench.<name>`` module exists."""
    if name in ("world", "check"):
        return globals()[f"{name}_section"]
    try:
        module = importlib.import_module(f"{__package__}.{name}")
    except ModuleNotFoundError as exc:
        if exc.name != f"{__package__}.{name}":
            raise
        return None
    return getattr(module, f"{name}_section")


def run_bench(preset: str = "small", seed: int = 0, world_folder: Path | None = None,
              progress: bool = True, only: tuple[str, ...] = (),
              on_section: Callable[[dict], None] | None = None) -> dict:
    """Build or reuse a world, run every section (or those in ``only``), return the nested report.

    Sections read what earlier ones left under ``<world>/work/bench``, so ``only`` reruns a
    later section on the earlier sections' outputs. ``on_section`` gets the report so far
    after each section (to save it: a failing section then loses only itself)."""
    unknown = sorted(set(only) - set(SECTIONS))
    if unknown:
        raise ScanfitError(f"unknown bench section(s) {', '.join(unknown)}; known: {', '.join(SECTIONS)}")
    world = obtain_world(preset, seed, world_folder, progress)
    report: dict = {"preset": preset, "seed": seed, "world_folder": str(world.folder)}
    for name in SECTIONS:
        section = section_function(name)
        if section is None or (only and name not in only):
            continue
        try:
            report[name] = section(world)
        except ScanfitError as exc:
            report[name] = {"error": str(exc)}
        if on_section is not None:
            on_section(report)
    return report


def write_report(report: dict, out: str | Path) -> None:
    """Write ``report`` as indented JSON to ``out``, atomically."""
    with atomic_output(out) as tmp:
        tmp.write_text(json.dumps(report, indent=2))


def format_table(report: dict) -> str:
    """A two-column, human-readable table of every figure of the report."""
    rows = []

    def add(prefix: str, figures: dict) -> None:
        for key, value in figures.items():
            if isinstance(value, dict):
                add(f"{prefix}{key}.", value)
            else:
                rows.append((f"{prefix}{key}", f"{value:.3f}" if isinstance(value, float) else str(value)))

    add("", {k: v for k, v in report.items() if isinstance(v, dict)})
    width = max(len(k) for k, _ in rows)
    header = f"scanfit bench — preset {report['preset']}, seed {report['seed']}"
    return "\n".join([header, "-" * len(header)] + [f"{k.ljust(width)}  {v}" for k, v in rows])
