"""Bench section ``perf``: what a stage's job costs at scanner resolution, with its peak memory.

``perf.match`` times one ``scanfit match`` job (skinned initialisation, the stage's defaults)
on a scan of the world at three densities of :data:`scanfit.world.scanner.SCAN_DENSITIES`:
the world's own scan (``cm``, about 18 500 vertices) and the same scan re-simulated from its
truth (the same placed body, scanner and markers) at ``scanner`` (about 300 000) and
``million`` (about 1 000 000). Each job runs alone in a fresh child process with one BLAS
thread, from reading the scan to the matched template: reading the mesh, preparing its
surface (KD-tree, faces around each vertex, rim), the initial template, the marker warp and
the whole schedule.

- ``seconds_per_scan``, ``seconds_per_scan_300k``, ``seconds_per_scan_1m``: the job's CPU
  seconds (processor time of the child, so other work on a shared machine does not count);
  ``ratio_300k`` the second over the first;
- ``peak_rss_gb``, ``peak_rss_gb_300k``, ``peak_rss_gb_1m``: the child's peak resident memory
  (GiB), the interpreter and its imports included;
- ``density.<name>``: per density the above, wall seconds, the scan's vertex count, the seconds
  the re-simulation took (cached under ``<world>/work/bench/perf/``) and the match's figures
  against the truth as the ``match`` section defines them (``surface_rms_mm``, ``corr_rms_mm``,
  ``normal_rms_mm``, ``corr_rms_mm_tangential``, ``surface_rms_mm_truth``,
  ``coverage_rms_mm_truth``, ``heldout_landmark_rms_mm``).

Markers and IK poses are the ``match`` section's (the project without the held-out landmarks).

On the ``paper`` preset's world (``scanfit bench --preset paper --only perf``, which builds that
world when the folder holds none) the section gives the world build's figures instead, from
its ``truth/world.h5`` summary: ``world_build_paper_minutes`` (wall), ``_cpu_minutes`` (the
build process and its workers), ``_seconds_per_scan``, ``_jobs``, ``_load_average`` (the
machine's 1, 5 and 15-minute load when it ended) and ``_reused`` (built by an earlier run, not
this one). ``perf.match`` stays a small-world figure (its IK would run on all 237 scans here).

``perf.paper`` is the paper-size corpus end to end there: ``scanfit run`` (the local profile,
every default) from an empty work folder (``<world>/work/bench/paper_run``) to ``model.h5`` and
``report.html``, with the :func:`scanfit.bench.ppca.heldout_subjects` left out of the model
(``--config ppca_holdout_subjects=...``) so that it can be scored on new people:

- ``run_minutes``: the run's wall minutes; ``cpu_minutes`` the sum of its jobs' CPU minutes;
  ``run_cpu_minutes`` the whole run's process tree's (Snakemake itself, its shells and the
  jobs) and ``overhead_cpu_minutes`` the difference, what scheduling the jobs cost;
  ``load_average`` the machine's 1, 5 and 15-minute load when it ended;
- ``peak_rss_gb``: the largest peak resident memory of any one job (GiB, Snakemake's benchmark
  of the job's process tree, :func:`scanfit.pipeline.workflow.job_benchmarks`);
- ``stage_minutes.<rule>``, ``stage_cpu_minutes.<rule>``, ``stage_peak_rss_gb.<rule>``,
  ``stage_jobs.<rule>``: per workflow rule the sum of its jobs' wall minutes (jobs run side by
  side, so these add up to more than ``run_minutes``), their CPU minutes, the largest job's peak
  memory and the number of jobs;
- ``model``: the learned model's ``train_rms_mm``, ``novel_subject_rms_mm`` and
  ``novel_subject_truth_rms_mm`` as the ``ppca`` section defines them
  (:func:`scanfit.bench.ppca.novel_subject_figures`), so that speed is not bought with accuracy.
"""
from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import time
import zlib
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np

from scanfit.bench.match import TruthScans, match_inputs, method_figures
from scanfit.bench.ppca import heldout_subjects, novel_subject_figures
from scanfit.bench.processes import own_peak_rss_gb
from scanfit.errors import ScanfitError
from scanfit.io.artifacts import atomic_output, file_hash, load_template, load_weights
from scanfit.io.inputs import ScanEntry, read_project
from scanfit.io.skeletons import read_poses
from scanfit.pipeline import match as match_stage
from scanfit.pipeline.workflow import job_benchmarks
from scanfit.workers import single_thread_pool
from scanfit.world.build import _write_ply
from scanfit.world.novel import body_triangles
from scanfit.world.scanner import ScannerConfig, scan_surface, scanner_at_density

