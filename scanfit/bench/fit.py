"""Bench figures of ``scanfit fit`` on a sample world's many-pose subject.

- ``train_rms_mm``: RMS over observed vertices of the fitted model against the matched scans;
- ``heldout_rms_mm``: on the subject's held-out scans, fitting only their poses (Gauss-Newton,
  everything else fixed);
- ``heldout_rms_mm_ssd``: the same for an SSD-alone character, fitted to the same training scans
  with the same schedule but no correctives (k = 0 throughout, ``FitSettings.correctives``
  False): the baseline the correctives must beat;
- ``heldout_rms_mm_k0``: the corrective character with its k zeroed (its dress was solved jointly
  with k, so this is not an SSD fit: it shows how much of the shape the offsets carry);
- ``*_arm``: each of the three restricted to the arm regions (the influence regions of the
  shoulder, elbow, forearm and wrist frames);
- ``heldout_per_scan``: each held-out scan's arm RMS of the three, and the corrective joint of
  its pose farthest from that joint's keys (``farthest_joint``, ``farthest_key_deg``): a pose
  far outside the training poses (beyond the RBF width, 23-34 degrees) gets no correction there;
- ``truth_rms_mm``: the model's posed vertices against the true correspondences of the
  training scans (all vertices, holes included) — reads ``truth/``, for benchmarking only.
"""
from __future__ import annotations

import resource
import time
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np

from scanfit.body import correctives as cv
from scanfit.io.artifacts import load_character
from scanfit.io.inputs import Subject, read_project
from scanfit.io.skeletons import read_poses
from scanfit.learning import fit
from scanfit.pipeline.fit import load_job, run_job

ARM_PREFIXES = ("shoulder", "elbow", "forearm", "wrist")


def arm_mask(bundle) -> np.ndarray:
    """(V,) bool: vertices in the influence region of an arm frame."""
    cols = [k for k, n in enumerate(bundle.influence_names) if n.startswith(ARM_PREFIXES)]
    return bundle.influence[:, cols].any(axis=1)


def _rms_mm(diff: np.ndarray, seen: np.ndarray) -> float:
    return 1e3 * float(np.sqrt((diff[seen] ** 2).sum(axis=-1).mean())) if seen.any() else float("nan")


def heldout_figures(model: fit.Model, chars: dict[str, fit.Character], targets: np.ndarray,
                    confidence: np.ndarray, poses: np.ndarray, arm: np.ndarray,
                    scan_ids: tuple[str, ...] | None = None, iterations: int = 10) -> dict:
    """Held-out RMS (mm) of each character of ``chars`` (key suffix -> character), fitting only
    the poses of the held-out scans, over observed and over arm vertices; given ``scan_ids``
    (H,), also ``heldout_per_scan``: each scan's arm RMS per character and how far its fitted
    pose (the first character's) is from the correctives' keys (the farthest corrective joint
    and its angle to its nearest key, degrees).

    targets (H, V, 3), confidence (H, V), poses (H, Q) starting poses; arm (V,) bool.
    """
    data = fit.FitData(targets, confidence, None)
    seen = data.data_weights(False) > 0
    out, per_scan, fitted = {}, {}, []
    for suffix, char in chars.items():
        held = replace(char, poses=np.asarray(poses, float))
        held = fit.solve_poses(model, data, held, fit.Variances(), iterations, trust_standard=False)
        fitted.append(held.poses)
        diff = fit.posed(model, held) - np.nan_to_num(targets)
        out[f"heldout_rms_mm{suffix}"] = _rms_mm(diff, seen)
        out[f"heldout_rms_mm{suffix}_arm"] = _rms_mm(diff, seen & arm[None])
        for h, scan_id in enumerate(scan_ids or ()):
            per_scan.setdefault(scan_id, {})[f"rms_mm{suffix}_arm"] = _rms_mm(diff[h], seen[h] & arm)
    if scan_ids:
        corr = model.correctives
        angles = np.degrees(cv.nearest_key_angles(corr, model.skeleton, fitted[0]))
        for h, scan_id in enumerate(scan_ids):
            d = int(np.argmax(angles[h]))
            per_scan[scan_id] |= {"farthest_joint": corr.joints[d], "farthest_key_deg": float(angles[h, d])}
        out["heldout_per_scan"] = per_scan
    return out


def train_figures(model: fit.Model, data: fit.FitData, char: fit.Character,
                  truth: np.ndarray | None = None) -> dict[str, float]:
    """train_rms_mm over observed vertices; truth_rms_mm against truth (S, V, 3) if given."""
    posed = fit.posed(model, char)
    seen = data.data_weights(False) > 0
    out = {"train_rms_mm": _rms_mm(posed - np.nan_to_num(data.targets), seen)}
    if truth is not None:
        out["truth_rms_mm"] = _rms_mm(posed - truth, np.ones(truth.shape[:2], bool))
    return out


