"""Template matching (Allen, Curless & Popović 2003).

Every template vertex i gets its own affine transform T_i (3 x 4) applied to its initial position
h_i = (v_i, 1) (metres, homogeneous), so the matched vertex is e_i = T_i h_i. The energy is

    E = w_d sum_i c_i |T_i h_i - p_i|^2                     data: p_i the closest compatible scan
                                                             point, c_i its scan confidence (0 if
                                                             none is compatible: holes, rims,
                                                             normals that disagree, too far)
      + w_s sum_{(i, j) in edges} |T_i - T_j|_F^2            smoothness of the affine field
      + w_m sum_k |sum_c beta_kc T_{f_kc} h_{f_kc} - m_k|^2   markers: template marker k at
                                                             barycentric beta_k in face f_k
      + eps sum_i |T_i - [I | 0]|_F^2                        a vanishing pull to the identity
                                                             that keeps the system definite

For fixed correspondences p_i the energy is quadratic in the affines and separates over the three
output coordinates with one shared matrix: with X (4V, 3) stacking the T_i^T, E = |A X - B|^2
for a sparse A, so one sparse factorisation of the (4V, 4V) normal matrix A^T A solves all three
right-hand sides. Matching alternates closest points and solves, along a schedule that starts
marker-dominated (the markers place the template, the data are not trusted yet) and ends
data-dominated with a loose smoothness (Allen 2003 §4.2).

The initial template (skinned, standard or a fitted character: Allen et al. 2006 §3) comes
from :mod:`scanfit.learning.match_init`. Before the affine fit, it is carried onto the markers
by the smoothest displacement field that does so (least-squares cotangent bi-Laplacian, a discrete thin
plate: :func:`marker_warp`), coarse before fine. The affine smoothness alone spreads a marker's pull
like a membrane, in a cone that is sharp at the marker and too weak between markers, and the
data term, which only pulls across the surface, then freezes whatever tangential offset is
left; the thin plate spreads the 70-odd markers' offsets smoothly over the whole body first.

Shapes: V template vertices, F template faces, N scan vertices, M markers. Metres throughout.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from scanfit.errors import ScanfitError
from scanfit.geometry import mesh
from scanfit.learning.match_init import bending_energy

# --- the schedule -----------------------------------------------------------------------------

@dataclass(frozen=True)
class Stage:
    """One step of the weight schedule: term weights, the data distance cut-off (m), iterations.

    Weights multiply sums of squares in metres (data, markers) and of unitless affine
    differences (smoothness); only their ratios matter.
    """

    data: float
    smooth: float
    markers: float
    max_distance_m: float
    iterations: int


# Marker-dominated to data-dominated (Allen 2003 §4.2): first the markers alone (with a loose
# smoothness) pull the template onto the scan's landmarks, then the data come in, weakly at
# first, with a shrinking distance cut-off while the markers and the smoothness relax. Tuned on
# the small sample world: a looser smoothness early gives better correspondences, because the
# data term only pulls across the surface and so freezes whatever sliding is left along it.
DEFAULT_SCHEDULE: tuple[Stage, ...] = (
    Stage(data=0.0, smooth=0.1, markers=10.0, max_distance_m=0.0, iterations=1),
    Stage(data=0.1, smooth=0.1, markers=10.0, max_distance_m=0.10, iterations=4),
    Stage(data=1.0, smooth=0.03, markers=3.0, max_distance_m=0.05, iterations=4),
    Stage(data=1.0, smooth=0.01, markers=1.0, max_distance_m=0.03, iterations=4),
    Stage(data=1.0, smooth=0.001, markers=0.1, max_distance_m=0.02, iterations=6),
)


# Markers (m^2) against the thin-plate bending of the warp's displacements (unitless): a marker
# missed by 1 cm costs as much as one unit of bending. Tuned on the seed-0 small world: the held-out
# landmarks' error of the warp projected onto the true surface is flat from 3e3 to 3e4 (8.6 mm).
WARP_MARKER_WEIGHT = 1e4


@dataclass(frozen=True)
class MatchSettings:
    """Matching controls.

    max_normal_angle_deg: a scan point is compatible only if its normal is within this angle of
    the deformed template's normal. identity_weight: eps of the identity pull. min_markers: scans
    with fewer present markers are refused. max_marker_gap_m: scans whose markers lie (median)
    further than this from the scan surface are refused (markers and scan do not overlap).
    tolerance_m: a stage stops early once no vertex moves more than this in an iteration.
    warp_marker_weight: weight of the markers against the thin-plate bending in :func:`marker_warp`
    (0: no warp, the affine fit starts from the initial template itself).
    """

    schedule: tuple[Stage, ...] = DEFAULT_SCHEDULE
    max_normal_angle_deg: float = 60.0
    identity_weight: float = 1e-8
    min_markers: int = 8
    max_marker_gap_m: float = 0.05
    tolerance_m: float = 2e-5
    warp_marker_weight: float = WARP_MARKER_WEIGHT

    def as_dict(self) -> dict:
        """JSON-able parameters (for the artifact's ``parameters``)."""
        return {"schedule": [s.__dict__ for s in self.schedule],
                "max_normal_angle_deg": self.max_normal_angle_deg,
                "identity_weight": self.identity_weight, "min_markers": self.min_markers,
                "max_marker_gap_m": self.max_marker_gap_m, "tolerance_m": self.tolerance_m,
                "warp_marker_weight": self.warp_marker_weight}


# --- closest points on the scan ---------------------------------------------------------------

def closest_on_triangles(points: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
                         ) -> np.ndarray:
    """Barycentric coordinates (K, 3) of the closest point to each of points (K, 3) on the
    triangles (a, b, c), each (K, 3); exact (Ericson, Real-Time Collision Detection §5.1.5),
    so a point closest to an edge or a corner gets exact zeros in the other coordinates."""
    ab, ac, ap = b - a, c - a, points - a
    bp, cp = points - b, points - c
    dot = lambda u, v: np.einsum("ij,ij->i", u, v)  # noqa: E731 (a local shorthand)
    d1, d2, d3, d4, d5, d6 = dot(ab, ap), dot(ac, ap), dot(ab, bp), dot(ac, bp), dot(ab, cp), dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2

    def ratio(num, den):
        return np.divide(num, den, out=np.zeros_like(num), where=den != 0)

    total = va + vb + vc
    v, w = ratio(vb, total), ratio(vc, total)
    bary = np.stack([1.0 - v - w, v, w], axis=1)
    # Ericson tests the Voronoi regions in the order A, B, AB, C, AC, BC, inside and returns at
    # the first hit; assigning them in reverse lets the earlier tests win.
    t = ratio(d4 - d3, (d4 - d3) + (d5 - d6))
    regions = [
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), np.stack([0 * t, 1 - t, t], 1)),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), np.stack([1 - (s := ratio(d2, d2 - d6)), 0 * s, s], 1)),
        ((d6 >= 0) & (d5 <= d6), np.array([0.0, 0.0, 1.0])),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), np.stack([1 - (r := ratio(d1, d1 - d3)), r, 0 * r], 1)),
        ((d3 >= 0) & (d4 <= d3), np.array([0.0, 1.0, 0.0])),
        ((d1 <= 0) & (d2 <= 0), np.array([1.0, 0.0, 0.0])),
    ]
    for mask, value in regions:
        bary = np.where(mask[:, None], value, bary)
    return bary


