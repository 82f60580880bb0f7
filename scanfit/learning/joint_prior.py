"""The joint-centre prior of eq. 9 on a subject's standard scan: joint centres regressed from
the scan's landmarks, for the fits that hold the skeleton to them (``scanfit fit``, the new
subject's fit)."""
from __future__ import annotations

import numpy as np

from scanfit.learning.joint_regressor import JointRegressor


def joint_centre_prior(regressor: JointRegressor, cube_names: tuple[str, ...], landmarks: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 9's joint centres from a standard scan's ``landmarks`` (M, 3) (NaN where missing),
    through the template's joint-centre ``regressor``: skeleton joint indices (J,) int64 (rows
    of ``cube_names``, the skeleton's joint-cube names) and their centres (J, 3) float64,
    metres, for the joints the present landmarks determine."""
    centres, ok = regressor.predict(landmarks)
    cubes = list(cube_names)
    joints = [cubes.index(c) for c in np.asarray(regressor.joints)[ok]]
    return np.array(joints, dtype=np.int64), centres[ok]
