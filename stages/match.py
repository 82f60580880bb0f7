"""``scanfit match PROJECT_OR_SCAN``: skinned-template matching of every scan (paper §3, Fig. 4).

Each scan gets ``<out-dir>/<scan id>.h5`` (the ``matched`` artifact). A scan whose artifact
already exists with the same inputs (mesh, markers, confidence, template, weights, the scan's
IK pose) and parameters is skipped, so an interrupted run resumes scan by scan; writes are
atomic. A scan that cannot be matched (no markers, markers off the scan, no IK pose, unreadable
mesh) is reported and the others go on; the command then fails listing them. SIGTERM or SIGINT
drops the scan being matched (nothing of it is written), keeps the finished ones and exits with
status 75 (EX_TEMPFAIL); a rerun goes on from the first scan not yet matched.

``--character CHAR.h5`` is the paper's second pass (§4.2.3: the learned skinning model
initialises the surface matching): the fitted character (dress, weights, bones, correctives)
posed at the scan's IK pose replaces the template skinned with the initial weights.
"""
from __future__ import annotations

import hashlib
import json
import signal
import threading
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import click
import numpy as np

from scanfit.body.landmarks import CAESAR_LANDMARKS
from scanfit.errors import ScanfitError
from scanfit.io.artifacts import (
    TemplateBundle,
    file_hash,
    load_character,
    load_template,
    load_weights,
    read_artifact,
    write_artifact,
)
from scanfit.io.inputs import ScanEntry, read_markers, read_project, read_scan
from scanfit.learning import fit, matching
from scanfit.pipeline.long_run import INTERRUPTED

INITS = ("skinned", "standard")
MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl")


@dataclass(frozen=True)
class Pose:
    """A scan's IK result: pose q (Q,) and its subject's bones b (B,)."""

    q: np.ndarray
    b: np.ndarray

    @property
    def hash(self) -> str:
        return hashlib.sha256(np.ascontiguousarray(self.q, "<f8").tobytes()
                              + np.ascontiguousarray(self.b, "<f8").tobytes()).hexdigest()


def read_poses(path: str | Path, bundle: TemplateBundle) -> dict[str, Pose]:
    """Scan id -> :class:`Pose` from a ``skeletons`` artifact made for ``bundle``'s template."""
    art = read_artifact(path, "skeletons", template_hash=bundle.hash)
    if art.names("pose_dof_names") != bundle.skeleton.pose_dof_names:
        raise ScanfitError(f"{art.path}: poses are for another skeleton than the template's")
    bones = art["subjects/bones"]
    return {str(s): Pose(q, bones[k]) for s, q, k in zip(art["scans/ids"], art["scans/poses"], art["scans/subject"])}


def scan_entries(path: str | Path, markers: str | Path | None, subjects: tuple[str, ...] = ()
                 ) -> tuple[list[ScanEntry], tuple[str, ...]]:
    """The scans to match and the marker names allowed: a project's scans (those of
    ``subjects`` if given), or one scan file (id = file stem, markers from ``markers`` or
    ``<stem>.markers.csv`` beside it)."""
    path = Path(path)
    if path.is_file() and path.suffix.lower() in MESH_SUFFIXES:
        if subjects:
            raise ScanfitError("--subject goes with a project, not a single scan file")
        marker_path = Path(markers) if markers else path.with_suffix(".markers.csv")
        return [ScanEntry(path.stem, path, marker_path)], tuple(CAESAR_LANDMARKS)
    if markers:
        raise ScanfitError("--markers goes with a single scan file, not a project")
    project = read_project(path)
    unknown = sorted(set(subjects) - {s.id for s in project.subjects})
    if unknown:
        raise ScanfitError(f"{path}: no subject {', '.join(unknown)}")
    return [scan for subj, scan in project.scans if not subjects or subj.id in subjects], project.marker_names


def scan_markers(entry: ScanEntry, known: tuple[str, ...], template_names: tuple[str, ...]) -> np.ndarray:
    """(M, 3) scan markers in the template's marker order, NaN where absent."""
    values = np.full((len(template_names), 3), np.nan)
    index = {n: i for i, n in enumerate(template_names)}
    for name, xyz in read_markers(entry.markers, known).items():
        if name in index:
            values[index[name]] = xyz
    return values


