"""Bench figures of ``scanfit skin-init``: the weights' constraints and an LBS baseline error.

``skin_init.lbs_rms_mm`` is the RMS distance, over every template vertex of every scan of a
sample world, between LBS (eq. 1) with the initial weights and the true body surface, given
what the fit stage will have to learn: the subject's true dress shape (its rest HM08 body at
the template's vertices), true bones (our skeleton's b fitted to the subject's true rest joint
centres) and the true pose. The world's poses are in the simulator's MakeHuman-rig
parametrisation, not our q, so "true pose" here is the q that best explains the scan's true
correspondences through LBS with these weights (least squares, Levenberg-Marquardt from a
rigid Kabsch start). That is the smallest error LBS with these weights can reach on each scan:
an optimistic baseline, which the fitted weights, dress shapes and correctives must beat.
Reads ``truth/`` and is for benchmarking only.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from scanfit.body.skeleton import Skeleton, forward_kinematics, forward_kinematics_jacobian, joint_centres
from scanfit.body.skinning import lbs, rigid_inverse
from scanfit.geometry.similarity import fit_similarity
from scanfit.io.artifacts import load_template, load_weights, read_artifact
from scanfit.learning.skin_weights import weight_figures
from scanfit.pipeline.skin_init import run as run_skin_init
from scanfit.pipeline.template import run as run_template


def fit_pose(skeleton: Skeleton, bones: np.ndarray, dress: np.ndarray, weights: sp.csr_matrix,
             target: np.ndarray, iterations: int = 30) -> np.ndarray:
    """(Q,) pose q minimising sum_i ||LBS(dress, weights, q, bones)_i - target_i||².

    dress, target (M, 3) metres; weights (M, J). Starts from the rigid fit of the root
    (quaternion and translation), then Levenberg-Marquardt on all pose DOFs.
    """
    from scipy.spatial.transform import Rotation

    q = skeleton.zero_pose()
    _, rot, trans = fit_similarity(dress, target, scale=False)
    x, y, z, w = Rotation.from_matrix(rot).as_quat()
    quat = np.array([w, x, y, z]) * (1.0 if w >= 0 else -1.0)  # w >= 0: far from (1 + d0) = 0
    centre = skeleton.root_position
    # Root frame T(c + t) R: a dress point p moves to R (p - c) + c + t; R is (1 + d0, d1, d2, d3).
    q[skeleton.pose_slices[skeleton.index("root")]] = np.concatenate(
        [rot @ centre + trans - centre, quat - np.array([1.0, 0.0, 0.0, 0.0])])

    w = weights.toarray() if sp.issparse(weights) else np.asarray(weights)
    dress_frames = forward_kinematics(skeleton, skeleton.zero_pose()[None], bones)[0]
    # Each point in each joint's dress frame, fixed for the fit (the bones do not change).
    local = np.einsum("jab,mb->mja", rigid_inverse(dress_frames)[:, :3, :],
                      np.concatenate([dress, np.ones((len(dress), 1))], axis=1))
    local = np.concatenate([local, np.ones(local.shape[:2] + (1,))], axis=2)

    def residual(q):
        frames, d_q, _ = forward_kinematics_jacobian(skeleton, q[None], bones)
        pos = np.einsum("mj,jab,mjb->ma", w, frames[0, :, :3, :], local, optimize=True)
        jac = np.einsum("mj,jkab,mjb->mak", w, d_q[0, :, :, :3, :], local, optimize=True)
        return (pos - target).ravel(), jac.reshape(-1, len(q))

    r, jac = residual(q)
    cost, damping = r @ r, 1e-3
    for _ in range(iterations):
        jtj, jtr = jac.T @ jac, jac.T @ r
        step = np.linalg.solve(jtj + damping * (np.diag(np.diag(jtj)) + 1e-9 * np.eye(len(q))), -jtr)
        r_new, jac_new = residual(q + step)
        if r_new @ r_new < cost:
            q, r, jac, damping = q + step, r_new, jac_new, damping / 3
            if cost - r @ r < 1e-10 * cost:
                cost = r @ r
                break
            cost = r @ r
        else:
            damping *= 10
    return q


def subject_dress(skeleton: Skeleton, rest_centres: dict[str, np.ndarray], rest_body: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """True bones (B,) for a subject and its rest body (V, 3) moved onto our dress skeleton.

    rest_centres: cube name -> (3,) true rest joint centres; rest_body (V, 3) at the template's
    vertices. Our zero pose pins the root at the template's pelvis, so the body is shifted by
    the root translation the bone fit finds.
    """
    bones = skeleton.bones_from_joint_centres(rest_centres)
    ours = joint_centres(forward_kinematics(skeleton, skeleton.zero_pose()[None], bones))[0]
    rows = [j for j, c in enumerate(skeleton.cube_names) if c in rest_centres]
    shift = np.mean([rest_centres[skeleton.cube_names[j]] - ours[j] for j in rows], axis=0)
    return bones, rest_body - shift


def lbs_rms_mm(bundle, weights: sp.csr_matrix, world_dir: str | Path, fit_vertices: int = 1500
               ) -> dict[str, float]:
    """RMS (mm) over all scans and template vertices of LBS with true dress, bones and best q.

    bundle: the :class:`~scanfit.io.artifacts.TemplateBundle`; weights (V, J). The pose is fitted
    on ``fit_vertices`` evenly spread vertices (for speed), the error measured on all.
    """
    import h5py

    truth = Path(world_dir) / "truth"
    skeleton, source = bundle.skeleton, bundle.template.source_vertex
    fit = np.linspace(0, len(source) - 1, min(fit_vertices, len(source))).astype(np.int64)
    w_fit = weights[fit]
    subjects: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    squared, count, per_scan = 0.0, 0, []
    for path in sorted((truth / "scans").glob("*.h5")):
        with h5py.File(path, "r") as h5:
            subject = h5.attrs["subject_id"]
            target = h5["hm08_body"][()].astype(np.float64)[source]
        if subject not in subjects:
            with h5py.File(truth / "subjects" / f"{subject}.h5", "r") as h5:
                names = [n.decode() if isinstance(n, bytes) else n for n in h5["rest_joints/names"][()]]
                centres = dict(zip(names, h5["rest_joints/positions"][()]))
                rest = h5["rest_hm08_body"][()].astype(np.float64)[source]
            subjects[subject] = subject_dress(skeleton, centres, rest)
        bones, dress = subjects[subject]
        q = fit_pose(skeleton, bones, dress[fit], w_fit, target[fit])
        frames = forward_kinematics(skeleton, np.stack([q, skeleton.zero_pose()]), bones)
        error = np.sum((lbs(dress, weights, frames[:1], frames[1])[0] - target) ** 2, axis=1)
        squared, count = squared + error.sum(), count + len(error)
        per_scan.append(np.sqrt(error.mean()))
    if not count:
        return {}
    return {"lbs_rms_mm": float(np.sqrt(squared / count) * 1000),
            "lbs_worst_scan_rms_mm": float(max(per_scan) * 1000), "lbs_n_scans": len(per_scan)}


def bench_figures(template_path: str | Path, weights_path: str | Path, world_dir: str | Path | None
                  ) -> dict[str, float]:
    """The ``skin_init`` figures: max_outside_region, max_sum_error, seconds (of the solve, from
    the artifact) and, when ``world_dir`` holds a world's truth, lbs_rms_mm (see the module)."""
    bundle = load_template(template_path)
    weights = load_weights(weights_path, bundle)
    figures = weight_figures(weights, bundle.influence, bundle.template.mirror, bundle.skeleton.joint_mirror)
    out = {k: figures[k] for k in ("max_outside_region", "max_sum_error", "min_weight", "max_weight")}
    out["seconds"] = float(read_artifact(weights_path, "weights").attributes.get("seconds", float("nan")))
    if world_dir is not None and (Path(world_dir) / "truth" / "scans").is_dir():
        start = time.perf_counter()
        out |= lbs_rms_mm(bundle, weights, world_dir)
        out["lbs_seconds"] = time.perf_counter() - start
    return out


def skin_init_section(world) -> dict[str, float]:
    """Bench section: build the template and the initial weights under
    ``world.folder/work/bench`` (ignored by git in the sample project) and score them."""
    folder = world.bench
    template_path, weights_path = folder / "template.h5", folder / "weights.h5"
    run_template(template_path)
    run_skin_init(template_path, weights_path)
    return bench_figures(template_path, weights_path, world.folder)
