"""Bench figures of ``scanfit ppca`` and of fitting the model to new subjects (paper §5, Fig. 5).

The model is learned from the artifacts the earlier sections left under ``world.folder/work/bench``
with :data:`HOLDOUT` two-pose subjects left out, starting from the many-pose subject's character
(its weights s and offsets k, §4.2.3 "initialize the rest of c̄ with the single-person
variables") when one is there: the workflow's ``characters/<id>.h5``, else the fit section's
``character_<id>.h5``; ``character`` names the one used (None: initial weights, k = 0).

- ``train_rms_mm``: RMS over the observed vertices of the training scans (paper 4.9 mm);
- ``novel_subject_rms_mm``: the held-out subjects' scans fitted through the new-subject path
  (``scanfit fit-subject``: IK, skinned matching with the model's weights, x and q), RMS over
  their matched scans' observed vertices (paper 8.1 mm); ``novel_subject_truth_rms_mm`` the same
  fit against the true correspondences, all vertices;
- ``novel_pose_rms_mm.{ours,ssd,single_person}``: training two-pose subjects posed in poses
  none of their scans has (:mod:`scanfit.world.novel`), against the true correspondences (all
  vertices) after fitting only the pose of each variant (IK start, then Levenberg-Marquardt):
  ours = the subject's k(x); ssd = k = 0; single_person = the many-pose subject's k transferred
  as it is (the subject's own v̄ and b). ``*_arm``: the arm regions only.
Reads ``truth/`` — for benchmarking only.
"""
from __future__ import annotations

import numpy as np

HOLDOUT = 2          # two-pose subjects held out of training (the last ones)
NOVEL_SUBJECTS = 3   # two-pose training subjects posed in novel poses
NOVEL_KINDS = ("bent-elbows", "raised-arms")


def _rms_mm(sq: list[np.ndarray]) -> float:
    return 1e3 * float(np.sqrt(np.concatenate([s.ravel() for s in sq]).mean())) if sq else float("nan")


def novel_pose_figures(body, structure, bundle, subject_ids, scan_markers_std, novel, many_id: str,
                       iterations: int = 10) -> dict:
    """RMS (mm) of ours / ssd / single_person in the novel poses, all vertices and arms.

    subject_ids: the subjects posed; scan_markers_std: their standard scans' markers (M, 3)
    each; novel: their :class:`scanfit.world.novel.NovelPose` lists."""
    from . import fit, ik
    from .bench_fit import arm_mask
    from .subject_fit import pattern_weights

    arm = arm_mask(bundle)
    weights = pattern_weights(structure, body.weights)
    _, _, k_many = body.character(body.subject(many_id))
    rest = bundle.template.markers.positions(bundle.template.vertices)
    sq = {name: [] for name in ("ours", "ssd", "single_person")}
    sq_arm = {name: [] for name in sq}
    for sid, std_markers, poses in zip(subject_ids, scan_markers_std, novel):
        dress, bones, k_own = body.character(body.subject(sid))
        measured = np.stack([std_markers] + [p.markers for p in poses])
        q0 = ik.fit_subject(bundle.skeleton, bundle.markers, rest, measured, 0).poses[1:]
        truth = np.stack([p.correspondence for p in poses])
        data = fit.FitData(truth, np.ones(truth.shape[:2]), None)
        for name, offsets in (("ours", k_own), ("ssd", np.zeros_like(k_own)), ("single_person", k_many)):
            char = fit.Character(dress, bones, q0, weights, offsets)
            char = fit.solve_poses(structure, data, char, fit.Variances(), iterations, trust_standard=False)
            err = ((fit.posed(structure, char) - truth) ** 2).sum(axis=-1)
            sq[name].append(err)
            sq_arm[name].append(err[:, arm])
    return {"novel_pose_rms_mm": {name: _rms_mm(v) for name, v in sq.items()}
            | {f"{name}_arm": _rms_mm(v) for name, v in sq_arm.items()}}


