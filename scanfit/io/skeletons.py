"""The ``skeletons`` artifact (marker IK's bones per subject and pose per scan) and the scan
markers it is fitted to, in the template's marker order."""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scanfit.errors import ScanfitError
from scanfit.io.artifacts import TemplateBundle, read_artifact, write_artifact
from scanfit.io.inputs import ScanEntry, read_markers
from scanfit.learning import ik


@dataclass(frozen=True)
class Pose:
    """A scan's IK result: pose q (Q,) and its subject's bones b (B,)."""

    q: np.ndarray
    b: np.ndarray

    @property
    def hash(self) -> str:
        return hashlib.sha256(np.ascontiguousarray(self.q, "<f8").tobytes()
                              + np.ascontiguousarray(self.b, "<f8").tobytes()).hexdigest()


@dataclass(frozen=True)
class ScanRow:
    """One fitted scan of the artifact: its id, its subject's row among the fits, whether it is
    the subject's standard scan, and its row among that subject's scans."""

    scan_id: str
    subject: int
    standard: bool
    index: int


def scan_markers(entry: ScanEntry, known: tuple[str, ...], template_names: tuple[str, ...]) -> np.ndarray:
    """(M, 3) scan markers in the template's marker order, NaN where absent (markers the
    template does not have are ignored); ``known``: the marker names the file may use."""
    values = np.full((len(template_names), 3), np.nan)
    index = {n: i for i, n in enumerate(template_names)}
    for name, xyz in read_markers(entry.markers, known).items():
        if name in index:
            values[index[name]] = xyz
    return values


def read_poses(path: str | Path, bundle: TemplateBundle) -> dict[str, Pose]:
    """Scan id -> :class:`Pose` from a ``skeletons`` artifact made for ``bundle``'s template."""
    art = read_artifact(path, "skeletons", template_hash=bundle.hash)
    if art.names("pose_dof_names") != bundle.skeleton.pose_dof_names:
        raise ScanfitError(f"{art.path}: poses are for another skeleton than the template's")
    bones = art["subjects/bones"]
    return {str(s): Pose(q, bones[k]) for s, q, k in zip(art["scans/ids"], art["scans/poses"], art["scans/subject"])}


def write_skeletons(out: str | Path, bundle: TemplateBundle, fits: list[tuple[str, ik.SkeletonFit]],
                    rows: list[ScanRow], parameters: dict, inputs: dict[str, str], attributes: dict) -> dict:
    """Write the ``skeletons`` artifact ``out`` (atomically) for ``bundle``'s template from
    (subject id, IK fit) per subject and the fitted scans ``rows`` in order; returns its
    datasets (see ``SCHEMAS['skeletons']``)."""
    skeleton = bundle.skeleton

    def per_scan(attr: str) -> np.ndarray:
        return np.stack([getattr(fits[r.subject][1], attr)[r.index] for r in rows])

    datasets = {
        "joint_names": list(skeleton.joint_names), "pose_dof_names": list(skeleton.pose_dof_names),
        "bone_dof_names": list(skeleton.bone_dof_names), "marker_names": list(bundle.template.markers.names),
        "marker_joint": bundle.markers.marker_joint,
        "subjects/ids": [sid for sid, _ in fits],
        "subjects/bones": np.stack([f.bones for _, f in fits]),
        "subjects/marker_offsets": np.stack([f.offsets for _, f in fits]),
        "subjects/prior_joints": np.stack([f.prior_joints for _, f in fits]),
        "subjects/cost": np.array([f.cost for _, f in fits]),
        "subjects/iterations": np.array([f.iterations for _, f in fits], dtype=np.int64),
        "subjects/converged": np.array([f.converged for _, f in fits]),
        "scans/ids": [r.scan_id for r in rows],
        "scans/subject": np.array([r.subject for r in rows], dtype=np.int64),
        "scans/standard": np.array([r.standard for r in rows]),
        "scans/poses": per_scan("poses"), "scans/joint_centres": per_scan("joint_centres"),
        "scans/marker_residuals": per_scan("residuals"), "scans/marker_status": per_scan("status"),
        "scans/marker_rms": per_scan("rms_m"),
    }
    write_artifact(out, "skeletons", datasets, template_hash=bundle.hash, parameters=parameters,
                   inputs=inputs, attributes=attributes)
    return datasets