HELDOUT = ("pose05-bent-elbows", "pose09-any")  # pose names of the many-pose subject kept out


def _section_inputs(world, subject: str | None, folder: Path) -> tuple[Subject, tuple[str, ...], list[Path], str]:
    """The subject to fit (the first many-pose one, or ``subject``), its held-out scan ids, the
    template, weights and skeletons paths, and what is missing of them and of its matches
    ('' when nothing is)."""
    needed = [folder / n for n in ("template.h5", "weights.h5", "skeletons.h5")]
    subjects = read_project(world.project).subjects
    chosen = (max(subjects, key=lambda s: len(s.scans)) if subject is None
              else next(s for s in subjects if s.id == subject))
    heldout = tuple(e.id for e in chosen.scans if e.id.endswith(HELDOUT))
    missing = [str(p) for p in needed + [folder / "matched" / f"{e.id}.h5" for e in chosen.scans]
               if not p.is_file()]
    missing_text = f"{', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}" if missing else ""
    return chosen, heldout, needed, missing_text


def _truth_correspondences(world, scan_ids: tuple[str, ...]) -> np.ndarray:
    """(S, V, 3) the true template correspondences of the scans (``truth/``)."""
    truth = []
    for scan_id in scan_ids:
        with h5py.File(Path(world.truth) / "scans" / f"{scan_id}.h5", "r") as h5:
            truth.append(h5["correspondence"][()])
    return np.stack(truth)


def fit_section(world, iterations: tuple[int, ...] = (10, 20, 80, 100), subject: str | None = None,
                folder: Path | None = None) -> dict:
    """Bench section: fit the world's first many-pose subject (or ``subject``) from the
    artifacts the earlier sections left under ``world.folder/work/bench`` (or ``folder``: template,
    weights, skeletons, matched/), holding out the scans named in :data:`HELDOUT`; skipped when an
    input is missing. The schedule's iterations are tuned on another many-pose subject than the
    reported one (docs/benchmarks.md)."""
    folder = world.bench if folder is None else Path(folder)
    subject, heldout, needed, missing = _section_inputs(world, subject, folder)
    if missing:
        return {"skipped": f"missing inputs: {missing}"}
    chars, models, seconds = {}, {}, {}
    for suffix, correctives in (("", True), ("_ssd", False)):
        start = time.perf_counter()
        settings = fit.FitSettings(iterations=iterations, correctives=correctives)
        args = (world.project, subject.id, needed[0], needed[1], needed[2], folder / "matched", settings)
        job = load_job(*args, holdout=heldout)
        out = folder / f"character_{subject.id}{suffix}.h5"
        run_job(job, out, restart=True, echo=lambda _m: None)
        seconds[suffix] = time.perf_counter() - start
        corr, chars[suffix], _, _ = load_character(out, job.bundle)
        models[suffix] = fit.template_model(job.bundle, corr)
    state, model = chars[""], models[""]
    figures = train_figures(model, job.data, state.char, _truth_correspondences(world, job.scan_ids))
    held = load_job(*args, holdout=tuple(i for i in job.scan_ids))
    poses = read_poses(needed[2], job.bundle)
    # The SSD-alone character's offsets are zero throughout: on the corrective character's keys
    # (chosen from its own fitted poses) they are zero too.
    no_offsets = np.zeros_like(state.char.offsets)
    candidates = {"": state.char, "_ssd": replace(chars["_ssd"].char, offsets=no_offsets),
                  "_k0": replace(state.char, offsets=no_offsets)}
    figures |= heldout_figures(model, candidates, held.data.targets, held.data.confidence,
                               np.stack([poses[i].q for i in held.scan_ids]), arm_mask(job.bundle), held.scan_ids)
    figures["train_rms_mm_ssd"] = train_figures(models["_ssd"], job.data, chars["_ssd"].char)["train_rms_mm"]
    v = state.var
    figures |= {"seconds": seconds[""], "seconds_ssd": seconds["_ssd"], "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                "variances": {"sigma_v_mm": 1e3 * float(np.sqrt(v.v)), "sigma_b_mm": 1e3 * float(np.sqrt(v.b)),
                              "sigma_s": float(np.sqrt(v.s)), "sigma_k_mm": 1e3 * float(np.sqrt(v.k))},
                "subject": subject.id, "n_train": len(job.scan_ids), "n_heldout": len(held.scan_ids)}
    return figures
