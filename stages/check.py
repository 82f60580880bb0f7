"""``scanfit check``: validate a project's config, scans and marker files before any stage runs."""
from __future__ import annotations

import click

from scanfit.pipeline.check import run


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