# Density name -> the suffix of its keys.
DENSITIES: dict[str, str] = {"cm": "", "scanner": "_300k", "million": "_1m"}
FIGURES = ("surface_rms_mm", "corr_rms_mm", "normal_rms_mm", "corr_rms_mm_tangential", "surface_rms_mm_truth",
           "coverage_rms_mm_truth", "heldout_landmark_rms_mm")


def world_scanner(world_dir: Path) -> ScannerConfig:
    """The scanner the world was built with (``truth/world.h5``)."""
    with h5py.File(world_dir / "truth" / "world.h5", "r") as h5:
        stored = json.loads(h5.attrs["scanner"])
    return ScannerConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in stored.items()})


def rescanned(world_dir: Path, scan_id: str, density: str, folder: Path) -> tuple[Path, dict]:
    """The world's scan ``scan_id`` re-simulated from its truth at ``density``: the PLY path
    under ``folder/density`` and {n_scan_vertices, simulate_seconds}, cached by the truth's
    contents and the scanner."""
    truth = world_dir / "truth" / "scans" / f"{scan_id}.h5"
    config = scanner_at_density(world_scanner(world_dir), density)
    key = file_hash(truth)[:16] + json.dumps(config.as_dict(), sort_keys=True)
    path, info_path = folder / density / f"{scan_id}.ply", folder / density / f"{scan_id}.json"
    if path.is_file() and info_path.is_file():
        info = json.loads(info_path.read_text())
        if info.pop("key") == key:
            return path, info
    with h5py.File(truth, "r") as h5:
        body = h5["hm08_body"][()].astype(np.float64)
    start = time.perf_counter()
    rng = np.random.default_rng([zlib.crc32(scan_id.encode()), list(DENSITIES).index(density)])
    scan = scan_surface(body, body_triangles(), config, rng)
    info = {"n_scan_vertices": len(scan.vertices), "simulate_seconds": time.perf_counter() - start}
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_ply(path, scan.vertices, scan.faces, scan.confidence)
    with atomic_output(info_path) as tmp:
        tmp.write_text(json.dumps(info | {"key": key}))
    return path, info


def match_job(entry: ScanEntry, known: tuple[str, ...], template_path: Path, weights_path: Path,
              skeletons_path: Path) -> dict:
    """One match job (run in the child): the matched vertices (V, 3) and confidence (V,), its
    CPU and wall seconds from reading the scan on, and the process's peak RSS in GiB."""
    bundle = load_template(template_path)
    weights = load_weights(weights_path, bundle)
    pose = read_poses(skeletons_path, bundle)[entry.id]
    cpu, wall = time.process_time(), time.perf_counter()
    result, _ = match_stage.match_scan(entry, known, bundle, "skinned", weights, pose)
    return {"vertices": result.vertices, "confidence": result.confidence,
            "cpu_seconds": time.process_time() - cpu, "wall_seconds": time.perf_counter() - wall,
            "peak_rss_gb": own_peak_rss_gb()}


def in_child(function, *args) -> dict:
    """``function(*args)`` in a fresh (spawned) child process with one BLAS thread."""
    with single_thread_pool(1) as pool:
        return pool.submit(function, *args).result()


