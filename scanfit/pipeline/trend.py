"""The trend stage's runner: a training subject's weight edited along the population trend at
constant height (paper §5, Fig. 6; :mod:`scanfit.learning.trends`), written as a vector file
(.npy, .txt or .csv, atomically) that ``scanfit pose --x`` accepts."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from scanfit.errors import ScanfitError
from scanfit.io.artifacts import atomic_output, load_model
from scanfit.learning import trends


def write_vector(path: str | Path, x: np.ndarray) -> None:
    """Write (K,) x as .npy, .txt or .csv (one row), atomically."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".npy", ".txt", ".csv"):
        raise ScanfitError(f"{path}: the identity file must be .npy, .txt or .csv")
    with atomic_output(path) as tmp:
        if suffix == ".npy":
            with open(tmp, "wb") as fh:
                np.save(fh, x)
        else:
            np.savetxt(tmp, x[None], delimiter="," if suffix == ".csv" else " ", fmt="%.17g")


def run(model_path: str | Path, subject: str, weight_change_kg: float, out: str | Path,
        hold_height: bool = False, exact_weight: bool = False, echo: Callable[[str], None] = print) -> np.ndarray:
    """Edit ``subject``'s weight by ``weight_change_kg``; writes and returns the new x (K,)."""
    model = load_model(model_path)
    trend = trends.fit_trend(model)
    x = model.subject(subject)
    edited = trends.edit_weight(model, trend, x, weight_change_kg, hold_height, exact_weight)
    (h0, w0), (h1, w1) = trends.measure(model, x), trends.measure(model, edited)
    write_vector(out, edited)
    echo(f"trend: fitted on {len(trend.subjects)} subjects (x residual RMS {trend.rms.mean():.3g})")
    echo(f"trend: {subject} height {h0:.4f} -> {h1:.4f} m ({1e3 * (h1 - h0):+.2f} mm), "
         f"weight {w0:.2f} -> {w1:.2f} kg ({w1 - w0:+.2f} kg of {weight_change_kg:+g}) -> {out}")
    return edited
