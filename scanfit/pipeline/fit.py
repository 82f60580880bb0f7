"""The fit stage's runner: the single-character MAP fit (paper §4.1, eq. 8) of one subject.

A :class:`FitJob` holds everything the fit needs, read from the stage artifacts
(:func:`load_job`); :func:`run_job` fits it into the ``character`` artifact. Resumable: between
optimiser rounds the whole state is written into the output file (status 'checkpoint') at most
every ``checkpoint_every`` seconds, always atomically; SIGTERM or SIGINT writes a checkpoint and
returns :data:`INTERRUPTED`. Running the same job again continues from the checkpoint and gives
the same iterates as an uninterrupted run. Progress goes to ``echo`` and to ``<out>.log``.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from scanfit.body import correctives as cv
from scanfit.errors import ScanfitError
from scanfit.io.artifacts import (
    TemplateBundle,
    character_datasets,
    file_hash,
    load_character,
    load_template,
    load_weights,
    read_artifact,
    write_artifact,
)
from scanfit.io.inputs import read_project
from scanfit.io.skeletons import read_poses, scan_markers
from scanfit.learning import fit
from scanfit.learning.joint_prior import joint_centre_prior
from scanfit.pipeline.long_run import INTERRUPTED, LongRun


@dataclass(frozen=True, eq=False)
class FitJob:
    """Everything a fit needs, in memory: structure, data, the start, settings and provenance."""

    bundle: TemplateBundle
    model: fit.Model
    data: fit.FitData
    start: fit.Character
    scan_ids: tuple[str, ...]
    settings: fit.FitSettings
    inputs: dict
    parameters: dict


def make_job(bundle: TemplateBundle, targets: np.ndarray, confidence: np.ndarray, scan_ids: tuple[str, ...],
             standard: int | None, poses: np.ndarray, bones: np.ndarray, weights, settings: fit.FitSettings,
             prior_joints: np.ndarray | None = None, prior_centres: np.ndarray | None = None,
             inputs: dict | None = None) -> FitJob:
    """The fit of one character: keys from its (IK) poses (chosen again from the fitted ones
    as the offsets enter, see :class:`scanfit.learning.fit.Fitter`), their zero keys and the
    dress from its standard scan.

    targets (S, V, 3) and confidence (S, V) of the matched scans; poses (S, Q), bones (B,);
    weights (V, J) sparse initial weights (zero outside the influence regions).
    """
    t = bundle.template
    model = fit.keyed_model(bundle, poses, fit.standard_poses(poses, standard))
    corr = model.correctives
    rows = np.repeat(np.arange(t.n_vertices), np.diff(model.pattern.indptr))
    w = np.asarray(weights[rows, model.pattern.indices]).ravel()
    data = fit.FitData(np.asarray(targets, float), np.asarray(confidence, float), standard,
                       np.zeros(0, np.int64) if prior_joints is None else np.asarray(prior_joints, np.int64),
                       np.zeros((0, 3)) if prior_centres is None else np.asarray(prior_centres, float))
    start = fit.Character(np.zeros_like(t.vertices), np.asarray(bones, float), np.asarray(poses, float), w,
                          np.zeros((corr.n_offsets, 3)))
    start = fit.symmetrised(model, replace(start, dress=fit.initial_dress(model, data, start.bones,
                                                                                start.poses, w)))
    parameters = {"settings": asdict(settings), "scans": list(scan_ids), "standard": standard}
    return FitJob(bundle, model, data, start, tuple(scan_ids), settings, dict(inputs or {}), parameters)


def rekeyed_model(job: FitJob, poses: np.ndarray) -> fit.Model:
    """The job's model with keys chosen from poses (S, Q), zero keys at its standard scan's."""
    return fit.keyed_model(job.bundle, poses, fit.standard_poses(poses, job.data.standard))


def write_character(job: FitJob, out: Path, state: fit.FitState, status: str,
                    correctives: cv.Correctives | None = None) -> None:
    """Write ``state`` as the character artifact ``out`` (atomically) with ``status``, its
    offsets laid out by ``correctives`` (default the job's)."""
    attributes = {"status": status}
    if state.log:
        attributes.update({"energy": state.log[-1][2], "rms_mm": state.log[-1][3]})
    write_artifact(out, "character",
                   character_datasets(correctives or job.model.correctives, state, job.scan_ids, job.model.pattern,
                                      job.bundle.influence_names),
                   template_hash=job.bundle.hash, parameters=job.parameters, inputs=job.inputs,
                   attributes=attributes)


def _resume_state(job: FitJob, out: Path) -> tuple[cv.Correctives, fit.FitState, str] | None:
    """The saved correctives, state and status of a previous run of the same job, None if
    there is none."""
    if not out.exists():
        return None
    try:
        correctives, state, scan_ids, status = load_character(out, job.bundle)
        art = read_artifact(out, "character", template_hash=job.bundle.hash)
    except ScanfitError as exc:
        raise ScanfitError(f"{out}: cannot resume from it ({exc}); rerun with --restart to start over") from None
    same = (art.parameters == json.loads(json.dumps(job.parameters, default=str))
            and art.inputs == job.inputs and scan_ids == job.scan_ids)
    if not same:
        raise ScanfitError(f"{out}: was made from other inputs or settings; rerun with --restart "
                           "to replace it")
    return correctives, state, status


def run_job(job: FitJob, out: str | Path, checkpoint_every: float = 60.0, restart: bool = False,
            echo: Callable[[str], None] = print) -> int:
    """Fit ``job`` into ``out``; returns 0 when complete, :data:`INTERRUPTED` after a signal.

    Checkpoints are written between rounds when ``checkpoint_every`` seconds have passed since
    the last one (0: after every round).
    """
    out = Path(out)
    resumed = None if restart else _resume_state(job, out)
    if resumed is not None and resumed[2] == "complete":
        echo(f"fit: {out} is complete (rerun with --restart to fit again)")
        return 0
    model, state = (fit.template_model(job.bundle, resumed[0]), resumed[1]) if resumed else (
        job.model, fit.FitState(0, 0, job.start, fit.Variances()))
    fitter = fit.Fitter(model, job.data, state, job.settings, rekey=lambda poses: rekeyed_model(job, poses))

    def save(status: str) -> None:
        write_character(job, out, fitter.state, status, fitter.model.correctives)

    with LongRun(out, echo, checkpoint_every) as run:
        run.say(f"fit: {len(job.scan_ids)} scans, {model.correctives.n_keys} keys, "
                f"{model.correctives.n_offsets} offset rows"
                + (f", resuming at stage {state.stage} iteration {state.spent}" if resumed else ""))
        while not fitter.state.done:
            keyed = fitter.model
            try:
                fitter.step(interrupt=lambda: run.stopped_by is not None)
            except fit.Interrupted:
                pass
            if fitter.model is not keyed:
                run.say(f"fit: keys chosen again from the fitted poses: {fitter.model.correctives.n_keys} keys, "
                        f"{fitter.model.correctives.n_offsets} offset rows")
            if run.stopped_by is not None:
                save("checkpoint")
                run.say(f"fit: stopped by signal {run.stopped_by}; checkpoint at stage {fitter.state.stage} "
                        f"iteration {fitter.state.spent} in {out}; rerun to continue")
                return INTERRUPTED
            stage, spent, energy, rms = fitter.state.log[-1]
            terms = ", ".join(f"{k} {v:.4g}" for k, v in fitter.terms.items() if k != "total")
            run.say(f"stage {stage} ({'+'.join(fit.SCHEDULE[stage])}) iteration {spent}: energy {energy:.6g} "
                    f"({terms}), rms {rms:.3f} mm")
            if not fitter.state.done and run.checkpoint_due():
                save("checkpoint")
        save("complete")
        v = fitter.state.var
        run.say(f"fit: complete -> {out}; sigma_v {1e3 * np.sqrt(v.v):.3f} mm, sigma_b {1e3 * np.sqrt(v.b):.3f} mm, "
                f"sigma_s {np.sqrt(v.s):.4g}, sigma_k {1e3 * np.sqrt(v.k):.3f} mm")
        return 0


# --- reading a project's artifacts --------------------------------------------------------------

def load_job(project: str | Path, subject: str, template_path: str | Path, weights_path: str | Path,
             skeletons_path: str | Path, matched_dir: str | Path, settings: fit.FitSettings,
             holdout: tuple[str, ...] = ()) -> FitJob:
    """The fit job of one subject of a project from the stage artifacts (scans in ``holdout``
    left out). The eq. 9 prior comes from the standard scan's markers through the template's
    joint-centre regressor (the one marker IK uses)."""
    proj = read_project(project)
    try:
        subj = next(s for s in proj.subjects if s.id == subject)
    except StopIteration:
        raise ScanfitError(f"{project}: no subject {subject!r}") from None
    bundle = load_template(template_path)
    weights = load_weights(weights_path, bundle)
    poses = read_poses(skeletons_path, bundle)
    entries = [e for e in subj.scans if e.id not in holdout]
    missing = [e.id for e in entries if e.id not in poses]
    if missing:
        raise ScanfitError(f"{skeletons_path}: no IK pose for {', '.join(missing)}")
    targets, confidence, inputs = [], [], {}
    for e in entries:
        path = Path(matched_dir) / f"{e.id}.h5"
        art = read_artifact(path, "matched", template_hash=bundle.hash)
        targets.append(art["vertices"])
        confidence.append(art["confidence"])
        inputs[str(path)] = file_hash(path)
    for p in (template_path, weights_path, skeletons_path):
        inputs[str(p)] = file_hash(p)
    ids = tuple(e.id for e in entries)
    standard = ids.index(subj.standard_scan) if subj.standard_scan in ids else None
    prior_joints = prior_centres = None
    if standard is not None:
        landmarks = scan_markers(entries[standard], proj.marker_names, bundle.template.markers.names)
        prior_joints, prior_centres = joint_centre_prior(bundle.markers.regressor, bundle.skeleton.cube_names,
                                                         landmarks)
    return make_job(bundle, np.stack(targets), np.stack(confidence), ids, standard,
                    np.stack([poses[i].q for i in ids]), poses[ids[0]].b, weights, settings,
                    prior_joints, prior_centres, inputs)
