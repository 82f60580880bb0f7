"""Shared by the export tests: a small learned-shape model on disk (the synthetic character of
:mod:`fit_synthetic` as a K = 0 model), motions for it, and the Khronos validator."""
from __future__ import annotations

import json
import subprocess
from dataclasses import dataclass
from pathlib import Path

import fit_synthetic as fs
import numpy as np

from scanfit.body.model import BodyModel
from scanfit.io.artifacts import model_datasets, write_artifact
from scanfit.learning import fit

JS = Path(__file__).resolve().parents[1] / "js"
BENT = {"elbow_l.flexion": 1.6, "knee_r.flexion": 1.4, "shoulder_r.elevation": 0.9}   # rad added


@dataclass
class Setup:
    syn: object
    model: BodyModel
    path: Path
    q_path: Path
    q: np.ndarray


def make_setup(folder: Path) -> Setup:
    """The model artifact of the synthetic character ``s07`` and a q file of its three training
    poses and a strongly bent pose (elbow, knee and shoulder far past the keys)."""
    syn = fs.make(fs.template_bundle(), n_scans=3)
    t = syn.bundle.template
    model = fit.body_model_of(syn.model, syn.truth, t.faces, syn.bundle.influence_names, t.hash, subject_id="s07")
    path = write_artifact(folder / "model.h5", "model", model_datasets(model), template_hash=t.hash,
                          attributes={"status": "complete"})
    bent = syn.truth.poses[1].copy()
    for name, angle in BENT.items():
        bent[model.skeleton.pose_dof_names.index(name)] += angle
    q = np.vstack([syn.truth.poses, bent])
    np.savetxt(folder / "q.csv", q, delimiter=",")
    return Setup(syn, model, path, folder / "q.csv", q)


def validate(*paths: Path) -> list[dict]:
    """The Khronos glTF-Validator's report of each file (``js/validate.mjs``)."""
    out = subprocess.run(["node", str(JS / "validate.mjs"), *map(str, paths)], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout)
