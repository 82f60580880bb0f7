"""The report stage's runner: one self-contained HTML page of pictures and figures from a
workflow's outputs (paper Figs. 3, 5 and the bench tables), built from the sections of
:mod:`scanfit.pipeline.report`.

Reads what is in the work folder (template.h5, skeletons.h5, matched/<scan>.h5,
characters/<subject>.h5, model.h5) and, if given, a bench JSON; a section whose inputs are
missing is listed as not available.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from scanfit.errors import ScanfitError
from scanfit.io.artifacts import atomic_output, load_character, load_model, load_template, read_artifact
from scanfit.io.inputs import read_project, read_scan
from scanfit.io.skeletons import read_poses
from scanfit.learning import fit
from scanfit.pipeline import model_viewer, report


def _matched(bundle, project, matched_dir: Path) -> tuple[report.Section, dict]:
    """The matched-scans section and scan id -> (vertices, confidence) of the matched scans."""
    entries = [e for _, e in project.scans if (matched_dir / f"{e.id}.h5").is_file()]
    found, ids, meshes, distances, confidences = {}, [], [], [], []
    for entry in tqdm(entries, desc="report: matched scans", unit="scan", leave=False):
        art = read_artifact(matched_dir / f"{entry.id}.h5", "matched", template_hash=bundle.hash)
        vertices, confidence = art["vertices"], art["confidence"]
        scan = read_scan(entry.mesh, entry.confidence)
        found[entry.id] = (vertices, confidence)
        ids.append(entry.id)
        meshes.append(report.render.aligned(vertices, bundle.template.vertices))
        distances.append(report.surface_distance_mm(vertices, scan.vertices, scan.faces))
        confidences.append(confidence)
    return report.matched_section(ids, meshes, distances, confidences, bundle.template.faces), found


def _characters(bundle, paths: list[Path], matched: dict, skeletons: Path) -> list[report.Section]:
    """Two sections per character artifact (fit errors; SSD versus corrected in novel poses)."""
    poses = read_poses(skeletons, bundle) if skeletons.is_file() else {}
    sections = []
    for path in paths:
        subject = path.stem
        correctives, state, scan_ids, status = load_character(path, bundle)
        if status != "complete":
            sections.append(report.Section(f"Character {subject}", missing=f"{path} is a checkpoint, not a "
                                                                           "complete fit"))
            continue
        absent = [i for i in scan_ids if i not in matched]
        if absent:
            sections.append(report.Section(f"Character {subject}",
                                           missing=f"matched scans {', '.join(absent[:3])} are missing"))
            continue
        model = fit.template_model(bundle, correctives)
        targets = np.stack([matched[i][0] for i in scan_ids])
        confidence = np.stack([matched[i][1] for i in scan_ids])
        novel_ids = [i for i in poses if i not in scan_ids]
        novel = np.stack([poses[i].q for i in novel_ids]) if novel_ids else np.zeros((0, 0))
        standard = read_artifact(path, "character", template_hash=bundle.hash).parameters.get("standard")
        sections += report.character_section(subject, model, state.char, list(scan_ids), targets, confidence,
                                             bundle.template.vertices, bundle.template.faces, novel_ids, novel,
                                             standard=standard)
    return sections


def _model(bundle, path: Path, project, matched: dict, skeletons: Path) -> list[report.Section]:
    """The model's reconstruction of its subjects' matched scans and the weight series (Fig. 6)."""
    import h5py

    titles = ("Correlated model (PPCA): reconstruction of the matched scans",
              "Weight editing at constant height (Fig. 6)")
    if not path.is_file():
        return [report.Section(t, missing=f"{path} is missing (scanfit ppca)") for t in titles]
    body_model = load_model(path, bundle.hash)
    with h5py.File(path, "r") as h5:
        status = str(h5.attrs.get("status", "complete"))
    if status != "complete":
        return [report.Section(t, missing=f"{path} is a checkpoint, not a complete model") for t in titles]
    poses = read_poses(skeletons, bundle) if skeletons.is_file() else {}
    subjects = []
    for subject in project.subjects:
        if subject.id not in body_model.subject_ids:
            continue
        ids = [e.id for e in subject.scans if e.id in matched and e.id in poses]
        if ids:
            subjects.append((subject.id, ids, np.stack([matched[i][0] for i in ids]),
                             np.stack([matched[i][1] for i in ids]), np.stack([poses[i].q for i in ids])))
    fit_model = fit.template_model(bundle, body_model.correctives, body_model.skeleton)
    sections = [report.model_section(fit_model, body_model, subjects, bundle.template.vertices)]
    if subjects:  # Fig. 5 for the subject scanned in the fewest poses, in the other subjects' poses
        few = min(subjects, key=lambda s: len(s[1]))
        novel = [i for i in poses if i not in few[1]]
        sections.append(report.novel_pose_comparison_section(
            fit_model, body_model, few[0], novel, np.stack([poses[i].q for i in novel]) if novel else np.zeros((0, 0)),
            bundle.template.vertices))
    pose_array = np.stack([p.q for p in poses.values()]) if poses else np.zeros((0, body_model.skeleton.n_pose_dofs))
    return sections + [report.weight_series_section(body_model), model_viewer.viewer_section(body_model, pose_array)]


def run(project_path: str | Path, work: str | Path, out: str | Path, bench: str | Path | None = None,
        characters: tuple[str, ...] = (), summary: str | Path | None = None) -> list[report.Section]:
    """Build the report of ``work`` (a workflow output folder) into ``out`` (atomically), and
    its headline figures as JSON into ``summary`` if given."""
    project = read_project(project_path)
    work = Path(work)
    bench_figures = None
    if bench is not None:
        try:
            bench_figures = json.loads(Path(bench).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ScanfitError(f"{bench}: not a readable bench JSON report ({exc})") from None
        if not isinstance(bench_figures, dict):
            raise ScanfitError(f"{bench}: a bench report is a JSON object of sections")
    template_path = work / "template.h5"
    character_paths = [Path(c) for c in characters] or sorted(
        p for p in (work / "characters").glob("*.h5") if not p.name.endswith(".checkpoint.h5"))
    sections: list[report.Section] = []
    if template_path.is_file():
        bundle = load_template(template_path)
        matched_section, matched = _matched(bundle, project, work / "matched")
        sections.append(matched_section)
        if character_paths:
            sections += _characters(bundle, character_paths, matched, work / "skeletons.h5")
        else:
            sections.append(report.Section("Fitted characters", missing=f"no character in {work / 'characters'} "
                                                                        "(scanfit fit)"))
        sections += _model(bundle, work / "model.h5", project, matched, work / "skeletons.h5")
    else:
        sections += [report.Section(title, missing=f"{template_path} is missing (scanfit template build)")
                     for title in ("Matched scans: distance to the scan surface", "Fitted characters",
                                   "Correlated model (PPCA)", "Weight editing at constant height (Fig. 6)")]
    sections.append(report.bench_section(bench_figures, str(bench)))
    notes = [f"Project {project.name}: {len(project.subjects)} subjects, {len(project.scans)} scans; "
             f"outputs in {work}."]
    page = report.to_html(f"scanfit report: {project.name}", sections, notes)
    with atomic_output(out) as tmp:
        tmp.write_text(page)
    if summary is not None:
        with atomic_output(summary) as tmp:
            tmp.write_text(json.dumps(report.summary(sections, out, work), indent=2) + "\n")
    return sections


def print_summary(summary: dict, echo: Callable[[str], None] = print) -> None:
    """The headline figures and where the outputs are, as :func:`scanfit.pipeline.report.summary` lists them."""
    for title, figures in summary["sections"].items():
        if isinstance(figures, str):
            echo(f"  {title}: not available ({figures})")
        for key, value in figures.items() if isinstance(figures, dict) else ():
            echo(f"  {title}: {key} = {value:.2f}")
    echo(f"report: {summary['report']}; artifacts in {summary['work']}")
