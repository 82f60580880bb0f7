"""L-BFGS-B over the active blocks of a character (the paper's optimiser for eq. 8, §4.1).

The blocks are packed into one vector, mirror-reduced (:mod:`scanfit.learning.mirror`) and
scaled by a Jacobi estimate of the Gauss-Newton diagonal; the enveloping weights are bounded to
[0, 1]. Each call starts with a fresh memory, so that a fit stopped between calls and resumed
gives the same iterates as an uninterrupted one.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np
import scipy.optimize

from scanfit.body import correctives as cv
from scanfit.learning.character import Character, FitData, Model, Variances
from scanfit.learning.energy import SUM_SIGMA, energy


class Interrupted(Exception):
    """Raised by :func:`minimise` (and so by :meth:`scanfit.learning.fit.Fitter.step`) when its
    interrupt callback fires mid-run; the fitter is left at the state it had before the segment."""


def _diagonal(model: Model, data: FitData, char: Character, var: Variances, name: str,
              trust_standard: bool) -> np.ndarray:
    """Approximate Gauss-Newton diagonal of a block, in the full layout (flattened): the
    optimiser's variables are scaled by its inverse square root (a Jacobi preconditioner),
    which matters most for offsets of rarely visited keys."""
    weights = data.data_weights(trust_standard) / var.v                           # (S, V)
    if name == "dress":
        return np.repeat(weights.sum(axis=0), 3)
    if name == "offsets":
        corr = model.correctives
        omega, _ = cv.rbf_weights(corr, model.skeleton, char.poses, derivatives=False)
        data_part = (weights[:, corr.offset_vertex] * omega[:, corr.offset_key] ** 2).sum(axis=0)
        prior_part = np.asarray(model.smoothness.multiply(model.smoothness).sum(axis=0)).ravel() / var.k
        return np.repeat(data_part + prior_part, 3)
    if name == "weights":
        rows = np.repeat(np.arange(len(char.dress)), np.diff(model.pattern.indptr))
        reach = 1.0 + (char.dress ** 2).sum(axis=1)
        return (weights.sum(axis=0) * reach)[rows] + 1.0 / SUM_SIGMA ** 2
    return np.full(char.block(name).size, {"poses": 1.0, "bones": 1e6}[name])


@dataclass(frozen=True, eq=False)
class _Packing:
    """How the active blocks map to the optimiser's vector: x = params / scale."""

    blocks: tuple[str, ...]
    scales: tuple[np.ndarray, ...]

    @classmethod
    def build(cls, model: Model, data: FitData, char: Character, var: Variances,
              blocks: tuple[str, ...], trust_standard: bool) -> "_Packing":
        scales = []
        for name in blocks:
            h = _diagonal(model, data, char, var, name, trust_standard)
            if name in model.mirrors:
                m = model.mirrors[name]
                h = np.bincount(m.source, m.sign ** 2 * h, minlength=m.n_params)
            scales.append(1.0 / np.sqrt(np.maximum(h, 1e-12 * max(h.max(), 1.0))))
        return cls(tuple(blocks), tuple(scales))

    def pack(self, model: Model, char: Character) -> np.ndarray:
        parts = []
        for name, scale in zip(self.blocks, self.scales):
            value = char.block(name).ravel()
            if name in model.mirrors:
                value = model.mirrors[name].project(value)
            parts.append(value / scale)
        return np.concatenate(parts)

    def unpack(self, model: Model, char: Character, x: np.ndarray) -> Character:
        out, start = {}, 0
        for name, scale in zip(self.blocks, self.scales):
            value = x[start:start + len(scale)] * scale
            if name in model.mirrors:
                value = model.mirrors[name].expand(value)
            out[name] = value.reshape(char.block(name).shape)
            start += len(scale)
        return replace(char, **out)

    def gradient(self, model: Model, grads: dict[str, np.ndarray]) -> np.ndarray:
        parts = []
        for name, scale in zip(self.blocks, self.scales):
            g = grads[name].ravel()
            if name in model.mirrors:
                g = model.mirrors[name].reduce(g)
            parts.append(g * scale)
        return np.concatenate(parts)

    def bounds(self) -> list[tuple[float | None, float | None]]:
        """Weights in [0, 1] (in scaled units), everything else free."""
        out: list[tuple[float | None, float | None]] = []
        for name, scale in zip(self.blocks, self.scales):
            out.extend([(0.0, 1.0 / sc) for sc in scale] if name == "weights" else [(None, None)] * len(scale))
        return out


def objective(model: Model, data: FitData, char: Character, var: Variances, blocks: tuple[str, ...],
              trust_standard: bool = True) -> tuple[_Packing, Callable[[np.ndarray], tuple[float, np.ndarray]]]:
    """The packing of the active ``blocks`` and f(x) -> (energy, gradient) over them, the
    other blocks held at ``char``."""
    packing = _Packing.build(model, data, char, var, blocks, trust_standard)

    def f(x: np.ndarray) -> tuple[float, np.ndarray]:
        terms, grads = energy(model, data, packing.unpack(model, char, x), var, trust_standard)
        return terms["total"], packing.gradient(model, grads)
    return packing, f


def minimise(model: Model, data: FitData, char: Character, var: Variances, blocks: tuple[str, ...],
             iterations: int, trust_standard: bool = True,
             interrupt: Callable[[], bool] | None = None) -> tuple[Character, int, bool]:
    """L-BFGS-B over ``blocks`` from ``char`` with a fresh memory, at most ``iterations``.

    Returns the new character, the iterations used and whether the optimiser converged.
    Raises :class:`Interrupted` if ``interrupt()`` becomes true during the run.
    """
    def callback(_x):
        if interrupt is not None and interrupt():
            raise Interrupted()
    packing, f = objective(model, data, char, var, blocks, trust_standard)
    res = scipy.optimize.minimize(f, packing.pack(model, char), jac=True, method="L-BFGS-B",
                                  bounds=packing.bounds(), callback=callback,
                                  options={"maxiter": iterations, "maxcor": 20, "ftol": 1e-12, "gtol": 1e-9})
    return packing.unpack(model, char, res.x), int(res.nit), bool(res.success and res.nit < iterations)
