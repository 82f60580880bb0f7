"""bench ppca's Fig. 5 pieces: the borrowed poses, the skinning's push of dress displacements,
and the world's novel poses reproducing its own posing."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
from fit_synthetic import make, template_bundle

from scanfit.bench import ppca as bp
from scanfit.body.model import BodyModel
from scanfit.body.template_build import build_template
from scanfit.errors import ScanfitError
from scanfit.geometry import mesh
from scanfit.io.assets import default_assets
from scanfit.io.inputs import ScanEntry, Subject
from scanfit.learning import fit
from scanfit.world.build import Preset, build_world
from scanfit.world.novel import body_triangles, scanned_pose, transferred_poses
from scanfit.world.scanner import ScannerConfig

TINY = Preset("tiny", (3,), 1, replace(ScannerConfig(), edge_m=0.015, surface_samples_per_m2=100_000.0))


def test_novel_pose_scans_leave_out_the_standard_and_the_two_pose_kinds():
    scans = tuple(ScanEntry(i, Path(f"{i}.ply"), Path(f"{i}.csv"))
                  for i in ("s00_standing", "s00_seated", "s00_pose02-bent-elbows", "s00_pose03-any"))
    many = Subject("s00", scans, "s00_standing")
    assert bp.novel_pose_scans(many) == ("s00_pose02-bent-elbows", "s00_pose03-any")


def test_linear_parts_carry_a_dress_displacement_into_each_pose():
    s = make(template_bundle(), n_scans=3, pose_scale=0.5)
    linear = bp._linear_parts(s.model, s.truth.bones, s.truth.weights, s.truth.poses)
    delta = np.random.default_rng(1).normal(0.0, 1e-2, s.truth.dress.shape)
    moved = fit.posed(s.model, replace(s.truth, dress=s.truth.dress + delta)) - fit.posed(s.model, s.truth)
    # LBS is affine in the dress shape: the push is exact, not a linearisation.
    np.testing.assert_allclose(moved, np.einsum("pvab,vb->pva", linear, delta), atol=1e-12)
    assert np.abs(moved).max() > 1e-2


def test_best_offsets_recover_the_true_offsets_of_noise_free_poses():
    s = make(template_bundle(), n_scans=4, pose_scale=0.5, noise_m=0.0, hole_fraction=0.0, pose_error=0.0)
    truth = fit.posed(s.model, s.truth)
    data = fit.FitData(truth, np.ones(truth.shape[:2]), None)
    # The truth's dress, bones, weights and poses with no correctives: what enveloping alone gives.
    start = replace(s.truth, offsets=np.zeros_like(s.truth.offsets))
    best = bp._best_offsets(s.model, data, start, iterations=2)
    rms = lambda char: float(np.sqrt(((fit.posed(s.model, char) - truth) ** 2).sum(axis=-1).mean()))
    assert rms(start) > 1e-3
    # The truth's own offsets fit exactly; the solved ones all but that (eq. 11 pulls on them,
    # and keys far from these poses stay undetermined), without the poses drifting.
    assert rms(best) < 0.05 * rms(start)
    assert np.abs(best.poses - s.truth.poses).max() < 1e-2


def _hand_built_model(seed: int, latents: np.ndarray):
    """A two-component model laid out by hand on a synthetic template: c̄ = [v̄ | b | k̄] and two
    components that move every part, subjects "a", "b", ... at ``latents`` (S, 2). Returns the
    model, c̄, W, k̄ (N, 3) and the number of template vertices."""
    s = make(template_bundle(), n_scans=3, pose_scale=0.5)
    model, t = s.model, s.bundle.template
    rng = np.random.default_rng(seed)
    k_bar = rng.normal(0.0, 1e-3, (model.correctives.n_offsets, 3))
    mean = np.concatenate([t.vertices.ravel(), model.skeleton.rest_bones(), k_bar.ravel()])
    components = rng.normal(0.0, 1e-3, (len(mean), 2))
    n_s = len(latents)
    body = BodyModel(model.skeleton, t.faces, fit.weight_matrix(model, s.truth.weights), model.skeleton.joint_names,
                     model.correctives, mean, components, 2, fit.Variances().as_array(), tuple("ab"[:n_s]), latents,
                     np.full(n_s, np.nan), np.full(n_s, np.nan), s.bundle.hash)
    return body, mean, components, k_bar, len(t.vertices)


def test_offset_variant_models_keep_the_shape_and_drop_the_offsets():
    body, mean, components, k_bar, n_v = _hand_built_model(5, np.zeros((1, 2)))
    n_k = len(k_bar)
    x = np.array([0.7, -1.3])
    # c = W x + c̄ by hand, split [v̄ | b | k].
    c = mean + components @ x
    dress, bones, offsets = c[:3 * n_v], c[3 * n_v:-3 * n_k], c[-3 * n_k:]
    assert bp.offset_variant_model(body, "ours") is body
    for name, want in (("mean_k", k_bar.ravel()), ("ssd", np.zeros(3 * n_k))):
        d, b, k = bp.offset_variant_model(body, name).character(x)
        np.testing.assert_allclose(d.ravel(), dress, rtol=0, atol=1e-15)
        np.testing.assert_allclose(b, bones, rtol=0, atol=1e-15)
        np.testing.assert_array_equal(k.ravel(), want)
    assert np.abs(offsets - k_bar.ravel()).max() > 1e-5
    with pytest.raises(ValueError, match="unknown variant 'nope'"):
        bp.offset_variant_model(body, "nope")


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("world") / "tiny"
    build_world(folder, TINY, seed=5, progress=False)
    return folder


def test_transferred_poses_reproduce_the_worlds_own_scans(world):
    template = build_template(default_assets())
    scans = ("s00_pose02-bent-elbows", "s00_seated")
    own = transferred_poses(world, 0, template, scans)
    other = transferred_poses(world, 1, template, scans)
    for scan, pose, moved in zip(scans, own, other):
        with h5py.File(world / "truth" / "scans" / f"{scan}.h5", "r") as h5:
            placement, truth = h5["placement"][()], h5["correspondence"][()]
            markers = h5["markers/true"][()]
        place = lambda x: x @ placement[:3, :3].T + placement[:3, 3]  # noqa: E731
        assert pose.name == scan
        np.testing.assert_allclose(place(pose.correspondence), truth, atol=1e-9)
        np.testing.assert_allclose(place(pose.markers), markers, atol=1e-9)
        np.testing.assert_array_equal(pose.body[template.source_vertex], pose.correspondence)
        # The truth's pose-dependent targets are on: the bent elbow / seated body differs from
        # the rest shape merely skinned, by a few millimetres at most vertices.
        change = np.linalg.norm(pose.correspondence - pose.enveloped, axis=1)
        assert 1e-3 < change.max() < 0.06
        # Another subject in the same pose: the same joint angles, another body.
        assert np.abs(moved.correspondence - pose.correspondence).max() > 5e-3
        # The template vertices lie on the posed body's own surface.
        closest = mesh.closest_points(pose.body, body_triangles(), pose.correspondence[:200])[0]
        np.testing.assert_allclose(closest, pose.correspondence[:200], atol=1e-9)
    # Their pose-dependent deformations differ (the bulges scale with identity), and not at all
    # from themselves.
    assert all(d.max() == 0 for d in bp.pose_dependent_difference(own, own))
    assert all(d.max() > 1e-6 for d in bp.pose_dependent_difference(other, own))


def test_identity_free_truth_carries_the_mean_deformation_of_the_others(world):
    template = build_template(default_assets())
    scans = ("s00_pose02-bent-elbows", "s00_seated")
    own, other = transferred_poses(world, 0, template, scans), transferred_poses(world, 1, template, scans)
    for p0, p1 in zip(own, other):
        # The whole body posed without its targets is the enveloped correspondences' body.
        np.testing.assert_array_equal(p1.enveloped_body[template.source_vertex], p1.enveloped)
        free = bp.identity_free(p1, [p0])
        # Subject 1's enveloping with subject 0's pose-dependent deformation, vertex by vertex.
        for v in (0, 1234, len(template.vertices) - 1):
            want = p1.enveloped[v] + (p0.correspondence[v] - p0.enveloped[v])
            np.testing.assert_allclose(free.correspondence[v], want, atol=1e-12)
        np.testing.assert_allclose(free.body - p1.enveloped_body, p0.body - p0.enveloped_body, atol=1e-12)
        np.testing.assert_array_equal(free.markers, p1.markers)
        # Over both subjects the deformation is their average; over itself nothing changes.
        both = bp.identity_free(p1, [p0, p1])
        np.testing.assert_allclose(2.0 * (both.correspondence - p1.enveloped),
                                   (p0.correspondence - p0.enveloped) + (p1.correspondence - p1.enveloped),
                                   atol=1e-12)
        np.testing.assert_allclose(bp.identity_free(p1, [p1]).body, p1.body, atol=1e-12)
        assert np.abs(free.correspondence - p1.correspondence).max() > 1e-4


def test_scanned_pose_of_a_missing_scan_is_a_clear_error(world):
    with pytest.raises(ScanfitError, match="no truth for scan 's00_nowhere'"):
        scanned_pose(world, "s00_nowhere")


def test_offset_variants_give_mean_k_the_models_mean_offsets_for_everyone():
    latents = np.array([[1.0, -0.5], [0.3, 2.0]])
    body, mean, components, k_bar, _ = _hand_built_model(4, latents)
    n_k = len(k_bar)
    own = {sid: (mean + components @ x)[-3 * n_k:].reshape(n_k, 3) for sid, x in zip("ab", latents)}
    for sid in "ab":
        variants = bp.offset_variants(body, sid, "b", character_offsets=k_bar * 2)
        assert list(variants) == ["ours", "ssd", "mean_k", "single_person", "single_character"]
        np.testing.assert_allclose(variants["mean_k"], k_bar, atol=1e-15)
        np.testing.assert_allclose(variants["ours"], own[sid], atol=1e-15)
        np.testing.assert_allclose(variants["single_person"], own["b"], atol=1e-15)
        assert not variants["ssd"].any()
        np.testing.assert_array_equal(variants["single_character"], k_bar * 2)
    assert "single_character" not in bp.offset_variants(body, "a", "b")
