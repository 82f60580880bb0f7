"""What marker IK needs from the template (Allen et al. 2006, §4.1.1): the joint each marker
rides on, the markers' rest offsets, and the eq. 9 joint-centre regressor.

Shapes: M markers (the template's), V template vertices, J skeleton joints. Metres.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scanfit.body.skeleton import Skeleton, rest_joint_centres
from scanfit.body.template import Template
from scanfit.learning.joint_regressor import JointRegressor, learn_joint_regressor

# The frames a marker may ride on: the shoulder and elbow frames without twist are left out,
# because skin on the upper arm and forearm follows (part of) the twist (§2.2).
_NO_MARKERS = ("shoulder_l", "shoulder_r", "elbow_l", "elbow_r")
# Landmarks on the shoulder girdle, which this skeleton's clavicle stands for: the acromion is
# a point of the scapula, but MakeHuman's upper-arm weights cover it, and riding on the
# humerus it swings with a raised arm that the scapula does not follow, is rejected as
# mislabelled and leaves the shoulder unconstrained (measured: 45-70 mm shoulder errors).
_ON_CLAVICLE = {"Lt. Acromion": "clavicle_l", "Rt. Acromion": "clavicle_r"}


def marker_joints(template: Template, skeleton: Skeleton, joint_weights: np.ndarray) -> np.ndarray:
    """(M,) int64: the joint each template marker rides on.

    The joint with the largest weight at the marker (barycentric blend of its face's corners)
    in ``joint_weights`` (V, J): MakeHuman's game_engine weights per joint on the template
    vertices, the upper arm and forearm split into their 50 % / 100 % twist halves as the
    influence regions are (:func:`scanfit.body.regions.split_joint_weights`). The acromions
    ride on the clavicles (:data:`_ON_CLAVICLE`).
    """
    weights = np.array(joint_weights, dtype=np.float64)
    weights[:, [skeleton.index(n) for n in _NO_MARKERS]] = 0.0
    m = template.markers
    at_marker = np.einsum("mk,mkj->mj", m.bary, weights[template.faces[m.face]])
    joint = np.argmax(at_marker, axis=1).astype(np.int64)
    for name, clavicle in _ON_CLAVICLE.items():
        if name in m.names:
            joint[m.names.index(name)] = skeleton.index(clavicle)
    return joint


def rest_offsets(skeleton: Skeleton, marker_joint: np.ndarray, rest_markers: np.ndarray) -> np.ndarray:
    """(M, 3) local offsets of markers at rest positions (M, 3) on the rest skeleton.

    The dress frames are pure translations, so a local offset is the marker minus its joint.
    """
    centres = rest_joint_centres(skeleton)
    return rest_markers - centres[marker_joint]


@dataclass(frozen=True, eq=False)
class MarkerModel:
    """What marker IK needs from the template: marker -> joint, and the eq. 9 regressor.

    marker_joint: (M,) int64 joint index per template marker; regressor: :class:`JointRegressor`.
    """

    marker_joint: np.ndarray
    regressor: JointRegressor

    def datasets(self, skeleton: Skeleton) -> dict[str, np.ndarray]:
        """The template artifact's ``ik/`` datasets (see ``SCHEMAS['template']``)."""
        r = self.regressor
        return {"ik/marker_joint": [skeleton.joint_names[j] for j in self.marker_joint],
                "ik/regressor_joints": list(r.joints), "ik/regressor_weights": r.weights,
                "ik/regressor_rms": r.rms_m, "ik/regressor_noise": np.float64(r.noise_m),
                "ik/train_landmarks": r.train_landmarks, "ik/train_centres": r.train_centres}

    @classmethod
    def from_datasets(cls, datasets: dict[str, np.ndarray], skeleton: Skeleton) -> "MarkerModel":
        """Inverse of :meth:`datasets`."""
        joint = np.array([skeleton.index(n) for n in datasets["ik/marker_joint"]], dtype=np.int64)
        regressor = JointRegressor(tuple(datasets["ik/regressor_joints"]), datasets["ik/regressor_weights"],
                                   datasets["ik/train_landmarks"], datasets["ik/train_centres"],
                                   float(datasets["ik/regressor_noise"]), datasets["ik/regressor_rms"])
        return cls(joint, regressor)


def build_marker_model(template: Template, skeleton: Skeleton, joint_weights: np.ndarray,
                       train_landmarks: np.ndarray, train_centres: np.ndarray, rng: np.random.Generator
                       ) -> MarkerModel:
    """Attach the markers and learn the joint-centre regressor from training bodies.

    joint_weights: (V, J) per-joint weights on the template vertices (:func:`marker_joints`);
    train_landmarks (N, M, 3) and train_centres (N, C, 3), metres: the template's markers and
    the true centres of the :func:`scanfit.learning.joint_regressor.regressor_joints` on N
    bodies at rest; rng draws their postures
    (:func:`scanfit.learning.joint_regressor.learn_joint_regressor`).
    """
    marker_joint = marker_joints(template, skeleton, joint_weights)
    rest = template.markers.positions(template.vertices)
    return MarkerModel(marker_joint, learn_joint_regressor(skeleton, marker_joint, rest, train_landmarks,
                                                           train_centres, rng))
