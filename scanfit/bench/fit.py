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
  training scans (all vertices, holes included) — reads ``truth/``, for benchmarking only;
- ``heldout_cv``: cross-validation over the held-out poses of every many-pose subject
  (:func:`heldout_cv`): each of its scans but the standard one is held out in exactly one fold
  (:data:`CV_FOLDS`: leave-one-pose-out), and each fold fits a corrective character and an SSD-alone one by
  their own fits on the same training scans; ``surface_rms_mm`` / ``surface_rms_mm_ssd`` (and
  ``*_arm``) are the held-out scans' distances to their true posed surfaces, as
  ``{"mean", "std", "n"}`` over the held-out scans; ``train_surface_rms_mm`` (``_ssd``) the
  same of each fold's characters on their own training scans, so the gap between the two is
  what the fit does not carry over to new poses; ``regions``: where both errors lie, per
  dominant skinning frame of the initial weights (:func:`region_summary`);
- ``standard_pose_corrective_rms_mm`` (``_max_mm``): how far the correctives move the
  character in its standard scan's fitted pose (posed with and without k, all vertices): the
  shape the offsets carry where the dress shape alone should be the person (§4.1.3-4.1.4);
- ``settings``: the fit schedule the section ran, the stage's default (``settings_equal_run``).
"""
from __future__ import annotations

import resource
import time
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np

from scanfit.bench import surfaces
from scanfit.body import correctives as cv
from scanfit.errors import ScanfitError
from scanfit.io.artifacts import load_character
from scanfit.io.inputs import Subject, read_project
from scanfit.io.skeletons import read_poses
from scanfit.learning import fit
from scanfit.pipeline.fit import load_job, run_job
from scanfit.workers import single_thread_pool
from scanfit.world.novel import body_triangles

ARM_PREFIXES = ("shoulder", "elbow", "forearm", "wrist")


def arm_mask(bundle) -> np.ndarray:
    """(V,) bool: vertices in the influence region of an arm frame."""
    cols = [k for k, n in enumerate(bundle.influence_names) if n.startswith(ARM_PREFIXES)]
    return bundle.influence[:, cols].any(axis=1)


def _rms_mm(diff: np.ndarray, seen: np.ndarray) -> float:
    return 1e3 * float(np.sqrt((diff[seen] ** 2).sum(axis=-1).mean())) if seen.any() else float("nan")


def held_out_posed(model: fit.Model, data: fit.FitData, char: fit.Character, start_poses: np.ndarray,
                   iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """A character on held-out scans: only their poses fitted (``iterations`` LM steps from
    ``start_poses`` (H, Q), the standard scan not trusted), the rest of the character fixed.
    Returns the fitted poses (H, Q) and the posed vertices (H, V, 3), metres."""
    held = replace(char, poses=np.asarray(start_poses, float))
    held = fit.solve_poses(model, data, held, fit.Variances(), iterations, trust_standard=False)
    return held.poses, fit.posed(model, held)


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
        held_poses, posed = held_out_posed(model, data, char, poses, iterations)
        fitted.append(held_poses)
        diff = posed - np.nan_to_num(targets)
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


def standard_pose_corrective_mm(model: fit.Model, chars: list[fit.Character], standards: list[int]
                                ) -> dict[str, float]:
    """RMS and max (mm) over all vertices of the correctives' move (posed with minus without the
    offsets) in each character's standard scan pose (``standards``: its row in char.poses)."""
    moves = []
    for char, std in zip(chars, standards, strict=True):
        one = replace(char, poses=char.poses[std:std + 1])
        moves.append(np.linalg.norm(fit.posed(model, one)[0] - fit.posed(model, one, use_offsets=False)[0], axis=1))
    moves = 1e3 * np.concatenate(moves)
    return {"standard_pose_corrective_rms_mm": float(np.sqrt((moves ** 2).mean())),
            "standard_pose_corrective_max_mm": float(moves.max())}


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


def _truth_array(world, scan_id: str, name: str) -> np.ndarray:
    """One array of a scan's truth (``truth/scans/<scan>.h5``): ``correspondence`` (V, 3), the
    true template correspondences, or ``hm08_body`` (B, 3), the true posed body (metres)."""
    with h5py.File(Path(world.truth) / "scans" / f"{scan_id}.h5", "r") as h5:
        return h5[name][()].astype(np.float64)


def _truth_correspondences(world, scan_ids: tuple[str, ...]) -> np.ndarray:
    """(S, V, 3) the true template correspondences of the scans (``truth/``)."""
    return np.stack([_truth_array(world, i, "correspondence") for i in scan_ids])


