"""The check stage's runner: a project's config, scans and marker files validated before any
stage runs."""
from __future__ import annotations

import json
from pathlib import Path

from tqdm import tqdm

from scanfit.io.artifacts import atomic_output
from scanfit.io.inputs import read_markers, read_project, read_scan


def run(project_path: str | Path, out: str | Path | None = None) -> dict:
    """Read every scan and marker file of the project; return (and optionally write) a summary.

    Any bad input raises :class:`ScanfitError` before ``out`` is written.
    """
    project = read_project(project_path)
    scans = []
    for subject, entry in tqdm(project.scans, desc="checking scans", unit="scan", leave=False):
        scan = read_scan(entry.mesh, entry.confidence)
        markers = read_markers(entry.markers, project.marker_names)
        scans.append({
            "subject": subject.id,
            "scan": entry.id,
            "vertices": int(len(scan.vertices)),
            "faces": int(len(scan.faces)),
            "mean_confidence": float(scan.confidence.mean()),
            "markers": len(markers),
        })
    summary = {"project": project.name, "subjects": len(project.subjects), "scans": scans}
    if out is not None:
        with atomic_output(out) as tmp:
            tmp.write_text(json.dumps(summary, indent=2))
    return summary
