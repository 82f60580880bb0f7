"""Bench figures of the sample world's truth itself: how identity-dependent its soft tissue is.

- ``identity_pose_dependent_rms_mm``: RMS (mm) over every subject of the world, every pose the
  world scanned but the standing ones, and every template vertex, of the identity-dependent
  part of the truth's pose-dependent deformation: the subject's pose-dependent offset in that
  pose (``scanfit.world.posing.pose_dependent_offsets``: MakeHuman targets plus soft tissue)
  minus the mean of those offsets over the world's subjects in the same pose. Each subject is
  given the driving joint angles of the scan (``pose/angles`` of its truth file), i.e. the
  same anatomical pose. Offsets are compared in rest space, where they are added: skinning
  moves each vertex rigidly, so it keeps an offset's length, and the subjects' skinning
  rotations in one pose differ by their rigs only. Standing poses are left out: the
  pose-dependent deformation is zero there by construction (the standard pose).
  This bounds what a model of identity-dependent correctives (paper §4.2, Fig. 5) can gain
  over one person's correctives transferred unchanged, in the world's own poses.
- ``identity_pose_dependent_rms_mm_arm``: the same over the template's arm vertices
  (:func:`scanfit.bench.fit.arm_mask`: the influence regions of the shoulder, elbow, forearm
  and wrist frames);
- ``identity_pose_dependent_n_poses``: how many poses the two are over.

:func:`soft_tissue_picture` draws the report picture of the same thing: the world's leanest and
fattest subjects in the same poses, coloured by their pose-dependent deformation.
Reads ``truth/`` — for benchmarking only.
"""
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np

from scanfit.bench.fit import arm_mask
from scanfit.body.regions import influence_regions
from scanfit.body.skeleton import Skeleton
from scanfit.body.template_build import build_template
from scanfit.errors import ScanfitError
from scanfit.io.assets import MakeHumanAssets, default_assets
from scanfit.io.population import MacroIdentity, morph
from scanfit.pipeline.render import heat_map_row
from scanfit.world.build import BODY_VERTICES
from scanfit.world.novel import transferred_poses
from scanfit.world.posing import pose_dependent_offsets
from scanfit.world.soft_tissue import soft_tissue, tissue_fields

# The poses of the picture: the first scan of the world of each kind (pose names).
PICTURE_POSES = ("seated", "bent-elbows", "raised-arms")


def _text(values) -> list[str]:
    return [v.decode() if isinstance(v, bytes) else str(v) for v in values]


def truth_identity(path: Path) -> MacroIdentity:
    """The :class:`MacroIdentity` written in a truth subject file (``identity/names, values``)."""
    with h5py.File(path, "r") as h5:
        values = dict(zip(_text(h5["identity/names"][()]), h5["identity/values"][()]))
    race = tuple(float(values.pop(f"race_{r}")) for r in ("african", "asian", "caucasian"))
    return MacroIdentity(**{k: float(v) for k, v in values.items()}, race=race)


def scan_angles(truth: Path) -> dict[str, dict[str, float]]:
    """Scan id -> the driving joint angles (radians) of every non-standing scan in ``truth/``."""
    out = {}
    for path in sorted((truth / "scans").glob("*.h5")):
        with h5py.File(path, "r") as h5:
            if h5.attrs["pose_name"] == "standing":
                continue
            out[path.stem] = dict(zip(_text(h5["pose/angle_names"][()]), h5["pose/angles"][()].astype(float)))
    return out


def arm_vertices(assets: MakeHumanAssets) -> tuple[np.ndarray, np.ndarray]:
    """The template's HM08 source vertices (V,) and its arm mask (V,) bool (the bench's)."""
    template = build_template(assets)
    influence, names = influence_regions(template.vertices, template.faces, template.source_vertex,
                                         Skeleton.from_assets(assets), assets)
    return template.source_vertex, arm_mask(SimpleNamespace(influence=influence, influence_names=tuple(names)))


