"""Held-out landmarks: CAESAR markers the bench withholds from IK and matching and scores after.

The bench's ik and match sections run on a copy of the world's project whose marker files lack
the rows of :data:`HELDOUT_LANDMARKS` (:func:`heldout_project`); the match section then scores
where each matched template puts those markers (``template.markers``, barycentric on the
template) against the truth's marker positions (``match.heldout_landmark_rms_mm``). A
landmark the stages never saw tests the dense correspondence between markers, which the
markers the matching is pulled to cannot.
"""
from __future__ import annotations

import csv
import io
from pathlib import Path

import yaml

from scanfit.errors import ScanfitError
from scanfit.io.artifacts import atomic_output

# Ten landmarks spread over the body (head, chest, flank, hip, back, shoulder, elbow, wrist,
# knee, ankle; left and right alternating), each with neighbours that stay to pose its limb:
# the eq. 9 joint regressor keeps at least five landmarks on every joint's support without
# them, and the bench's swapped marker pair (``scanfit.bench.ik.SWAPPED_PAIR``) is not among them.
HELDOUT_LANDMARKS: tuple[str, ...] = (
    "Sellion", "Substernale", "Lt. 10th Rib", "Rt. Iliocristale", "10th Rib Midspine",
    "Rt. Axilla, Post.", "Lt. Radiale", "Rt. Ulnar Styloid", "Lt. Knee Crease", "Rt. Sphyrion")


def _write_if_changed(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically unless it already holds it (keeps the stages'
    up-to-date checks on the unchanged files)."""
    if path.is_file() and path.read_text(encoding="utf-8") == text:
        return
    with atomic_output(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def filtered_markers(path: Path, withheld: tuple[str, ...]) -> str:
    """The text of the marker CSV ``path`` (header ``name,x,y,z``) without the rows of ``withheld``."""
    try:
        rows = list(csv.reader(path.read_text(encoding="utf-8").splitlines()))
    except (OSError, UnicodeDecodeError) as exc:
        raise ScanfitError(f"{path}: unreadable marker file: {exc}") from None
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    for k, row in enumerate(rows):
        if k == 0 or not row or row[0].strip() not in withheld:
            writer.writerow(row)
    return out.getvalue()


def heldout_project(project_path: str | Path, out_dir: str | Path,
                    withheld: tuple[str, ...] = HELDOUT_LANDMARKS) -> Path:
    """Write ``out_dir/project.yaml``: the project at ``project_path`` with its scans' meshes
    and confidences referred to where they are, and its marker files copied into ``out_dir``
    without the rows of ``withheld``; returns the new config's path. Files already current are
    left untouched."""
    project_path = Path(project_path)
    project_path = project_path / "project.yaml" if project_path.is_dir() else project_path
    out_dir = Path(out_dir)
    try:
        config = yaml.safe_load(project_path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise ScanfitError(f"{project_path}: cannot read the project config: {exc}") from None
    if not isinstance(config, dict) or not isinstance(config.get("subjects"), list):
        raise ScanfitError(f"{project_path}: a project config with a subjects list is needed")
    root = project_path.parent.resolve()
    for subject in config["subjects"]:
        for scan in subject.get("scans") or []:
            for key in ("mesh", "confidence"):
                if scan.get(key):
                    scan[key] = str(root / scan[key])
            source = root / scan["markers"]
            target = out_dir / f"{scan['id']}.markers.csv"
            _write_if_changed(target, filtered_markers(source, withheld))
            scan["markers"] = target.name
    _write_if_changed(out_dir / "project.yaml", yaml.safe_dump(config, sort_keys=False))
    return out_dir / "project.yaml"
