"""``scanfit check``: validate a project's config, scans and marker files before any stage runs."""
from __future__ import annotations

import json
from pathlib import Path

import click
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


@click.command("check")
@click.argument("project", type=click.Path())
@click.option("--out", type=click.Path(), default=None, help="Write the summary as JSON here.")
def command(project: str, out: str | None) -> None:
    """Validate PROJECT (a project.yaml or its folder): every scan mesh and marker file."""
    summary = run(project, out)
    click.echo(f"{summary['project']}: {summary['subjects']} subjects, {len(summary['scans'])} scans")
    for row in summary["scans"]:
        click.echo(f"  {row['subject']:>8} {row['scan']:<24} {row['vertices']:>7} vertices "
                   f"{row['markers']:>3} markers  confidence {row['mean_confidence']:.2f}")
