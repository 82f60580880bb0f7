"""Bench figures of attribute editing (paper §5, Fig. 6) on the model the ppca section made.

For every training subject with metadata, its weight is edited by :data:`EDIT_KG` along the
height/weight trend (:func:`scanfit.learning.trends.edit_weight`, the paper's edit) and the edited
character is measured in the standard pose:

- ``height_change_mm``: the largest |height change| over the subjects (mean in
  ``height_change_mm_mean``);
- ``weight_error_pct``: the largest |measured weight change - EDIT_KG| as a percentage of
  EDIT_KG (mean in ``weight_error_pct_mean``);
- ``held.*``: the same with ``hold_height`` (the height direction corrects the measured height);
- ``exact.*``: the same with ``hold_height`` and ``exact_weight`` (the weight step is scaled to
  the measured change too);
- ``subjects``: per subject id, its measured height/weight and the two changes.

Skipped without ``<world>/work/bench/model.h5`` or when it has no latent dimensions.
"""
from __future__ import annotations

import numpy as np

from scanfit.errors import ScanfitError
from scanfit.io.artifacts import load_model
from scanfit.learning.trends import edit_weight, fit_trend, measure

EDIT_KG = 10.0


def _edits(model, trend, hold_height: bool, exact_weight: bool = False) -> dict:
    rows = {}
    for sid in trend.subjects:
        x = model.subject(sid)
        h0, w0 = measure(model, x)
        h1, w1 = measure(model, edit_weight(model, trend, x, EDIT_KG, hold_height, exact_weight))
        rows[sid] = {"height_m": h0, "weight_kg": w0, "height_change_mm": 1e3 * (h1 - h0),
                     "weight_change_kg": w1 - w0}
    dh = np.array([abs(r["height_change_mm"]) for r in rows.values()])
    dw = np.array([abs(r["weight_change_kg"] - EDIT_KG) for r in rows.values()]) / EDIT_KG * 100
    return {"height_change_mm": float(dh.max()), "height_change_mm_mean": float(dh.mean()),
            "weight_error_pct": float(dw.max()), "weight_error_pct_mean": float(dw.mean()), "subjects": rows}


def trend_section(world) -> dict:
    """Bench section: +EDIT_KG weight edits of every training subject (see the module doc)."""
    path = world.bench / "model.h5"
    if not path.is_file():
        return {"skipped": f"missing inputs: {path} (the ppca section's model)"}
    model = load_model(path)
    try:
        trend = fit_trend(model)
    except ScanfitError as exc:
        return {"skipped": str(exc)}
    figures = _edits(model, trend, hold_height=False)
    held = _edits(model, trend, hold_height=True)
    held.pop("subjects")
    exact = _edits(model, trend, hold_height=True, exact_weight=True)
    exact.pop("subjects")
    measured = np.array([[r["height_m"], r["weight_kg"]] for r in figures["subjects"].values()])
    metadata = np.column_stack([model.subject_height, model.subject_weight])[
        [model.subject_ids.index(s) for s in trend.subjects]]
    return figures | {"held": held, "exact": exact, "edit_kg": EDIT_KG, "n_subjects": len(trend.subjects),
                      "n_latent": model.n_latent, "latent_rms": float(trend.rms.mean()),
                      "measured_minus_metadata": {
                          "height_mm_mean": float(1e3 * (measured[:, 0] - metadata[:, 0]).mean()),
                          "weight_kg_mean": float((measured[:, 1] - metadata[:, 1]).mean())}}
