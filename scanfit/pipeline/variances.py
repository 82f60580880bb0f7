"""The variances stage's runner: sigma_v^2, sigma_b^2, sigma_s^2, sigma_k^2 of a fitted
character re-estimated in closed form (paper §4.1.6, eq. 12) and written back into it."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from scanfit.errors import ScanfitError
from scanfit.io.artifacts import load_character, read_artifact
from scanfit.learning import fit, variances
from scanfit.pipeline.fit import FitJob, write_character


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