def match_figures(world, densities: tuple[str, ...] = tuple(DENSITIES)) -> dict:
    """The ``perf.match`` figures (see the module) on the world's first scan at ``densities``."""
    project, template_path, weights_path, skeletons_path = match_inputs(world)
    config = read_project(project)
    _, entry = config.scans[0]
    bundle = load_template(template_path)
    truths = TruthScans(world.folder, body_triangles(), bundle.template.source_vertex)
    out: dict = {"scan": entry.id, "density": {}}
    for density in densities:
        info = {"n_scan_vertices": None, "simulate_seconds": 0.0}
        job_entry = entry
        if density != "cm":
            mesh, info = rescanned(world.folder, entry.id, density, world.bench / "perf")
            job_entry = replace(entry, mesh=mesh, confidence=None)
        job = in_child(match_job, job_entry, config.marker_names, template_path, weights_path, skeletons_path)
        figures = method_figures({entry.id: (job["vertices"], job["confidence"], job["wall_seconds"], job["cpu_seconds"])},
                           truths, bundle.template)
        if info["n_scan_vertices"] is None:
            with h5py.File(world.truth / "scans" / f"{entry.id}.h5", "r") as h5:
                info["n_scan_vertices"] = int(h5.attrs["n_scan_vertices"])
        out["density"][density] = info | {"seconds_per_scan": job["cpu_seconds"], "wall_seconds": job["wall_seconds"],
                                          "peak_rss_gb": job["peak_rss_gb"]} | {k: figures[k] for k in FIGURES}
        suffix = DENSITIES[density]
        out[f"seconds_per_scan{suffix}"] = job["cpu_seconds"]
        out[f"peak_rss_gb{suffix}"] = job["peak_rss_gb"]
    if "cm" in out["density"] and "scanner" in out["density"]:
        out["ratio_300k"] = out["seconds_per_scan_300k"] / out["seconds_per_scan"]
    return out


def world_build_figures(summary: dict) -> dict:
    """The ``perf.world_build_paper_*`` figures (see the module) of a world's build summary."""
    figures = {"minutes": summary["build_seconds"] / 60.0,
               "seconds_per_scan": summary["build_seconds"] / summary["n_scans"],
               "reused": summary["reused"]}
    if "build_cpu_seconds" in summary:      # worlds built before the build recorded them lack these
        figures |= {"cpu_minutes": summary["build_cpu_seconds"] / 60.0, "jobs": summary["build_jobs"],
                    "load_average": summary["build_load_average"]}
    return {f"world_build_paper_{key}": value for key, value in figures.items()}


def _children_cpu_seconds() -> float:
    """User and system seconds of this process's finished (and waited-for) descendants."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def paper_run_figures(world) -> dict:
    """The ``perf.paper`` figures (see the module): ``scanfit run`` on the world from an empty
    work folder; its Snakemake log goes to ``<world>/work/bench/paper_run.log``."""
    out = world.bench / "paper_run"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    held = [s.id for s in heldout_subjects(read_project(world.project))]
    command = [str(Path(sys.executable).with_name("scanfit")), "run", str(world.project), "--out", str(out),
               "--config", f"ppca_holdout_subjects={','.join(held)}"]
    log = world.bench / "paper_run.log"
    start, before = time.perf_counter(), _children_cpu_seconds()
    with log.open("w") as stream:
        status = subprocess.run(command, check=False, stdout=stream, stderr=subprocess.STDOUT).returncode
    minutes, run_cpu = (time.perf_counter() - start) / 60.0, (_children_cpu_seconds() - before) / 60.0
    if status != 0:
        raise ScanfitError(f"{log}: scanfit run on the paper world stopped (exit {status})")
    jobs = job_benchmarks(out)
    rules = sorted({job.rule for job in jobs})
    per_rule = {rule: [job for job in jobs if job.rule == rule] for rule in rules}
    cpu = sum(job.cpu_seconds for job in jobs) / 60.0
    return {"run_minutes": minutes, "cpu_minutes": cpu, "run_cpu_minutes": run_cpu,
            "overhead_cpu_minutes": run_cpu - cpu, "load_average": list(os.getloadavg()),
            "peak_rss_gb": max(job.peak_rss_gb for job in jobs),
            "stage_minutes": {r: sum(job.seconds for job in js) / 60.0 for r, js in per_rule.items()},
            "stage_cpu_minutes": {r: sum(job.cpu_seconds for job in js) / 60.0 for r, js in per_rule.items()},
            "stage_peak_rss_gb": {r: max(job.peak_rss_gb for job in js) for r, js in per_rule.items()},
            "stage_jobs": {r: len(js) for r, js in per_rule.items()}, "heldout_subjects": held,
            "model": novel_subject_figures(world, out / "model.h5", out)}


def perf_section(world) -> dict:
    """Bench section: ``perf.match`` on a small world; on the paper preset's the world build's
    figures and ``perf.paper``, the corpus end to end (see the module)."""
    if world.summary["preset"] == "paper":
        return world_build_figures(world.summary) | {"paper": paper_run_figures(world)}
    return {"match": match_figures(world)}
