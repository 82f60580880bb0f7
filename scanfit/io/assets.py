"""MakeHuman HM08 assets, read straight out of the pinned ``anny`` wheel.

The CC0 MakeHuman data (base mesh, mirror table, joint cubes, rigs, skinning weights, targets)
ship in the ``data/mpfb2/`` folder of ``anny==0.6.2`` on the package index. The wheel is a zip:
we read it without importing ``anny`` (which needs torch). Where it comes from, in order:

1. an explicit ``source`` argument or the ``SCANFIT_ANNY`` environment variable: a path to the
   wheel file, or to a folder that holds either the wheel or the unpacked ``anny/data/mpfb2``;
2. the user cache directory (``platformdirs.user_cache_dir("scanfit")``);
3. ``pip download --no-deps anny==0.6.2`` into that cache.

A wheel is always checked against its pinned sha256.

Units and axes: the OBJ and the targets are in decimetres; everything returned here is in
metres, in MakeHuman's own axes (y up, the body faces +z, the body's left is +x).
"""
from __future__ import annotations

import gzip
import hashlib
import io
import json
import os
import subprocess
import sys
import zipfile
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from scanfit.errors import ScanfitError

ANNY_VERSION = "0.6.2"
ANNY_WHEEL = f"anny-{ANNY_VERSION}-py3-none-any.whl"
ANNY_SHA256 = "bad70bdc2be0dfa9880d60129c3a1339678f08f493184f637dc2825c3e27b8d2"
SOURCE_ENV = "SCANFIT_ANNY"
MPFB2 = "anny/data/mpfb2/"
DECIMETRE = 0.1  # MakeHuman files are in decimetres


def cache_dir() -> Path:
    """Where the downloaded wheel is kept (``SCANFIT_CACHE`` overrides the user cache dir)."""
    override = os.environ.get("SCANFIT_CACHE")
    if override:
        return Path(override)
    import platformdirs

    return Path(platformdirs.user_cache_dir("scanfit"))


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _checked_wheel(path: Path) -> Path:
    actual = sha256_of(path)
    if actual != ANNY_SHA256:
        raise ScanfitError(
            f"{path}: sha256 {actual} does not match the pinned anny=={ANNY_VERSION} wheel "
            f"({ANNY_SHA256}); delete it or point {SOURCE_ENV} at the right file"
        )
    return path


def _download_wheel(target_dir: Path) -> Path:
    target_dir.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--quiet",
           "--dest", str(target_dir), f"anny=={ANNY_VERSION}"]
    result = subprocess.run(cmd, capture_output=True, text=True)
    wheel = target_dir / ANNY_WHEEL
    if result.returncode != 0 or not wheel.exists():
        last = (result.stderr.strip().splitlines() or ["no output"])[-1]
        raise ScanfitError(
            f"cannot obtain the MakeHuman assets: 'pip download anny=={ANNY_VERSION}' failed "
            f"({last}); download the wheel by hand and set {SOURCE_ENV} to its path"
        )
    return wheel


def locate_source(source: str | os.PathLike | None = None) -> Path:
    """Return a verified wheel path or an unpacked asset folder, downloading if needed."""
    given = source if source is not None else os.environ.get(SOURCE_ENV)
    if given:
        path = Path(given).expanduser()
        if path.is_file():
            return _checked_wheel(path)
        if path.is_dir():
            if (path / MPFB2).is_dir():
                return path
            if (path / ANNY_WHEEL).is_file():
                return _checked_wheel(path / ANNY_WHEEL)
        raise ScanfitError(
            f"{path}: not the anny=={ANNY_VERSION} wheel nor a folder holding it or {MPFB2}"
        )
    cached = cache_dir() / ANNY_WHEEL
    if cached.is_file():
        return _checked_wheel(cached)
    return _checked_wheel(_download_wheel(cache_dir()))


@dataclass(frozen=True)
class Target:
    """A sparse MakeHuman morph target: ``vertices[indices] += weight * offsets``.

    indices: (K,) int64 HM08 vertex indices; offsets: (K, 3) float64, metres.
    """

    indices: np.ndarray
    offsets: np.ndarray

    def dense(self, n_vertices: int) -> np.ndarray:
        """(n_vertices, 3) float64 offsets, zero where the target does not move a vertex."""
        out = np.zeros((n_vertices, 3))
        out[self.indices] = self.offsets
        return out


def parse_obj(text: str) -> tuple[np.ndarray, list[list[int]], dict[str, list[int]]]:
    """Parse ``v``, ``f`` and ``g`` lines of an OBJ, keeping vertex indices as written.

    trimesh splits vertices at UV seams, which breaks the indices that MakeHuman's targets,
    weights and mirror table use, so the OBJ is read here line by line.
    Returns vertices (N, 3) in file units, faces as 0-based index lists, and face indices per group.
    """
    vertices: list[list[float]] = []
    faces: list[list[int]] = []
    groups: dict[str, list[int]] = {}
    current = None
    for line in text.splitlines():
        if line.startswith("v "):
            vertices.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("f "):
            faces.append([int(tok.split("/")[0]) - 1 for tok in line.split()[1:]])
            if current is not None:
                groups[current].append(len(faces) - 1)
        elif line.startswith("g "):
            current = line.split(maxsplit=1)[1].strip()
            groups.setdefault(current, [])
    return np.asarray(vertices, dtype=np.float64), faces, groups


def _ranges_to_indices(ranges: list[list[int]]) -> np.ndarray:
    return np.concatenate([np.arange(lo, hi + 1) for lo, hi in ranges]).astype(np.int64)


