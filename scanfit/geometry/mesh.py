"""Small mesh operators on plain arrays (libigl style).

Conventions: ``vertices`` is (V, 3) float64 (metres where it matters), ``faces`` is (F, 3)
int64 triangle indices into ``vertices``; sparse matrices are ``scipy.sparse`` CSR, (V, V).
Nothing here reads files or depends on the human-body specifics of scanfit.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import trimesh
from scipy.sparse.csgraph import connected_components as _cc


def edges(faces: np.ndarray) -> np.ndarray:
    """(E, 2) int64 unique undirected edges of a triangle mesh, each row sorted (lo, hi)."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def edge_face_counts(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges (E, 2) and how many faces use each, (E,) int64."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0, return_counts=True)


def adjacency(faces: np.ndarray, n_vertices: int | None = None) -> sp.csr_matrix:
    """Vertex adjacency, (V, V) CSR float64 with 1.0 where two vertices share an edge.

    ``n_vertices`` defaults to ``faces.max() + 1``; pass it when trailing vertices are unused.
    """
    f = np.asarray(faces, dtype=np.int64)
    n = int(f.max()) + 1 if n_vertices is None else int(n_vertices)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    a = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    # Each interior edge is seen from both its faces; collapse the duplicates to 1.
    a.data[:] = 1.0
    return a


def degrees(adj: sp.csr_matrix) -> np.ndarray:
    """(V,) int64 number of neighbours of each vertex."""
    return np.diff(adj.indptr).astype(np.int64)


def umbrella(faces: np.ndarray, n_vertices: int | None = None) -> sp.csr_matrix:
    """Uniform (umbrella) Laplacian U, (V, V) CSR: ``(U @ x)_i = mean_{j ~ i} x_j - x_i``.

    Works on any per-vertex quantity ``x`` of shape (V,) or (V, k). Isolated vertices get a
    zero row (so U x = 0 there) rather than a division by zero.
    """
    adj = adjacency(faces, n_vertices)
    deg = degrees(adj).astype(np.float64)
    inv = np.divide(1.0, deg, out=np.zeros_like(deg), where=deg > 0)
    return (sp.diags(inv) @ adj - sp.diags((deg > 0).astype(np.float64))).tocsr()


