"""Symmetry of the fit's parameters (Allen et al. 2006, §4.1.5): one side's values mirrored.

The dress shape, the enveloping weights and the corrective offsets are parametrised by one side
of the body; the other side is the mirror image (x negated for 3-vectors, equal for weights).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MirrorMap:
    """Linear map from one side's parameters to a mirror-symmetric full vector.

    full[n] = sign[n] * params[source[n]] (sign 0: held at zero, e.g. the x of a vertex on the
    mid-plane). n_params: length of the parameter vector.
    """

    source: np.ndarray
    sign: np.ndarray
    n_params: int

    @classmethod
    def from_partners(cls, partner: np.ndarray, width: int, flip_x: bool) -> "MirrorMap":
        """Rows (R,) of ``width`` values each, row r mirrored by row partner[r].

        flip_x: rows are 3-vectors whose mirror image negates x; a row that is its own mirror
        then has x = 0. Otherwise mirrored values are equal.
        """
        partner = np.asarray(partner, dtype=np.int64)
        rows = np.arange(len(partner))
        canonical = np.minimum(rows, partner)
        order = np.unique(canonical, return_inverse=True)[1]
        source = (order[:, None] * width + np.arange(width)).ravel()
        sign = np.ones((len(rows), width))
        if flip_x:
            mirrored = rows != canonical
            sign[mirrored, 0] = -1.0
            sign[partner == rows, 0] = 0.0
        return cls(source, sign.ravel(), int(order.max() + 1) * width if len(rows) else 0)

    def expand(self, params: np.ndarray) -> np.ndarray:
        return self.sign * params[self.source]

    def reduce(self, grad_full: np.ndarray) -> np.ndarray:
        """Gradient wrt the parameters from the gradient wrt the full vector (the transpose)."""
        return np.bincount(self.source, self.sign * grad_full, minlength=self.n_params)

    def project(self, full: np.ndarray) -> np.ndarray:
        """Parameters of the symmetric vector nearest ``full`` (mirror pairs averaged)."""
        count = np.bincount(self.source, self.sign ** 2, minlength=self.n_params)
        return np.divide(self.reduce(full), count, out=np.zeros(self.n_params), where=count > 0)