# The bench fits with the stage's schedule (``scanfit fit --iterations``' default, the same as
# FitSettings'), so its figures are those of a user's `scanfit run`.
FIT_ITERATIONS = fit.FitSettings().iterations
# Folds of held-out poses per many-pose subject; None: leave-one-pose-out. Each fold then trains
# on all of the subject's scans but one, so the CV scores the fit with the poses a user's fit
# would have (3 folds of 3 scored it with two poses fewer, and the fewer the poses, the farther a
# held-out pose lies from the keys).
CV_FOLDS: int | None = None
CV_WORKERS = 2
SSD_BASELINE = ("own fit without correctives (FitSettings.correctives False, k = 0 throughout) on the same "
                "training scans, IK poses and schedule; scored on the same held-out scans and vertices, "
                "its poses fitted from the same IK start")


def _fit_pair(world, subject: str, needed: list[Path], folder: Path, holdout: tuple[str, ...],
              name: str, iterations: tuple[int, ...]) -> tuple[dict, dict, dict, object]:
    """Fit ``subject`` twice on the same scans (those not in ``holdout``), schedule and inputs:
    with correctives (suffix '') and without (suffix '_ssd', ``FitSettings.correctives`` False:
    the SSD-alone character by its own fit), written to ``folder/<name><suffix>.h5``. Returns
    (suffix -> fit state, suffix -> model, suffix -> (wall, CPU) seconds, the corrective fit's job)."""
    states, models, seconds, jobs = {}, {}, {}, {}
    for suffix, correctives in (("", True), ("_ssd", False)):
        start, cpu = time.perf_counter(), time.process_time()
        settings = fit.FitSettings(iterations=iterations, correctives=correctives)
        job = load_job(world.project, subject, *needed, folder / "matched", settings, holdout=holdout)
        out = folder / f"{name}{suffix}.h5"
        run_job(job, out, restart=True, echo=lambda _m: None)
        seconds[suffix] = (time.perf_counter() - start, time.process_time() - cpu)
        corr, states[suffix], _, _ = load_character(out, job.bundle)
        models[suffix], jobs[suffix] = fit.template_model(job.bundle, corr), job
    return states, models, seconds, jobs[""]


