"""``scanfit fit-subject MODEL SCAN...``: fit the learned model to a new subject's scans (paper §5).

Marker IK gives the scans' poses and the subject's bones (the first scan, or ``--standard``, is
the standing scan of eq. 9); each scan is matched by the skinned template with the model's
weights; then the subject's latent x and every pose q are optimised against the matched scans
(:mod:`scanfit.pipeline.fit_subject`). Writes ``<out-dir>/<scan id>.ply`` (the fitted mesh per
scan) and ``<out-dir>/subject.h5`` (the ``subject_fit`` artifact: x, b, q and RMS per scan, the
fitted meshes), each atomically.
"""
from __future__ import annotations

import click

from scanfit.io.artifacts import load_template
from scanfit.pipeline.fit_subject import run, write_outputs


@click.command("fit-subject")
@click.argument("model", type=click.Path(dir_okay=False, exists=True))
@click.argument("scans", nargs=-1, required=True, type=click.Path(dir_okay=False, exists=True))
@click.option("--template", "template_path", type=click.Path(dir_okay=False), required=True,
              help="The template artifact the model was made for.")
@click.option("--out-dir", type=click.Path(file_okay=False), required=True,
              help="Folder for <scan>.ply and subject.h5.")
@click.option("--standard", type=int, default=0, show_default=True, help="Index of the standing scan among SCANS.")
@click.option("--iterations", type=click.IntRange(1), default=10, show_default=True,
              help="Levenberg-Marquardt steps on x and the poses together.")
def command(model, scans, template_path, out_dir, standard, iterations) -> None:
    """Fit the model's latent x and a pose per scan to a new subject's scans (paper §5)."""
    result, ids, _ = run(model, scans, template_path, standard, iterations)
    bundle = load_template(template_path)
    write_outputs(out_dir, result, ids, standard, bundle.template.faces, bundle.hash, model)
    click.echo(f"fit-subject: {len(ids)} scans, RMS {', '.join(f'{r:.2f}' for r in result.rms_mm)} mm -> {out_dir}")
