"""A synthetic character for the fit tests: our own model (known v̄, b, s, k) posed at known q
with noise, on a coarse template. Recovering it is a legitimate test of the fit's
gradients, block solvers and schedule (not of the model's realism)."""
from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import numpy as np

from scanfit.io.assets import default_assets
from scanfit.learning import fit
from scanfit.learning import skin_weights as sw
from scanfit.pipeline.template import build_bundle


@dataclass
class Synthetic:
    bundle: object
    model: fit.Model
    truth: fit.Character
    data: fit.FitData
    start: fit.Character


@functools.lru_cache(maxsize=None)
def template_bundle(vertices: int = 1500):
    """A coarse template, built once per test run."""
    return build_bundle(default_assets(), vertices)


def make(bundle, n_scans: int = 4, pose_scale: float = 0.2, noise_m: float = 5e-4,
         offset_m: float = 4e-3, pose_error: float = 0.02, bone_scale: float = 1.0, seed: int = 0,
         hole_fraction: float = 0.1) -> Synthetic:
    """Scans of a known character: standard scan 0 near the zero pose, the others random
    within ``pose_scale`` rad per DOF; smooth offsets of about ``offset_m``; holes (confidence
    0) on a random ``hole_fraction`` of each non-standard scan; the start has the true
    weights, bones scaled by ``bone_scale``, poses off by ``pose_error`` rad, zero offsets, and the dress
    from the standard scan (§4.1.3)."""
    rng = np.random.default_rng(seed)
    skel, t = bundle.skeleton, bundle.template
    q = rng.normal(scale=pose_scale, size=(n_scans, skel.n_pose_dofs))
    q[0] *= 0.1
    q[:, :3] = rng.normal(scale=0.05, size=(n_scans, 3))
    q = fit.normalised_quaternions(skel, q)
    model = fit.keyed_model(bundle, q)
    corr = model.correctives
    dense = sw.skinning_weights(t.vertices, t.umbrella, bundle.influence, skel).toarray()
    rows = np.repeat(np.arange(t.n_vertices), np.diff(model.pattern.indptr))
    weights = dense[rows, model.pattern.indices]
    # Smooth offsets: a few low-frequency waves of the dress position, one phase per key.
    x = t.vertices[corr.offset_vertex]
    phase = rng.uniform(0, 2 * np.pi, size=(corr.n_keys, 3))[corr.offset_key]
    offsets = offset_m * np.sin(6.0 * x[:, [1, 2, 0]] + phase)
    truth = fit.symmetrised(model, fit.Character(t.vertices.copy(), skel.rest_bones(), q, weights, offsets))
    clean = fit.posed(model, truth)
    confidence = rng.uniform(0.5, 1.0, size=clean.shape[:2])
    confidence[1:][rng.random(size=confidence[1:].shape) < hole_fraction] = 0.0
    targets = clean + rng.normal(scale=noise_m, size=clean.shape)
    data = fit.FitData(targets, confidence, 0)
    poses0 = fit.normalised_quaternions(skel, q + rng.normal(scale=pose_error, size=q.shape))
    bones0 = skel.rest_bones() * bone_scale
    start = fit.Character(np.zeros_like(t.vertices), bones0, poses0, weights, np.zeros_like(offsets))
    start = fit.symmetrised(model, replace(start, dress=fit.initial_dress(model, data, bones0, poses0, weights)))
    return Synthetic(bundle, model, truth, data, start)
