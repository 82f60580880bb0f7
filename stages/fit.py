"""``scanfit fit PROJECT --subject ID``: the single-character MAP fit (paper §4.1, eq. 8).

Reads the subject's matched scans, its IK bones and poses and the initial weights; writes the
``character`` artifact. Resumable: between optimiser rounds the whole state is written into
the output file (status 'checkpoint') at most every ``--checkpoint-every`` seconds, always
atomically; SIGTERM or SIGINT writes a checkpoint and exits with status 75 (EX_TEMPFAIL).
Rerunning the same command continues from the checkpoint and gives the same iterates as an
uninterrupted run; ``--restart`` ignores it. Progress goes to the terminal and to
``<out>.log``. The corrective keys are chosen from the IK poses and chosen again from the
fitted poses when the offsets enter the schedule (``--keys-from ik`` keeps the IK ones); the
artifact stores the keys it was fitted with (:mod:`scanfit.pipeline.fit`).
"""
from __future__ import annotations

import click

from scanfit.learning import fit
from scanfit.pipeline.fit import load_job, run_job
from scanfit.stages._options import learning_inputs


@click.command("fit")
@click.argument("project", type=click.Path(exists=True))
@click.option("--subject", required=True, help="Subject id in the project.")
@learning_inputs
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="Character artifact to write.")
@click.option("--holdout", multiple=True, help="Leave this scan out of the fit (repeatable).")
@click.option("--iterations", default="40,60,100,100", show_default=True,
              help="L-BFGS-B iterations of the four schedule stages (q+v̄; +s+b; +k; after the variances).")
@click.option("--checkpoint-every", type=float, default=60.0, show_default=True, help="Seconds between checkpoints.")
@click.option("--restart", is_flag=True, help="Ignore an existing checkpoint and start over.")
@click.option("--keys-from", type=click.Choice(["fitted", "ik"]), default="fitted", show_default=True,
              help="Poses the corrective keys are chosen from: the fitted ones, as the offsets enter the "
                   "schedule, or the IK poses throughout (the paper's choice).")
def command(project, subject, template_path, weights_path, skeletons_path, matched_dir, out, holdout,
            iterations, checkpoint_every, restart, keys_from) -> None:
    """Fit one character (v̄, b, s, k and q per scan) to its matched scans (paper §4.1)."""
    try:
        its = tuple(int(x) for x in iterations.split(","))
    except ValueError:
        raise click.BadParameter("want four comma-separated integers", param_hint="--iterations") from None
    if len(its) != len(fit.SCHEDULE):
        raise click.BadParameter(f"want {len(fit.SCHEDULE)} integers", param_hint="--iterations")
    job = load_job(project, subject, template_path, weights_path, skeletons_path, matched_dir,
                   fit.FitSettings(iterations=its, keys_from_fitted_poses=keys_from == "fitted"), tuple(holdout))
    raise SystemExit(run_job(job, out, checkpoint_every, restart, click.echo))