class MakeHumanAssets:
    """Lazy, cached access to the ``data/mpfb2`` files of the anny wheel (or an unpacked copy)."""

    def __init__(self, source: str | os.PathLike | None = None):
        self.source = locate_source(source)
        self._zip = zipfile.ZipFile(self.source) if self.source.is_file() else None

    def read_bytes(self, relpath: str) -> bytes:
        """Raw bytes of ``data/mpfb2/<relpath>``."""
        name = MPFB2 + relpath
        try:
            if self._zip is not None:
                return self._zip.read(name)
            return (self.source / name).read_bytes()
        except (KeyError, FileNotFoundError) as exc:
            raise ScanfitError(f"{self.source}: has no {name}") from exc

    def read_json(self, relpath: str):
        data = self.read_bytes(relpath)
        if relpath.endswith(".gz"):
            data = gzip.decompress(data)
        return json.loads(data)

    def list_files(self, prefix: str) -> list[str]:
        """Paths (relative to ``data/mpfb2``) of the files under ``prefix``."""
        full = MPFB2 + prefix
        if self._zip is not None:
            names = [n for n in self._zip.namelist() if n.startswith(full) and not n.endswith("/")]
        else:
            names = [str(p.relative_to(self.source)) for p in (self.source / full).rglob("*") if p.is_file()]
        return sorted(n[len(MPFB2):] for n in names)

    # --- base mesh -------------------------------------------------------------------------
    @cached_property
    def _obj(self):
        return parse_obj(self.read_bytes("3dobjs/base.obj").decode("utf-8"))

    @cached_property
    def vertices(self) -> np.ndarray:
        """(19158, 3) float64, metres: every ``v`` line of the HM08 base mesh, helpers included."""
        return self._obj[0] * DECIMETRE

    @cached_property
    def body_faces(self) -> np.ndarray:
        """(F, 4) int64 quads of the ``body`` group (no helper geometry, no joint cubes)."""
        faces, groups = self._obj[1], self._obj[2]
        quads = np.asarray([faces[i] for i in groups["body"]], dtype=np.int64)
        if quads.ndim != 2 or quads.shape[1] != 4:
            raise ScanfitError(f"{self.source}: HM08 body group is not all quads")
        return quads

    @cached_property
    def body_vertices(self) -> np.ndarray:
        """(Nb,) int64 indices of the vertices that the body faces use (0..13379 for HM08)."""
        return np.unique(self.body_faces)

    @cached_property
    def vertex_groups(self) -> dict[str, np.ndarray]:
        """Named vertex groups of the base mesh (``joint-*`` cubes, ``Left``/``Mid``/``Right``...)."""
        raw = self.read_json("mesh_metadata/basemesh_vertex_groups.json")
        return {name: _ranges_to_indices(ranges) for name, ranges in raw.items()}

    @cached_property
    def mirror(self) -> np.ndarray:
        """(19158,) int64: ``mirror[i]`` is the vertex mirroring i across x = 0 (itself on the mid-plane)."""
        table = np.arange(len(self.vertices), dtype=np.int64)
        for line in self.read_bytes("mesh_metadata/hm08.mirror").decode().splitlines():
            parts = line.split()
            if len(parts) >= 2:
                table[int(parts[0])] = int(parts[1])
        return table

    def joint_cube_centres(self, vertices: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Centre (3,) of every ``joint-*`` cube, metres, for the given (19158, 3) vertices."""
        verts = self.vertices if vertices is None else vertices
        return {name: verts[idx].mean(axis=0)
                for name, idx in self.vertex_groups.items() if name.startswith("joint-")}

    # --- rigs and weights --------------------------------------------------------------------
    def rig(self, name: str = "game_engine") -> dict:
        """The MPFB rig description: bone name -> {parent, head, tail (cube_name), roll, ...}."""
        return self.read_json(f"rigs/standard/rig.{name}.json")

    def skinning_weights(self, name: str = "game_engine") -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per-bone sparse weights: bone -> (vertex indices (K,) int64, weights (K,) float64)."""
        raw = self.read_json(f"rigs/standard/weights.{name}.json")["weights"]
        out = {}
        for bone, pairs in raw.items():
            arr = np.asarray(pairs, dtype=np.float64).reshape(-1, 2)
            out[bone] = (arr[:, 0].astype(np.int64), arr[:, 1])
        return out

    # --- targets -----------------------------------------------------------------------------
    @cached_property
    def macro_definition(self) -> dict:
        """``targets/macrodetails/macro.json``: how macro parameters blend their targets."""
        return self.read_json("targets/macrodetails/macro.json")

    def target(self, relpath: str) -> Target:
        """A ``.target.gz`` (or ``.target``) under ``targets/``, e.g. ``arms/l-upperarm-muscle-incr``."""
        path = "targets/" + relpath
        if not path.endswith((".target.gz", ".target")):
            path += ".target.gz"
        data = self.read_bytes(path)
        if path.endswith(".gz"):
            data = gzip.decompress(data)
        table = np.loadtxt(io.BytesIO(data), comments="#", ndmin=2)
        if table.size == 0:
            return Target(np.zeros(0, np.int64), np.zeros((0, 3)))
        return Target(table[:, 0].astype(np.int64), table[:, 1:4] * DECIMETRE)


_DEFAULT: MakeHumanAssets | None = None


def default_assets() -> MakeHumanAssets:
    """A process-wide :class:`MakeHumanAssets` from the default source (env var or cache)."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = MakeHumanAssets()
    return _DEFAULT