def connected_components(faces: np.ndarray, n_vertices: int | None = None) -> tuple[int, np.ndarray]:
    """Vertex-connected components: (count, (V,) int64 label per vertex).

    Unused vertices are components of their own, so count them out if you pass ``n_vertices``.
    """
    n, labels = _cc(adjacency(faces, n_vertices), directed=False)
    return int(n), labels.astype(np.int64)


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """(B, 2) int64 edges used by exactly one face (the rims of the surface's openings)."""
    e, counts = edge_face_counts(faces)
    return e[counts == 1]


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Vertex index sets (each (k,) int64, sorted) of the connected pieces of the boundary."""
    b = boundary_edges(faces)
    if len(b) == 0:
        return []
    verts, inv = np.unique(b, return_inverse=True)
    inv = inv.reshape(-1, 2)
    g = sp.csr_matrix((np.ones(len(b)), (inv[:, 0], inv[:, 1])), shape=(len(verts), len(verts)))
    n, labels = _cc(g, directed=False)
    return [verts[labels == k] for k in range(n)]


def is_edge_manifold(faces: np.ndarray) -> bool:
    """True when no edge is shared by more than two faces."""
    return bool(edge_face_counts(faces)[1].max() <= 2)


def is_vertex_manifold(faces: np.ndarray, n_vertices: int | None = None) -> bool:
    """True when the faces around every used vertex form a single fan (disc or half-disc).

    Tested by counting, per vertex, the connected pieces of its one-ring of faces, linked
    through the edges they share at that vertex.
    """
    f = np.asarray(faces, dtype=np.int64)
    n_faces = len(f)
    # Corner 3t+k sits at vertex faces[t, k]; its two edges lead to the face's other two vertices.
    corner_v = f.reshape(-1)
    nxt = f[:, [1, 2, 0]].reshape(-1)
    prv = f[:, [2, 0, 1]].reshape(-1)
    # Key a half-fan link by (centre vertex, other vertex); corners sharing a key are adjacent.
    keys = np.concatenate([np.stack([corner_v, nxt], 1), np.stack([corner_v, prv], 1)])
    owner = np.concatenate([np.arange(3 * n_faces), np.arange(3 * n_faces)])
    order = np.lexsort((keys[:, 1], keys[:, 0]))
    k_sorted, o_sorted = keys[order], owner[order]
    same = (k_sorted[1:] == k_sorted[:-1]).all(1)
    a, b = o_sorted[:-1][same], o_sorted[1:][same]
    g = sp.csr_matrix((np.ones(len(a)), (a, b)), shape=(3 * n_faces, 3 * n_faces))
    _, labels = _cc(g, directed=False)
    pieces = np.unique(np.stack([corner_v, labels], 1), axis=0)[:, 0]
    return bool(np.bincount(pieces).max() <= 1)


def is_manifold(faces: np.ndarray) -> bool:
    """Edge- and vertex-manifold (a surface, possibly with boundary), no duplicate faces."""
    f = np.sort(np.asarray(faces, dtype=np.int64), axis=1)
    if len(np.unique(f, axis=0)) != len(f):
        return False
    return is_edge_manifold(faces) and is_vertex_manifold(faces)


def dilate(faces: np.ndarray, mask: np.ndarray, rings: int = 1) -> np.ndarray:
    """Grow a (V,) boolean vertex mask by ``rings`` edge rings; returns a new (V,) bool array."""
    adj = adjacency(faces, len(mask))
    out = np.asarray(mask, dtype=bool).copy()
    for _ in range(int(rings)):
        out = out | (adj @ out.astype(np.float64) > 0)
    return out


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) unit normals (right-hand rule on the face's vertex order); zero for degenerate faces."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) triangle areas, in the square of the vertices' unit."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit area-weighted vertex normals; zero for unused vertices."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    # The unnormalised cross product is twice the area times the unit normal: area weighting.
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    acc = np.zeros_like(v)
    for k in range(3):
        np.add.at(acc, f[:, k], n)
    length = np.linalg.norm(acc, axis=1, keepdims=True)
    return np.divide(acc, length, out=np.zeros_like(acc), where=length > 0)


def triangle_angles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) interior angles in radians, column k at corner ``faces[:, k]``."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    out = np.empty(f.shape)
    for k in range(3):
        a = v[f[:, (k + 1) % 3]] - v[f[:, k]]
        b = v[f[:, (k + 2) % 3]] - v[f[:, k]]
        cos = np.einsum("ij,ij->i", a, b) / np.maximum(
            np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
        out[:, k] = np.arccos(np.clip(cos, -1.0, 1.0))
    return out


def aspect_ratios(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) longest edge over shortest altitude, scaled so an equilateral triangle gives 1."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    lengths = np.stack([np.linalg.norm(v[f[:, (k + 1) % 3]] - v[f[:, k]], axis=1) for k in range(3)], 1)
    longest = lengths.max(axis=1)
    area = face_areas(v, f)
    altitude = 2.0 * area / np.maximum(longest, 1e-300)
    return np.divide(longest * np.sqrt(3) / 2, altitude, out=np.full(len(f), np.inf), where=altitude > 0)


def points_from_barycentric(vertices: np.ndarray, faces: np.ndarray, face_index: np.ndarray,
                            bary: np.ndarray) -> np.ndarray:
    """(M, 3) points ``sum_k bary[:, k] * vertices[faces[face_index, k]]``.

    vertices (V, 3), faces (F, 3) int, face_index (M,) int, bary (M, 3) barycentric weights.
    """
    v = np.asarray(vertices, dtype=np.float64)
    corners = v[np.asarray(faces)[np.asarray(face_index, dtype=np.int64)]]  # (M, 3, 3)
    return np.einsum("mk,mkd->md", np.asarray(bary, dtype=np.float64), corners)


def barycentric_of(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(M, 3) barycentric coordinates of points (M, 3) in the planes of triangles (M, 3, 3).

    The point is projected onto the triangle's plane first; coordinates can be negative when the
    projection falls outside the triangle (see :func:`closest_points` for clamped ones).
    """
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.float64)
    e0, e1, d = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0], p - t[:, 0]
    d00 = np.einsum("ij,ij->i", e0, e0)
    d01 = np.einsum("ij,ij->i", e0, e1)
    d11 = np.einsum("ij,ij->i", e1, e1)
    d20 = np.einsum("ij,ij->i", d, e0)
    d21 = np.einsum("ij,ij->i", d, e1)
    denom = d00 * d11 - d01 * d01
    b1 = (d11 * d20 - d01 * d21) / denom
    b2 = (d00 * d21 - d01 * d20) / denom
    return np.stack([1.0 - b1 - b2, b1, b2], axis=1)


