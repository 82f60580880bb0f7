"""``scanfit variances CHARACTER``: re-estimate sigma_v^2, sigma_b^2, sigma_s^2, sigma_k^2 of a
fitted character in closed form (paper §4.1.6, eq. 12) and write them back into it."""
from __future__ import annotations

import click
import numpy as np

from scanfit.learning import fit
from scanfit.pipeline.fit import load_job
from scanfit.pipeline.variances import run
from scanfit.stages._options import learning_inputs


@click.command("variances")
@click.argument("character", type=click.Path(dir_okay=False, exists=True))
@click.option("--project", type=click.Path(dir_okay=False, exists=True), required=True)
@click.option("--subject", required=True)
@learning_inputs
@click.option("--holdout", multiple=True, help="Scans left out of the fit (as given to scanfit fit).")
def command(character, project, subject, template_path, weights_path, skeletons_path, matched_dir, holdout) -> None:
    """Re-estimate the variances of CHARACTER in closed form from its matched scans (paper eq. 12)."""
    job = load_job(project, subject, template_path, weights_path, skeletons_path, matched_dir,
                   fit.FitSettings(), tuple(holdout))
    v = run(job, character)
    click.echo(f"variances: sigma_v {1e3 * np.sqrt(v.v):.3f} mm, sigma_b {1e3 * np.sqrt(v.b):.3f} mm, "
               f"sigma_s {np.sqrt(v.s):.4g}, sigma_k {1e3 * np.sqrt(v.k):.3f} mm -> {character}")
