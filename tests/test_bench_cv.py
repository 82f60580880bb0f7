"""Bench fit's cross-validated held-out poses, recomputed apart: the folds hold every varied pose
out once and never the standard one, the spread is numpy's mean and sample deviation, the
surface distance is a brute-force point-to-triangle distance, and the bench's fit and ppca
settings are the stages' click defaults (``settings_equal_run``)."""
from __future__ import annotations

import numpy as np
import pytest

from scanfit.bench import fit as bench_fit
from scanfit.bench import ppca as bench_ppca
from scanfit.errors import ScanfitError
from scanfit.stages import fit as fit_stage
from scanfit.stages import ppca as ppca_stage


def test_folds_cover_every_varied_pose_exactly_once():
    ids = tuple(f"s01-pose{i:02d}" for i in range(10))
    for n_folds in (1, 2, 3, 4, 9, 20):
        folds = bench_fit.pose_folds(ids, "s01-pose00", n_folds)
        held = [i for f in folds for i in f]
        assert sorted(held) == sorted(ids[1:]) and len(held) == len(set(held))
        assert len(folds) == min(n_folds, 9)
        assert max(map(len, folds)) - min(map(len, folds)) <= 1
    assert bench_fit.pose_folds(ids, "s01-pose00", 3)[0] == ("s01-pose01", "s01-pose04", "s01-pose07")
    # Leave-one-pose-out (the bench's default, None): one scan a fold, in scan order.
    assert all(len(f) == 1 for f in bench_fit.pose_folds(ids, "s01-pose00", 9))
    assert bench_fit.pose_folds(ids, "s01-pose00", None) == [(i,) for i in ids[1:]]
    assert bench_fit.CV_FOLDS is None
    with pytest.raises(ScanfitError):
        bench_fit.pose_folds(("only",), "only", 3)
    with pytest.raises(ScanfitError):
        bench_fit.pose_folds(ids, "s01-pose00", 0)


def test_cv_summary_is_numpys_mean_and_sample_std():
    rng = np.random.default_rng(3)
    keys = bench_fit.CV_FIGURES
    per_scan = {f"scan{h}": {k: float(v) for k, v in zip(keys, rng.uniform(2, 9, len(keys)))} for h in range(7)}
    per_scan["scan6"]["rms_mm"] = float("nan")  # a scan with no observed vertex
    out = bench_fit.cv_summary(per_scan)
    for key in keys:
        values = np.array([r[key] for r in per_scan.values()])
        values = values[~np.isnan(values)]
        assert out[key]["n"] == len(values)
        assert out[key]["mean"] == pytest.approx(np.mean(values))
        assert out[key]["std"] == pytest.approx(np.std(values, ddof=1))
    gains = [100 * (r["surface_rms_mm_arm"] / r["surface_rms_mm_ssd_arm"] - 1) for r in per_scan.values()]
    assert out["arm_gain_pct"]["mean"] == pytest.approx(np.mean(gains))
    assert out["arm_gain_pct"]["std"] == pytest.approx(np.std(gains, ddof=1))
    single = bench_fit.spread([4.0])
    assert single["mean"] == 4.0 and np.isnan(single["std"]) and single["n"] == 1


def _point_triangle_sq(p, a, b, c):
    """Squared distance from p to triangle abc, exactly: the plane foot when it falls inside,
    else the nearest of the three edges (each a clamped projection onto its segment)."""
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n)
    foot = p - np.dot(p - a, n) * n
    w = np.linalg.lstsq(np.column_stack([b - a, c - a]), foot - a, rcond=None)[0]
    if w.min() >= 0 and w.sum() <= 1:
        return float(np.dot(p - a, n) ** 2)
    best = np.inf
    for e0, e1 in ((a, b), (b, c), (c, a)):
        t = np.clip(np.dot(p - e0, e1 - e0) / np.dot(e1 - e0, e1 - e0), 0.0, 1.0)
        best = min(best, float(((e0 + t * (e1 - e0) - p) ** 2).sum()))
    return best


