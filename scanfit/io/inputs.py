"""Readers for what users bring: scan meshes, marker CSVs and the project config.

Every reader validates as it reads and raises :class:`ScanfitError` with a one-line message
that names the file and says what is wrong. Units are metres: a scan or marker file whose
extent only makes sense in millimetres is refused rather than silently rescaled.
"""
from __future__ import annotations

import csv
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np
import trimesh

from scanfit.body.landmarks import CAESAR_LANDMARKS
from scanfit.errors import ScanfitError

PROJECT_FORMAT = 1
# A standing person spans under 2.5 m; a scan in millimetres spans hundreds of units.
MAX_EXTENT_M = 4.0


@dataclass(frozen=True)
class Scan:
    """A range scan: triangle mesh and per-vertex confidence.

    vertices (N, 3) float64, metres; faces (F, 3) int64; confidence (N,) float64 in [0, 1].
    """

    path: Path
    vertices: np.ndarray
    faces: np.ndarray
    confidence: np.ndarray


def _check_extent(path: Path, points: np.ndarray, what: str) -> None:
    extent = float(np.ptp(points, axis=0).max()) if len(points) else 0.0
    if extent > MAX_EXTENT_M:
        raise ScanfitError(
            f"{path}: {what} span {extent:.1f} units; scanfit expects metres "
            f"(is this file in millimetres? divide coordinates by 1000)"
        )


def _read_confidence_sidecar(path: Path, n_vertices: int) -> np.ndarray:
    try:
        values = np.load(path) if path.suffix == ".npy" else np.loadtxt(path, ndmin=1)
    except (OSError, ValueError) as exc:
        raise ScanfitError(f"{path}: unreadable confidence file: {exc}") from None
    values = np.asarray(values, dtype=np.float64).ravel()
    if len(values) != n_vertices:
        raise ScanfitError(f"{path}: {len(values)} confidence values for a scan of {n_vertices} vertices")
    return values


def read_scan(path: str | os.PathLike, confidence: str | os.PathLike | None = None) -> Scan:
    """Read a scan mesh (any format trimesh reads: PLY, OBJ, OFF, STL).

    Per-vertex confidence comes from ``confidence`` (a .npy or text sidecar, one value per
    vertex) if given, else from a PLY vertex property ``confidence``, else is 1 everywhere.
    """
    path = Path(path)
    if not path.is_file():
        raise ScanfitError(f"{path}: scan file does not exist")
    if path.stat().st_size == 0:
        raise ScanfitError(f"{path}: scan file is empty")
    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as exc:  # trimesh raises many types for malformed files
        raise ScanfitError(f"{path}: cannot read scan mesh: {exc}") from None
    vertices = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64)
    if len(vertices) == 0 or len(faces) == 0:
        raise ScanfitError(f"{path}: scan has no {'vertices' if len(vertices) == 0 else 'faces'}")
    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices)).any(axis=1).sum())
        raise ScanfitError(f"{path}: {bad} scan vertices have NaN or infinite coordinates")
    _check_extent(path, vertices, "scan vertices")

    if confidence is not None:
        conf = _read_confidence_sidecar(Path(confidence), len(vertices))
    else:
        raw = mesh.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
        if raw is not None and "confidence" in (raw.dtype.names or ()):
            conf = np.asarray(raw["confidence"], dtype=np.float64).ravel()
        else:
            conf = np.ones(len(vertices))
    if not np.isfinite(conf).all() or conf.min() < 0 or conf.max() > 1:
        raise ScanfitError(f"{path}: confidence values must lie in [0, 1]")
    return Scan(path=path, vertices=vertices, faces=faces, confidence=conf)


def read_markers(path: str | os.PathLike, known_names: Iterable[str]) -> dict[str, np.ndarray]:
    """Read a marker CSV with header ``name,x,y,z`` (metres); absent markers are absent rows.

    Returns marker name -> (3,) float64 position, in file order. Unknown names, duplicated
    names, non-numeric or non-finite coordinates and millimetre-sized files are errors.
    """
    path = Path(path)
    known = set(known_names)
    if not path.is_file():
        raise ScanfitError(f"{path}: marker file does not exist")
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ScanfitError(f"{path}: unreadable marker file: {exc}") from None
    if not rows:
        raise ScanfitError(f"{path}: marker file is empty")
    header = [h.strip().lower() for h in rows[0]]
    if header != ["name", "x", "y", "z"]:
        raise ScanfitError(f"{path}: header must be 'name,x,y,z', found {','.join(rows[0])!r}")
    markers: dict[str, np.ndarray] = {}
    for line_no, row in enumerate(rows[1:], start=2):
        if not row or all(not cell.strip() for cell in row):
            continue
        if len(row) != 4:
            raise ScanfitError(f"{path}:{line_no}: expected 4 fields (name,x,y,z), found {len(row)}")
        name = row[0].strip()
        if name not in known:
            raise ScanfitError(f"{path}:{line_no}: unknown marker name {name!r}")
        if name in markers:
            raise ScanfitError(f"{path}:{line_no}: marker {name!r} appears twice")
        try:
            xyz = np.array([float(v) for v in row[1:]])
        except ValueError:
            raise ScanfitError(f"{path}:{line_no}: non-numeric coordinates for {name!r}") from None
        if not np.isfinite(xyz).all():
            raise ScanfitError(f"{path}:{line_no}: NaN or infinite coordinates for {name!r}")
        markers[name] = xyz
    if not markers:
        raise ScanfitError(f"{path}: marker file has no markers")
    _check_extent(path, np.array(list(markers.values())), "markers")
    return markers


