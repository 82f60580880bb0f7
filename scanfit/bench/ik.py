"""Bench figures of ``scanfit ik``: joint centres, bone lengths and marker fit against the truth.

``ik.joint_rms_mm`` is the RMS 3-D distance, over every scan and every joint centre of the
skeleton (one per MakeHuman joint cube), between the fitted M_{q,b,j} origin and the
simulator's true joint centre; ``_many_pose`` and ``_two_pose`` split it by subjects with
more than two or exactly two scans (``_many_pose`` is the figure the 10 mm target is
about; ``_many_pose_by_subject`` gives it per subject), and ``_no_prior`` is the two-pose
figure of a fit without the eq. 9 prior (what the prior buys). ``ik.bone_length_rms_mm`` compares, per subject, the
distance of each joint centre to its parent's at the fitted bones with the same distance
between the true rest joint centres. ``ik.segment_rotation_rms_deg`` (and ``_arms``): how far
each limb segment's fitted orientation is from the truth, which joint centres do not show (a
limb's twist about its own axis): per scan and segment, the angle between the fitted frame's
rotation from rest and the rotation that best carries the segment's template vertices to
their true positions (:func:`segment_rotation_errors`). ``ik.swap_*_max_move_mm``: how far a swapped marker pair
in one scan of a two-pose subject moves its joint centres (:func:`swap_figures`). The section
fits the project without the landmarks the match section holds out
(:data:`scanfit.bench.heldout.HELDOUT_LANDMARKS`, named in ``ik.heldout_landmarks``), so every
figure here is on the reduced marker set. Reads ``truth/`` and is for benchmarking only.
"""
from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from scanfit.bench.heldout import HELDOUT_LANDMARKS, heldout_project
from scanfit.body.regions import split_joint_weights
from scanfit.body.skeleton import Skeleton, forward_kinematics, joint_centres
from scanfit.errors import ScanfitError
from scanfit.geometry.similarity import fit_similarity
from scanfit.io.artifacts import load_template, read_artifact
from scanfit.io.assets import MakeHumanAssets
from scanfit.io.inputs import read_project
from scanfit.learning.ik import IkSettings, fit_skeleton
from scanfit.pipeline.ik import run as run_ik
from scanfit.pipeline.ik import subject_markers
from scanfit.pipeline.template import run as run_template


def _truth_joints(path: Path, group: str) -> dict[str, np.ndarray]:
    with h5py.File(path, "r") as h5:
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in h5[f"{group}/names"][()]]
        return dict(zip(names, h5[f"{group}/positions"][()]))


def _segments(skeleton: Skeleton) -> list[tuple[int, int]]:
    """(joint, parent joint) pairs of distinct joint centres: one per bone of the skeleton."""
    first = {}
    for j, cube in enumerate(skeleton.cube_names):
        first.setdefault(cube, j)
    out = []
    for j, p in enumerate(skeleton.parents):
        if p >= 0 and first[skeleton.cube_names[j]] == j:
            out.append((j, first[skeleton.cube_names[p]]))
    return out


def _joint_errors(skeletons, world_dir: Path, skeleton: Skeleton) -> dict[str, np.ndarray]:
    """Scan id -> (C,) 3-D joint-centre errors (metres) over the distinct joint centres."""
    cubes = list(dict.fromkeys(skeleton.cube_names))
    rows = [skeleton.cube_names.index(c) for c in cubes]
    out = {}
    for scan_id, centres in zip(skeletons["scans/ids"], skeletons["scans/joint_centres"]):
        truth = _truth_joints(world_dir / "truth" / "scans" / f"{scan_id}.h5", "joints")
        out[str(scan_id)] = np.linalg.norm(centres[rows] - np.array([truth[c] for c in cubes]), axis=1)
    return out


# Limb segments: the frame whose rotation moves them (the upper arm and forearm by their full
# twist frames, which the distal half of each follows).
SEGMENT_FRAMES = ("shoulder_twist100", "forearm_twist100", "hip", "knee")