def identity_pose_dependent_figures(world_folder: str | Path, assets: MakeHumanAssets | None = None) -> dict:
    """The figures of the module docstring for the world in ``world_folder``."""
    truth = Path(world_folder) / "truth"
    assets = assets or default_assets()
    subjects = []
    for path in sorted((truth / "subjects").glob("*.h5")):
        identity = truth_identity(path)
        rest = morph(assets, identity)
        with h5py.File(path, "r") as h5:
            if np.abs(rest[:BODY_VERTICES] - h5["rest_hm08_body"][()]).max() > 1e-4:
                raise ScanfitError(f"{path}: the subject's rest body cannot be regenerated from its identity")
        subjects.append((identity, rest, tissue_fields(assets, rest, soft_tissue(identity))))
    poses = scan_angles(truth)
    if len(subjects) < 2 or not poses:
        raise ScanfitError(f"{truth}: needs two subjects and a non-standing scan")
    source, arm = arm_vertices(assets)
    total = total_arm = 0.0
    for scan_id, angles in poses.items():
        try:
            offsets = np.stack([pose_dependent_offsets(assets, identity, angles, rest, fields)[0][source]
                                for identity, rest, fields in subjects])              # (S, V, 3)
        except KeyError as exc:
            raise ScanfitError(f"{truth}: scan {scan_id} has no joint angle {exc} (a world built before the "
                               "soft tissue: rebuild it with scanfit sample build --force)") from None
        squared = ((offsets - offsets.mean(axis=0)) ** 2).sum(axis=-1)                # (S, V)
        total += squared.mean()
        total_arm += squared[:, arm].mean()
    return {"identity_pose_dependent_rms_mm": 1e3 * float(np.sqrt(total / len(poses))),
            "identity_pose_dependent_rms_mm_arm": 1e3 * float(np.sqrt(total_arm / len(poses))),
            "identity_pose_dependent_n_poses": len(poses)}


def _picture_scans(truth: Path) -> list[str]:
    """Scan ids of the first scan of each kind of :data:`PICTURE_POSES` the world has."""
    names = {}
    for path in sorted((truth / "scans").glob("*.h5")):
        with h5py.File(path, "r") as h5:
            names[path.stem] = str(h5.attrs["pose_name"])
    return [next(s for s, n in names.items() if n.endswith(kind)) for kind in PICTURE_POSES
            if any(n.endswith(kind) for n in names.values())]


def soft_tissue_picture(world_folder: str | Path, out: str | Path, assets: MakeHumanAssets | None = None) -> Path:
    """Write a PNG to ``out``: the world's subjects with the least and the most body fat
    (:func:`scanfit.world.soft_tissue.soft_tissue`) posed alike in the world's first seated,
    bent-elbow and raised-arm scans (those it has), each body coloured by the length (mm) of
    its true pose-dependent deformation (``correspondence - enveloped`` of
    :class:`scanfit.world.novel.NovelPose`) on the template's vertices. Returns ``out``."""
    truth = Path(world_folder) / "truth"
    assets = assets or default_assets()
    paths = sorted((truth / "subjects").glob("*.h5"))
    scans = _picture_scans(truth)
    if len(paths) < 2 or not scans:
        raise ScanfitError(f"{truth}: needs two subjects and a seated, bent-elbow or raised-arm scan")
    fat = [soft_tissue(truth_identity(p)).body_fat for p in paths]
    template = build_template(assets)
    meshes, values, titles = [], [], []
    for k in (int(np.argmin(fat)), int(np.argmax(fat))):
        for pose in transferred_poses(world_folder, k, template, tuple(scans)):
            meshes.append(pose.correspondence)
            values.append(1e3 * np.linalg.norm(pose.correspondence - pose.enveloped, axis=1))
            titles.append(f"{paths[k].stem} ({fat[k]:.0f} % fat)\n{pose.name}")
    vmax = max(5.0, float(np.percentile(np.concatenate(values), 99.5)))
    png = heat_map_row(meshes, template.faces, values, titles, vmax, "pose-dependent deformation (mm)")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(png)
    return out
