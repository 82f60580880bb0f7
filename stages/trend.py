"""``scanfit trend MODEL --subject ID --weight-change KG --out X``: edit a training subject's
weight along the population trend at constant height (paper §5, Fig. 6).

The trend regresses the model's per-subject x on the subjects' height and weight metadata
(:mod:`scanfit.learning.trends`); the edited identity x is written as a vector file (.npy, .txt or
.csv, atomically) that ``scanfit pose --x`` accepts (:mod:`scanfit.pipeline.trend`).
"""
from __future__ import annotations

import click

from scanfit.pipeline.trend import run


@click.command("trend")
@click.argument("model", type=click.Path(dir_okay=False, exists=True))
@click.option("--subject", required=True, help="The training subject to edit.")
@click.option("--weight-change", type=float, required=True, help="Weight change, kg (e.g. 10).")
@click.option("--hold-height", is_flag=True,
              help="Also move along the height trend so that the mesh's measured height stays the same.")
@click.option("--exact-weight", is_flag=True,
              help="Scale the edit so that the mesh's measured weight changes by exactly the asked amount.")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="Edited x (.npy, .txt or .csv).")
def command(model, subject, weight_change, hold_height, exact_weight, out) -> None:
    """Edit a subject's weight at constant height using the model's height/weight trend."""
    run(model, subject, weight_change, out, hold_height, exact_weight, click.echo)