def segment_rotation_errors(bundle, skeletons, world_dir: Path, assets, min_weight: float = 0.7
                            ) -> dict[str, np.ndarray]:
    """Scan id -> (G,) orientation errors (radians) of the segments of :data:`SEGMENT_FRAMES`
    (left then right): the rotation angle between the fitted frame's rotation from rest
    M_{q,b,j} M_{0,b,j}^-1 and the Kabsch rotation of the template vertices the frame's weight
    (the template's split MakeHuman weights) exceeds ``min_weight`` for, from rest to the
    scan's true correspondences (in the world frame: the truth's placement applied)."""
    skeleton, template = bundle.skeleton, bundle.template
    weights = split_joint_weights(template.vertices, template.source_vertex, skeleton, assets)
    frames = [skeleton.index(f"{name}_{side}") for side in "lr" for name in SEGMENT_FRAMES]
    members = [np.flatnonzero(weights[:, j] > min_weight) for j in frames]
    subject_bones = dict(zip(skeletons["subjects/ids"], skeletons["subjects/bones"]))
    subject_ids = skeletons["subjects/ids"]
    out = {}
    for scan_id, pose, k in zip(skeletons["scans/ids"], skeletons["scans/poses"], skeletons["scans/subject"]):
        bones = subject_bones[subject_ids[k]]
        posed = forward_kinematics(skeleton, np.stack([pose, skeleton.zero_pose()]), bones)[:, frames, :3, :3]
        fitted = posed[0] @ np.swapaxes(posed[1], -1, -2)
        with h5py.File(world_dir / "truth" / "scans" / f"{scan_id}.h5", "r") as h5:
            truth, placement = h5["correspondence"][()], h5["placement"][()]
        angles = []
        for g, v in enumerate(members):
            rest_to_truth = fit_similarity(template.vertices[v], (truth[v] - placement[:3, 3]) @ placement[:3, :3], False)[1]
            true = placement[:3, :3] @ rest_to_truth
            cos = (np.trace(true.T @ fitted[g]) - 1.0) / 2.0
            angles.append(np.arccos(np.clip(cos, -1.0, 1.0)))
        out[str(scan_id)] = np.array(angles)
    return out


def _rms_mm(errors: list[np.ndarray]) -> float:
    return float(np.sqrt(np.mean(np.concatenate(errors) ** 2)) * 1000) if errors else float("nan")


def bench_figures(template_path: str | Path, skeletons_path: str | Path, world_dir: str | Path,
                  no_prior_path: str | Path | None = None) -> dict:
    """The ``ik`` figures (see the module) of a skeletons artifact made on the world in
    ``world_dir``; ``no_prior_path``: a ``--no-prior`` fit of (at least) its two-pose subjects."""
    world_dir = Path(world_dir)
    bundle = load_template(template_path)
    skeleton = bundle.skeleton
    art = read_artifact(skeletons_path, "skeletons", template_hash=bundle.hash)
    subject_of = {str(s): str(art["subjects/ids"][k]) for s, k in zip(art["scans/ids"], art["scans/subject"])}
    n_scans = {sid: list(subject_of.values()).count(sid) for sid in art["subjects/ids"]}
    errors = _joint_errors(art, world_dir, skeleton)

    def split(errs: dict[str, np.ndarray], two: bool) -> list[np.ndarray]:
        return [e for s, e in errs.items() if (n_scans[subject_of[s]] == 2) == two]

    many = [sid for sid, n in n_scans.items() if n > 2]
    figures = {"joint_rms_mm": _rms_mm(list(errors.values())),
               "joint_rms_mm_many_pose": _rms_mm(split(errors, False)),
               "joint_rms_mm_many_pose_by_subject": {
                   str(sid): _rms_mm([e for s, e in errors.items() if subject_of[s] == sid]) for sid in many},
               "joint_rms_mm_two_pose": _rms_mm(split(errors, True))}
    if no_prior_path is not None:
        no_prior = read_artifact(no_prior_path, "skeletons", template_hash=bundle.hash)
        loose = _joint_errors(no_prior, world_dir, skeleton)
        figures["joint_rms_mm_no_prior"] = _rms_mm([e for s, e in loose.items() if n_scans.get(subject_of.get(s)) == 2])

    segments = _segments(skeleton)
    lengths = []
    for sid, bones in zip(art["subjects/ids"], art["subjects/bones"]):
        rest = joint_centres(forward_kinematics(skeleton, skeleton.zero_pose()[None], bones))[0]
        truth = _truth_joints(world_dir / "truth" / "subjects" / f"{sid}.h5", "rest_joints")
        for j, p in segments:
            true = np.linalg.norm(truth[skeleton.cube_names[j]] - truth[skeleton.cube_names[p]])
            lengths.append(np.linalg.norm(rest[j] - rest[p]) - true)
    used = art["scans/marker_status"] == 1
    residuals = np.linalg.norm(art["scans/marker_residuals"], axis=2)[used]
    rotations = np.stack(list(segment_rotation_errors(bundle, art, world_dir, MakeHumanAssets()).values()))
    arms = np.tile([name.endswith("twist100") for name in SEGMENT_FRAMES], 2)
    figures |= {"segment_rotation_rms_deg": float(np.degrees(np.sqrt((rotations ** 2).mean()))),
                "segment_rotation_rms_deg_arms": float(np.degrees(np.sqrt((rotations[:, arms] ** 2).mean())))}
    return figures | {"bone_length_rms_mm": _rms_mm([np.asarray(lengths)]),
                      "marker_rms_mm": _rms_mm([residuals]),
                      "seconds": float(art.attributes.get("seconds", float("nan"))),
                      "n_skipped_scans": len(json.loads(art.attributes.get("skipped", "[]")))}


