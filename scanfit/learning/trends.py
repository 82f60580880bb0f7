"""Attribute trends of the body model (paper §5, Fig. 6): latent x regressed on the subjects'
height and weight, and weight edits at constant height.

The trend is the least-squares linear map x ≈ a_h h + a_w w + a_0 over the training subjects
with metadata. Editing a subject's weight by Δw at constant height moves x along a_w (the
partial derivative at fixed h): x' = x + Δw a_w. With ``hold_height`` the edit also moves along
a_h so that the height measured on the model's mesh stays exactly the subject's (the trend
alone keeps the *regressed* height, not the measured one); with ``exact_weight`` the step
along a_w is scaled so that the measured weight changes by exactly Δw (the trend's regressed
weight change can be half again as large or small on the mesh).

Measurements (:func:`measure`) are taken on the character's dress shape (the standard pose
q = 0, where the correctives vanish): height is the vertical extent, weight the enclosed
volume times the body density the sample world uses. Metres and kilograms.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.optimize import root

from scanfit.body.model import BodyModel
from scanfit.errors import ScanfitError

# Average human body density, the value the sample world weighs its subjects with
# (scanfit.world.build, whose import is too heavy for this; a test keeps the two equal).
DENSITY_KG_M3 = 1010.0

HEIGHT_TOLERANCE_M = 1e-5   # hold_height stops within this of the original height
WEIGHT_TOLERANCE_KG = 1e-3  # exact_weight stops within this of the asked change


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
    dress = model.character(np.asarray(x, dtype=np.float64))[0]
    mesh = trimesh.Trimesh(dress, model.faces, process=False)
    return float(np.ptp(dress[:, 1])), float(abs(mesh.volume) * DENSITY_KG_M3)


def edit_weight(model: BodyModel, trend: Trend, x: np.ndarray, delta_kg: float, hold_height: bool = False,
                exact_weight: bool = False) -> np.ndarray:
    """(K,) x moved by ``delta_kg`` along the trend's weight direction at constant height.

    hold_height: also move along a_h so that the mesh's measured height stays the subject's;
    exact_weight: scale the step along a_w so that the measured weight changes by exactly
    ``delta_kg`` (the trend alone gives the regressed change, which the mesh need not follow).
    Either or both are solved by :func:`scipy.optimize.root` on the steps along a_w and a_h,
    to :data:`HEIGHT_TOLERANCE_M` and :data:`WEIGHT_TOLERANCE_KG`; raises
    :class:`ScanfitError` when the directions cannot reach them."""
    x = np.asarray(x, dtype=np.float64)
    if not (hold_height or exact_weight):
        return x + delta_kg * trend.per_kg
    height0, weight0 = measure(model, x)

    def edited(steps: np.ndarray) -> np.ndarray:
        along_kg = steps[0] if exact_weight else delta_kg
        return x + along_kg * trend.per_kg + (steps[-1] * trend.per_metre if hold_height else 0.0)

    def misses(y: np.ndarray) -> tuple[float, float]:
        """(kg, m): how far the measured weight change and height of y (K,) are from the targets."""
        height, weight = measure(model, y)
        return weight - weight0 - delta_kg, height - height0

    def residual(steps: np.ndarray) -> np.ndarray:
        weight_miss, height_miss = misses(edited(steps))
        # Kilograms and millimetres: residuals of like size for the solver.
        return np.array(([weight_miss] if exact_weight else []) + ([1e3 * height_miss] if hold_height else []))

    start = np.array(([delta_kg] if exact_weight else []) + ([0.0] if hold_height else []))
    steps = root(residual, start, method="hybr").x
    weight_miss, height_miss = misses(edited(steps))
    missed = ([f"height {1e3 * height_miss:+.2f} mm"] if hold_height and abs(height_miss) >= HEIGHT_TOLERANCE_M else []) \
        + ([f"weight {weight_miss:+.3f} kg"] if exact_weight and abs(weight_miss) >= WEIGHT_TOLERANCE_KG else [])
    if missed:
        raise ScanfitError(f"trend: the edit missed its targets ({', '.join(missed)} off): the trend's directions "
                           "do not move the measured mesh enough")
    return edited(steps)
