"""``scanfit run PROJECT``: the whole workflow (``scanfit.workflows``' Snakefile) from scans to characters,
model and report, locally or through Slurm, then the headline figures and where the outputs are.

A thin wrapper around Snakemake with one of the workflow's profiles: what it runs is exactly
``snakemake -s <workflows>/Snakefile --profile <workflows>/profiles/<profile> --config ...``
(printed first), so every step stays runnable by hand and a rerun resumes.
"""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import click

from scanfit.io.inputs import read_project
from scanfit.pipeline.work_report import print_summary
from scanfit.pipeline.workflow import snakemake_command


@click.command("run")
@click.argument("project", type=click.Path(exists=True))
@click.option("--out", type=click.Path(file_okay=False), help="Output folder (default: PROJECT's folder/work).")
@click.option("--profile", default="local", show_default=True, help="local, slurm, or a Snakemake profile folder.")
@click.option("--config", "config", multiple=True, metavar="KEY=VALUE",
              help="Workflow config (template_vertices, fit_subjects, fit_iterations, checkpoint_every, ...).")
@click.argument("snakemake_args", nargs=-1, type=click.UNPROCESSED)
def command(project, out, profile, config, snakemake_args) -> None:
    """Run the workflow on PROJECT (project.yaml or its folder); extra arguments after `--` go
    to Snakemake (e.g. `-- --dry-run`)."""
    project_yaml = read_project(project).path
    out = Path(out) if out else project_yaml.parent / "work"
    cmd = snakemake_command(project_yaml.resolve(), out.resolve(), profile, tuple(config), tuple(snakemake_args))
    click.echo(" ".join(cmd))
    status = subprocess.run(cmd, env={**os.environ, "PYTHONUNBUFFERED": "1"}).returncode
    if status != 0:
        click.echo(f"scanfit run: the workflow stopped (exit {status}); rerun the same command to resume", err=True)
        raise SystemExit(status)
    summary = out / "summary.json"
    if summary.is_file() and "--dry-run" not in snakemake_args and "-n" not in snakemake_args:
        click.echo("headline figures:")
        print_summary(json.loads(summary.read_text()), click.echo)
