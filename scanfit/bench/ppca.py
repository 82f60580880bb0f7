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
  fit against the true correspondences, all vertices; ``novel_subject_variants_rms_mm`` and
  ``novel_subject_surface_rms_mm`` (``.ours``, ``.mean_k``, ``.ssd``) the same subjects fitted
  on the same matches by the model, by the model with every subject's offsets k̄ and by the
  model without offsets, each with its own x and q (:func:`offset_variant_model`), against
  the matched scans and the true posed surface;
- ``novel_pose_rms_mm.{ours,ssd,mean_k,single_person}`` (Fig. 5): :data:`NOVEL_SUBJECTS` two-pose
  training subjects put in poses none of their scans has, against the truth, after fitting
  only the pose of each variant (IK start, then Levenberg-Marquardt to the true
  correspondences): ours = the subject's k(x); ssd = k = 0; mean_k = the model's mean offsets
  k̄ (the part of c̄ for k: identity-independent correctives, the same for every subject);
  single_person = the many-pose
  subject's k transferred as it is (the subject's own v̄ and b); single_character = the same
  with the k of the many-pose subject's own character fit (§4.1, the ``character`` the model
  started from) instead of the model's k(x) for it (left out, with the reason in
  ``single_character_skipped``, when that character's key layout is not the model's);
  best_offsets = the offsets solved against the very truth scored, the subject's dress,
  bones and weights kept (:func:`_best_offsets`): in-sample, what no correctives of this model
  can beat in these poses; ``novel_pose_best_offsets_ratio`` (best_offsets / mean_k of the
  surface figure) is thus a floor under ours / mean_k, far below it when the offsets can
  express the truth and only predicting them for a new subject and pose is what fails (they
  also absorb the dress shape's error there, so it is a loose floor).
  ``*_arm``: the arm regions.
  The poses are those the many-pose subject was scanned in (:func:`novel_pose_scans`: the
  truth's per-bone rotations, :func:`scanfit.world.novel.transferred_poses`) but its standard
  one and the two-pose subjects' own kinds (standing, seated). Why: the paper's Fig. 5 poses
  were "drawn from a motion capture sequence" that the 69-pose subject covers, so the model
  is asked for poses within the range it learned, never a posed subject's own; poses drawn
  afresh from :func:`scanfit.world.poses.random_pose` would put the shoulder 27-77° from every
  corrective key (RBF width 34°), where k ≈ 0 and ours = ssd by construction.
  Beside the all-vertex figure, which keeps the matching stage's tangential error
  (~10 mm in the subject's own standing scan, ``standing_rms_mm``), two figures meant to be
  free of it (identity-independent):
  ``novel_pose_surface_rms_mm`` the distance of the posed model's vertices to the true posed
  surface (``standing_surface_rms_mm`` the same in the standing scan), and
  ``novel_pose_change_rms_mm`` the error of the change from the standing pose (each vertex's
  standing residual carried into the pose by the model's skinning, then subtracted).
  ``truth_pose_dependent_rms_mm``: the size of the truth's pose-dependent targets in these
  poses (the most any corrective can add to enveloping, DQS's volume keeping aside), and its
  ``identity`` (``identity_arm``) part: how far those targets' effect is from the many-pose
  subject's own in the same poses, the most a model of their identity dependence can gain
  over single_person.
- ``standard_pose_corrective_rms_mm`` (``_max_mm``): how far each training subject's k(x) moves
  it in its standard scan's fitted pose, all vertices (:func:`scanfit.bench.fit.standard_pose_corrective_mm`),
  its RBFs recentred at its stored dress pose as everywhere it is posed (the novel poses too).
Reads ``truth/`` — for benchmarking only.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import h5py
import numpy as np

from scanfit.bench.fit import arm_mask, standard_pose_corrective_mm
from scanfit.body import correctives as cv
from scanfit.body.landmarks import CAESAR_LANDMARKS
from scanfit.body.skeleton import forward_kinematics
from scanfit.geometry import mesh
from scanfit.io.artifacts import load_character, load_model, load_template
from scanfit.io.inputs import read_project
from scanfit.io.skeletons import scan_markers
from scanfit.learning import fit, ik
from scanfit.learning.offsets import solve_offsets
from scanfit.learning.ppca import PPCA
from scanfit.learning.subject_fit import fit_identity, fit_structure, pattern_weights
from scanfit.pipeline.fit_subject import matched_subject
from scanfit.pipeline.ppca import load_ppca_job, run_job
from scanfit.world.novel import body_triangles, transferred_poses

HOLDOUT = 2          # two-pose subjects held out of training (the last ones)
NOVEL_SUBJECTS = 3   # two-pose training subjects posed in novel poses
# The two-pose subjects' own kinds of pose, left out of the poses borrowed from the many-pose subject.
OWN_KINDS = ("standing", "seated")


def heldout_subjects(proj) -> list:
    """The :data:`HOLDOUT` last two-pose subjects of a project (:class:`scanfit.io.inputs.Project`),
    left out of the model to score it on new people."""
    return [s for s in proj.subjects if len(s.scans) <= 2][-HOLDOUT:]


def novel_pose_scans(many) -> tuple[str, ...]:
    """The many-pose subject's (an :class:`scanfit.io.inputs.Subject`) scans whose true poses are
    the novel poses: all but its standard scan and those named for the two-pose subjects' own
    kinds (:data:`OWN_KINDS`)."""
    return tuple(e.id for e in many.scans if e.id != many.standard_scan and not any(k in e.id for k in OWN_KINDS))


def _rms_mm(sq: list[np.ndarray]) -> float:
    return 1e3 * float(np.sqrt(np.concatenate([s.ravel() for s in sq]).mean())) if sq else float("nan")


@dataclass(frozen=True)
class PosedSubject:
    """A two-pose training subject to pose anew: its id, its standard scan's measured markers
    (M, 3), true correspondences (V, 3) and true posed HM08 body (13380, 3), metres (world
    frame), and its novel poses (:class:`scanfit.world.novel.NovelPose`, rig frame)."""

    id: str
    standard_markers: np.ndarray
    standard_truth: np.ndarray
    standard_body: np.ndarray
    novel: list


def _linear_parts(structure, bones: np.ndarray, weights: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(P, V, 3, 3) linear part of each vertex's blended skinning transform sum_j s_ij M_j M̄_j^-1
    at poses (P, Q): how a small dress-space displacement of the vertex moves when posed."""
    skel = structure.skeleton
    frames = forward_kinematics(skel, poses, bones)
    dress = forward_kinematics(skel, skel.zero_pose()[None], bones)[0]
    rot = (frames[..., :3, :3] @ np.swapaxes(dress[:, :3, :3], -1, -2)).reshape(len(poses), -1, 9)
    w = fit.weight_matrix(structure, weights)
    return np.stack([np.asarray(w @ r).reshape(-1, 3, 3) for r in rot])


def pose_dependent_difference(novel: list, reference: list) -> list[np.ndarray]:
    """Squared distances (V,) per pose between the truth's pose-dependent deformations
    (``correspondence - enveloped``) of two subjects in the same poses (NovelPose lists)."""
    return [(((p.correspondence - p.enveloped) - (r.correspondence - r.enveloped)) ** 2).sum(axis=-1)
            for p, r in zip(novel, reference, strict=True)]


def offset_variants(body, subject_id: str, many_id: str, character_offsets: np.ndarray | None = None
                    ) -> dict[str, np.ndarray]:
    """Variant name -> the corrective offsets (N, 3), metres, the subject ``subject_id`` of the
    model ``body`` is posed with in the novel poses (module docstring): ``ours`` its own k(x),
    ``ssd`` zero, ``mean_k`` the model's k̄ (the offsets part of c̄, the same for everyone),
    ``single_person`` the many-pose subject ``many_id``'s k(x), and, given its character's
    ``character_offsets`` (N, 3), ``single_character``."""
    k_own = body.character(body.subject(subject_id))[2]
    variants = {"ours": k_own, "ssd": np.zeros_like(k_own), "mean_k": body.split(body.mean)[2],
                "single_person": body.character(body.subject(many_id))[2]}
    return variants | ({} if character_offsets is None else {"single_character": character_offsets})


def identity_free(pose, others: list):
    """The truth of one subject's novel pose (a :class:`scanfit.world.novel.NovelPose`) with
    its pose-dependent deformation (``correspondence - enveloped``, ``body - enveloped_body``)
    replaced by the mean of ``others``' in the same pose (NovelPose list, e.g. the pose-dense
    subjects'): its identity-dependent part taken away, its enveloping and markers kept."""
    at_template = np.mean([o.correspondence - o.enveloped for o in others], axis=0)
    on_body = np.mean([o.body - o.enveloped_body for o in others], axis=0)
    return replace(pose, correspondence=pose.enveloped + at_template, body=pose.enveloped_body + on_body)


def novel_pose_figures(body, structure, bundle, subjects: list[PosedSubject], many_id: str,
                       iterations: int = 10, character_offsets: np.ndarray | None = None,
                       many_novel: list | None = None, best_offsets: bool = False,
                       dense_novel: list[list] | None = None) -> dict:
    """RMS (mm) of ours / ssd / mean_k / single_person (and single_character, given the many-pose
    character's offsets (N, 3)) in the novel poses (module docstring), all
    vertices and arms: against the true correspondences (``novel_pose_rms_mm``), their
    pose-dependent change from the subject's standing pose (``novel_pose_change_rms_mm``), in
    the subject's standing scan (``standing_rms_mm``), the distance to the true posed surface
    (``novel_pose_surface_rms_mm``, ``standing_surface_rms_mm``), and the truth's own
    pose-dependent deformation (``truth_pose_dependent_rms_mm``). Given ``many_novel``, the
    many-pose subject in the same poses (NovelPose list), also
    ``truth_pose_dependent_rms_mm.identity``: how far each subject's true pose-dependent
    deformation is from the many-pose subject's in the same pose, the most that learning its
    identity dependence can gain over transferring one person's exactly. With ``best_offsets``,
    also the variant of that name (:func:`_best_offsets`). Given ``dense_novel`` (every
    pose-dense training subject's NovelPose list in the same poses), also the variant
    ``identity_oracle`` (mean_k against the truth without its identity-dependent part,
    :func:`identity_free`) and ``truth_pose_dependent_rms_mm.identity_mean`` (that part's
    size) and ``identity_mean_surface`` (its template vertices' distance from the true surface:
    the part of it a surface figure sees)."""
    arm = arm_mask(bundle)
    weights = pattern_weights(structure, body.weights)
    rest = bundle.template.markers.positions(bundle.template.vertices)
    names = tuple(offset_variants(body, body.subject_ids[0], many_id, character_offsets))
    names += ("best_offsets",) if best_offsets else ()
    names += ("identity_oracle",) if dense_novel is not None else ()
    figures = {key: {name: [] for name in names} for key in (
        "novel_pose_rms_mm", "novel_pose_change_rms_mm", "novel_pose_surface_rms_mm", "standing_rms_mm",
        "standing_surface_rms_mm")}
    triangles = body_triangles()
    truth_change, identity_change, identity_mean, identity_surface = [], [], [], []
    for subj in subjects:
        dress, bones, _ = body.character(body.subject(subj.id))
        recentring = cv.recentring(body.correctives, body.skeleton, body.dress_pose(subj.id))
        measured = np.stack([subj.standard_markers] + [p.markers for p in subj.novel])
        # IK of the standing scan and the novel poses together (shared bones), as fit-subject starts.
        q0 = ik.fit_skeleton(bundle.skeleton, bundle.markers, rest, measured, 0).poses
        truth = np.stack([subj.standard_truth] + [p.correspondence for p in subj.novel])
        surfaces = [subj.standard_body] + [p.body for p in subj.novel]
        truth_change += [((p.correspondence - p.enveloped) ** 2).sum(axis=-1) for p in subj.novel]
        if many_novel is not None:
            identity_change += pose_dependent_difference(subj.novel, many_novel)
        data = fit.FitData(truth, np.ones(truth.shape[:2]), None)
        fitted = {name: fit.solve_poses(structure, data, fit.Character(dress, bones, q0, weights, offsets, recentring),
                                        fit.Variances(), iterations, trust_standard=False)
                  for name, offsets in offset_variants(body, subj.id, many_id, character_offsets).items()}
        if best_offsets:
            fitted["best_offsets"] = _best_offsets(structure, data, fitted["mean_k"], iterations)
        targets = {name: (truth, surfaces) for name in fitted}
        if dense_novel is not None:
            free = [identity_free(p, list(others)) for p, others in zip(subj.novel, zip(*dense_novel), strict=True)]
            identity_mean += [((p.correspondence - f.correspondence) ** 2).sum(axis=-1) for p, f in zip(subj.novel, free)]
            identity_surface.append(_surface_sq(np.stack([f.correspondence for f in free]),
                                                [p.body for p in subj.novel], triangles))
            free_truth = np.stack([subj.standard_truth] + [f.correspondence for f in free])
            targets["identity_oracle"] = (free_truth, [subj.standard_body] + [f.body for f in free])
            fitted["identity_oracle"] = fit.solve_poses(
                structure, fit.FitData(free_truth, np.ones(truth.shape[:2]), None),
                replace(fitted["mean_k"], poses=q0), fit.Variances(), iterations, trust_standard=False)
        for name, char in fitted.items():
            target, target_surfaces = targets[name]
            model = fit.posed(structure, char)                                   # (1 + P, V, 3)
            residual = model - target
            # The standing residual (identity and matching error) carried into each novel pose
            # by the model's own skinning: what remains is the error of the pose-dependent change.
            linear = _linear_parts(structure, bones, weights, char.poses)
            carried = np.einsum("pvab,vbc,vc->pva", linear[1:], np.linalg.inv(linear[0]), residual[0])
            figures["standing_rms_mm"][name].append((residual[0] ** 2).sum(axis=-1)[None])
            figures["novel_pose_rms_mm"][name].append((residual[1:] ** 2).sum(axis=-1))
            figures["novel_pose_change_rms_mm"][name].append(((residual[1:] - carried) ** 2).sum(axis=-1))
            surface = _surface_sq(model, target_surfaces, triangles)
            figures["standing_surface_rms_mm"][name].append(surface[:1])
            figures["novel_pose_surface_rms_mm"][name].append(surface[1:])
    pose_dependent = ({"all": truth_change} | ({"identity": identity_change} if many_novel is not None else {})
                      | ({"identity_mean": identity_mean, "identity_mean_surface": identity_surface}
                         if dense_novel is not None else {}))
    return _summarised(figures, pose_dependent, arm)


def _best_offsets(structure, data, char, iterations: int):
    """The character (a fitted :class:`scanfit.learning.fit.Character`) with the offsets that
    fit ``data`` (the true correspondences of the poses scored) best, eq. 8 with its dress,
    bones, weights and recentring kept (:func:`scanfit.learning.offsets.solve_offsets`), then
    its poses re-fitted: in-sample, so no correctives of this model in these poses do better."""
    char = solve_offsets(structure, data, char, fit.Variances(), trust_standard=False)
    return fit.solve_poses(structure, data, char, fit.Variances(), iterations, trust_standard=False)


def _surface_sq(points: np.ndarray, surfaces: list[np.ndarray], triangles: np.ndarray) -> np.ndarray:
    """(P, V) squared distances of posed vertices (P, V, 3) to the true bodies' surfaces
    (vertices (H, 3) each, on ``triangles``)."""
    return np.stack([((mesh.closest_points(b, triangles, x)[0] - x) ** 2).sum(axis=-1)
                     for b, x in zip(surfaces, points)])


def _summarised(figures: dict, truth: dict, arm: np.ndarray) -> dict:
    """RMS (mm) of every figure's squared distances per variant, all vertices and ``arm`` (V,)
    ones; ``truth``: the truth's pose-dependent squared sizes, ``all`` and any of ``identity``,
    ``identity_mean``, ``identity_mean_surface``."""
    out = {key: {name: _rms_mm(sq) for name, sq in per.items()}
           | {f"{name}_arm": _rms_mm([s[:, arm] for s in sq]) for name, sq in per.items()}
           for key, per in figures.items()}
    rows = {"all": _rms_mm(truth["all"]), "arm": _rms_mm([s[arm] for s in truth["all"]])}
    for part in (p for p in truth if p != "all"):
        rows |= {part: _rms_mm(truth[part]), f"{part}_arm": _rms_mm([s[..., arm] for s in truth[part]])}
    return out | {"truth_pose_dependent_rms_mm": rows}


# The stage's EM sweeps (``scanfit ppca --iterations``' default, PPCA's), as a user's run has.
PPCA_ITERATIONS = PPCA().iterations


def ppca_section(world, iterations: int = PPCA_ITERATIONS, folder: Path | None = None) -> dict:
    """Bench section (module docstring) on the artifacts under ``world.folder/work/bench`` (or
    ``folder``); skipped when an earlier section's artifact is missing."""
    folder = world.bench if folder is None else Path(folder)
    proj = read_project(world.project)
    needed = [folder / n for n in ("template.h5", "weights.h5", "skeletons.h5")]
    needed += [folder / "matched" / f"{e.id}.h5" for s in proj.subjects for e in s.scans]
    missing = [str(p) for p in needed if not p.is_file()]
    if missing:
        return {"skipped": f"missing inputs: {', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}"}
    held = heldout_subjects(proj)
    many = max(proj.subjects, key=lambda s: len(s.scans)).id
    character = next((p for p in (folder / "characters" / f"{many}.h5", folder / f"character_{many}.h5")
                      if p.is_file()), None)
    start = time.perf_counter()
    # As the stage: without a character, eq. 12 re-estimates the variances at sweep 1.
    est = PPCA(iterations=iterations, variance_iteration=None if character else 1)
    job = load_ppca_job(world.project, *needed[:3], folder / "matched", est, character,
                        holdout_subjects=tuple(s.id for s in held))
    run_job(job, folder / "model.h5", restart=True, echo=lambda _m: None)
    figures = model_figures(world, folder / "model.h5", character, folder)
    return figures | {"train_seconds": time.perf_counter() - start - figures["evaluation_seconds"],
                      "n_components": est.n_components, "offset_components": est.offset_components_of(job.subjects),
                      "iterations": iterations, "character": None if character is None else str(character),
                      "settings": {"iterations": iterations, "variance_iteration": est.variance_iteration,
                                   "settings_equal_run": iterations == PPCA_ITERATIONS}}


def _truth_of(world, scan_id: str, *names: str) -> list[np.ndarray]:
    """The datasets ``names`` of the world's ``truth/scans/<scan_id>.h5``, float64."""
    with h5py.File(Path(world.truth) / "scans" / f"{scan_id}.h5", "r") as h5:
        return [h5[n][()].astype(np.float64) for n in names]


# The novel subjects fitted with the model as learned, with every subject's offsets k̄, and
# with none: a correlated model should keep the ordering ours < mean_k < ssd.
NOVEL_SUBJECT_VARIANTS = ("ours", "mean_k", "ssd")


def offset_variant_model(body, variant: str):
    """The model ``body`` (a :class:`scanfit.body.model.BodyModel`) as fitted in one of
    :data:`NOVEL_SUBJECT_VARIANTS`: ``ours`` itself, ``mean_k`` with its components' offset
    rows zeroed (identity-independent correctives k̄ for everyone; x then moves only the dress
    and bones), ``ssd`` with k̄ zeroed too (no correctives)."""
    if variant not in NOVEL_SUBJECT_VARIANTS:
        raise ValueError(f"offset_variant_model: unknown variant {variant!r}")
    if variant == "ours":
        return body
    start = 3 * body.n_vertices + body.skeleton.n_bone_dofs
    mean, components = body.mean.copy(), body.components.copy()
    components[start:] = 0.0
    if variant == "ssd":
        mean[start:] = 0.0
    return replace(body, mean=mean, components=components)


def novel_subject_figures(world, model_path: Path, folder: Path) -> dict:
    """``train_rms_mm`` (the model's own figure), ``novel_subject_rms_mm`` and
    ``novel_subject_truth_rms_mm`` (module docstring) of the model in ``model_path``: every
    world subject it was not trained on fitted through ``scanfit fit-subject``'s path (IK,
    matching with the model's weights, x and q; the template in ``folder``); and for each of
    :data:`NOVEL_SUBJECT_VARIANTS` (:func:`offset_variant_model`, x and q fitted by the
    variant's own fit on the same matches) ``novel_subject_variants_rms_mm`` (against the
    matched scans' observed vertices) and ``novel_subject_surface_rms_mm`` (every vertex's
    distance to the true posed surface)."""
    bundle = load_template(folder / "template.h5")
    body = load_model(model_path, bundle.hash)
    structure = fit_structure(body, bundle)
    models = {name: offset_variant_model(body, name) for name in NOVEL_SUBJECT_VARIANTS}
    with h5py.File(model_path, "r") as h5:
        train_rms = float(h5.attrs["rms_mm"])
    sq = {key: {name: [] for name in models} for key in ("match", "truth", "surface")}
    triangles = body_triangles()
    for s in [s for s in read_project(world.project).subjects if s.id not in body.subject_ids]:
        entries = list(s.scans)
        standard = [e.id for e in entries].index(s.standard_scan)
        data, poses, _ = matched_subject(body, bundle, tuple(e.mesh for e in entries), standard, progress=False)
        seen = data.confidence > 0
        truth, surfaces = zip(*[_truth_of(world, e.id, "correspondence", "hm08_body") for e in entries])
        for name, model in models.items():
            posed = fit_identity(model, structure, data, poses).posed
            sq["match"][name].append(((posed - data.targets) ** 2).sum(axis=-1)[seen])
            sq["truth"][name].append(((posed - np.stack(truth)) ** 2).sum(axis=-1))
            sq["surface"][name].append(_surface_sq(posed, list(surfaces), triangles))
    return {"train_rms_mm": train_rms, "novel_subject_rms_mm": _rms_mm(sq["match"]["ours"]),
            "novel_subject_truth_rms_mm": _rms_mm(sq["truth"]["ours"]),
            "novel_subject_variants_rms_mm": {name: _rms_mm(v) for name, v in sq["match"].items()},
            "novel_subject_surface_rms_mm": {name: _rms_mm(v) for name, v in sq["surface"].items()}}


def model_figures(world, model_path, character_path=None, folder: Path | None = None) -> dict:
    """Every figure but the training time of the model in ``model_path`` (trained on the world's
    subjects but the :data:`HOLDOUT` last two-pose ones); ``character_path``: the many-pose
    subject's character, for the single_character variant (None: without it); ``folder``: where
    the template is (``world.folder/work/bench`` by default)."""
    start = time.perf_counter()
    folder = world.bench if folder is None else Path(folder)
    proj = read_project(world.project)
    bundle = load_template(folder / "template.h5")
    body = load_model(model_path, bundle.hash)
    structure = fit_structure(body, bundle)
    with h5py.File(model_path, "r") as h5:
        status = str(h5.attrs["status"])
        scan_ids, fitted = [i.decode() for i in h5["ppca/scan_ids"][()]], h5["ppca/poses"][()]
    held = [s for s in proj.subjects if s.id not in body.subject_ids]
    figures = novel_subject_figures(world, model_path, folder)
    trained = [s for s in proj.subjects if len(s.scans) <= 2 and s.id in body.subject_ids][:NOVEL_SUBJECTS]
    many = max(proj.subjects, key=lambda s: len(s.scans))
    index = {s.id: k for k, s in enumerate(proj.subjects)}
    pose_scans = novel_pose_scans(many)
    posed = [PosedSubject(s.id, scan_markers(s.scan(s.standard_scan), tuple(CAESAR_LANDMARKS), bundle.template.markers.names),
                          *_truth_of(world, s.standard_scan, "correspondence", "hm08_body"),
                          transferred_poses(world.folder, index[s.id], bundle.template, pose_scans))
             for s in trained]
    standard_of, weights, standing = {s.id: s.standard_scan for s in proj.subjects}, pattern_weights(structure, body.weights), []
    for sid in body.subject_ids:
        dress, bones, offsets = body.character(body.subject(sid))
        standing.append(fit.Character(dress, bones, fitted[[scan_ids.index(standard_of[sid])]], weights, offsets,
                                      cv.recentring(body.correctives, body.skeleton, body.dress_pose(sid))))
    figures |= standard_pose_corrective_mm(structure, standing, [0] * len(standing))
    character_offsets = None
    if character_path is not None:
        character_offsets = load_character(character_path, bundle)[1].char.offsets
        if character_offsets.shape != (body.correctives.n_offsets, 3):
            figures["single_character_skipped"] = (
                f"{character_path}: {len(character_offsets)} offset rows, the model has "
                f"{body.correctives.n_offsets} (another key layout)")
            character_offsets = None
    many_novel = transferred_poses(world.folder, index[many.id], bundle.template, pose_scans)
    dense_novel = [many_novel if s.id == many.id else transferred_poses(world.folder, index[s.id], bundle.template,
                                                                        pose_scans)
                   for s in proj.subjects if len(s.scans) > 2 and s.id in body.subject_ids]
    figures |= novel_pose_figures(body, structure, bundle, posed, many.id, character_offsets=character_offsets,
                                  many_novel=many_novel, best_offsets=True, dense_novel=dense_novel)
    pose, surface = figures["novel_pose_rms_mm"], figures["novel_pose_surface_rms_mm"]
    return figures | {"novel_pose_ours_below_ssd_pct": 100.0 * (1.0 - pose["ours"] / pose["ssd"]),
                      "novel_pose_best_offsets_ratio": surface["best_offsets"] / surface["mean_k"],
                      "novel_pose_identity_oracle_ratio": surface["identity_oracle"] / surface["mean_k"],
                      "model_status": status, "evaluation_seconds": time.perf_counter() - start,
                      "train_subjects": list(body.subject_ids), "heldout_subjects": [s.id for s in held],
                      "novel_pose_subjects": [s.id for s in trained], "novel_pose_scans": list(pose_scans),
                      "many_pose_subject": many.id}