def fit_section(world, iterations: tuple[int, ...] = FIT_ITERATIONS, subject: str | None = None,
                folder: Path | None = None, cv_folds: int | None = CV_FOLDS) -> dict:
    """Bench section: fit the world's first many-pose subject (or ``subject``) from the
    artifacts the earlier sections left under ``world.folder/work/bench`` (or ``folder``: template,
    weights, skeletons, matched/), holding out the scans named in :data:`HELDOUT`, then
    ``cv_folds`` folds of held-out poses of every many-pose subject (:func:`heldout_cv`; None:
    leave-one-pose-out, 0: no CV);
    skipped when an input is missing."""
    folder = world.bench if folder is None else Path(folder)
    subject, heldout, needed, missing = _section_inputs(world, subject, folder)
    if missing:
        return {"skipped": f"missing inputs: {missing}"}
    chars, models, seconds, job = _fit_pair(world, subject.id, needed, folder, heldout,
                                            f"character_{subject.id}", iterations)
    state, model = chars[""], models[""]
    figures = train_figures(model, job.data, state.char, _truth_correspondences(world, job.scan_ids))
    held = load_job(world.project, subject.id, *needed, folder / "matched", job.settings,
                    holdout=tuple(i for i in job.scan_ids))
    poses = read_poses(needed[2], job.bundle)
    # The SSD-alone character's offsets are zero throughout: on the corrective character's keys
    # (chosen from its own fitted poses) they are zero too.
    no_offsets = np.zeros_like(state.char.offsets)
    candidates = {"": state.char, "_ssd": replace(chars["_ssd"].char, offsets=no_offsets),
                  "_k0": replace(state.char, offsets=no_offsets)}
    figures |= heldout_figures(model, candidates, held.data.targets, held.data.confidence,
                               np.stack([poses[i].q for i in held.scan_ids]), arm_mask(job.bundle), held.scan_ids)
    figures["train_rms_mm_ssd"] = train_figures(models["_ssd"], job.data, chars["_ssd"].char)["train_rms_mm"]
    figures |= standard_pose_corrective_mm(model, [state.char], [job.data.standard])
    v = state.var
    figures |= {"seconds": seconds[""][0], "seconds_ssd": seconds["_ssd"][0],
                "cpu_seconds": seconds[""][1], "cpu_seconds_ssd": seconds["_ssd"][1],
                "variances": {"sigma_v_mm": 1e3 * float(np.sqrt(v.v)), "sigma_b_mm": 1e3 * float(np.sqrt(v.b)),
                              "sigma_s": float(np.sqrt(v.s)), "sigma_k_mm": 1e3 * float(np.sqrt(v.k))},
                "subject": subject.id, "n_train": len(job.scan_ids), "n_heldout": len(held.scan_ids),
                "settings": {"iterations": list(iterations), "keys_from_fitted_poses": job.settings.keys_from_fitted_poses,
                             "settings_equal_run": tuple(iterations) == FIT_ITERATIONS},
                "ssd_baseline": SSD_BASELINE}
    if cv_folds is None or cv_folds > 0:
        figures["heldout_cv"] = heldout_cv(world, needed, folder, cv_folds, iterations)
    figures["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return figures


def pose_folds(scan_ids: tuple[str, ...], standard: str, n_folds: int | None) -> list[tuple[str, ...]]:
    """Every scan of ``scan_ids`` but ``standard`` dealt in turn (scan order) into ``n_folds``
    folds (None, or more folds than varied scans: one scan a fold, leave-one-pose-out), so
    each varied pose is held out exactly once and the standard scan never (the fit needs it)."""
    varied = [s for s in scan_ids if s != standard]
    if (n_folds is not None and n_folds < 1) or not varied:
        raise ScanfitError(f"pose folds: want n_folds >= 1 and a varied scan, got {n_folds} folds of {len(varied)} scans")
    k = len(varied) if n_folds is None else min(n_folds, len(varied))
    return [tuple(varied[f::k]) for f in range(k)]


def spread(values) -> dict:
    """``{"mean", "std", "n"}`` of per-scan figures: their mean, their sample standard deviation
    (ddof 1; NaN below two values) and their count; NaN values (no vertex seen) left out."""
    x = np.asarray([v for v in values if np.isfinite(v)], float)
    return {"mean": float(x.mean()) if len(x) else float("nan"),
            "std": float(x.std(ddof=1)) if len(x) > 1 else float("nan"), "n": int(len(x))}


def surface_distances_sq(posed: np.ndarray, bodies: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(H, V) squared distances (m^2) of posed template vertices (H, V, 3) to the true posed
    bodies' surfaces (H, B, 3 vertices on ``triangles`` (T, 3)): every vertex, holes included."""
    return np.stack([surfaces.distances_to_surface(x, b, triangles) ** 2 for b, x in zip(bodies, posed)])


def dominant_regions(model: fit.Model, weights: np.ndarray, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Each skinning frame's region: name -> (V,) bool, the vertices whose largest weight of
    ``weights`` (the model's non-zeros, e.g. the initial weights) is that frame's; frames no
    vertex is dominated by are left out. The regions partition the vertices."""
    dominant = np.asarray(fit.weight_matrix(model, weights).argmax(axis=1)).ravel()
    return {names[j]: dominant == j for j in np.unique(dominant)}


def _fold_scores(pairs: dict, held, start_poses: np.ndarray, bodies: np.ndarray, triangles: np.ndarray,
                 arm: np.ndarray, iterations: int = 10, regions: dict[str, np.ndarray] | None = None
                 ) -> dict[str, dict]:
    """Per held-out scan of ``held`` (a fit job of the fold's scans), for each suffix of
    ``pairs`` (suffix -> (model, character)): only the poses fitted from ``start_poses`` (H, Q)
    to the matched scans, then the RMS (mm) to the true surface ``bodies`` (H, B, 3), all and
    arm vertices, and against the matched scan over its observed vertices; given ``regions``
    (:func:`dominant_regions`), also ``region_sq_mm2<suffix>``, each region's sum of squared
    surface distances (mm^2), and ``region_vertices``, its vertex count."""
    data = held.data
    seen = data.data_weights(False) > 0
    rows = {scan_id: {} for scan_id in held.scan_ids}
    for suffix, (model, char) in pairs.items():
        posed = held_out_posed(model, data, char, start_poses, iterations)[1]
        surface = surface_distances_sq(posed, bodies, triangles)
        diff = posed - np.nan_to_num(data.targets)
        for h, scan_id in enumerate(held.scan_ids):
            rows[scan_id] |= {f"surface_rms_mm{suffix}": 1e3 * float(np.sqrt(surface[h].mean())),
                              f"surface_rms_mm{suffix}_arm": 1e3 * float(np.sqrt(surface[h, arm].mean())),
                              f"rms_mm{suffix}": _rms_mm(diff[h], seen[h])}
            if regions:
                rows[scan_id] |= {f"region_sq_mm2{suffix}": {n: 1e6 * float(surface[h, m].sum()) for n, m in regions.items()},
                                  "region_vertices": {n: int(m.sum()) for n, m in regions.items()}}
    return rows


def train_scores(pairs: dict, bodies: np.ndarray, triangles: np.ndarray, scan_ids: tuple[str, ...],
                 regions: dict[str, np.ndarray] | None = None) -> dict[str, dict]:
    """Per training scan of ``scan_ids`` (S,), for each suffix of ``pairs`` (suffix -> (model,
    character fitted to those scans)): the RMS distance (mm) of the character in its own fitted
    pose to the scan's true posed surface ``bodies`` (S, B, 3), every vertex
    (``train_surface_rms_mm<suffix>``), and with ``regions`` each region's sum of squared
    distances (``train_region_sq_mm2<suffix>``, mm^2) and vertex count (``region_vertices``):
    how well the fit follows the poses it saw, beside how well it predicts the held-out ones."""
    rows = {scan_id: {} for scan_id in scan_ids}
    for suffix, (model, char) in pairs.items():
        surface = surface_distances_sq(fit.posed(model, char), bodies, triangles)
        for s, scan_id in enumerate(scan_ids):
            rows[scan_id][f"train_surface_rms_mm{suffix}"] = 1e3 * float(np.sqrt(surface[s].mean()))
            if regions:
                rows[scan_id] |= {f"train_region_sq_mm2{suffix}": {n: 1e6 * float(surface[s, m].sum())
                                                                   for n, m in regions.items()},
                                  "region_vertices": {n: int(m.sum()) for n, m in regions.items()}}
    return rows


def _pooled_rms(rows: list[dict], key: str, name: str) -> float:
    """RMS (mm) of region ``name`` over ``rows`` from their ``key`` sums and vertex counts."""
    return float(np.sqrt(sum(r[key][name] for r in rows) / sum(r["region_vertices"][name] for r in rows)))


def region_summary(per_scan: dict[str, dict], train: dict[str, dict] | None = None) -> dict[str, dict[str, float]]:
    """Where the held-out surface error lies: per region of the rows' ``region_sq_mm2`` (all
    scans pooled), the RMS (mm) of the corrective and SSD-alone characters and the region's
    share (%) of each one's squared error over all vertices and scans; given ``train``
    (:func:`train_scores` rows with regions), also each region's ``train_surface_rms_mm``
    (``_ssd``) over the training scans."""
    rows = [r for r in per_scan.values() if "region_vertices" in r]
    trained = [r for r in (train or {}).values() if "region_vertices" in r]
    out = {}
    for suffix in ("", "_ssd"):
        sums = {n: sum(r[f"region_sq_mm2{suffix}"][n] for r in rows) for n in rows[0]["region_vertices"]}
        total = sum(sums.values())
        for name, value in sums.items():
            out.setdefault(name, {})[f"surface_rms_mm{suffix}"] = _pooled_rms(rows, f"region_sq_mm2{suffix}", name)
            out[name][f"share_pct{suffix}"] = 100.0 * value / total if total > 0 else float("nan")
            if trained:
                out[name][f"train_surface_rms_mm{suffix}"] = _pooled_rms(trained, f"train_region_sq_mm2{suffix}", name)
    return out


CV_FIGURES = ("surface_rms_mm", "surface_rms_mm_ssd", "surface_rms_mm_arm", "surface_rms_mm_ssd_arm",
              "rms_mm", "rms_mm_ssd")


def cv_summary(per_scan: dict[str, dict[str, float]], train: dict[str, dict] | None = None) -> dict:
    """The CV figures over the held-out scans: :func:`spread` of each of :data:`CV_FIGURES`,
    and ``arm_gain_pct``, the spread of each scan's ``100 (surface_rms_mm_arm /
    surface_rms_mm_ssd_arm - 1)`` (paired: negative where the correctives help); ``regions``
    (:func:`region_summary`) when the rows hold the regions' errors. Given ``train`` (each
    fold's :func:`train_scores` rows, keyed by fold and scan), also ``train_surface_rms_mm``
    (``_ssd``): their spread over every fold's training scans."""
    rows = list(per_scan.values())
    out = {key: spread([r[key] for r in rows]) for key in CV_FIGURES}
    out["arm_gain_pct"] = spread([100.0 * (r["surface_rms_mm_arm"] / r["surface_rms_mm_ssd_arm"] - 1.0) for r in rows])
    for suffix in ("", "_ssd") if train else ():
        out[f"train_surface_rms_mm{suffix}"] = spread([r[f"train_surface_rms_mm{suffix}"] for r in train.values()])
    if any("region_vertices" in r for r in rows):
        out["regions"] = region_summary(per_scan, train)
    return out


def _cv_fold(world, subject: str, k: int, fold: tuple[str, ...], needed: list[Path], folder: Path,
             iterations: tuple[int, ...]) -> tuple[dict, dict, float, float]:
    """One fold of :func:`heldout_cv`: the corrective and the SSD-alone characters of ``subject``
    fitted without the scans of ``fold`` (:func:`_fit_pair`), scored on them (:func:`_fold_scores`)
    and on their own training scans (:func:`train_scores`) against the true posed bodies.
    Returns (held-out scan id -> figures, '<subject>:<fold>:<training scan id>' -> figures,
    wall seconds, CPU seconds)."""
    start, cpu = time.perf_counter(), time.process_time()
    states, models, _, job = _fit_pair(world, subject, needed, folder, fold, f"cv/character_{subject}_fold{k}",
                                       iterations)
    held = load_job(world.project, subject, *needed, folder / "matched", job.settings, holdout=job.scan_ids)
    bodies = np.stack([_truth_array(world, i, "hm08_body") for i in held.scan_ids])
    poses = read_poses(needed[2], job.bundle)
    pairs = {suffix: (models[suffix], states[suffix].char) for suffix in ("", "_ssd")}
    regions = dominant_regions(job.model, job.start.weights, job.bundle.influence_names)
    rows = _fold_scores(pairs, held, np.stack([poses[i].q for i in held.scan_ids]), bodies, body_triangles(),
                        arm_mask(job.bundle), regions=regions)
    rows = {i: r | {"subject": subject, "fold": k} for i, r in rows.items()}
    trained = train_scores(pairs, np.stack([_truth_array(world, i, "hm08_body") for i in job.scan_ids]),
                           body_triangles(), job.scan_ids, regions)
    trained = {f"{subject}:{k}:{i}": r for i, r in trained.items()}
    return rows, trained, time.perf_counter() - start, time.process_time() - cpu


def heldout_cv(world, needed: list[Path], folder: Path, n_folds: int | None, iterations: tuple[int, ...],
               workers: int = CV_WORKERS) -> dict:
    """Cross-validated held-out poses of every many-pose subject (more than two scans): each fold
    of :func:`pose_folds` fitted and scored by :func:`_cv_fold` (``workers`` folds at a time, each
    in its own process with one BLAS thread; 1: in this process); :func:`cv_summary` of them all,
    with ``per_scan`` rows (each with its ``subject`` and ``fold``), ``folds``, ``seconds`` (wall)
    and ``cpu_seconds`` (the folds' CPU added up: the budget's measure on a shared machine)."""
    many = [s for s in read_project(world.project).subjects if len(s.scans) > 2]
    (folder / "cv").mkdir(parents=True, exist_ok=True)
    folds = {s.id: pose_folds(tuple(e.id for e in s.scans), s.standard_scan, n_folds) for s in many}
    tasks = [(world, sid, k, fold, needed, folder, iterations) for sid, fs in folds.items() for k, fold in enumerate(fs)]
    start = time.perf_counter()
    if workers > 1 and len(tasks) > 1:
        # The folds are independent fits: on a 2-core machine two at a time halve the CV's wall time.
        with single_thread_pool(workers) as pool:
            results = list(pool.map(_cv_fold, *zip(*tasks)))
    else:
        results = [_cv_fold(*t) for t in tasks]
    per_scan = {i: r for rows, _, _, _ in results for i, r in rows.items()}
    summary = cv_summary(per_scan, {i: r for _, trained, _, _ in results for i, r in trained.items()})
    # The regions' per-scan sums are only the summary's inputs (a region table per scan would swamp the report).
    per_scan = {i: {k: v for k, v in r.items() if not k.startswith("region_")} for i, r in per_scan.items()}
    return summary | {"per_scan": per_scan, "folds": {s: [list(f) for f in fs] for s, fs in folds.items()},
                                   "n_folds": {s: len(fs) for s, fs in folds.items()}, "workers": workers,
                                   "seconds": time.perf_counter() - start,
                                   "cpu_seconds": sum(r[3] for r in results)}
