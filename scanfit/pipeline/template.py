"""The template stage's runner: the canonical template mesh M (paper §2.1) and what is derived
from it once (dress skeleton, regions, the markers' joints and the eq. 9 joint-centre
regressor), written as the template artifact."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from scanfit.body.regions import deformation_regions, influence_regions, split_joint_weights
from scanfit.body.skeleton import Skeleton
from scanfit.body.template import Template
from scanfit.body.template_build import build_template
from scanfit.io import assets as mh
from scanfit.io.artifacts import TemplateBundle, template_datasets, write_artifact
from scanfit.io.population import training_bodies
from scanfit.learning.joint_regressor import regressor_joints
from scanfit.learning.marker_model import MarkerModel, build_marker_model

# The joint-centre regressor's training bodies: MakeHuman bodies drawn uniformly over the macro
# ranges (scanfit.io.population.sample_training_identity) from their own seed stream, not from
# the sample world's identity generator (the postures drawn for them use the next seed).
TRAINING_BODIES = 40
TRAINING_SEED = 2006


def marker_model(assets: mh.MakeHumanAssets, template: Template, skeleton: Skeleton,
                 n_bodies: int = TRAINING_BODIES, seed: int = TRAINING_SEED) -> MarkerModel:
    """The markers' joints and the eq. 9 regressor learned from ``n_bodies`` MakeHuman bodies
    drawn apart from any world (:func:`scanfit.io.population.training_bodies`)."""
    joint_weights = split_joint_weights(template.vertices, template.source_vertex, skeleton, assets)
    landmarks, centres = training_bodies(assets, template, regressor_joints(skeleton), n_bodies, seed)
    return build_marker_model(template, skeleton, joint_weights, landmarks, centres,
                              np.random.default_rng(seed + 1))


def build_bundle(assets: mh.MakeHumanAssets, target_vertices: int = 7000) -> TemplateBundle:
    """The template mesh M with its markers, dress skeleton, regions and marker model, from HM08."""
    template = build_template(assets, target_vertices=target_vertices)
    skeleton = Skeleton.from_assets(assets)
    influence, influence_names = influence_regions(template.vertices, template.faces,
                                                   template.source_vertex, skeleton, assets)
    deformation, deformation_names = deformation_regions(influence, skeleton)
    return TemplateBundle(None, template, skeleton, influence, tuple(influence_names),
                          deformation, tuple(deformation_names), marker_model(assets, template, skeleton))


def run(out: str | Path, target_vertices: int = 7000, source: str | None = None) -> TemplateBundle:
    """Build the template from the asset wheel or folder ``source`` (default: the pinned one)
    and write it atomically to ``out``."""
    assets = mh.MakeHumanAssets(source)
    bundle = build_bundle(assets, target_vertices)
    write_artifact(out, "template", template_datasets(bundle), template_hash=bundle.hash,
                   parameters={"target_vertices": target_vertices},
                   inputs={f"anny=={mh.ANNY_VERSION}": mh.ANNY_SHA256})
    return bundle
