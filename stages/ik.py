"""``scanfit ik PROJECT``: marker IK with bone estimation and the joint-centre prior (paper §4.1.1)."""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import click
import numpy as np

from scanfit.errors import ScanfitError
from scanfit.io.artifacts import file_hash, load_template, write_artifact
from scanfit.io.inputs import Project, read_markers, read_project
from scanfit.learning import ik


def subject_markers(project: Project, subject, names: tuple[str, ...], settings: ik.IkSettings,
                    warn) -> tuple[list, np.ndarray]:
    """The subject's fittable scans and their markers (S, M, 3), NaN where absent.

    Markers the template does not have are ignored; a scan with too few markers is refused:
    ``warn`` gets a message naming its file, and the scan is left out.
    """
    scans, rows = [], []
    index = {n: i for i, n in enumerate(names)}
    for scan in subject.scans:
        values = np.full((len(names), 3), np.nan)
        for name, xyz in read_markers(scan.markers, project.marker_names).items():
            if name in index:
                values[index[name]] = xyz
        reason = ik.check_scan(values, settings)
        if reason:
            warn(f"{scan.markers}: {reason}; scan {scan.id} skipped")
            continue
        scans.append(scan)
        rows.append(values)
    return scans, np.asarray(rows).reshape(-1, len(names), 3)


def run(project_path: str | Path, template_path: str | Path, out: str | Path,
        settings: ik.IkSettings = ik.IkSettings(), subjects: tuple[str, ...] = (),
        progress: bool = True, warn=None) -> dict:
    """Fit every (or the named) subject and write ``skeletons.h5`` atomically; return a summary."""
    from tqdm import tqdm

    warn = warn or (lambda message: click.echo(f"scanfit ik: warning: {message}", err=True))
    project = read_project(project_path)
    bundle = load_template(template_path)
    chosen = [s for s in project.subjects if not subjects or s.id in subjects]
    unknown = sorted(set(subjects) - {s.id for s in project.subjects})
    if unknown:
        raise ScanfitError(f"{project.path}: no subject {', '.join(unknown)}")
    skeleton, model, template = bundle.skeleton, bundle.markers, bundle.template
    names = template.markers.names
    rest = template.markers.positions(template.vertices)
    fits, scan_rows, skipped = [], [], []
    start = time.perf_counter()
    for subject in tqdm(chosen, desc="ik", unit="subject", disable=not progress):
        scans, measured = subject_markers(project, subject, names, settings, warn)
        skipped += [s.id for s in subject.scans if s not in scans]
        if not scans:
            warn(f"subject {subject.id}: no scan left to fit; subject skipped")
            continue
        ids = [s.id for s in scans]
        standard = ids.index(subject.standard_scan) if subject.standard_scan in ids else None
        if standard is None and settings.use_prior:
            warn(f"subject {subject.id}: standard scan {subject.standard_scan} skipped, fitted without the prior")
        fit = ik.fit_subject(skeleton, model, rest, measured, standard, settings)
        fits.append((subject.id, fit))
        scan_rows += [(s.id, len(fits) - 1, i == standard, i) for i, s in enumerate(scans)]
    if not fits:
        raise ScanfitError(f"{project.path}: no subject could be fitted")
    seconds = time.perf_counter() - start

    def per_scan(attr: str) -> np.ndarray:
        return np.stack([getattr(fits[k][1], attr)[i] for _, k, _, i in scan_rows])

    datasets = {
        "joint_names": list(skeleton.joint_names), "pose_dof_names": list(skeleton.pose_dof_names),
        "bone_dof_names": list(skeleton.bone_dof_names), "marker_names": list(names),
        "marker_joint": model.marker_joint,
        "subjects/ids": [sid for sid, _ in fits],
        "subjects/bones": np.stack([f.bones for _, f in fits]),
        "subjects/marker_offsets": np.stack([f.offsets for _, f in fits]),
        "subjects/prior_joints": np.stack([f.prior_joints for _, f in fits]),
        "subjects/cost": np.array([f.cost for _, f in fits]),
        "subjects/iterations": np.array([f.iterations for _, f in fits], dtype=np.int64),
        "subjects/converged": np.array([f.converged for _, f in fits]),
        "scans/ids": [sid for sid, _, _, _ in scan_rows],
        "scans/subject": np.array([k for _, k, _, _ in scan_rows], dtype=np.int64),
        "scans/standard": np.array([std for _, _, std, _ in scan_rows]),
        "scans/poses": per_scan("poses"), "scans/joint_centres": per_scan("joint_centres"),
        "scans/marker_residuals": per_scan("residuals"), "scans/marker_status": per_scan("status"),
        "scans/marker_rms": per_scan("rms_m"),
    }
    inputs = {str(template_path): file_hash(template_path), str(project.path): file_hash(project.path)}
    inputs |= {str(s.markers): file_hash(s.markers) for subject in chosen for s in subject.scans}
    write_artifact(out, "skeletons", datasets, template_hash=bundle.hash,
                   parameters=dataclasses.asdict(settings) | {"subjects": list(subjects)}, inputs=inputs,
                   attributes={"seconds": seconds, "skipped": json.dumps(skipped)})
    return {"n_subjects": len(fits), "n_scans": len(scan_rows), "skipped": skipped, "seconds": seconds,
            "marker_rms_mm": float(np.sqrt(np.nanmean(datasets["scans/marker_rms"] ** 2)) * 1000)}


@click.command("ik")
@click.argument("project", type=click.Path(exists=True))
@click.option("--template", "template_path", type=click.Path(dir_okay=False), required=True,
              help="Template artifact (scanfit template build).")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="skeletons.h5 to write.")
@click.option("--no-prior", is_flag=True, help="Markers alone, without the joint-centre prior of eq. 9.")
@click.option("--subject", "subjects", multiple=True, help="Fit only this subject (repeatable).")
@click.option("--min-markers", type=click.IntRange(4), default=ik.IkSettings.min_markers, show_default=True,
              help="Scans with fewer markers are skipped with a warning.")
def command(project: str, template_path: str, out: str, no_prior: bool, subjects: tuple[str, ...],
            min_markers: int) -> None:
    """Fit bones per subject and a pose per scan to PROJECT's markers (paper §4.1.1)."""
    settings = ik.IkSettings(use_prior=not no_prior, min_markers=min_markers)
    summary = run(project, template_path, out, settings, subjects)
    click.echo(f"ik: {summary['n_subjects']} subjects, {summary['n_scans']} scans "
               f"({len(summary['skipped'])} skipped), marker RMS {summary['marker_rms_mm']:.1f} mm "
               f"-> {out} ({summary['seconds']:.0f} s)")
