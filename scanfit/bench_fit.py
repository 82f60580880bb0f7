"""Bench figures of ``scanfit fit`` on a sample world's many-pose subject.

- ``train_rms_mm``: RMS over observed vertices of the fitted model against the matched scans;
- ``heldout_rms_mm``: on the subject's held-out scans, fitting only their poses (Gauss-Newton,
  everything else fixed); ``heldout_rms_mm_ssd`` the same with k = 0 (SSD alone); ``*_arm`` the
  same two restricted to the arm regions (the influence regions of the shoulder, elbow, forearm
  and wrist frames);
- ``truth_rms_mm``: the model's posed vertices against the true correspondences of the
  training scans (all vertices, holes included) — reads ``truth/``, for benchmarking only.
"""
from __future__ import annotations

import numpy as np

from . import fit

ARM_PREFIXES = ("shoulder", "elbow", "forearm", "wrist")


def arm_mask(bundle) -> np.ndarray:
    """(V,) bool: vertices in the influence region of an arm frame."""
    cols = [k for k, n in enumerate(bundle.influence_names) if n.startswith(ARM_PREFIXES)]
    return bundle.influence[:, cols].any(axis=1)


def _rms_mm(diff: np.ndarray, seen: np.ndarray) -> float:
    return 1e3 * float(np.sqrt((diff[seen] ** 2).sum(axis=-1).mean())) if seen.any() else float("nan")


def heldout_figures(model: fit.Model, char: fit.Character, targets: np.ndarray, confidence: np.ndarray,
                    poses: np.ndarray, arm: np.ndarray, iterations: int = 10) -> dict[str, float]:
    """Held-out RMS (mm) with correctives and with k = 0, over observed and arm vertices.

    targets (H, V, 3), confidence (H, V), poses (H, Q) starting poses; arm (V,) bool.
    """
    data = fit.FitData(targets, confidence, None)
    seen = data.data_weights(False) > 0
    out = {}
    for suffix, offsets in (("", char.offsets), ("_ssd", np.zeros_like(char.offsets))):
        held = fit.replace(char, poses=np.asarray(poses, float), offsets=offsets)
        held = fit.solve_poses(model, data, held, fit.Variances(), iterations, trust_standard=False)
        diff = fit.posed(model, held) - np.nan_to_num(targets)
        out[f"heldout_rms_mm{suffix}"] = _rms_mm(diff, seen)
        out[f"heldout_rms_mm{suffix}_arm"] = _rms_mm(diff, seen & arm[None])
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