@dataclass(frozen=True)
class Correspondences:
    """Closest scan points of query points (K,): points (K, 3), normals (K, 3) unit, confidence
    (K,) interpolated scan confidence, on_rim (K,) bool (the closest point is on the scan's
    boundary: the query lies over a hole or beyond the scan's edge)."""

    points: np.ndarray
    normals: np.ndarray
    confidence: np.ndarray
    on_rim: np.ndarray


class ScanSurface:
    """A scan mesh prepared for closest-point queries.

    vertices (N, 3) metres, faces (F, 3), confidence (N,). Queries look at the triangles around
    the ``neighbours`` nearest scan vertices (KD-tree), which holds the true closest triangle
    on a scan mesh of near-uniform edges.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, confidence: np.ndarray,
                 neighbours: int = 2):
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        self.confidence = np.asarray(confidence, dtype=np.float64)
        self.neighbours = int(neighbours)
        self.normals = mesh.vertex_normals(self.vertices, self.faces)
        self.tree = cKDTree(self.vertices)
        n = len(self.vertices)
        # Faces around each vertex, padded with -1 to the largest valence.
        incidence = sp.csr_matrix((np.ones(self.faces.size), (self.faces.ravel(),
                                   np.repeat(np.arange(len(self.faces)), 3))), shape=(n, len(self.faces)))
        counts = np.diff(incidence.indptr)
        self.vertex_faces = np.full((n, max(int(counts.max()), 1)), -1, dtype=np.int64)
        self.vertex_faces[np.repeat(np.arange(n), counts),
                          np.arange(incidence.nnz) - np.repeat(incidence.indptr[:-1], counts)] = incidence.indices
        # Which face edges (corner k to corner k+1) and vertices lie on the scan's boundary: the
        # edges only one face uses, counted over one integer key per edge (a sort of (3F,)
        # integers, not of (3F, 2) rows: a tenth of the time on a 300 000-vertex scan).
        nxt = np.roll(self.faces, -1, axis=1)
        keys = np.minimum(self.faces, nxt) * n + np.maximum(self.faces, nxt)
        _, inverse, counts = np.unique(keys.ravel(), return_inverse=True, return_counts=True)
        self.rim_edge = (counts[inverse] == 1).reshape(self.faces.shape)          # (F, 3)
        self.rim_vertex = np.zeros(n, dtype=bool)
        self.rim_vertex[self.faces[self.rim_edge]] = True
        self.rim_vertex[nxt[self.rim_edge]] = True

    def closest(self, points: np.ndarray) -> Correspondences:
        """Closest points on the scan surface to query points (K, 3)."""
        points = np.asarray(points, dtype=np.float64)
        k = min(self.neighbours, len(self.vertices))
        _, near = self.tree.query(points, k=k)
        near = np.asarray(near).reshape(len(points), k)
        candidates = self.vertex_faces[near].reshape(len(points), k * self.vertex_faces.shape[1])
        valid = candidates >= 0
        faces = np.where(valid, candidates, 0)
        corners = self.vertices[self.faces[faces]]                # (K, C, 3, 3)
        query = np.broadcast_to(points[:, None], faces.shape + (3,)).reshape(-1, 3)
        flat = corners.reshape(-1, 3, 3)
        bary = closest_on_triangles(query, flat[:, 0], flat[:, 1], flat[:, 2])
        found = np.einsum("ik,ikd->id", bary, flat)
        dist = np.where(valid.ravel(), np.linalg.norm(found - query, axis=1), np.inf).reshape(faces.shape)
        best = np.argmin(dist, axis=1)
        pick = np.arange(len(points)) * faces.shape[1] + best
        face, bary, found = faces[np.arange(len(points)), best], bary[pick], found[pick]
        f = self.faces[face]
        normals = np.einsum("ik,ikd->id", bary, self.normals[f])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
        # On a rim edge when the coordinate opposite that edge is zero; at a rim corner when the
        # point is that corner.
        on_edge = (bary[:, [2, 0, 1]] == 0) & self.rim_edge[face]
        on_corner = (bary == 1) & self.rim_vertex[f]
        return Correspondences(found, normals, np.einsum("ik,ik->i", bary, self.confidence[f]),
                               on_edge.any(axis=1) | on_corner.any(axis=1))


def compatible(corr: Correspondences, points: np.ndarray, normals: np.ndarray,
               max_distance_m: float, max_normal_angle_deg: float) -> np.ndarray:
    """(K,) bool: the closest scan point is usable for query points (K, 3) with normals (K, 3):
    not on the scan's rim, nearer than ``max_distance_m``, normals within the angle."""
    near = np.linalg.norm(corr.points - points, axis=1) < max_distance_m
    facing = np.einsum("ij,ij->i", corr.normals, normals) > np.cos(np.radians(max_normal_angle_deg))
    return near & facing & ~corr.on_rim


