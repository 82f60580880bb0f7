"""scanfit report: headless renders, the report's error figures, and the page degrading gracefully."""
from __future__ import annotations

import base64
import io
import re
from dataclasses import replace
from pathlib import Path

import fit_synthetic as fs
import numpy as np
import pytest
import trimesh
from click.testing import CliRunner
from test_trends import model as trend_model  # noqa: F401 (a fixture: the stretch/widen K = 3 model)

from scanfit.learning import fit
from scanfit.pipeline import render, report
from scanfit.stages.cli import main


def png_pixels(png: bytes) -> np.ndarray:
    import matplotlib.image

    return matplotlib.image.imread(io.BytesIO(png))


def test_draw_mesh_culls_back_faces_and_colours_by_value():
    import matplotlib.pyplot as plt

    sphere = trimesh.creation.icosphere(subdivisions=3)
    fig, ax = plt.subplots()
    render.draw_mesh(ax, sphere.vertices, sphere.faces, sphere.vertices[:, 0], norm=None, view="front")
    drawn = len(ax.collections[0].get_paths())
    plt.close(fig)
    # A closed sphere seen from the front shows about half its faces.
    assert 0.4 * len(sphere.faces) < drawn < 0.6 * len(sphere.faces)
    # Values rising with x: the right of the picture is darker (YlOrRd) than its left.
    pixels = png_pixels(render.heat_map_row([sphere.vertices], sphere.faces, [sphere.vertices[:, 0] + 1], ["x"],
                                            2.0, "value"))[..., :3]
    body = pixels.sum(axis=-1) < 2.9  # not the white background
    cols = np.nonzero(body.any(axis=0))[0]
    left, right = cols[0] + (cols[-1] - cols[0]) // 6, cols[-1] - (cols[-1] - cols[0]) // 6 - 60  # colour bar
    assert pixels[body[:, left], left].mean() > pixels[body[:, right], right].mean() + 0.1


def test_aligned_undoes_a_rigid_motion():
    rng = np.random.default_rng(0)
    reference = rng.normal(size=(50, 3))
    motion = trimesh.transformations.random_rotation_matrix(rng.random(3))
    motion[:3, 3] = [0.3, -1.0, 2.0]
    np.testing.assert_allclose(render.aligned(trimesh.transform_points(reference, motion), reference), reference,
                               atol=1e-9)


def test_surface_distance_is_the_distance_to_the_scan_surface():
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    points = np.array([[0.5, 0.5, 0.01], [0.2, 0.7, -0.003], [1.003, 0.5, 0.004]])
    np.testing.assert_allclose(report.surface_distance_mm(points, square, faces), [10.0, 3.0, 5.0], atol=1e-9)


@pytest.fixture(scope="module")
def synthetic():
    return fs.make(fs.template_bundle(), n_scans=3)


def test_fitted_errors_against_matched_scans(synthetic):
    s = synthetic
    posed, error = report.fitted_errors_mm(s.model, s.truth, s.data.targets, s.data.confidence)
    np.testing.assert_allclose(posed, fit.posed(s.model, s.truth))
    assert np.array_equal(np.isnan(error), s.data.confidence == 0)
    expected = 1e3 * np.linalg.norm(posed - s.data.targets, axis=-1)
    seen = s.data.confidence > 0
    np.testing.assert_allclose(error[seen], expected[seen])
    assert 0.6 < report.rms(error) < 1.2  # 0.5 mm noise per coordinate: about 0.87 mm


def test_novel_pose_meshes_show_where_the_correctives_move_the_surface(synthetic):
    s = synthetic
    poses = fit.normalised_quaternions(s.bundle.skeleton, np.random.default_rng(1).normal(
        scale=0.3, size=(5, s.bundle.skeleton.n_pose_dofs)))
    order, ssd, corrected, shift = report.novel_pose_meshes(s.model, s.truth, poses, count=3)
    moved = replace(s.truth, poses=poses[order])
    np.testing.assert_allclose(ssd, fit.posed(s.model, moved, use_offsets=False))
    np.testing.assert_allclose(corrected, fit.posed(s.model, moved))
    all_shift = 1e3 * np.linalg.norm(fit.posed(s.model, replace(s.truth, poses=poses))
                                     - fit.posed(s.model, replace(s.truth, poses=poses), use_offsets=False),
                                     axis=-1).max(axis=1)
    assert list(order) == list(np.argsort(-all_shift)[:3]) and shift.max() > 0
    _, _, _, none = report.novel_pose_meshes(s.model, replace(s.truth, offsets=0 * s.truth.offsets), poses)
    assert np.all(none == 0)