@dataclass(frozen=True)
class CharacterInit:
    """A fitted character to pose as the initial template: its fit model and parameters."""

    model: fit.Model
    char: fit.Character


def read_character(path: str | Path, bundle: TemplateBundle) -> CharacterInit:
    """The complete character artifact at ``path``, made for ``bundle``'s template."""
    correctives, state, _, status = load_character(path, bundle)
    if status != "complete":
        raise ScanfitError(f"{path}: character fit is not complete (status {status!r}); finish 'scanfit fit' first")
    return CharacterInit(fit.template_model(bundle, correctives), state.char)


def _inputs(entry: ScanEntry, template_path: Path, weights_path: Path | None, skeletons_path: Path | None,
            pose: Pose | None) -> dict[str, str]:
    files = [entry.mesh, entry.markers, entry.confidence, template_path, weights_path]
    inputs = {str(f): file_hash(f) for f in files if f is not None}
    if pose is not None:
        # The scan's own pose, not the whole skeletons file: re-running IK on other subjects
        # does not invalidate this match.
        inputs[f"{skeletons_path}#{entry.id}"] = pose.hash
    return inputs


def _up_to_date(out: Path, bundle: TemplateBundle, inputs: dict[str, str], parameters: dict) -> bool:
    """The artifact at ``out`` was made from the same input contents and parameters."""
    if not out.is_file():
        return False
    try:
        art = read_artifact(out, "matched", template_hash=bundle.hash)
    except ScanfitError:
        return False
    # Compare contents, not paths: the same files reached from another folder are the same input.
    same_params = art.parameters == json.loads(json.dumps(parameters, sort_keys=True, default=str))
    return sorted(art.inputs.values()) == sorted(inputs.values()) and same_params


def match_scan(entry: ScanEntry, known: tuple[str, ...], bundle: TemplateBundle, init: str,
               weights=None, pose: Pose | None = None,
               settings: matching.MatchSettings = matching.MatchSettings(),
               interrupt=None, character: CharacterInit | None = None) -> tuple[matching.MatchResult, np.ndarray]:
    """Match one scan; returns the result and the initial vertices (V, 3). ``interrupt`` as in
    :func:`scanfit.learning.matching.match`; with ``character`` (skinned init), the character posed at
    the scan's pose is the initial template instead of the template skinned with ``weights``."""
    template = bundle.template
    scan = read_scan(entry.mesh, entry.confidence)
    markers = scan_markers(entry, known, template.markers.names)
    surface = matching.ScanSurface(scan.vertices, scan.faces, scan.confidence)
    try:
        matching.check_markers(surface, markers, settings)
    except ScanfitError as exc:
        raise ScanfitError(f"{entry.markers}: {exc}") from None
    if init == "skinned":
        if pose is None:
            raise ScanfitError(f"scan {entry.id}: no IK pose in the skeletons artifact (was it skipped by ik?)")
        if character is not None:
            initial = matching.character_initialisation(character.model, character.char, pose.q)
        else:
            initial = matching.skinned_initialisation(template.vertices, weights, bundle.skeleton, pose.q, pose.b)
    else:
        initial = matching.standard_initialisation(
            template.vertices, template.markers.positions(template.vertices), markers)
    result = matching.match(initial, template.faces, template.markers.face, template.markers.bary,
                            surface, markers, settings, interrupt=interrupt)
    return result, initial


