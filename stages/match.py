"""``scanfit match PROJECT_OR_SCAN``: skinned-template matching of every scan (paper §3, Fig. 4).

Each scan gets ``<out-dir>/<scan id>.h5`` (the ``matched`` artifact); an interrupted run
resumes scan by scan (:mod:`scanfit.pipeline.match`). A scan that cannot be matched is reported
and the others go on; the command then fails listing them. SIGTERM or SIGINT drops the scan
being matched, keeps the finished ones and exits with status 75 (EX_TEMPFAIL); a rerun goes on
from the first scan not yet matched.

``--character CHAR.h5`` is the paper's second pass (§4.2.3: the learned skinning model
initialises the surface matching): the fitted character (dress, weights, bones, correctives)
posed at the scan's IK pose replaces the template skinned with the initial weights.
"""
from __future__ import annotations

import click
import numpy as np

from scanfit.errors import ScanfitError
from scanfit.pipeline.long_run import INTERRUPTED
from scanfit.pipeline.match import INITS, run


@click.command("match")
@click.argument("project_or_scan", type=click.Path(exists=True))
@click.option("--template", "template_path", type=click.Path(dir_okay=False), required=True,
              help="Template artifact (scanfit template build).")
@click.option("--weights", "weights_path", type=click.Path(dir_okay=False),
              help="Initial enveloping weights (scanfit skin-init); needed by --init skinned.")
@click.option("--skeletons", "skeletons_path", type=click.Path(dir_okay=False),
              help="IK poses (scanfit ik); needed by --init skinned.")
@click.option("--out-dir", type=click.Path(file_okay=False), required=True, help="Folder of matched/<scan>.h5.")
@click.option("--init", type=click.Choice(INITS), default="skinned", show_default=True,
              help="skinned: the template posed by LBS with the IK pose (§3); standard: the unposed "
                   "template placed by the markers (Allen 2003).")
@click.option("--character", "character_path", type=click.Path(dir_okay=False),
              help="A fitted character (scanfit fit) posed at each scan's IK pose as the initial template "
                   "(the paper's second pass, §4.2.3); replaces --weights.")
@click.option("--scan", "scan_ids", multiple=True, help="Match only this scan (repeatable).")
@click.option("--subject", "subjects", multiple=True, help="Match only this subject's scans (repeatable).")
@click.option("--markers", type=click.Path(dir_okay=False),
              help="Marker CSV of a single scan file (default: <scan>.markers.csv beside it).")
def command(project_or_scan: str, template_path: str, weights_path: str | None, skeletons_path: str | None,
            out_dir: str, init: str, character_path: str | None, scan_ids: tuple[str, ...],
            subjects: tuple[str, ...], markers: str | None) -> None:
    """Match the template to every scan: data + smoothness + marker terms (Allen 2003)."""
    s = run(project_or_scan, template_path, out_dir, init, weights_path, skeletons_path, scan_ids, markers,
            character_path=character_path, subjects=subjects)
    times = list(s["seconds"].values())
    mean = f", {np.mean(times):.1f} s per scan" if times else ""
    click.echo(f"match ({'character' if character_path else init}): {len(s['matched'])} matched, {len(s['skipped'])} up to date, "
               f"{len(s['failed'])} failed{mean} -> {out_dir}")
    for scan_id, message in s["failed"].items():
        click.echo(f"scanfit match: scan {scan_id} failed: {message}", err=True)
    if s["interrupted"] is not None:
        click.echo(f"scanfit match: stopped by signal {s['interrupted']}; scan {s['pending'][0]} dropped, "
                   f"{len(s['pending'])} scans left unmatched; rerun to continue", err=True)
        raise SystemExit(INTERRUPTED)
    if s["failed"]:
        raise ScanfitError(f"{len(s['failed'])} of {len(s['failed']) + len(s['matched']) + len(s['skipped'])} "
                           f"scans failed: {', '.join(s['failed'])}")