@dataclass(frozen=True)
class ScanEntry:
    """One scan of a project: its id, mesh path, marker path, optional confidence sidecar."""

    id: str
    mesh: Path
    markers: Path
    confidence: Path | None = None


@dataclass(frozen=True)
class Subject:
    """A person in the project: scans, which one is the standard standing pose, metadata."""

    id: str
    scans: tuple[ScanEntry, ...]
    standard_scan: str
    height_m: float | None = None
    weight_kg: float | None = None

    def scan(self, scan_id: str) -> ScanEntry:
        return next(s for s in self.scans if s.id == scan_id)


@dataclass(frozen=True)
class Project:
    """A scanfit project: subjects with their scans, and the marker names in use."""

    path: Path
    name: str
    subjects: tuple[Subject, ...]
    marker_names: tuple[str, ...]
    extra: dict = field(default_factory=dict)

    @property
    def root(self) -> Path:
        return self.path.parent

    @property
    def scans(self) -> list[tuple[Subject, ScanEntry]]:
        return [(subject, scan) for subject in self.subjects for scan in subject.scans]


def _require(cond: bool, path: Path, message: str) -> None:
    if not cond:
        raise ScanfitError(f"{path}: {message}")


def _optional_float(path: Path, where: str, value) -> float | None:
    if value is None:
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ScanfitError(f"{path}: {where} must be a number, found {value!r}") from None
    _require(np.isfinite(number) and number > 0, path, f"{where} must be positive, found {value!r}")
    return number


def _load_config(path: Path) -> tuple[Path, dict]:
    """The config file (``path`` or ``project.yaml`` in it) and its parsed top-level mapping."""
    import yaml

    if path.is_dir():
        path = path / "project.yaml"
    if not path.is_file():
        raise ScanfitError(f"{path}: project config does not exist")
    try:
        config = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise ScanfitError(f"{path}: invalid YAML: {str(exc).splitlines()[0]}") from None
    _require(isinstance(config, dict), path, "project config must be a mapping")
    _require(config.get("scanfit_project") == PROJECT_FORMAT, path,
             f"'scanfit_project: {PROJECT_FORMAT}' missing or unsupported")
    _require(config.get("units", "m") == "m", path, "only 'units: m' (metres) is supported")
    return path, config


def _read_scans(path: Path, sid: str, raw: dict, seen_scans: set[str]) -> list[ScanEntry]:
    """Subject ``sid``'s scan entries, their files checked; scan ids must be new to ``seen_scans``."""
    root = path.parent
    scans = []
    for raw_scan in raw.get("scans") or []:
        _require(isinstance(raw_scan, dict) and {"id", "mesh", "markers"} <= set(raw_scan), path,
                 f"subject {sid!r}: each scan needs id, mesh and markers")
        scan_id = str(raw_scan["id"])
        _require(scan_id not in seen_scans, path, f"scan id {scan_id!r} used twice")
        seen_scans.add(scan_id)
        conf = raw_scan.get("confidence")
        entry = ScanEntry(scan_id, root / raw_scan["mesh"], root / raw_scan["markers"],
                          root / conf if conf else None)
        for file in (entry.mesh, entry.markers, entry.confidence):
            _require(file is None or file.is_file(), path,
                     f"scan {scan_id!r}: file {file} does not exist")
        scans.append(entry)
    _require(scans, path, f"subject {sid!r} has no scans")
    return scans


def _read_subjects(path: Path, raw_subjects) -> tuple[Subject, ...]:
    """The ``subjects`` list of the config at ``path``."""
    subjects = []
    seen_scans: set[str] = set()
    _require(isinstance(raw_subjects, list) and raw_subjects, path, "no subjects listed")
    for i, raw in enumerate(raw_subjects):
        _require(isinstance(raw, dict) and "id" in raw, path, f"subject #{i + 1} has no id")
        sid = str(raw["id"])
        _require(all(s.id != sid for s in subjects), path, f"subject {sid!r} listed twice")
        scans = _read_scans(path, sid, raw, seen_scans)
        standard = str(raw.get("standard_scan", scans[0].id))
        _require(any(s.id == standard for s in scans), path,
                 f"subject {sid!r}: standard_scan {standard!r} is not one of its scans")
        subjects.append(Subject(
            id=sid, scans=tuple(scans), standard_scan=standard,
            height_m=_optional_float(path, f"subject {sid!r} height_m", raw.get("height_m")),
            weight_kg=_optional_float(path, f"subject {sid!r} weight_kg", raw.get("weight_kg")),
        ))
    return tuple(subjects)


def read_project(path: str | os.PathLike) -> Project:
    """Read and validate ``project.yaml`` (or the folder holding it).

    Format (paths relative to the config file)::

        scanfit_project: 1
        name: my-study
        units: m
        markers: {extra: [My Marker]}      # optional project markers beyond the CAESAR 73
        subjects:
          - id: s00
            height_m: 1.74                 # optional
            weight_kg: 71.0                # optional
            standard_scan: s00_standing
            scans:
              - {id: s00_standing, mesh: s00/standing.ply, markers: s00/standing.csv}
    """
    path, config = _load_config(Path(path))
    extra = list((config.get("markers") or {}).get("extra") or [])
    clash = set(extra) & set(CAESAR_LANDMARKS)
    _require(not clash, path, f"extra markers repeat CAESAR names: {sorted(clash)}")
    _require(len(set(extra)) == len(extra), path, "extra marker names are not unique")
    return Project(
        path=path,
        name=str(config.get("name", path.parent.name)),
        subjects=_read_subjects(path, config.get("subjects")),
        marker_names=tuple(CAESAR_LANDMARKS) + tuple(extra),
        extra={k: v for k, v in config.items() if k not in {"scanfit_project", "name", "units", "markers", "subjects"}},
    )