@contextmanager
def stop_on_signals():
    """Within the block, SIGTERM and SIGINT only record their number in the yielded dict
    (``{"signal": None}`` until one arrives), so work can stop at a clean point. Outside the
    main thread (where handlers cannot be installed) signals keep their usual effect."""
    stop: dict = {"signal": None}
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum, _frame):
        stop["signal"] = signum

    previous = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def run(project_or_scan: str | Path, template_path: str | Path, out_dir: str | Path, init: str = "skinned",
        weights_path: str | Path | None = None, skeletons_path: str | Path | None = None,
        scan_ids: tuple[str, ...] = (), markers: str | Path | None = None,
        settings: matching.MatchSettings = matching.MatchSettings(), progress: bool = True,
        character_path: str | Path | None = None, subjects: tuple[str, ...] = ()) -> dict:
    """Match every scan (or the named ones, or the named subjects') into ``out_dir``; return a
    summary. ``character_path``:
    a fitted character to start from (skinned init only; then no weights are needed).

    Summary: matched / skipped (up to date) scan ids, failed (scan id -> message), seconds
    (scan id -> matching time of the scans matched now); after SIGTERM or SIGINT, ``interrupted``
    is the signal's number (else None) and ``pending`` the scans left unmatched, the one that was
    being matched (dropped) first.
    """
    from tqdm import tqdm

    if init not in INITS:
        raise ScanfitError(f"--init must be one of {', '.join(INITS)}, not {init!r}")
    template_path, out_dir = Path(template_path), Path(out_dir)
    bundle = load_template(template_path)
    weights = poses = character = None
    if init == "skinned" and character_path is not None:
        if skeletons_path is None:
            raise ScanfitError("--character needs --skeletons (scanfit ik) for the scans' poses")
        # The character's file stands in for the weights among the inputs of every scan.
        weights_path, skeletons_path = Path(character_path), Path(skeletons_path)
        character = read_character(weights_path, bundle)
        poses = read_poses(skeletons_path, bundle)
    elif init == "skinned":
        if weights_path is None or skeletons_path is None:
            raise ScanfitError("--init skinned needs --weights (scanfit skin-init) and --skeletons (scanfit ik)")
        weights_path, skeletons_path = Path(weights_path), Path(skeletons_path)
        weights = load_weights(weights_path, bundle)
        poses = read_poses(skeletons_path, bundle)
    elif character_path is not None:
        raise ScanfitError("--character goes with --init skinned, not standard")
    else:
        weights_path = skeletons_path = None
    entries, known = scan_entries(project_or_scan, markers, subjects)
    unknown = sorted(set(scan_ids) - {e.id for e in entries})
    if unknown:
        raise ScanfitError(f"{project_or_scan}: no scan {', '.join(unknown)}")
    entries = [e for e in entries if not scan_ids or e.id in scan_ids]
    label = "character" if character is not None else init
    # The skinned template's proportions follow the subject's bones (matching.bone_stretches);
    # artifacts made before that kept the template's and are not up to date.
    parameters = {"init": label} | ({"proportions": "bone_stretches"} if label == "skinned" else {}) | settings.as_dict()
    summary: dict = {"matched": [], "skipped": [], "failed": {}, "seconds": {}, "interrupted": None,
                     "pending": []}
    bar = tqdm(entries, desc=f"match ({label})", unit="scan", disable=not progress)
    with stop_on_signals() as stop:
        def interrupt() -> bool:
            return stop["signal"] is not None

        for position, entry in enumerate(bar):
            bar.set_postfix_str(entry.id)
            out = out_dir / f"{entry.id}.h5"
            try:
                if interrupt():
                    raise matching.Interrupted
                pose = poses.get(entry.id) if poses is not None else None
                inputs = _inputs(entry, template_path, weights_path, skeletons_path, pose)
                if _up_to_date(out, bundle, inputs, parameters):
                    summary["skipped"].append(entry.id)
                    continue
                result, initial = match_scan(entry, known, bundle, init, weights, pose, settings, interrupt, character)
            except ScanfitError as exc:
                summary["failed"][entry.id] = str(exc)
                continue
            except matching.Interrupted:
                summary["interrupted"] = stop["signal"]
                summary["pending"] = [e.id for e in entries[position:]]
                break
            write_artifact(out, "matched",
                           {"vertices": result.vertices, "confidence": result.confidence,
                            "initial_vertices": initial},
                           template_hash=bundle.hash, parameters=parameters, inputs=inputs,
                           attributes={"scan_id": entry.id, "init": label, "iterations": result.iterations,
                                       "seconds": result.seconds, "cpu_seconds": result.cpu_seconds}
                           | {f"energy_{k}": v for k, v in result.energies.items()})
            summary["matched"].append(entry.id)
            summary["seconds"][entry.id] = result.seconds
    bar.close()
    return summary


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
