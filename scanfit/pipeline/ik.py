"""The ik stage's runner: marker IK with bone estimation and the joint-centre prior (paper
§4.1.1) for every subject of a project, into the ``skeletons`` artifact."""
from __future__ import annotations

import contextlib
import dataclasses
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from scanfit.errors import ScanfitError
from scanfit.io.artifacts import TemplateBundle, file_hash, load_template
from scanfit.io.inputs import Project, Subject, read_project
from scanfit.io.skeletons import ScanRow, scan_markers, write_skeletons
from scanfit.learning import ik
from scanfit.workers import single_thread_pool


def _stderr_warning(message: str) -> None:
    print(f"scanfit ik: warning: {message}", file=sys.stderr)


def subject_markers(project: Project, subject: Subject, names: tuple[str, ...], settings: ik.IkSettings,
                    warn: Callable[[str], None]) -> tuple[list, np.ndarray]:
    """The subject's fittable scans and their markers (S, M, 3), NaN where absent.

    Markers the template does not have are ignored; a scan with too few markers is refused:
    ``warn`` gets a message naming its file, and the scan is left out.
    """
    scans, rows = [], []
    for scan in subject.scans:
        values = scan_markers(scan, project.marker_names, names)
        reason = ik.check_scan(values, settings)
        if reason:
            warn(f"{scan.markers}: {reason}; scan {scan.id} skipped")
            continue
        scans.append(scan)
        rows.append(values)
    return scans, np.asarray(rows).reshape(-1, len(names), 3)


def _fit_subjects(project: Project, chosen: list[Subject], bundle: TemplateBundle, settings: ik.IkSettings,
                  progress: bool, warn: Callable[[str], None], jobs: int = 1
                  ) -> tuple[list[tuple[str, ik.SkeletonFit]], list[ScanRow], list[str]]:
    """IK of each subject of ``chosen`` (``jobs`` at once): the (subject id, fit) pairs, the
    fitted scans in order and the ids of the scans skipped."""
    from tqdm import tqdm

    template = bundle.template
    names = template.markers.names
    rest = template.markers.positions(template.vertices)
    problems, rows, skipped = [], [], []
    for subject in chosen:
        scans, measured = subject_markers(project, subject, names, settings, warn)
        skipped += [s.id for s in subject.scans if s not in scans]
        if not scans:
            warn(f"subject {subject.id}: no scan left to fit; subject skipped")
            continue
        ids = [s.id for s in scans]
        standard = ids.index(subject.standard_scan) if subject.standard_scan in ids else None
        if standard is None and settings.use_prior:
            warn(f"subject {subject.id}: standard scan {subject.standard_scan} skipped, fitted without the prior")
        problems.append((subject.id, measured, standard))
        rows += [ScanRow(s.id, len(problems) - 1, i == standard, i) for i, s in enumerate(scans)]
    arguments = [(bundle.skeleton, bundle.markers, rest, measured, standard, settings)
                 for _, measured, standard in problems]
    # Each subject's IK depends on its own markers only, so the fits do not depend on ``jobs``.
    with contextlib.ExitStack() as stack:
        mapper = map if jobs <= 1 else stack.enter_context(single_thread_pool(jobs)).map
        fitted = list(tqdm(mapper(_fit_skeleton, arguments), total=len(arguments), desc="ik", unit="subject",
                           disable=not progress))
    return [(subject_id, fit) for (subject_id, _, _), fit in zip(problems, fitted)], rows, skipped


def _fit_skeleton(arguments: tuple) -> ik.SkeletonFit:
    return ik.fit_skeleton(*arguments)


def run(project_path: str | Path, template_path: str | Path, out: str | Path,
        settings: ik.IkSettings = ik.IkSettings(), subjects: tuple[str, ...] = (),
        progress: bool = True, warn: Callable[[str], None] | None = None, jobs: int = 1) -> dict:
    """Fit every (or the named) subject, ``jobs`` at once in spawned processes, and write
    ``skeletons.h5`` atomically; return a summary (n_subjects, n_scans, skipped scan ids,
    seconds, marker_rms_mm). ``warn`` gets each scan or subject left out (default: a warning on
    stderr)."""
    warn = warn or _stderr_warning
    project = read_project(project_path)
    bundle = load_template(template_path)
    chosen = [s for s in project.subjects if not subjects or s.id in subjects]
    unknown = sorted(set(subjects) - {s.id for s in project.subjects})
    if unknown:
        raise ScanfitError(f"{project.path}: no subject {', '.join(unknown)}")
    start = time.perf_counter()
    fits, rows, skipped = _fit_subjects(project, chosen, bundle, settings, progress, warn, jobs)
    if not fits:
        raise ScanfitError(f"{project.path}: no subject could be fitted")
    seconds = time.perf_counter() - start
    inputs = {str(template_path): file_hash(template_path), str(project.path): file_hash(project.path)}
    inputs |= {str(s.markers): file_hash(s.markers) for subject in chosen for s in subject.scans}
    datasets = write_skeletons(out, bundle, fits, rows,
                               parameters=dataclasses.asdict(settings) | {"subjects": list(subjects)},
                               inputs=inputs, attributes={"seconds": seconds, "skipped": json.dumps(skipped)})
    return {"n_subjects": len(fits), "n_scans": len(rows), "skipped": skipped, "seconds": seconds,
            "marker_rms_mm": float(np.sqrt(np.nanmean(datasets["scans/marker_rms"] ** 2)) * 1000)}
