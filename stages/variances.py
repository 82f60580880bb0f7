"""``scanfit variances CHARACTER``: re-estimate sigma_v^2, sigma_b^2, sigma_s^2, sigma_k^2 of a
fitted character in closed form (paper §4.1.6, eq. 12) and write them back into it."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import click
import numpy as np
from scanfit.stages._options import learning_inputs
from scanfit.stages.fit import FitJob, load_job, write_character

from scanfit.errors import ScanfitError
from scanfit.io.artifacts import load_character, read_artifact
from scanfit.learning import fit, variances


def run(job: FitJob, character: str | Path) -> fit.Variances:
    """Eq. 12 at the character stored in ``character`` (fitted to ``job``'s data); the file is
    rewritten atomically with the new variances, its status and everything else unchanged."""
    correctives, state, scan_ids, status = load_character(character, job.bundle)
    if scan_ids != job.scan_ids:
        raise ScanfitError(f"{character}: was fitted to other scans than the ones given "
                           f"({len(scan_ids)} in the file, {len(job.scan_ids)} given; check --holdout)")
    model = fit.template_model(job.bundle, correctives)
    var = variances.estimate(fit.residuals(model, job.data, state.char, job.settings.trust_standard), model, state.var)
    art = read_artifact(character, "character", template_hash=job.bundle.hash)
    write_character(replace(job, model=model, parameters=art.parameters, inputs=art.inputs), Path(character),
           replace(state, var=var), status)
    return var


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