# --- the linear least-squares system ----------------------------------------------------------

class AffineSystem:
    """The normal equations of the matching energy for a template with initial vertices (V, 3).

    Unknowns X (4V, 3): rows 4i..4i+3 are T_i^T, so that the matched vertices are ``D X`` with
    D (V, 4V) holding h_i in row i. Marker rows K (M, 4V) hold beta_kc h_c at the markers'
    corners. Smoothness is (L kron I_4) with L the graph Laplacian of the template's edges.
    Internally the unknowns are kept in a fill-reducing order, found once on the (V, V) vertex
    graph (every term couples only a vertex's own four rows and those of its neighbours), so
    each solve is a plain factorisation without a fresh ordering of the 4V unknowns.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, marker_face: np.ndarray,
                 marker_bary: np.ndarray):
        v = np.asarray(vertices, dtype=np.float64)
        n = len(v)
        self.n_vertices = n
        adj = mesh.adjacency(faces, n)
        laplacian = sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj
        # SuperLU's perm_c gives each column's new position; the elimination order is its inverse.
        graph = (laplacian + sp.identity(n)).tocsc()
        vertex_order = np.argsort(spla.splu(graph, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                            options={"SymmetricMode": True}).perm_c)
        self.order = (4 * vertex_order[:, None] + np.arange(4)).ravel()
        h = np.concatenate([v, np.ones((n, 1))], axis=1)
        rows = np.repeat(np.arange(n), 4)
        self.D = sp.csr_matrix((h.ravel(), (rows, np.arange(4 * n))), shape=(n, 4 * n))[:, self.order]
        corners = np.asarray(faces)[np.asarray(marker_face)]                      # (M, 3)
        m = len(corners)
        values = np.asarray(marker_bary)[:, :, None] * h[corners]                # (M, 3, 4)
        cols = 4 * corners[:, :, None] + np.arange(4)
        self.K = sp.csr_matrix((values.ravel(), (np.repeat(np.arange(m), 12), cols.ravel())),
                               shape=(m, 4 * n))[:, self.order]
        self.edges = mesh.edges(faces)
        self.smooth = sp.kron(laplacian, sp.identity(4), format="csr")[self.order][:, self.order]
        self.identity = np.tile(np.eye(4, 3), (n, 1))                            # X of T_i = [I | 0]

    def vertices(self, x: np.ndarray) -> np.ndarray:
        """Matched vertices (V, 3) of affines X (4V, 3)."""
        return self.D @ x[self.order]

    def markers(self, x: np.ndarray) -> np.ndarray:
        """Template marker positions (M, 3) under affines X (4V, 3)."""
        return self.K @ x[self.order]

    def solve(self, data_weight: np.ndarray, data_targets: np.ndarray, smooth_weight: float,
              marker_weight: np.ndarray, marker_targets: np.ndarray, identity_weight: float) -> np.ndarray:
        """Minimise the energy for fixed targets; returns X (4V, 3).

        data_weight (V,) per-vertex weights (stage weight times confidence, 0 where incompatible);
        data_targets (V, 3); marker_weight (M,) (0 for absent markers); marker_targets (M, 3),
        any finite value where the weight is 0.
        """
        wd, wm = sp.diags(data_weight), sp.diags(marker_weight)
        normal = (self.D.T @ wd @ self.D + self.K.T @ wm @ self.K + smooth_weight * self.smooth
                  + identity_weight * sp.identity(4 * self.n_vertices)).tocsc()
        rhs = (self.D.T @ (data_weight[:, None] * data_targets)
               + self.K.T @ (marker_weight[:, None] * marker_targets) + identity_weight * self.identity[self.order])
        # Symmetric positive definite and already ordered: no pivoting, no new ordering.
        lu = spla.splu(normal, permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        x = np.empty_like(rhs)
        x[self.order] = lu.solve(rhs)
        return x

    def smoothness(self, x: np.ndarray) -> float:
        """sum over edges of |T_i - T_j|_F^2 for affines X (4V, 3)."""
        d = x.reshape(-1, 4, 3)
        return float(((d[self.edges[:, 0]] - d[self.edges[:, 1]]) ** 2).sum())


# --- the marker warp --------------------------------------------------------------------------

def marker_warp(vertices: np.ndarray, faces: np.ndarray, marker_face: np.ndarray, marker_bary: np.ndarray,
                scan_markers: np.ndarray, marker_weight: float = WARP_MARKER_WEIGHT) -> np.ndarray:
    """The template (V, 3) moved by the smoothest displacement field D (V, 3) that carries its
    markers onto the scan's: D minimises D^T E D + marker_weight sum_k |beta_k D_{f_k} - r_k|^2
    with E the thin-plate bending energy on the template
    (:func:`scanfit.learning.match_init.bending_energy`: constant offsets cost nothing) and r_k
    the offset from template marker k to scan marker k (M, 3), NaN where absent (left out).

    The metric bending beats the umbrella bi-Laplacian it replaced: on the seed-0 small world
    the held-out landmarks' error of the warp projected onto the true surface is 8.6 mm against 9.2.
    """
    v = np.asarray(vertices, dtype=np.float64)
    n = len(v)
    present = np.isfinite(scan_markers).all(axis=1)
    corners = np.asarray(faces)[np.asarray(marker_face)[present]]                 # (P, 3)
    k = sp.csr_matrix((np.asarray(marker_bary)[present].ravel(),
                       (np.repeat(np.arange(len(corners)), 3), corners.ravel())), shape=(len(corners), n))
    offsets = scan_markers[present] - k @ v
    # The tiny ridge keeps parts without markers (none on the template) definite.
    normal = (bending_energy(v, faces) + marker_weight * (k.T @ k) + 1e-12 * sp.identity(n)).tocsc()
    return v + spla.splu(normal).solve(marker_weight * (k.T @ offsets))


# --- matching ---------------------------------------------------------------------------------

@dataclass
class MatchResult:
    """The matched template of one scan.

    vertices (V, 3): e_i, metres, in the scan's frame. confidence (V,): scan confidence at the
    final compatible closest point, 0 where there was none (holes, rims, disagreeing normals).
    energies: final unweighted terms (data m^2 confidence-weighted, smoothness, markers m^2),
    the final stage's weighted total, data / marker RMS (m). iterations: closest-point rounds.
    seconds: wall time; cpu_seconds: processor time of this process (one core's worth when
    the numerical libraries run single-threaded, whatever else shares the machine).
    """

    vertices: np.ndarray
    confidence: np.ndarray
    energies: dict[str, float]
    iterations: int
    seconds: float
    cpu_seconds: float
    history: list[dict[str, float]] = field(default_factory=list)


def check_markers(surface: ScanSurface, scan_markers: np.ndarray, settings: MatchSettings) -> None:
    """Refuse markers (M, 3) (NaN if absent) that are too few or do not lie on the scan."""
    present = np.isfinite(scan_markers).all(axis=1)
    if present.sum() < settings.min_markers:
        raise ScanfitError(f"only {int(present.sum())} markers present; matching needs at least "
                           f"{settings.min_markers}")
    gap = float(np.median(np.linalg.norm(
        surface.closest(scan_markers[present]).points - scan_markers[present], axis=1)))
    if gap > settings.max_marker_gap_m:
        raise ScanfitError(f"markers lie {gap * 1000:.0f} mm (median) from the scan surface, more than "
                           f"{settings.max_marker_gap_m * 1000:.0f} mm: markers and scan do not overlap")


class Interrupted(Exception):
    """Matching was asked to stop (``interrupt()`` returned True) between closest-point rounds."""


def match(initial: np.ndarray, faces: np.ndarray, marker_face: np.ndarray, marker_bary: np.ndarray,
          surface: ScanSurface, scan_markers: np.ndarray, settings: MatchSettings = MatchSettings(),
          progress: Callable[[int], None] | None = None,
          interrupt: Callable[[], bool] | None = None) -> MatchResult:
    """Fit the template with initial vertices (V, 3) and faces (F, 3) to a scan: first
    :func:`marker_warp` (unless ``settings.warp_marker_weight`` is 0), then the schedule.

    marker_face (M,), marker_bary (M, 3): the template markers; scan_markers (M, 3) in the same
    order, NaN where absent. progress(n) is called after every closest-point round, and
    interrupt() before each: when it returns True, :class:`Interrupted` is raised.
    Raises :class:`ScanfitError` when the markers cannot guide the match (see :func:`check_markers`).
    """
    start, cpu_start = time.perf_counter(), time.process_time()
    check_markers(surface, scan_markers, settings)
    if settings.warp_marker_weight > 0:
        initial = marker_warp(initial, faces, marker_face, marker_bary, scan_markers, settings.warp_marker_weight)
    system = AffineSystem(initial, faces, marker_face, marker_bary)
    present = np.isfinite(scan_markers).all(axis=1)
    marker_targets = np.where(present[:, None], scan_markers, 0.0)
    x = system.identity.copy()
    current = system.vertices(x)
    history: list[dict[str, float]] = []
    iterations = 0
    for stage in settings.schedule:
        for _ in range(stage.iterations):
            if interrupt is not None and interrupt():
                raise Interrupted
            corr = surface.closest(current)
            usable = compatible(corr, current, mesh.vertex_normals(current, faces),
                                stage.max_distance_m, settings.max_normal_angle_deg)
            confidence = np.where(usable, corr.confidence, 0.0)
            x = system.solve(stage.data * confidence, corr.points, stage.smooth,
                             stage.markers * present, marker_targets, settings.identity_weight)
            moved, current = current, system.vertices(x)
            iterations += 1
            step = float(np.linalg.norm(current - moved, axis=1).max())
            history.append({"stage": len(history), "matched_fraction": float(usable.mean()), "max_step_m": step})
            if progress is not None:
                progress(1)
            if step < settings.tolerance_m:
                break
    # Confidence and energies at the final vertices, with the last stage's compatibility test.
    last = settings.schedule[-1]
    corr = surface.closest(current)
    usable = compatible(corr, current, mesh.vertex_normals(current, faces), last.max_distance_m,
                        settings.max_normal_angle_deg)
    confidence = np.where(usable, corr.confidence, 0.0)
    residual = ((current - corr.points) ** 2).sum(axis=1)
    marker_residual = ((system.markers(x) - marker_targets) ** 2).sum(axis=1)[present]
    energies = {"data": float((confidence * residual).sum()), "smoothness": system.smoothness(x),
                "markers": float(marker_residual.sum()),
                "data_rms_m": float(np.sqrt(residual[usable].mean())) if usable.any() else float("nan"),
                "markers_rms_m": float(np.sqrt(marker_residual.mean())),
                "matched_fraction": float(usable.mean())}
    energies["total"] = (last.data * energies["data"] + last.smooth * energies["smoothness"]
                         + last.markers * energies["markers"])
    return MatchResult(current, confidence, energies, iterations, time.perf_counter() - start,
                       time.process_time() - cpu_start, history)
