"""``scanfit bench``: run every existing stage on a sample world and score it against the truth."""
from __future__ import annotations

from pathlib import Path

import click

from scanfit.bench.suite import format_table, run_bench, write_report
from scanfit.world.build import PRESETS


@click.command("bench")
@click.option("--preset", default="small", show_default=True, help=f"sample world: {', '.join(PRESETS)}")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--out", default="report.json", show_default=True, type=click.Path(dir_okay=False),
              help="JSON report")
@click.option("--world", type=click.Path(file_okay=False),
              help="folder of the sample world to reuse or build (default: under the user cache)")
@click.option("--only", multiple=True, help="run only this section (repeatable); later sections reuse the "
              "outputs earlier ones left in <world>/work/bench")
def command(preset: str, seed: int, out: str, world: str | None, only: tuple[str, ...]) -> None:
    """Score the pipeline on a simulated world with ground truth; print a table, write JSON
    (after every section, with "complete": false until the last)."""
    report = run_bench(preset, seed, Path(world) if world else None, only=only,
                       on_section=lambda so_far: write_report(so_far | {"complete": False}, out))
    write_report(report | {"complete": True}, out)
    click.echo(format_table(report))
    click.echo(f"report written to {out}")
