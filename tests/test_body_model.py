"""The body model of eq. 13 and its real-time posing: against the fit's reference posing
(:func:`scanfit.learning.fit.posed`), the character layout, float32, save/load and bad input."""
from __future__ import annotations

from dataclasses import replace

import fit_synthetic as fs
import numpy as np
import pytest

from scanfit.body import model as body_model
from scanfit.bench.pose import Baseline
from scanfit.body.model import BodyModel
from scanfit.body.skeleton import forward_kinematics, local_rotations
from scanfit.errors import ScanfitError
from scanfit.io.artifacts import load_model, model_datasets, write_artifact
from scanfit.learning import fit


@pytest.fixture(scope="module")
def syn():
    syn = fs.make(fs.template_bundle(), n_scans=5, pose_scale=0.4)
    skel = syn.model.skeleton
    # Carrying angles and bone lengths away from rest, so the bone-dependent precomputation counts.
    bones = skel.rest_bones() * 1.03
    for k, name in enumerate(skel.bone_dof_names):
        if name.endswith("carrying"):
            bones[k] = 0.1 * (1 + k % 3)
    syn.truth = replace(syn.truth, bones=bones)
    return syn


def _model(syn) -> BodyModel:
    t = syn.bundle.template
    return fit.body_model_of(syn.model, syn.truth, t.faces, syn.bundle.influence_names, t.hash,
                                    fit.Variances(v=2e-6), "s00", 1.7, 70.0)


def test_k0_model_poses_as_the_fit(syn):
    model = _model(syn)
    assert model.n_latent == 0 and model.subject_ids == ("s00",)
    reference = fit.posed(syn.model, syn.truth)
    x = model.subject("s00")
    np.testing.assert_allclose(model.pose(x, syn.truth.poses), reference, rtol=0, atol=1e-12)
    np.testing.assert_allclose(model.pose(x, syn.truth.poses[2]), reference[2], rtol=0, atol=1e-12)
    dress, bones, offsets = model.character(x)
    np.testing.assert_array_equal(dress, syn.truth.dress)
    np.testing.assert_array_equal(bones, syn.truth.bones)
    np.testing.assert_array_equal(offsets, syn.truth.offsets)


def test_latent_model_poses_its_character(syn):
    """K = 3 with random components: pose(x, q) is the fit's posing of character(x); the layout
    of c is [dress | bones | offsets] and batched identities pose one per row."""
    base = _model(syn)
    rng = np.random.default_rng(1)
    n_v, n_b = base.n_vertices, syn.model.skeleton.n_bone_dofs
    scale = np.concatenate([np.full(3 * n_v, 5e-3), np.full(n_b, 1e-2), np.full(len(base.mean) - 3 * n_v - n_b, 2e-3)])
    w = rng.normal(size=(len(base.mean), 3)) * scale[:, None]
    w[3 * n_v + n_b:, 2] = 0.0
    model = replace(base, components=w, offset_components=2, subject_latents=np.zeros((1, 3)))
    xs = rng.normal(size=(2, 3))
    q = syn.truth.poses[:2]
    got = model.pose(xs, q)
    for p, x in enumerate(xs):
        dress, bones, offsets = model.character(x)
        c = w @ x + base.mean
        np.testing.assert_array_equal(dress.ravel(), c[:3 * n_v])
        char = replace(syn.truth, dress=dress, bones=bones, offsets=offsets, poses=q[p:p + 1])
        np.testing.assert_allclose(got[p], fit.posed(syn.model, char)[0], rtol=0, atol=1e-12)
    assert model.character(xs)[0].shape == (2, n_v, 3)


def test_float32_path_is_within_a_micrometre(syn):
    model = _model(syn)
    ident = model.identity(model.subject("s00"), dtype=np.float32)
    got = ident.pose(syn.truth.poses)
    assert got.dtype == np.float32
    reference = fit.posed(syn.model, syn.truth)
    err = np.abs(got - reference).max()
    assert 0 < err < 1e-5
    single = ident.pose(syn.truth.poses[1])
    assert single.dtype == np.float32 and np.abs(single - reference[1]).max() < 1e-5