# Far apart, on different limbs: a mislabel that drags a leg if it is not caught.
SWAPPED_PAIR = ("Lt. Radial Styloid", "Rt. Femoral Lateral Epicn")


def swap_figures(project_path: str | Path, template_path: str | Path, subject_id: str) -> dict[str, float]:
    """Largest move (mm) of any joint centre of ``subject_id`` when :data:`SWAPPED_PAIR` is
    swapped in its standard scan (``swap_standard_max_move_mm``) or in another scan
    (``swap_other_max_move_mm``), against the fit of the unaltered markers."""
    project = read_project(project_path)
    bundle = load_template(template_path)
    names = bundle.template.markers.names
    rest = bundle.template.markers.positions(bundle.template.vertices)
    subject = next(s for s in project.subjects if s.id == subject_id)
    scans, measured = subject_markers(project, subject, names, IkSettings(), lambda message: None)
    standard = [s.id for s in scans].index(subject.standard_scan)
    pair = [names.index(n) for n in SWAPPED_PAIR]

    def fit(markers: np.ndarray) -> np.ndarray:
        return fit_skeleton(bundle.skeleton, bundle.markers, rest, markers, standard).joint_centres

    clean = fit(measured)
    out = {}
    for key, scan in (("standard", standard), ("other", (standard + 1) % len(scans))):
        swapped = measured.copy()
        swapped[scan, pair] = swapped[scan, pair[::-1]]
        out[f"swap_{key}_max_move_mm"] = float(np.linalg.norm(fit(swapped) - clean, axis=2).max() * 1000)
    return out


def ik_section(world) -> dict:
    """Bench section: fit the world's project, less the held-out landmarks
    (:func:`scanfit.bench.heldout.heldout_project`), with and (two-pose subjects) without the
    prior under ``world.folder/work/bench``, reusing the template there when it is current."""
    folder = world.bench
    project = heldout_project(world.project, folder / "heldout-project")
    template_path = folder / "template.h5"
    try:
        load_template(template_path)
    except ScanfitError:
        run_template(template_path)
    with_prior, without = folder / "skeletons.h5", folder / "skeletons_no_prior.h5"
    run_ik(project, template_path, with_prior, progress=False)
    two_pose = tuple(s.id for s in read_project(project).subjects if len(s.scans) == 2)
    run_ik(project, template_path, without, IkSettings(use_prior=False), two_pose, progress=False)
    return (bench_figures(template_path, with_prior, world.folder, without)
            | (swap_figures(project, template_path, two_pose[0]) if two_pose else {})
            | {"heldout_landmarks": list(HELDOUT_LANDMARKS)})
