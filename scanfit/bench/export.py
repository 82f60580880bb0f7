"""Bench figures of the glTF export (``scanfit export``) of the world's model.

The model is the pose section's (:func:`scanfit.bench.pose.bench_model`: ``model.h5`` if the
ppca section made it, else a K = 0 model of the fit section's character, else the template
with zero offsets); the motion is :data:`FRAMES` poses blending pairs of the world's IK poses.

- ``seconds_1000_frames``: wall-clock seconds to build and write the GLB of the first subject
  with that motion (the frames' kinematics and RBF weights, the document, the file);
- ``glb_mb``: its size in MB (10^6 bytes), and ``morph_targets``, ``influence_sets``;
- ``max_error_mm``: the largest distance over every vertex, on :data:`CHECKED` frames, between
  what three.js in headless Chromium computes from the file (every JOINTS_n set blended in
  page JS with three.js's bone matrices and morphs) and :meth:`Identity.pose`;
- ``threejs_four_max_error_mm``: the same for three.js's own four-influence blend of the file,
  and ``influences4_max_error_mm`` the export limited to four influences (``--influences 4``)
  against the full model: what a player that blends four shows;
- ``threejs_skipped`` instead of the two three.js figures when no headless browser can run
  (Playwright or Chromium missing: ``scripts/install.sh --dev`` installs them).
"""
from __future__ import annotations

import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from scanfit.bench.pose import bench_model, blended_poses
from scanfit.errors import ScanfitError
from scanfit.io import gltf
from scanfit.pipeline import export
from scanfit.pipeline.browser import three_vertices

FRAMES = 1000
FPS = 30.0
CHECKED = 4


def _write(model, x, q, path: Path, influences: int | None = None) -> float:
    start = time.perf_counter()
    body, motion = export.build(model, x, q, 1.0 / FPS, influences)
    doc, blob = gltf.document(body, motion)
    gltf.save(doc, blob, path, "glb")
    return time.perf_counter() - start


def export_section(world) -> dict:
    """Bench section: export time, size and the three.js comparison (see the module doc)."""
    try:
        model, source, poses = bench_model(world.bench)
    except FileNotFoundError as exc:
        return {"skipped": f"missing inputs: {exc}"}
    x = model.subject_latents[0]
    q = blended_poses(poses, FRAMES)
    checked = np.linspace(0, FRAMES - 1, CHECKED).round().astype(int)
    times = list(checked / FPS)
    with tempfile.TemporaryDirectory(dir=world.bench) as folder:
        full, four = Path(folder) / "body.glb", Path(folder) / "four.glb"
        seconds = _write(model, x, q, full)
        _write(model, x, q, four, influences=4)
        body, _ = export.build(model, x)
        glb_mb = full.stat().st_size / 1e6
        try:
            every, _ = three_vertices(full, times, all_sets=True)
            own, _ = three_vertices(full, times)
        except ScanfitError as exc:
            every = own = None
            skipped = str(exc)
    reference = model.identity(x).pose(q[checked])
    limited = replace(model, weights=gltf.limit_influences(model.weights, 4)).identity(x).pose(q[checked])

    def worst_mm(a: np.ndarray, b: np.ndarray) -> float:
        return 1e3 * float(np.linalg.norm(a - b, axis=2).max())

    out = {"model": source, "vertices": model.n_vertices, "frames": FRAMES, "seconds_1000_frames": seconds,
           "glb_mb": glb_mb, "morph_targets": len(body.targets),
           "influence_sets": len(gltf.influence_sets(model.weights)[0]),
           "influences4_max_error_mm": worst_mm(limited, reference)}
    if every is None:
        return out | {"threejs_skipped": skipped}
    return out | {"max_error_mm": worst_mm(every, reference), "threejs_four_max_error_mm": worst_mm(own, reference)}