def test_plain_numpy_baseline_poses_as_the_model(syn):
    """The bench's plain-numpy eq. 1 + correctives (dense blend and weights) and the real-time
    path give the same meshes, for a latent identity with offsets and carrying angles, one pose
    and a batch crossing the pose blocks; the compiled kinematics give the skeleton's frames."""
    base = _model(syn)
    rng = np.random.default_rng(4)
    w = rng.normal(size=(len(base.mean), 2)) * 2e-3
    model = replace(base, components=w, offset_components=2, subject_latents=np.zeros((1, 2)))
    x = rng.normal(size=2)
    q = np.repeat(syn.truth.poses, body_model.POSE_BLOCK // 4, axis=0)
    reference = Baseline(model, x).pose(q)
    extent = np.ptp(reference, axis=1).max()
    ident = model.identity(x)
    assert np.abs(ident.pose(q) - reference).max() < 1e-12 * extent
    assert np.abs(ident.pose(q[3]) - reference[3]).max() < 1e-12 * extent
    assert np.abs(ident.offsets).max() > 1e-4                  # the correctives do move the mesh
    frames, rotations = ident.frames(q)
    np.testing.assert_allclose(frames, forward_kinematics(model.skeleton, q, ident.bones), rtol=0, atol=1e-14)
    np.testing.assert_allclose(rotations, local_rotations(model.skeleton, q), rtol=0, atol=1e-14)


def test_batches_larger_than_a_block_match_single_poses(syn):
    model = _model(syn)
    ident = model.identity(model.subject("s00"))
    q = np.repeat(syn.truth.poses, (body_model.POSE_BLOCK // 5) + 2, axis=0)
    assert len(q) > body_model.POSE_BLOCK
    batch = ident.pose(q)
    np.testing.assert_allclose(batch[-1], ident.pose(q[-1]), rtol=0, atol=1e-14)


def test_every_block_and_vertex_run_boundary(syn, monkeypatch):
    """Small pose blocks and vertex runs, none dividing its total: every pose of the batch is
    still the fit's posing, in float64 and float32, and the runs cover every vertex once."""
    monkeypatch.setattr(body_model, "POSE_BLOCK", 7)
    monkeypatch.setattr(body_model, "RUN_LENGTH", 37)
    model = _model(syn)
    assert model.n_vertices % 37 and len(syn.truth.poses) == 5
    runs = model._skin_runs
    assert runs.length.max() == 37 and runs.length.min() < 37
    np.testing.assert_array_equal(np.sort(runs.vertex), np.arange(model.n_vertices))
    assert runs.length.sum() == model.n_vertices
    q = np.concatenate([syn.truth.poses] * 3)                               # 15 poses: blocks 7, 7, 1
    reference = np.concatenate([fit.posed(syn.model, syn.truth)] * 3)
    exact = model.identity(model.subject("s00"))
    np.testing.assert_allclose(exact.pose(q), reference, rtol=0, atol=1e-12)
    for one, expected in zip(q[:5], reference):
        np.testing.assert_allclose(exact.pose(one), expected, rtol=0, atol=1e-12)
    fast = model.identity(model.subject("s00"), dtype=np.float32)
    assert np.abs(fast.pose(q) - reference).max() < 1e-5


def test_round_trip_through_the_model_artifact(syn, tmp_path):
    model = _model(syn)
    path = write_artifact(tmp_path / "model.h5", "model", model_datasets(model), template_hash=model.template_hash,
                          attributes={"status": "complete"})
    back = load_model(path, template_hash=model.template_hash)
    assert back.joint_names == model.joint_names and back.subject_ids == ("s00",)
    np.testing.assert_array_equal(back.mean, model.mean)
    np.testing.assert_array_equal(back.variances, model.variances)
    assert back.subject_height[0] == 1.7 and back.subject_weight[0] == 70.0 and back.components.shape == (len(model.mean), 0)
    np.testing.assert_allclose(back.pose(np.zeros(0), syn.truth.poses), model.pose(np.zeros(0), syn.truth.poses),
                               rtol=0, atol=1e-12)
    np.testing.assert_array_equal(back.correctives.linear, model.correctives.linear)
    with pytest.raises(ScanfitError, match="not the current template"):
        load_model(path, template_hash="0" * 64)


def test_a_model_artifact_without_the_linear_part_poses_with_gaussians_alone(syn, tmp_path):
    """Artifacts written before the RBFs had a linear part hold Gaussians alone, and load so."""
    model = _model(syn)
    data = model_datasets(model)
    del data["correctives/linear"]
    path = write_artifact(tmp_path / "old.h5", "model", data, template_hash=model.template_hash)
    back = load_model(path)
    assert back.correctives.linear is None
    gaussians = replace(model, correctives=replace(model.correctives, linear=None))
    q = syn.truth.poses
    np.testing.assert_allclose(back.pose(np.zeros(0), q), gaussians.pose(np.zeros(0), q), rtol=0, atol=1e-12)
    assert np.abs(back.pose(np.zeros(0), q) - model.pose(np.zeros(0), q)).max() > 1e-6


def test_damaged_model_artifact_is_refused(syn, tmp_path):
    model = _model(syn)
    data = model_datasets(model)
    data["mean"] = data["mean"][:-3]
    path = write_artifact(tmp_path / "model.h5", "model", data, template_hash=model.template_hash)
    with pytest.raises(ScanfitError, match="model.h5: damaged model artifact"):
        load_model(path)


def test_bad_pose_and_identity_sizes_raise(syn):
    model = _model(syn)
    n_q = syn.model.skeleton.n_pose_dofs
    with pytest.raises(ScanfitError, match=f"q must have {n_q} values"):
        model.pose(np.zeros(0), np.zeros(n_q - 1))
    with pytest.raises(ScanfitError, match="identity x must have 0 values"):
        model.pose(np.zeros(2), np.zeros(n_q))
    with pytest.raises(ScanfitError, match="no subject"):
        model.subject("nobody")


def test_an_identity_with_its_dress_pose_poses_as_the_fit_with_its_recentring(syn):
    """The real-time path folds an identity's recentring into its keys once: it agrees with
    :func:`scanfit.body.correctives.rbf_weights` and the fit's posing of the recentred
    character, in float64 and float32, and its correctives vanish in its dress pose."""
    from scanfit.body import correctives as cv

    model = _model(syn)
    skel, corr = syn.model.skeleton, model.correctives
    dress_pose = syn.truth.poses[1]
    rec = cv.recentring(corr, skel, dress_pose)
    char = replace(syn.truth, recentring=rec)
    x = model.subject("s00")
    ident = model.identity(x, dress_pose=dress_pose)
    q = syn.truth.poses
    np.testing.assert_allclose(ident.pose(q), fit.posed(syn.model, char), rtol=0, atol=1e-12)
    omega, _ = cv.rbf_weights(corr, skel, q, derivatives=False, recentring=rec)
    np.testing.assert_allclose(ident.rbf_weights(ident.frames(q)[1]), omega, rtol=0, atol=1e-12)
    assert np.abs(ident.pose(q) - model.identity(x).pose(q)).max() > 1e-5
    # In its dress pose the offsets vanish: the pose is the dress shape skinned alone.
    skinned = body_model.Identity.build(model, ident.dress, ident.bones, np.zeros_like(ident.offsets))
    np.testing.assert_allclose(ident.pose(dress_pose), skinned.pose(dress_pose), rtol=0, atol=1e-12)
    fast = model.identity(x, dtype=np.float32, dress_pose=dress_pose)
    assert np.abs(fast.pose(q) - ident.pose(q)).max() < 1e-5


def test_a_training_subject_poses_with_its_stored_dress_pose_through_the_artifact(syn, tmp_path):
    model = replace(_model(syn), subject_dress_poses=syn.truth.poses[2:3].copy())
    path = write_artifact(tmp_path / "model.h5", "model", model_datasets(model), template_hash=model.template_hash,
                          attributes={"status": "complete"})
    back = load_model(path)
    np.testing.assert_array_equal(back.subject_dress_poses, syn.truth.poses[2:3])
    np.testing.assert_array_equal(back.dress_pose("s00"), syn.truth.poses[2])
    q = syn.truth.poses
    expected = model.identity(model.subject("s00"), dress_pose=syn.truth.poses[2]).pose(q)
    np.testing.assert_allclose(back.subject_identity("s00").pose(q), expected, rtol=0, atol=1e-12)
    # A model without dress poses (or a NaN row) uses the shared zero keys.
    plain = load_model(write_artifact(tmp_path / "plain.h5", "model", model_datasets(_model(syn)),
                                      template_hash=model.template_hash))
    assert plain.dress_pose("s00") is None
    np.testing.assert_allclose(plain.subject_identity("s00").pose(q), plain.identity(plain.subject("s00")).pose(q),
                               rtol=0, atol=0)
    with pytest.raises(ValueError, match="dress poses do not match"):
        replace(model, subject_dress_poses=np.zeros((2, q.shape[1])))


def test_a_model_artifact_of_the_previous_version_is_refused(syn, tmp_path):
    import h5py

    model = _model(syn)
    path = write_artifact(tmp_path / "model.h5", "model", model_datasets(model), template_hash=model.template_hash)
    with h5py.File(path, "r+") as h5:
        h5.attrs["schema_version"] = 2
        del h5["subjects/dress_poses"]
    with pytest.raises(ScanfitError, match=r"model.h5: model schema version 2 is not the supported version 3; "
                                           r"re-run the stage that made it"):
        load_model(path)
