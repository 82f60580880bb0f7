"""Bench figures of the model stages trained on the true correspondences: the matching removed.

The fit and ppca sections score models learned from matched scans, so every figure carries the
matching's correspondence error (``match.corr_rms_mm``, about 12 mm on the small world, most of
it tangential sliding that markers and smoothness cannot see: ``match.marker_floor``). This
section reruns both on *oracle* matches instead: each scan's ``matched`` artifact with e_i the
true position of template vertex i on the scanned body (``hm08_body[template.source_vertex]``)
and the real match's confidence (the same holes), with everything else as in the real chain
(template, initial weights, the marker-IK poses and bones). Its ``fit`` and ``ppca`` figures
(same keys as those sections') then say what the model stages achieve on their own, and the
difference from the real sections' what the matching costs them.

Written under ``world.folder/work/bench/oracle/`` (``matched/``, the characters, ``model.h5``);
skipped when the real chain's artifacts are missing. Reads ``truth/``: benchmarking only.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np

from scanfit.bench.fit import fit_section
from scanfit.bench.ppca import ppca_section
from scanfit.io.artifacts import file_hash, load_template, read_artifact, write_artifact

INPUTS = ("template.h5", "weights.h5", "skeletons.h5")


def write_oracle_matches(bench: Path, out: Path, truth: Path) -> list[str]:
    """For every ``bench/matched/<scan>.h5``, ``out/matched/<scan>.h5`` holding the scan's true
    correspondences (V, 3) with the real match's confidence (V,) and initial vertices, and
    copies of the template, weights and skeletons beside them; returns the scan ids."""
    (out / "matched").mkdir(parents=True, exist_ok=True)
    for name in INPUTS:
        shutil.copyfile(bench / name, out / name)
    bundle = load_template(out / "template.h5")
    ids = []
    for path in sorted((bench / "matched").glob("*.h5")):
        real = read_artifact(path, "matched", template_hash=bundle.hash)
        truth_path = truth / "scans" / path.name
        with h5py.File(truth_path, "r") as h5:
            body = h5["hm08_body"][()].astype(np.float64)
        write_artifact(out / "matched" / path.name, "matched",
                       {"vertices": body[bundle.template.source_vertex], "confidence": real["confidence"],
                        "initial_vertices": real["initial_vertices"]},
                       template_hash=bundle.hash, parameters={"oracle": "true correspondences"},
                       inputs={str(path): file_hash(path), str(truth_path): file_hash(truth_path)},
                       attributes={"scan_id": path.stem, "init": "truth", "iterations": 0,
                                   "seconds": 0.0, "cpu_seconds": 0.0})
        ids.append(path.stem)
    return ids


def oracle_section(world) -> dict:
    """Bench section (module docstring): ``{"fit": ..., "ppca": ..., "n_scans": ...}``."""
    bench = world.bench
    missing = [n for n in INPUTS if not (bench / n).is_file()]
    if missing or not any((bench / "matched").glob("*.h5")):
        return {"skipped": f"missing inputs under {bench}: {', '.join(missing) or 'matched/'}"}
    out = bench / "oracle"
    ids = write_oracle_matches(bench, out, Path(world.truth))
    # No cross-validation here: the real section's folds say how held-out poses spread, and
    # repeating them on oracle matches would double the bench's longest part.
    return {"fit": fit_section(world, folder=out, cv_folds=0), "ppca": ppca_section(world, folder=out), "n_scans": len(ids)}
