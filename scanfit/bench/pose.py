"""Bench figures of the real-time posing path (paper §6) on the world's template.

The real-time path is :meth:`BodyModel.identity` (everything that depends only on x,
precomputed once) then :meth:`Identity.pose`, in float32 (``dtype=np.float32``); its largest
difference from the float64 path is ``float32_max_error_um``. The section runs in a spawned
child process with one BLAS thread (:func:`scanfit.workers.single_thread_pool`), and
times are that process's CPU seconds (``time.process_time``), so that other jobs on a shared
machine do not count (a second BLAS thread waiting for a busy core would count its spinning);
the ``*_wall`` figures are wall-clock, and ``load_average`` says how busy the machine was.

- ``ms_per_mesh``: one pose per call (median over the world's IK poses, repeated; ``_least``
  the fastest call, nearer what an idle machine gives); ``ms_per_mesh_float64`` the same in
  float64;
- ``meshes_per_s_batch``: :data:`BATCH` poses in one call (median over :data:`BATCH_REPEATS`
  calls; ``_best`` the fastest); ``meshes_per_s_batch_float64`` the same in float64;
- ``identity_ms``: precomputing one identity (character(x) and its posing structure);
- ``peak_rss_mb``: the child's own peak resident memory after the batches (the section alone);
- ``baseline_ms_per_mesh``: the same eq. 1 + correctives in plain numpy (:class:`Baseline`:
  dense key blend and dense skinning weights, one BLAS product each, float64), one pose per
  call as ``ms_per_mesh_float64``, in the same run; ``baseline_max_rel_error`` its largest
  difference from the model's float64 meshes over the batch's first :data:`CHECKED` poses,
  relative to the meshes' extent (a check that both compute the same function), and
  ``speedup_vs_baseline_float64`` the baseline's time over ``ms_per_mesh_float64``.

The model is ``model.h5`` under ``<world>/work/bench`` when the ppca section made it, else a
K = 0 model from the fit section's character, else one from the template, the initial weights
and correctives keyed on the IK poses with zero offsets (the same sizes and sparsity, so the
same cost). The batch poses blend pairs of the world's IK poses at random.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from scanfit.bench.processes import own_peak_rss_gb
from scanfit.body.model import BodyModel
from scanfit.body.skeleton import forward_kinematics, local_rotations
from scanfit.body.skinning import rigid_inverse
from scanfit.io.artifacts import load_character, load_model, load_template, load_weights
from scanfit.io.skeletons import read_poses
from scanfit.learning import fit
from scanfit.workers import single_thread_pool

BATCH = 1000
BATCH_REPEATS = 3
SINGLE_REPEATS = 5
CHECKED = 100      # batch poses whose float32 meshes are compared with float64


def bench_model(folder: Path) -> tuple[BodyModel, str, np.ndarray]:
    """(model, where it came from, IK poses (S, Q) of the world's scans) from the artifacts in
    ``folder`` (a world's work/bench); raises FileNotFoundError naming what is missing."""
    needed = [folder / n for n in ("template.h5", "weights.h5", "skeletons.h5")]
    missing = [str(p) for p in needed if not p.is_file()]
    if missing:
        raise FileNotFoundError(", ".join(missing))
    bundle = load_template(needed[0])
    poses = np.stack([p.q for p in read_poses(needed[2], bundle).values()])
    t = bundle.template
    if (folder / "model.h5").is_file():
        return load_model(folder / "model.h5", bundle.hash), "model.h5", poses
    characters = sorted(folder.glob("character_*.h5"))
    if characters:
        corr, state, _, _ = load_character(characters[0], bundle)
        fit_model, char, source = fit.template_model(bundle, corr), state.char, characters[0].name
    else:
        fit_model, char, source = fit.keyed_model(bundle, poses), None, "template + weights, zero offsets"
    if char is None:
        weights = load_weights(needed[1], bundle)
        rows = np.repeat(np.arange(t.n_vertices), np.diff(fit_model.pattern.indptr))
        char = fit.Character(t.vertices, bundle.skeleton.rest_bones(), poses,
                             np.asarray(weights[rows, fit_model.pattern.indices]).ravel(),
                             np.zeros((fit_model.correctives.n_offsets, 3)))
    return (fit.body_model_of(fit_model, char, t.faces, bundle.influence_names, bundle.hash),
            source, poses)


class Baseline:
    """Eq. 2 then eq. 1 for one identity of ``model`` in plain numpy, the reference the
    real-time path is timed against: RBF values from the joints' relative rotations, the key
    blend as one dense (P, C) x (C, 3V) product, the skinning transforms blended by the dense
    (V, J) weights, all float64. What depends on x alone is precomputed, as the model does."""

    def __init__(self, model: BodyModel, x: np.ndarray):
        self.model = model
        self.dress, self.bones, offsets = model.character(np.asarray(x, dtype=np.float64))
        corr = model.correctives
        dense = np.zeros((corr.n_keys, model.n_vertices, 3))
        np.add.at(dense, (corr.offset_key, corr.offset_vertex), offsets)
        self.offsets = dense.reshape(corr.n_keys, -1)                              # (C, 3V)
        self.weights = model.weights.toarray()                                     # (V, J)
        self.inverse_dress = rigid_inverse(
            forward_kinematics(model.skeleton, model.skeleton.zero_pose()[None], self.bones)[0])

    def rbf_weights(self, q: np.ndarray) -> np.ndarray:
        """omega (P, C) of eq. 2 for poses q (P, Q): Gaussians of the chordal distance to each
        key, the interpolation matrix, plus the linear part on [1, vec(R_j - I)]."""
        corr = self.model.correctives
        rot = local_rotations(self.model.skeleton, q)[:, corr.joint_index]           # (P, D, 3, 3)
        distance2 = ((rot[:, corr.key_joint] - corr.key_rotations) ** 2).sum(axis=(2, 3))
        omega = np.exp(-distance2 / (2.0 * corr.width[corr.key_joint] ** 2)) @ corr.interpolation
        if corr.linear is not None:
            features = (rot - np.eye(3)).reshape(len(q), -1)
            omega += np.concatenate([np.ones((len(q), 1)), features], axis=1) @ corr.linear
        return omega

    def pose(self, q: np.ndarray) -> np.ndarray:
        """Posed vertices (P, V, 3) metres for poses q (P, Q)."""
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        corrected = self.dress + (self.rbf_weights(q) @ self.offsets).reshape(len(q), -1, 3)
        transforms = forward_kinematics(self.model.skeleton, q, self.bones) @ self.inverse_dress
        blended = (self.weights @ transforms[:, :, :3].reshape(len(q), -1, 12)).reshape(len(q), -1, 3, 4)
        return np.einsum("pvab,pvb->pva", blended[..., :3], corrected) + blended[..., 3]


def blended_poses(poses: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """n poses (n, Q), each a random convex blend of two of ``poses`` (S, Q) (quaternion DOFs
    blended linearly are still valid: the skeleton normalises (1 + d0, d1, d2, d3))."""
    rng = np.random.default_rng(seed)
    a, b = rng.integers(len(poses), size=(2, n))
    t = rng.uniform(size=(n, 1))
    return (1 - t) * poses[a] + t * poses[b]


def _per_mesh_ms(ident, poses: np.ndarray) -> tuple[float, float, float]:
    """Median CPU ms, median wall ms and least CPU ms of posing one pose per call."""
    cpu, wall = [], []
    for _ in range(SINGLE_REPEATS):
        for q in poses:
            c, w = time.process_time(), time.perf_counter()
            ident.pose(q)
            cpu.append(time.process_time() - c)
            wall.append(time.perf_counter() - w)
    return 1e3 * float(np.median(cpu)), 1e3 * float(np.median(wall)), 1e3 * float(np.min(cpu))


def _batch_rate(ident, poses: np.ndarray) -> tuple[float, float, float, np.ndarray]:
    """(median CPU meshes/s, median wall meshes/s, best CPU meshes/s, the meshes) of posing
    ``poses`` in one call, repeated :data:`BATCH_REPEATS` times."""
    cpu, wall = [], []
    for _ in range(BATCH_REPEATS):
        out = None                                  # the previous batch's meshes freed first
        c, w = time.process_time(), time.perf_counter()
        out = ident.pose(poses)
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - w)
    return len(poses) / np.median(cpu), len(poses) / np.median(wall), len(poses) / np.min(cpu), out


def pose_section(world) -> dict:
    """Bench section: posing speed and memory at the template's size (see the module doc),
    measured in a child process with one BLAS thread."""
    with single_thread_pool(1) as pool:
        return pool.submit(pose_figures, world.bench).result()


def pose_figures(folder: Path) -> dict:
    """The section's figures on the artifacts in ``folder`` (a world's work/bench)."""
    try:
        model, source, poses = bench_model(folder)
    except FileNotFoundError as exc:
        return {"skipped": f"missing inputs: {exc}"}
    load = os.getloadavg()[0]
    x = model.subject_latents[0]
    start = time.process_time()
    fast = model.identity(x, dtype=np.float32)
    identity_ms = 1e3 * (time.process_time() - start)
    exact = model.identity(x)
    batch = blended_poses(poses, BATCH)
    figures = {}
    for suffix, ident in (("", fast), ("_float64", exact)):
        (figures[f"ms_per_mesh{suffix}"], figures[f"ms_per_mesh{suffix}_wall"],
         figures[f"ms_per_mesh{suffix}_least"]) = _per_mesh_ms(ident, poses)
        (figures[f"meshes_per_s_batch{suffix}"], figures[f"meshes_per_s_batch{suffix}_wall"],
         figures[f"meshes_per_s_batch{suffix}_best"], out) = _batch_rate(ident, batch)
        if not suffix:
            sample = out[:CHECKED].astype(np.float64)
        del out
    reference = exact.pose(batch[:CHECKED])
    error_um = 1e6 * float(np.abs(sample - reference).max())
    baseline = Baseline(model, x)
    figures["baseline_ms_per_mesh"], figures["baseline_ms_per_mesh_wall"], figures["baseline_ms_per_mesh_least"] = (
        _per_mesh_ms(baseline, poses))
    figures["speedup_vs_baseline_float64"] = figures["baseline_ms_per_mesh"] / figures["ms_per_mesh_float64"]
    figures["baseline_max_rel_error"] = float(np.abs(baseline.pose(batch[:CHECKED]) - reference).max()
                                              / np.ptp(reference, axis=1).max())
    figures |= {"float32_max_error_um": error_um, "identity_ms": identity_ms,
                "peak_rss_mb": 1024 * own_peak_rss_gb(),
                "load_average": load, "n_vertices": model.n_vertices, "n_keys": model.correctives.n_keys,
                "n_offset_rows": model.correctives.n_offsets, "n_latent": model.n_latent,
                "batch": BATCH, "model": source}
    return figures
