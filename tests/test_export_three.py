"""An independent evaluation of ``scanfit export``: three.js in headless Chromium (no network)
loads the GLB, sets the animation to each frame and reads back the skinned and morphed
vertices, which must match ``scanfit pose`` within 0.1 mm, on the training poses and a strongly
bent one; with the morph weights zeroed they must match skinning alone.

three.js blends JOINTS_0 only (four influences, renormalised): page JS blends every JOINTS_n
set with three.js's own bone matrices and morphs for the exact check, three.js's own four-blend
is exact on the vertices with at most four influences, and ``--influences 4`` makes a file that
three.js's own blend plays exactly (at the cost measured here against the full model).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from click.testing import CliRunner
from export_model import make_setup

from scanfit.body.model import Identity
from scanfit.io.gltf import limit_influences
from scanfit.pipeline.browser import three_vertices
from scanfit.stages.cli import main

TOLERANCE_M = 1e-4


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    folder = tmp_path_factory.mktemp("three")
    setup = make_setup(folder)
    for name, extra in (("body.glb", []), ("four.glb", ["--influences", "4"])):
        result = CliRunner().invoke(main, ["export", str(setup.path), "--subject", "s07", "--q", str(setup.q_path),
                                           "--fps", "30", "--out", str(folder / name), *extra])
        assert result.exit_code == 0, result.output
    return setup, folder


def _times(setup) -> list[float]:
    return [p / 30 for p in range(len(setup.q))]


def test_three_js_matches_scanfit_pose_on_every_vertex(exported):
    setup, folder = exported
    model = setup.model
    reference = model.identity(model.subject("s07")).pose(setup.q)
    every, info = three_vertices(folder / "body.glb", _times(setup), all_sets=True)
    assert (info["vertices"], info["joints"], info["sets"]) == (model.n_vertices, model.skeleton.n_joints, 2)
    error = np.linalg.norm(every - reference, axis=2)
    assert error.max() < TOLERANCE_M, error.max(axis=1)
    # three.js's own four-influence blend is exact where a vertex has at most four weights.
    own, _ = three_vertices(folder / "body.glb", _times(setup))
    few = np.asarray((model.weights != 0).sum(axis=1)).ravel() <= 4
    assert np.linalg.norm(own - reference, axis=2)[:, few].max() < TOLERANCE_M
    # The bent pose (last frame) really is bent: its mesh is far from every training pose's.
    assert np.linalg.norm(reference[-1] - reference[1], axis=1).max() > 0.2


def test_with_the_morph_weights_zeroed_three_js_shows_skinning_alone(exported):
    setup, folder = exported
    model = setup.model
    ident = model.identity(model.subject("s07"))
    skinned = Identity.build(model, ident.dress, ident.bones, np.zeros_like(ident.offsets)).pose(setup.q)
    corrected = ident.pose(setup.q)
    zeroed, _ = three_vertices(folder / "body.glb", _times(setup), zero_morphs=True, all_sets=True)
    assert np.linalg.norm(zeroed - skinned, axis=2).max() < TOLERANCE_M
    # ... and the correctives the file carries move the mesh well beyond the tolerance.
    assert np.linalg.norm(corrected - skinned, axis=2).max() > 30 * TOLERANCE_M


def test_four_influences_play_exactly_in_three_js_and_cost_millimetres(exported):
    setup, folder = exported
    model = setup.model
    four = replace(model, weights=limit_influences(model.weights, 4))
    own, _ = three_vertices(folder / "four.glb", _times(setup))
    limited = four.identity(model.subject("s07")).pose(setup.q)
    assert np.linalg.norm(own - limited, axis=2).max() < TOLERANCE_M
    # The truncation's cost against the full model is real (this synthetic model has up to
    # eight influences on a fifth of its vertices); the bench reports it for the world's model.
    full = model.identity(model.subject("s07")).pose(setup.q)
    assert np.linalg.norm(limited - full, axis=2).max() > TOLERANCE_M
