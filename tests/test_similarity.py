"""The least-squares similarity between paired points (Umeyama)."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from scanfit.geometry.similarity import fit_similarity


def test_rigid_similarity_is_recovered():
    rng = np.random.default_rng(2)
    source = rng.normal(size=(20, 3))
    rot = Rotation.from_rotvec([0.3, -1.2, 0.4]).as_matrix()
    scale, r, t = fit_similarity(source, 1.1 * source @ rot.T + [1, 2, 3])
    np.testing.assert_allclose(scale * r, 1.1 * rot, atol=1e-12)
    np.testing.assert_allclose(t, [1, 2, 3], atol=1e-12)


def test_without_scale_the_fit_is_rigid():
    rng = np.random.default_rng(3)
    source = rng.normal(size=(12, 3))
    rot = Rotation.from_rotvec([-0.7, 0.2, 1.1]).as_matrix()
    scale, r, t = fit_similarity(source, 1.3 * source @ rot.T, scale=False)
    assert scale == 1.0
    np.testing.assert_allclose(r, rot, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0)
