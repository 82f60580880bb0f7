"""The least-squares similarity between paired point sets (Umeyama 1991; Kabsch without scale)."""
from __future__ import annotations

import numpy as np


def fit_similarity(source: np.ndarray, target: np.ndarray, scale: bool = True
                   ) -> tuple[float, np.ndarray, np.ndarray]:
    """Scale s, rotation R (3, 3) and translation t (3,) minimising |s R source + t - target|^2.

    source, target: (K, 3) paired points, any one unit (t comes out in it). With ``scale``
    False, s is 1 and the fit is rigid (Kabsch). R is a proper rotation (det +1) even when the
    points are mirrored.
    """
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    a, b = source - mu_s, target - mu_t
    u, sing, vt = np.linalg.svd(b.T @ a)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rot = u @ d @ vt
    s = float(np.trace(np.diag(sing) @ d) / (a**2).sum()) if scale else 1.0
    return s, rot, mu_t - s * rot @ mu_s
