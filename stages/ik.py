"""``scanfit ik PROJECT``: marker IK with bone estimation and the joint-centre prior (paper §4.1.1)."""
from __future__ import annotations

import click

from scanfit.learning import ik
from scanfit.pipeline.ik import run


@click.command("ik")
@click.argument("project", type=click.Path(exists=True))
@click.option("--template", "template_path", type=click.Path(dir_okay=False), required=True,
              help="Template artifact (scanfit template build).")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="skeletons.h5 to write.")
@click.option("--no-prior", is_flag=True, help="Markers alone, without the joint-centre prior of eq. 9.")
@click.option("--subject", "subjects", multiple=True, help="Fit only this subject (repeatable).")
@click.option("--min-markers", type=click.IntRange(4), default=ik.IkSettings.min_markers, show_default=True,
              help="Scans with fewer markers are skipped with a warning.")
@click.option("--jobs", type=click.IntRange(1), default=1, show_default=True,
              help="Subjects fitted at once, each in its own process.")
def command(project: str, template_path: str, out: str, no_prior: bool, subjects: tuple[str, ...],
            min_markers: int, jobs: int) -> None:
    """Fit bones per subject and a pose per scan to PROJECT's markers (paper §4.1.1)."""
    settings = ik.IkSettings(use_prior=not no_prior, min_markers=min_markers)
    summary = run(project, template_path, out, settings, subjects, jobs=jobs)
    click.echo(f"ik: {summary['n_subjects']} subjects, {summary['n_scans']} scans "
               f"({len(summary['skipped'])} skipped), marker RMS {summary['marker_rms_mm']:.1f} mm "
               f"-> {out} ({summary['seconds']:.0f} s)")