def closest_points(vertices: np.ndarray, faces: np.ndarray,
                   points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest surface points to query points (M, 3).

    Returns (closest (M, 3), face_index (M,) int64, bary (M, 3)) with bary clamped into the
    triangle (all >= 0, summing to 1), so that ``points_from_barycentric`` gives ``closest``.
    """
    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces), process=False)
    closest, _, tri = trimesh.proximity.closest_point(mesh, np.asarray(points, dtype=np.float64))
    tri = np.asarray(tri, dtype=np.int64)
    bary = barycentric_of(closest, mesh.vertices[mesh.faces[tri]])
    # The closest point lies in the triangle, so any negative weight is round-off.
    bary = np.clip(bary, 0.0, None)
    bary /= bary.sum(axis=1, keepdims=True)
    return points_from_barycentric(vertices, faces, tri, bary), tri, bary


def _interior_edge_pairs(faces: np.ndarray) -> np.ndarray:
    """(K, 6) int64 rows (a, b, c, d, t1, t2): face t1 = (a, b, c) and t2 = (b, a, d) in cyclic order."""
    f = np.asarray(faces, dtype=np.int64)
    t = np.repeat(np.arange(len(f)), 3)
    a = f.reshape(-1)
    b = f[:, [1, 2, 0]].reshape(-1)
    opp = f[:, [2, 0, 1]].reshape(-1)
    n = int(f.max()) + 1
    key = a * n + b
    rev = b * n + a
    order = np.argsort(key)
    pos = np.searchsorted(key[order], rev)
    pos = np.minimum(pos, len(key) - 1)
    match = order[pos]
    ok = (key[match] == rev) & (a < b)
    h1, h2 = np.nonzero(ok)[0], match[ok]
    return np.stack([a[h1], b[h1], opp[h1], opp[h2], t[h1], t[h2]], axis=1)


def improve_by_flips(vertices: np.ndarray, faces: np.ndarray, max_dihedral_deg: float = 10.0,
                     min_gain_deg: float = 1.0, protect: np.ndarray | None = None,
                     max_rounds: int = 50) -> np.ndarray:
    """Flip interior edges where that raises the smaller angle of the two triangles.

    Vertices stay put, so this only re-links them: it is meant to remove slivers after a
    decimation that must keep vertex positions. An edge is flipped only where its two faces are
    within ``max_dihedral_deg`` of coplanar (so the surface shape barely changes), the new faces
    do not fold over, the new edge does not already exist, both old endpoints keep at least three
    neighbours, and the smallest angle of the pair grows by at least ``min_gain_deg``.
    ``protect`` (V,) bool: never create an edge joining two protected vertices (e.g. keep a
    symmetry plane free of interior edges). Deterministic. Returns new faces (F, 3) int64, same
    orientation convention.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).copy()
    cos_max = np.cos(np.radians(max_dihedral_deg))
    gain_min = np.radians(min_gain_deg)
    for _ in range(max_rounds):
        pairs, cand = _flip_candidates(v, f, cos_max, gain_min, protect)
        if len(cand) == 0 or _flip_greedily(f, pairs, cand, len(v)) == 0:
            break
    return f


def _unit_normals(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """(K, 3) unit normals of the triangles (p, q, r), each (K, 3)."""
    n = np.cross(q - p, r - p)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def _min_angles(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """(K,) smallest angle (radians) of each triangle (p, q, r), each (K, 3)."""
    return triangle_angles(np.concatenate([p, q, r]), np.arange(3 * len(p)).reshape(3, -1).T).min(axis=1)


def _flip_candidates(v: np.ndarray, f: np.ndarray, cos_max: float, gain_min: float,
                     protect: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The interior edge pairs (E, 6) of :func:`_interior_edge_pairs` and the indices of those
    worth flipping (:func:`improve_by_flips`' conditions on shape and gain), best gain first,
    ties by index."""
    pairs = _interior_edge_pairs(f)
    a, b, c, d, _, _ = pairs.T
    pa, pb, pc, pd = v[a], v[b], v[c], v[d]
    n1, n2 = _unit_normals(pa, pb, pc), _unit_normals(pb, pa, pd)
    m1, m2 = _unit_normals(pa, pd, pc), _unit_normals(pd, pb, pc)
    old = np.minimum(_min_angles(pa, pb, pc), _min_angles(pb, pa, pd))
    new = np.minimum(_min_angles(pa, pd, pc), _min_angles(pd, pb, pc))
    ok = ((np.einsum("ij,ij->i", n1, n2) > cos_max)
          & (np.einsum("ij,ij->i", m1, m2) > cos_max)
          & (np.einsum("ij,ij->i", m1, n1 + n2) > 0)
          & (np.einsum("ij,ij->i", m2, n1 + n2) > 0)
          & (new - old > gain_min))
    if protect is not None:
        ok &= ~(protect[c] & protect[d])
    cand = np.nonzero(ok)[0]
    return pairs, cand[np.lexsort((cand, -(new - old)[cand]))]


def _flip_greedily(f: np.ndarray, pairs: np.ndarray, cand: np.ndarray, n_vertices: int) -> int:
    """Flip the candidate edges ``cand`` of ``pairs`` in order, in place in the faces f (F, 3),
    skipping those whose faces an earlier flip changed, whose new edge exists, or whose old
    endpoints would keep fewer than three neighbours; returns how many were flipped."""
    a, b, c, d, t1, t2 = pairs.T
    deg = degrees(adjacency(f, n_vertices))
    existing = set(map(tuple, edges(f).tolist()))
    used_faces: set[int] = set()
    flipped = 0
    for k in cand.tolist():
        e_new = (min(c[k], d[k]), max(c[k], d[k]))
        if (t1[k] in used_faces or t2[k] in used_faces or e_new in existing
                or deg[a[k]] <= 3 or deg[b[k]] <= 3):
            continue
        deg[[a[k], b[k]]] -= 1
        deg[[c[k], d[k]]] += 1
        used_faces.update((int(t1[k]), int(t2[k])))
        existing.add(e_new)
        f[t1[k]] = (a[k], d[k], c[k])
        f[t2[k]] = (d[k], b[k], c[k])
        flipped += 1
    return flipped