def test_surface_distance_matches_brute_force():
    rng = np.random.default_rng(1)
    body = rng.normal(size=(6, 3))
    triangles = np.array([[0, 1, 2], [1, 3, 2], [3, 4, 5], [0, 2, 5]])
    posed = rng.normal(size=(2, 5, 3))
    bodies = np.stack([body, body + [0.0, 0.0, 0.5]])
    got = bench_fit.surface_distances_sq(posed, bodies, triangles)
    assert got.shape == (2, 5)
    for h in range(2):
        for i in range(5):
            want = min(_point_triangle_sq(posed[h, i], *bodies[h][t]) for t in triangles)
            assert got[h, i] == pytest.approx(want, rel=1e-9, abs=1e-12)


def _click_default(command, name):
    return next(p.default for p in command.params if p.name == name)


def test_bench_settings_are_the_stages_defaults():
    stage_fit = tuple(int(x) for x in _click_default(fit_stage.command, "iterations").split(","))
    assert bench_fit.FIT_ITERATIONS == stage_fit
    assert _click_default(fit_stage.command, "keys_from") == "fitted"
    assert bench_fit.fit.FitSettings().keys_from_fitted_poses
    assert bench_ppca.PPCA_ITERATIONS == _click_default(ppca_stage.command, "iterations")
    # The sections' own defaults are those constants.
    import inspect
    assert inspect.signature(bench_fit.fit_section).parameters["iterations"].default == stage_fit
    assert (inspect.signature(bench_ppca.ppca_section).parameters["iterations"].default
            == _click_default(ppca_stage.command, "iterations"))


def _held_out_synthetic():
    """A synthetic character posed in three held-out scans (ids a, b, c): (bundle, model, true
    character, posed vertices (S, V, 3), faces, the held-out scans, the true character with its
    offsets zeroed: SSD alone)."""
    from dataclasses import replace
    from types import SimpleNamespace

    import fit_synthetic as fs

    from scanfit.learning import fit

    syn = fs.make(fs.template_bundle(), n_scans=3, hole_fraction=0.0)
    model, truth = syn.model, syn.truth
    posed = fit.posed(model, truth)
    held = SimpleNamespace(data=fit.FitData(posed, np.ones(posed.shape[:2]), None), scan_ids=("a", "b", "c"))
    ssd = replace(truth, offsets=np.zeros_like(truth.offsets))
    return syn.bundle, model, truth, posed, syn.bundle.template.faces, held, ssd


def test_fold_scores_vanish_on_the_truth_and_bound_the_baseline_by_its_correspondences():
    """The true character on its own posed surface scores zero; the SSD-alone one (offsets
    zeroed) scores more, and its distance to the surface is at most its distance to the true
    correspondences (which lie on that surface), recomputed here with trimesh at its own poses."""
    import trimesh

    from scanfit.learning import fit

    bundle, model, truth, posed, faces, held, ssd = _held_out_synthetic()
    arm = bench_fit.arm_mask(bundle)
    rows = bench_fit._fold_scores({"": (model, truth), "_ssd": (model, ssd)}, held, truth.poses, posed, faces, arm)
    assert set(rows) == {"a", "b", "c"}
    ssd_solved = fit.solve_poses(model, held.data, ssd, fit.Variances(), 10, trust_standard=False)
    ssd_posed = fit.posed(model, ssd_solved)
    for h, scan_id in enumerate(held.scan_ids):
        row = rows[scan_id]
        assert row["surface_rms_mm"] < 1e-3 and row["rms_mm"] < 1e-3
        assert row["surface_rms_mm_ssd"] > 0.1
        surface = trimesh.Trimesh(posed[h], faces, process=False)
        closest = trimesh.proximity.closest_point(surface, ssd_posed[h])[0]
        want = 1e3 * np.sqrt(((closest - ssd_posed[h]) ** 2).sum(axis=1).mean())
        assert row["surface_rms_mm_ssd"] == pytest.approx(want, rel=1e-6)
        want_arm = 1e3 * np.sqrt(((closest - ssd_posed[h])[arm] ** 2).sum(axis=1).mean())
        assert row["surface_rms_mm_ssd_arm"] == pytest.approx(want_arm, rel=1e-6)
        assert row["surface_rms_mm_ssd"] <= row["rms_mm_ssd"] + 1e-9


