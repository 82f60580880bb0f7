"""Extra, novel poses of a sample world's subject with ground truth, for benchmarks only.

The subject's identity and truth rig (with its joint offsets) are regenerated exactly as
:func:`scanfit.world.build.build_world` made them (:func:`scanfit.world.build.subject_body`
on the same seed sequence, checked against the truth's rest body), then posed by the simulator's
ground-truth model in poses none of its scans has: freshly drawn ones of a kind of
:func:`scanfit.world.poses.random_pose` (:func:`novel_poses`), or the poses another subject
was scanned in, read from the truth (:func:`transferred_poses`: the per-bone local rotations,
in each bone's rest frame, carry over between subjects of the same rig). Nothing here is written into
the world.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from scanfit.errors import ScanfitError
from scanfit.io.assets import default_assets
from scanfit.world.build import BODY_VERTICES, hm08_triangles, subject_body
from scanfit.world.poses import random_pose
from scanfit.world.posing import Pose, dual_quaternion_skinning, pose_body, weight_matrix
from scanfit.world.rig import skinning_transforms


@dataclass(frozen=True)
class NovelPose:
    """One novel pose: its name, the true template correspondences (V, 3) metres (the template's
    source vertices on the posed body, in the rig's frame: no placement), the true marker
    positions (M, 3) in the template's marker order, ``enveloped`` (V, 3) metres: the same
    correspondences of the body posed without its pose-dependent targets (dual-quaternion
    skinning of the rest shape alone), so ``correspondence - enveloped`` is the truth's
    pose-dependent deformation in this pose; ``body`` (13380, 3) metres the whole posed
    HM08 body (its surface: :func:`body_triangles`) and ``enveloped_body`` (13380, 3) the same
    without the pose-dependent targets."""

    name: str
    correspondence: np.ndarray
    markers: np.ndarray
    enveloped: np.ndarray
    body: np.ndarray
    enveloped_body: np.ndarray


def body_triangles() -> np.ndarray:
    """(T, 3) int64 triangles of the HM08 body (its quads split), over its 13380 vertices: the
    true surface of :attr:`NovelPose.body` and of the truth's ``hm08_body``."""
    # The world builder's own split, so the surface is the one the scans were sampled from.
    return hm08_triangles(default_assets())


class _Subject:
    """A world's subject regenerated: its identity, rest body, rig and skinning weights."""

    def __init__(self, world_folder: str | Path, subject_index: int):
        folder = Path(world_folder)
        with h5py.File(folder / "truth" / "world.h5", "r") as h5:
            summary = json.loads(h5.attrs["summary"])
        with h5py.File(folder / "truth" / "subjects" / f"s{subject_index:02d}.h5", "r") as h5:
            true_rest = h5["rest_hm08_body"][()]
        self.assets = default_assets()
        child = np.random.SeedSequence(summary["seed"]).spawn(summary["n_subjects"])[subject_index]
        drawn = subject_body(self.assets, np.random.default_rng(child))
        self.identity, self.rest, self.rig = drawn.identity, drawn.rest, drawn.rig
        if np.abs(self.rest[:BODY_VERTICES] - true_rest).max() > 1e-4:
            raise ScanfitError(f"{folder}: subject s{subject_index:02d} cannot be regenerated "
                               "(built by another version?)")
        self.weights = weight_matrix(self.assets, self.rig)

    def posed(self, template, pose: Pose) -> NovelPose:
        """The subject in ``pose`` as a :class:`NovelPose` of ``template``'s vertices and markers."""
        body = pose_body(self.assets, self.identity, self.rest, self.rig, self.weights, pose)
        plain = dual_quaternion_skinning(self.rest, self.weights,
                                         skinning_transforms(self.rig, pose.local_matrices(self.rig)))
        full, plain = body.vertices[:BODY_VERTICES], plain[:BODY_VERTICES]
        m = template.markers
        corners = template.source_vertex[template.faces[m.face]]
        return NovelPose(pose.name, full[template.source_vertex], np.einsum("mk,mkd->md", m.bary, full[corners]),
                         plain[template.source_vertex], full, plain)


def novel_poses(world_folder: str | Path, subject_index: int, template, kinds: tuple[str, ...] =
                ("bent-elbows", "raised-arms", "any"), seed: int = 7) -> list[NovelPose]:
    """Poses of kind ``kinds`` (see :func:`scanfit.world.poses.random_pose`) of subject number
    ``subject_index`` of the world in ``world_folder``; ``template`` the
    :class:`scanfit.body.template.Template` whose correspondences to report. Raises
    :class:`ScanfitError` if the regenerated identity does not match the world's truth."""
    subject = _Subject(world_folder, subject_index)
    rng = np.random.default_rng([seed, subject_index])
    return [subject.posed(template, random_pose(subject.rig, rng, f"novel{k:02d}-{kind}", kind))
            for k, kind in enumerate(kinds)]


def scanned_pose(world_folder: str | Path, scan_id: str) -> Pose:
    """The true pose of scan ``scan_id`` of the world (its per-bone local rotations), named by the scan."""
    path = Path(world_folder) / "truth" / "scans" / f"{scan_id}.h5"
    if not path.is_file():
        raise ScanfitError(f"{path}: no truth for scan {scan_id!r}")
    with h5py.File(path, "r") as h5:
        bones = [b.decode() if isinstance(b, bytes) else str(b) for b in h5["pose/bones"][()]]
        rotvec = h5["pose/rotvec"][()]
    return Pose(scan_id, {b: rv for b, rv in zip(bones, rotvec) if np.any(rv != 0)})


def transferred_poses(world_folder: str | Path, subject_index: int, template, scan_ids: tuple[str, ...]
                      ) -> list[NovelPose]:
    """Subject number ``subject_index`` posed in the true poses of the world's scans ``scan_ids``
    (usually another subject's: :func:`scanned_pose`), each named by its scan; ``template`` as
    in :func:`novel_poses`. Raises :class:`ScanfitError` as :func:`novel_poses` does, or for a
    scan without truth."""
    poses = [scanned_pose(world_folder, s) for s in scan_ids]
    subject = _Subject(world_folder, subject_index)
    return [subject.posed(template, p) for p in poses]
