"""``scanfit ppca PROJECT``: the multi-identity model c = W x + c̄ (paper §4.2, eq. 13).

Reads every subject's matched scans, IK bones and poses, the initial weights (or the many-pose
subject's ``character`` from ``scanfit fit``: its weights, keys and offsets start the model) and
writes the ``model`` artifact. Resumable as ``scanfit fit`` is: between EM blocks the state is
written into the output (status 'checkpoint', the EM's own state under ``ppca/``) at most every
``--checkpoint-every`` seconds, atomically; SIGTERM or SIGINT writes a checkpoint and exits with
status 75; rerunning the same command continues, ``--restart`` starts over. Progress goes to
the terminal and to ``<out>.log`` (:mod:`scanfit.pipeline.ppca`).
"""
from __future__ import annotations

import click

from scanfit.learning import ppca
from scanfit.pipeline.ppca import load_ppca_job, run_job
from scanfit.stages._options import learning_inputs


@click.command("ppca")
@click.argument("project", type=click.Path(exists=True))
@learning_inputs
@click.option("--character", type=click.Path(dir_okay=False, exists=True), default=None,
              help="The many-pose subject's character (scanfit fit): its weights, keys and offsets start the model.")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="Model artifact to write.")
@click.option("--components", type=click.IntRange(0), default=9, show_default=True, help="Latent dimensions K.")
@click.option("--offset-components", type=click.IntRange(0), default=None,
              help="Leading components that carry corrective offsets k [default: half the subjects "
                   "scanned in more than two poses, at most 3 (paper §4.2.3)].")
@click.option("--iterations", type=click.IntRange(1), default=3, show_default=True, help="EM sweeps.")
@click.option("--holdout-subject", multiple=True, help="Leave this subject out of training (repeatable).")
@click.option("--checkpoint-every", type=float, default=60.0, show_default=True, help="Seconds between checkpoints.")
@click.option("--restart", is_flag=True, help="Ignore an existing checkpoint and start over.")
@click.option("--jobs", type=click.IntRange(1), default=1, show_default=True,
              help="Subjects whose latents (x and poses) are fitted at once, in worker processes; "
                   "the model does not depend on it.")
def command(project, template_path, weights_path, skeletons_path, matched_dir, character, out, components,
            offset_components, iterations, holdout_subject, checkpoint_every, restart, jobs) -> None:
    """Learn the multi-identity model c = W x + c̄ from every subject's matched scans (paper §4.2)."""
    if offset_components is not None and offset_components > components:
        raise click.BadParameter("cannot exceed --components", param_hint="--offset-components")
    # Without a character the variances start at the paper's guesses (1 mm sigma_v): eq. 12 then
    # re-estimates them once, at the start of sweep 1 (:class:`scanfit.learning.ppca.PPCA`).
    est = ppca.PPCA(n_components=components, offset_components=offset_components, iterations=iterations,
                    variance_iteration=None if character else 1, jobs=jobs)
    job = load_ppca_job(project, template_path, weights_path, skeletons_path, matched_dir, est, character,
                        tuple(holdout_subject))
    raise SystemExit(run_job(job, out, checkpoint_every, restart, click.echo))
