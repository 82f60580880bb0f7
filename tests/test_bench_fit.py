"""Bench fit's held-out figures on a synthetic character: the per-scan split agrees with the
pooled figure, and the farthest-from-the-keys joint is the one a test pose turns out of range."""
from __future__ import annotations

from dataclasses import replace

import fit_synthetic as fs
import numpy as np

from scanfit.bench.fit import arm_mask, heldout_figures
from scanfit.body import correctives as cv
from scanfit.learning import fit


def test_heldout_per_scan_splits_the_pooled_figure_and_names_the_far_joint():
    syn = fs.make(fs.template_bundle(), n_scans=3)
    model, truth, data = syn.model, syn.truth, syn.data
    poses = truth.poses.copy()
    poses[2, model.skeleton.pose_dof_names.index("elbow_r.flexion")] += 1.5
    targets = fit.posed(model, replace(truth, poses=poses))
    arm = arm_mask(syn.bundle)
    ids = ("a", "b", "c")
    chars = {"": truth, "_k0": replace(truth, offsets=np.zeros_like(truth.offsets))}
    out = heldout_figures(model, chars, targets, data.confidence, poses, arm, ids)
    per = out["heldout_per_scan"]
    assert set(per) == set(ids)
    seen = fit.FitData(targets, data.confidence, None).data_weights(False) > 0
    for suffix in chars:
        counts = np.array([(seen[h] & arm).sum() for h in range(3)])
        pooled = np.sqrt((np.array([per[i][f"rms_mm{suffix}_arm"] for i in ids]) ** 2 * counts).sum() / counts.sum())
        assert np.isclose(pooled, out[f"heldout_rms_mm{suffix}_arm"], rtol=1e-9)
    # The true character at its own (noise-free) poses: nothing left to fit.
    assert out["heldout_rms_mm_arm"] < 1e-3
    assert per["c"]["farthest_joint"] == "elbow_r"
    angle = np.degrees(cv.nearest_key_angles(model.correctives, model.skeleton, poses[2:])[0])
    assert np.isclose(per["c"]["farthest_key_deg"], angle.max(), atol=0.5)
    assert per["c"]["farthest_key_deg"] > np.degrees(model.correctives.width.max())
