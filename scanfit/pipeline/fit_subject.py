"""The fit-subject stage's runner: the learned model fitted to a new subject's scans (paper §5).

Marker IK gives the scans' poses and the subject's bones (``standard`` is the standing scan of
eq. 9); each scan is matched by the skinned template with the model's weights; then the
subject's latent x and every pose q are optimised against the matched scans with the eq. 9
prior (the joint centres regressed from the standard scan's landmarks, as ``scanfit fit`` has
it) on the standard scan (:mod:`scanfit.learning.subject_fit`). The outputs are the fitted mesh
per scan (PLY) and the ``subject_fit`` artifact (x, b, q and RMS per scan, the fitted meshes).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from scanfit.body.landmarks import CAESAR_LANDMARKS
from scanfit.errors import ScanfitError
from scanfit.io.artifacts import atomic_output, file_hash, load_model, load_template, write_artifact
from scanfit.io.skeletons import Pose, scan_markers
from scanfit.learning import fit, ik
from scanfit.learning.joint_prior import joint_centre_prior
from scanfit.learning.subject_fit import IdentityFit, fit_identity, fit_structure
from scanfit.pipeline.match import match_scan, scan_entries


def matched_subject(body, bundle, scans: tuple[str | Path, ...], standard: int = 0, progress: bool = True
                    ) -> tuple[fit.FitData, np.ndarray, list[str]]:
    """IK and matching of one new subject's scan files (markers beside each as
    ``<stem>.markers.csv``) for the model ``body`` on its template ``bundle``: the matched
    scans with the eq. 9 prior on the standard one (:class:`scanfit.learning.fit.FitData`),
    the IK poses (S, Q) radians and the scan ids."""
    from tqdm import tqdm

    entries = [scan_entries(s, None)[0][0] for s in scans]
    if not 0 <= standard < len(entries):
        raise ScanfitError(f"--standard {standard}: want a scan index in 0..{len(entries) - 1}")
    names = bundle.template.markers.names
    measured = np.stack([scan_markers(e, tuple(CAESAR_LANDMARKS), names) for e in entries])
    settings = ik.IkSettings()
    for e, m in zip(entries, measured):
        reason = ik.check_scan(m, settings)
        if reason:
            raise ScanfitError(f"{e.markers}: {reason}")
    rest = bundle.template.markers.positions(bundle.template.vertices)
    skeleton_fit = ik.fit_skeleton(bundle.skeleton, bundle.markers, rest, measured, standard, settings)
    targets, confidence = [], []
    for e, q in tqdm(list(zip(entries, skeleton_fit.poses)), desc="fit-subject: match", unit="scan",
                     disable=not progress):
        result, _ = match_scan(e, tuple(CAESAR_LANDMARKS), bundle, "skinned", body.weights,
                               Pose(q, skeleton_fit.bones))
        targets.append(result.vertices)
        confidence.append(result.confidence)
    prior = joint_centre_prior(bundle.markers.regressor, bundle.skeleton.cube_names, measured[standard])
    data = fit.FitData(np.stack(targets), np.stack(confidence), standard, *prior)
    return data, skeleton_fit.poses, [e.id for e in entries]


def run(model_path: str | Path, scans: tuple[str | Path, ...], template_path: str | Path,
        standard: int = 0, iterations: int = 10, progress: bool = True) -> tuple[IdentityFit, list[str], dict]:
    """IK, matching (:func:`matched_subject`) and the x, q fit of one new subject's scan files.
    Returns the fit, the scan ids and the matched scans' confidence and vertices (for the
    caller's reports)."""
    bundle = load_template(template_path)
    body = load_model(model_path, bundle.hash)
    data, poses, ids = matched_subject(body, bundle, scans, standard, progress)
    result = fit_identity(body, fit_structure(body, bundle), data, poses, iterations)
    return result, ids, {"targets": data.targets, "confidence": data.confidence}


def write_outputs(out_dir: str | Path, result: IdentityFit, scan_ids: list[str], standard: int,
                  faces: np.ndarray, template_hash: str, model_path: str | Path) -> None:
    """The fitted mesh per scan (``<out_dir>/<scan id>.ply``) and the ``subject_fit`` artifact
    ``<out_dir>/subject.h5``, each atomically."""
    import trimesh

    out_dir = Path(out_dir)
    for scan_id, vertices in zip(scan_ids, result.posed):
        with atomic_output(out_dir / f"{scan_id}.ply") as tmp:
            trimesh.Trimesh(vertices, faces, process=False).export(tmp, file_type="ply")
    write_artifact(out_dir / "subject.h5", "subject_fit",
                   {"x": result.x, "bones": result.bones, "scans/ids": scan_ids, "scans/standard": np.int64(standard),
                    "scans/poses": result.poses, "scans/vertices": result.posed, "scans/rms": 1e-3 * result.rms_mm,
                    "faces": faces},
                   template_hash=template_hash, parameters={"standard": standard},
                   inputs={str(model_path): file_hash(model_path)}, attributes={"model": file_hash(model_path)})
