"""Attribute trends of the body model (paper §5, Fig. 6): latent x regressed on the subjects'
height and weight, and weight edits at constant height.

The trend is the least-squares linear map x ≈ a_h h + a_w w + a_0 over the training subjects
with metadata. Editing a subject's weight by Δw at constant height moves x along a_w (the
partial derivative at fixed h): x' = x + Δw a_w. With ``hold_height`` the edit also moves along
a_h so that the height measured on the model's mesh stays exactly the subject's (the trend
alone keeps the *regressed* height, not the measured one).

Measurements (:func:`measure`) are taken on the character's dress shape (the standard pose
q = 0, where the correctives vanish): height is the vertical extent, weight the enclosed
volume times the body density the sample world uses. Metres and kilograms.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .body_model import BodyModel
from .errors import ScanfitError

# Average human body density, the value the sample world weighs its subjects with
# (scanfit.world.build, whose import is too heavy for this; a test keeps the two equal).
DENSITY_KG_M3 = 1010.0

HEIGHT_TOLERANCE_M = 1e-5   # hold_height stops within this of the original height


@dataclass(frozen=True)
class Trend:
    """x ≈ [h, w, 1] @ coefficients: coefficients (3, K) rows a_h (per metre), a_w (per kg),
    a_0; subjects (S',) the ids it was fitted on; rms (K,) residual of each latent dim."""

    coefficients: np.ndarray
    subjects: tuple[str, ...]
    rms: np.ndarray

    @property
    def per_metre(self) -> np.ndarray:
        return self.coefficients[0]

    @property
    def per_kg(self) -> np.ndarray:
        return self.coefficients[1]

    def predict(self, height_m: float, weight_kg: float) -> np.ndarray:
        """(K,) the trend's x for a height and weight."""
        return np.array([height_m, weight_kg, 1.0]) @ self.coefficients


def fit_trend(model: BodyModel) -> Trend:
    """Regress the training subjects' x on their height and weight metadata; raises
    :class:`ScanfitError` when K = 0 or fewer than 4 subjects have both."""
    if model.n_latent == 0:
        raise ScanfitError("trend: the model has no latent dimensions (K = 0); nothing to regress")
    known = np.isfinite(model.subject_height) & np.isfinite(model.subject_weight)
    if known.sum() < 4:
        raise ScanfitError(f"trend: only {int(known.sum())} subjects have height and weight metadata; "
                           "a trend needs at least 4")
    design = np.column_stack([model.subject_height[known], model.subject_weight[known], np.ones(known.sum())])
    if np.linalg.matrix_rank(design) < 3:
        raise ScanfitError("trend: the subjects' heights and weights are collinear; the trend is not determined")
    latents = model.subject_latents[known]
    coefficients = np.linalg.lstsq(design, latents, rcond=None)[0]
    rms = np.sqrt(((design @ coefficients - latents) ** 2).mean(axis=0))
    return Trend(coefficients, tuple(np.asarray(model.subject_ids)[known]), rms)


def measure(model: BodyModel, x: np.ndarray) -> tuple[float, float]:
    """(height m, weight kg) of the character of x (K,) in the standard pose."""
    import trimesh

    dress = model.character(np.asarray(x, dtype=np.float64))[0]
    mesh = trimesh.Trimesh(dress, model.faces, process=False)
    return float(np.ptp(dress[:, 1])), float(abs(mesh.volume) * DENSITY_KG_M3)


def edit_weight(model: BodyModel, trend: Trend, x: np.ndarray, delta_kg: float, hold_height: bool = False,
                iterations: int = 20) -> np.ndarray:
    """(K,) x moved by ``delta_kg`` along the trend's weight direction at constant height (see
    the module doc for ``hold_height``, solved by the secant method along a_h)."""
    x = np.asarray(x, dtype=np.float64)
    edited = x + delta_kg * trend.per_kg
    if not hold_height:
        return edited
    target = measure(model, x)[0]

    def miss(step: float) -> float:
        return measure(model, edited + step * trend.per_metre)[0] - target

    a, fa = 0.0, miss(0.0)
    b = -fa              # a_h moves the regressed height one metre per unit: a first guess
    fb = miss(b)
    for _ in range(iterations):
        if abs(fb) < HEIGHT_TOLERANCE_M or fb == fa:
            break
        a, fa, b = b, fb, b - fb * (b - a) / (fb - fa)
        fb = miss(b)
    if abs(fb) >= HEIGHT_TOLERANCE_M:
        raise ScanfitError(f"trend: could not hold the height (still {1e3 * fb:.2f} mm off); "
                           "the height direction of the trend does not change the measured height")
    return edited + b * trend.per_metre