def ppca_section(world, iterations: int = 4) -> dict:
    """Bench section (module docstring); skipped when an earlier section's artifact is missing."""
    import time
    from pathlib import Path

    from stages.ppca import load_ppca_job, run_job

    from .inputs import read_project
    from .ppca import PPCA

    folder = Path(world.folder) / "work" / "bench"
    proj = read_project(world.project)
    needed = [folder / n for n in ("template.h5", "weights.h5", "skeletons.h5")]
    needed += [folder / "matched" / f"{e.id}.h5" for s in proj.subjects for e in s.scans]
    missing = [str(p) for p in needed if not p.is_file()]
    if missing:
        return {"skipped": f"missing inputs: {', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}"}
    held = [s for s in proj.subjects if len(s.scans) <= 2][-HOLDOUT:]
    many = max(proj.subjects, key=lambda s: len(s.scans)).id
    character = next((p for p in (folder / "characters" / f"{many}.h5", folder / f"character_{many}.h5")
                      if p.is_file()), None)
    start = time.perf_counter()
    est = PPCA(iterations=iterations)
    job = load_ppca_job(world.project, *needed[:3], folder / "matched", est, character,
                        holdout_subjects=tuple(s.id for s in held))
    run_job(job, folder / "model.h5", restart=True, echo=lambda _m: None)
    figures = model_figures(world, folder / "model.h5")
    return figures | {"train_seconds": time.perf_counter() - start - figures["evaluation_seconds"],
                      "n_components": est.n_components, "offset_components": est.offset_components,
                      "iterations": iterations, "character": None if character is None else str(character)}


def model_figures(world, model_path) -> dict:
    """Every figure but the training time of the model in ``model_path`` (trained on the world's
    subjects but the :data:`HOLDOUT` last two-pose ones)."""
    import time
    from pathlib import Path

    import h5py

    from stages.fit_subject import run as fit_new_subject
    from stages.match import scan_markers

    from .artifacts import load_model, load_template
    from .inputs import read_project
    from .landmarks import CAESAR_LANDMARKS
    from .subject_fit import fit_structure
    from .world.novel import novel_poses

    start = time.perf_counter()
    folder = Path(world.folder) / "work" / "bench"
    proj = read_project(world.project)
    bundle = load_template(folder / "template.h5")
    body = load_model(model_path, bundle.hash)
    structure = fit_structure(body, bundle)
    with h5py.File(model_path, "r") as h5:
        train_rms, status = float(h5.attrs["rms_mm"]), str(h5.attrs["status"])
    held = [s for s in proj.subjects if s.id not in body.subject_ids]

    def truth_of(scan_id):
        with h5py.File(Path(world.truth) / "scans" / f"{scan_id}.h5", "r") as h5:
            return h5["correspondence"][()]

    sq_match, sq_truth = [], []
    for s in held:
        entries = list(s.scans)
        standard = [e.id for e in entries].index(s.standard_scan)
        result, ids, matched = fit_new_subject(model_path, tuple(e.mesh for e in entries), folder / "template.h5",
                                               standard, progress=False)
        seen = matched["confidence"] > 0
        sq_match.append(((result.posed - matched["targets"]) ** 2).sum(axis=-1)[seen])
        truth = np.stack([truth_of(e.id) for e in entries])
        sq_truth.append(((result.posed - truth) ** 2).sum(axis=-1))

    trained = [s for s in proj.subjects if len(s.scans) <= 2 and s.id in body.subject_ids][:NOVEL_SUBJECTS]
    many = max(proj.subjects, key=lambda s: len(s.scans))
    index = {s.id: k for k, s in enumerate(proj.subjects)}
    std_markers = [scan_markers(s.scan(s.standard_scan), tuple(CAESAR_LANDMARKS), bundle.template.markers.names)
                   for s in trained]
    novel = [novel_poses(world.folder, index[s.id], bundle.template, NOVEL_KINDS) for s in trained]
    figures = {"train_rms_mm": train_rms, "novel_subject_rms_mm": _rms_mm(sq_match),
               "novel_subject_truth_rms_mm": _rms_mm(sq_truth)}
    figures |= novel_pose_figures(body, structure, bundle, [s.id for s in trained], std_markers, novel, many.id)
    pose = figures["novel_pose_rms_mm"]
    return figures | {"novel_pose_ours_below_ssd_pct": 100.0 * (1.0 - pose["ours"] / pose["ssd"]),
                      "model_status": status, "evaluation_seconds": time.perf_counter() - start,
                      "train_subjects": list(body.subject_ids), "heldout_subjects": [s.id for s in held],
                      "novel_pose_subjects": [s.id for s in trained], "novel_pose_kinds": list(NOVEL_KINDS),
                      "many_pose_subject": many.id}