def test_region_summary_partitions_the_held_out_error_by_dominant_frame():
    """The regions of the dominant skinning frames partition the vertices; pooled over the
    scans, each region's RMS is recomputed from the surface distances and the shares of each
    character's squared error add up to 100 %."""
    from scanfit.learning import fit

    bundle, model, truth, posed, faces, held, ssd = _held_out_synthetic()
    regions = bench_fit.dominant_regions(model, truth.weights, bundle.influence_names)
    assert np.array_equal(sum(m.astype(int) for m in regions.values()), np.ones(len(posed[0]), int))
    rows = bench_fit._fold_scores({"": (model, truth), "_ssd": (model, ssd)}, held, truth.poses, posed, faces,
                                  bench_fit.arm_mask(bundle), regions=regions)
    summary = bench_fit.cv_summary(rows)["regions"]
    assert set(summary) == set(regions)
    ssd_posed = fit.posed(model, fit.solve_poses(model, held.data, ssd, fit.Variances(), 10, trust_standard=False))
    distances = bench_fit.surface_distances_sq(ssd_posed, posed, faces)
    for name, mask in regions.items():
        want = 1e3 * np.sqrt(distances[:, mask].mean())
        assert summary[name]["surface_rms_mm_ssd"] == pytest.approx(want, rel=1e-6)
        assert summary[name]["surface_rms_mm"] < 1e-3
    assert sum(r["share_pct_ssd"] for r in summary.values()) == pytest.approx(100.0)
    assert max(r["share_pct_ssd"] for r in summary.values()) < 100.0


def test_train_scores_are_the_fitted_poses_distances_to_the_true_surfaces():
    """On its training scans a character is scored in its own poses (no pose fit): the true
    character on its own surfaces scores zero, the SSD-alone one its trimesh distance; the
    summary pools them, per region too."""
    import trimesh

    from scanfit.learning import fit

    bundle, model, truth, posed, faces, held, ssd = _held_out_synthetic()
    regions = bench_fit.dominant_regions(model, truth.weights, bundle.influence_names)
    pairs = {"": (model, truth), "_ssd": (model, ssd)}
    train = bench_fit.train_scores(pairs, posed, faces, held.scan_ids, regions)
    ssd_posed = fit.posed(model, ssd)  # the SSD-alone character at the true poses, unfitted
    distances = []
    for h, scan_id in enumerate(held.scan_ids):
        closest = trimesh.proximity.closest_point(trimesh.Trimesh(posed[h], faces, process=False), ssd_posed[h])[0]
        distances.append(((closest - ssd_posed[h]) ** 2).sum(axis=1))
        assert train[scan_id]["train_surface_rms_mm"] < 1e-3
        assert train[scan_id]["train_surface_rms_mm_ssd"] == pytest.approx(1e3 * np.sqrt(distances[-1].mean()), rel=1e-6)
    rows = bench_fit._fold_scores(pairs, held, truth.poses, posed, faces, bench_fit.arm_mask(bundle), regions=regions)
    summary = bench_fit.cv_summary(rows, {f"s:0:{i}": r for i, r in train.items()})
    assert summary["train_surface_rms_mm_ssd"]["n"] == 3
    assert summary["train_surface_rms_mm_ssd"]["mean"] == pytest.approx(
        np.mean([1e3 * np.sqrt(d.mean()) for d in distances]), rel=1e-6)
    distances = np.stack(distances)
    for name, mask in regions.items():
        assert summary["regions"][name]["train_surface_rms_mm_ssd"] == pytest.approx(
            1e3 * np.sqrt(distances[:, mask].mean()), rel=1e-6)
        assert summary["regions"][name]["train_surface_rms_mm"] < 1e-3
