"""``scanfit report PROJECT --work DIR --out report.html``: one self-contained HTML page of
pictures and figures from a workflow's outputs (paper Figs. 3, 5 and the bench tables).

Reads what is in the work folder (template.h5, skeletons.h5, matched/<scan>.h5,
characters/<subject>.h5) and, if given, a bench JSON; a section whose inputs are missing is
listed as not available (:mod:`scanfit.pipeline.work_report`). Prints the headline figures and
where the outputs are.
"""
from __future__ import annotations

import click

from scanfit.pipeline import report
from scanfit.pipeline.work_report import print_summary, run


@click.command("report")
@click.argument("project", type=click.Path(exists=True))
@click.option("--work", type=click.Path(file_okay=False, exists=True), required=True,
              help="Workflow output folder (template.h5, skeletons.h5, matched/, characters/).")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="HTML page to write.")
@click.option("--bench", type=click.Path(dir_okay=False, exists=True), help="A scanfit bench JSON report.")
@click.option("--character", "characters", multiple=True, type=click.Path(dir_okay=False, exists=True),
              help="Character artifact(s) to show (default: WORK/characters/*.h5).")
@click.option("--summary", type=click.Path(dir_okay=False), help="Also write the headline figures as JSON here.")
def command(project, work, out, bench, characters, summary) -> None:
    """Write an HTML report with error heat maps, novel-pose comparisons and bench tables."""
    sections = run(project, work, out, bench, tuple(characters), summary)
    print_summary(report.summary(sections, out, work), click.echo)