def test_character_sections_embed_pictures(synthetic):
    s = synthetic
    t = s.bundle.template
    sections = report.character_section("syn", s.model, s.truth, ["a", "b", "c"], s.data.targets,
                                        s.data.confidence, t.vertices, t.faces, ["d", "e"], s.truth.poses[:2],
                                        standard=0)
    assert [len(x.figures) for x in sections] == [1, 3] and not any(x.missing for x in sections)
    moved = 1e3 * np.linalg.norm(fit.posed(s.model, s.truth)[0] - fit.posed(s.model, s.truth, use_offsets=False)[0],
                                 axis=1)
    assert np.isclose(sections[1].headline["corrective move in the standard pose, mm RMS"], report.rms(moved))
    page = report.to_html("test", sections, [])
    images = re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", page)
    assert len(images) == 4 and png_pixels(base64.b64decode(images[0])).shape[0] > 50
    assert "http" not in page


def test_model_section_reconstructs_the_scans_of_its_subjects(synthetic):
    s = synthetic
    t = s.bundle.template
    body = fit.body_model_of(s.model, s.truth, t.faces, s.bundle.influence_names, t.hash, subject_id="syn")
    fit_model = fit.template_model(s.bundle, body.correctives, body.skeleton)
    start = s.truth.poses + 0.01  # the model's own poses are solved again, from IK-like starts
    section = report.model_section(fit_model, body, [("syn", ["a", "b", "c"], s.data.targets, s.data.confidence,
                                                      start)], t.vertices)
    assert not section.missing and len(section.figures) == 1
    # The model is the truth: what is left is the 0.5 mm noise (about 0.87 mm RMS).
    assert 0.6 < section.headline["model reconstruction RMS, mm (observed vertices, all scans)"] < 1.2
    assert report.model_section(fit_model, body, [], t.vertices).missing


def test_novel_pose_comparison_shows_ssd_average_and_own_correctives(trend_model):
    bundle = fs.template_bundle()
    fit_model = fit.template_model(bundle, trend_model.correctives, trend_model.skeleton)
    poses = fit.normalised_quaternions(bundle.skeleton, np.random.default_rng(2).normal(
        scale=0.3, size=(3, bundle.skeleton.n_pose_dofs)))
    section = report.novel_pose_comparison_section(fit_model, trend_model, "s01", ["p0", "p1", "p2"], poses,
                                                   bundle.template.vertices, count=2)
    assert not section.missing and len(section.figures) == 2
    assert report.novel_pose_comparison_section(fit_model, trend_model, "s01", [], np.zeros((0, 0)),
                                                bundle.template.vertices).missing


def test_weight_series_edits_along_the_trend(trend_model):
    section = report.weight_series_section(trend_model, changes_kg=(-10.0, 0.0, 10.0))
    assert not section.missing and len(section.figures) == 1
    assert abs(section.headline["measured weight change for +10 kg, kg"] - 10.0) < 2.0
    assert abs(section.headline["height change for +10 kg, mm"]) < 5.0
    k0 = replace(trend_model, components=np.zeros((len(trend_model.mean), 0)), offset_components=0,
                 subject_latents=np.zeros((len(trend_model.subject_ids), 0)))
    assert "no latent dimensions" in report.weight_series_section(k0).missing


def test_report_without_outputs_lists_every_section_as_not_available(tiny_project: Path, tmp_path: Path):
    work = tmp_path / "work"
    work.mkdir()
    result = CliRunner().invoke(main, ["report", str(tiny_project), "--work", str(work), "--out",
                                       str(tmp_path / "r.html"), "--summary", str(tmp_path / "s.json")])
    assert result.exit_code == 0, result.output
    page = (tmp_path / "r.html").read_text()
    assert page.count("not available") >= 4 and "<img" not in page
    assert "not available" in result.output and str(tmp_path / "r.html") in result.output


def test_bench_figures_become_tables(tiny_project: Path, tmp_path: Path):
    bench = tmp_path / "bench.json"
    bench.write_text('{"fit": {"train_rms_mm": 4.25, "variances": {"sigma_v_mm": 1.5}}, "world": {"skipped": "x"}}')
    result = CliRunner().invoke(main, ["report", str(tiny_project), "--work", str(tmp_path), "--out",
                                       str(tmp_path / "r.html"), "--bench", str(bench)])
    assert result.exit_code == 0, result.output
    page = (tmp_path / "r.html").read_text()
    assert "fit.variances.sigma_v_mm" in page and "4.25" in page


def test_bad_bench_report_is_a_one_line_error_and_writes_nothing(tiny_project: Path, tmp_path: Path):
    bench = tmp_path / "bench.json"
    bench.write_text("{not json")
    result = CliRunner().invoke(main, ["report", str(tiny_project), "--work", str(tmp_path), "--out",
                                       str(tmp_path / "r.html"), "--bench", str(bench)])
    assert result.exit_code == 2
    assert str(bench) in result.output and len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "r.html").exists()
