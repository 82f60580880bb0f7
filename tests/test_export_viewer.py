"""The report's model viewer in headless Chromium with no network: the page loads from its one
file, the canvas is drawn (not blank), the correctives toggle changes the mesh and the picture,
and the subject menu switches the body."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from export_model import make_setup

from scanfit.pipeline import model_viewer, report
from scanfit.pipeline.browser import ORIGIN, offline_page


def two_subject_model(model):
    """The setup's K = 0 model given one latent dimension that enlarges the dress by 10 %
    (bones unchanged), and two subjects at x = 0 and x = 1."""
    component = np.zeros((len(model.mean), 1))
    component[:3 * model.n_vertices, 0] = 0.1 * model.mean[:3 * model.n_vertices]
    return replace(model, components=component, subject_ids=("s07", "s08"), subject_latents=np.array([[0.0], [1.0]]),
                   subject_height=np.full(2, np.nan), subject_weight=np.full(2, np.nan))


@pytest.fixture(scope="module")
def page_file(tmp_path_factory):
    folder = tmp_path_factory.mktemp("viewer")
    setup = make_setup(folder)
    section = model_viewer.viewer_section(two_subject_model(setup.model), setup.q)
    assert section.missing is None
    path = folder / "report.html"
    path.write_text(report.to_html("viewer test", [section], []))
    return path


def _canvas(page) -> np.ndarray:
    import io

    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(page.locator("canvas").screenshot())).convert("RGB"), dtype=float)


def test_viewer_plays_offline_and_toggles_the_correctives(page_file, tmp_path):
    with offline_page({"report.html": page_file}) as (page, blocked):
        page.goto(f"{ORIGIN}/report.html")
        page.wait_for_function("window.scanfitViewer && window.scanfitViewer.ready", timeout=60_000)
        duration = page.evaluate("scanfitViewer.gltf.animations[0].duration")
        # The loop passes the bent pose (the setup's last) three quarters of the way through.
        page.evaluate("t => scanfitViewer.setTime(t)", 0.75 * duration)
        on = _canvas(page)
        weights_on = page.evaluate("Array.from(scanfitViewer.mesh.morphTargetInfluences)")
        page.locator(".scanfit-correctives").uncheck()
        off = _canvas(page)
        page.locator(".scanfit-correctives").check()
        again = _canvas(page)
        page.locator("select").select_option("1")
        page.wait_for_function("window.scanfitViewer.ready", timeout=60_000)
        page.evaluate("t => scanfitViewer.setTime(t)", 0.75 * duration)
        other = _canvas(page)
        (tmp_path / "viewer.png").write_bytes(page.locator("#scanfit-viewer").screenshot())
    assert not blocked
    background = np.array([0xf4, 0xf4, 0xf4], float)
    body = np.abs(on - background).sum(axis=2) > 30
    assert 0.02 < body.mean() < 0.9, body.mean()                        # a body is drawn, not a blank canvas
    assert np.abs(np.array(weights_on)).max() > 0.05                    # the bent pose's correctives are on
    changed = np.abs(on - off).sum(axis=2) > 10
    assert changed.sum() > 20                                          # the correctives move the surface
    np.testing.assert_allclose(again, on, atol=2)                      # and come back when switched on
    assert (np.abs(other - on).sum(axis=2) > 30).mean() > 0.005         # the other subject is larger
