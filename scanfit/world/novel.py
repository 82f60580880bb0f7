"""Extra, novel poses of a sample world's subject with ground truth, for benchmarks only.

The subject's identity is regenerated exactly as :func:`scanfit.world.build.build_world` made
it (same seed sequence, checked against the truth's rest body), then posed by the simulator's
ground-truth model in poses none of its scans has. Nothing here is written into the world.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ScanfitError
from . import identity as ident
from .build import BODY_VERTICES
from .posing import pose_body, weight_matrix
from .poses import random_pose
from .rig import build_rig


@dataclass(frozen=True)
class NovelPose:
    """One novel pose: its name, the true template correspondences (V, 3) metres (the template's
    source vertices on the posed body, in the rig's frame: no placement) and the true marker
    positions (M, 3) in the template's marker order."""

    name: str
    correspondence: np.ndarray
    markers: np.ndarray


def novel_poses(world_folder: str | Path, subject_index: int, template, kinds: tuple[str, ...] =
                ("bent-elbows", "raised-arms", "any"), seed: int = 7) -> list[NovelPose]:
    """Poses of kind ``kinds`` (see :func:`scanfit.world.poses.random_pose`) of subject number
    ``subject_index`` of the world in ``world_folder``; ``template`` the
    :class:`scanfit.template.Template` whose correspondences to report. Raises
    :class:`ScanfitError` if the regenerated identity does not match the world's truth."""
    import h5py

    from ..assets import default_assets

    folder = Path(world_folder)
    with h5py.File(folder / "truth" / "world.h5", "r") as h5:
        summary = json.loads(h5.attrs["summary"])
    with h5py.File(folder / "truth" / "subjects" / f"s{subject_index:02d}.h5", "r") as h5:
        true_rest = h5["rest_hm08_body"][()]
    assets = default_assets()
    child = np.random.SeedSequence(summary["seed"]).spawn(summary["n_subjects"])[subject_index]
    subject = ident.sample_identity(np.random.default_rng(child))
    rest = ident.morph(assets, subject)
    if np.abs(rest[:BODY_VERTICES] - true_rest).max() > 1e-4:
        raise ScanfitError(f"{folder}: subject s{subject_index:02d} cannot be regenerated (built by another version?)")
    rig = build_rig(assets, rest)
    weights = weight_matrix(assets, rig)
    rng = np.random.default_rng([seed, subject_index])
    out = []
    for k, kind in enumerate(kinds):
        pose = random_pose(rig, rng, f"novel{k:02d}-{kind}", kind)
        body = pose_body(assets, subject, rest, rig, weights, pose).vertices[:BODY_VERTICES]
        m = template.markers
        corners = template.source_vertex[template.faces[m.face]]
        out.append(NovelPose(pose.name, body[template.source_vertex], np.einsum("mk,mkd->md", m.bary, body[corners])))
    return out
