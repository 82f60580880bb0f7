"""Initial enveloping weights s of Allen et al. 2006, §4.1.2 (with the twist splits of §2.2).

The weights are the minimiser of the squared-umbrella prior of eq. 10,

    min_s  sum_j || U² s_j ||²    subject to  s_ij = 0 where vertex i is outside region j,
                                              sum_j s_ij = 1 at every vertex i,

where s_j (V,) is joint j's weight over the mesh and U the uniform umbrella operator. It is a
quadratic with linear constraints, solved exactly by one sparse linear solve (no gradient
descent); starting "from the normalised regions" only matters for an iterative solver, and the
normalised regions serve here as the reference the energy must fall from. The shoulder and
forearm twist frames (§2.2) are solved as one segment each and shared out along the bone
(:func:`skinning_weights`).

Shapes: V vertices, J joints (skinning frames), E = number of (vertex, joint) region entries.
Weights are scipy.sparse CSR (V, J), non-negative, with stored entries only inside regions.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from scanfit.body.skeleton import Skeleton, forward_kinematics, joint_centres

# §2.2: the shoulder's elevation/abduction acts near the joint centre while its twist is spread
# along the upper arm, "a 50 %-twist region at the top of the upper arm and a 100 %-twist region
# below"; the forearm likewise. The frames of one chain differ only in how much of the twist
# they carry. regions.py gives the 0 % and 50 % frames the same region, and even with the
# regions cut into bands the prior starves a frame that is nowhere alone (it drives the
# shoulder frame to ~0.01), so a chain is solved as one segment and then shared out by the
# twist each vertex should follow. Chain -> (frames by twist fraction, segment start, segment
# end, t_full): the twist fraction rises linearly from 0 at the start joint to 1 at the
# fraction t_full of the segment (t_full = 3/4 keeps each frame's share inside its region:
# the 100 % frame starts where the 0 % and 50 % frames' half-segment region ends, t ~ 0.3-0.7).
TWIST_CHAINS: dict[str, tuple[tuple[str, ...], str, str, float]] = {
    "shoulder": (("shoulder", "shoulder_twist50", "shoulder_twist100"), "shoulder", "elbow", 0.75),
    "forearm": (("elbow", "forearm_twist50", "forearm_twist100"), "elbow", "wrist", 0.75),
}
TWIST_FRACTIONS = np.array([0.0, 0.5, 1.0])  # of the frames of a chain, in order


def _chains(skeleton: Skeleton, chains) -> list[tuple[list[int], int, int, float]]:
    """Each chain on each side as (frame indices, start joint, end joint, t_full)."""
    out = []
    for frames, start, end, t_full in chains.values():
        for side in ("_l", "_r"):
            out.append(([skeleton.index(f + side) for f in frames], skeleton.index(start + side),
                        skeleton.index(end + side), t_full))
    return out


def skinning_weights(vertices: np.ndarray, umbrella: sp.csr_matrix, regions: np.ndarray,
                     skeleton: Skeleton, chains=TWIST_CHAINS, nonnegative: bool = True) -> sp.csr_matrix:
    """The initial weights (V, J) CSR of §4.1.2, twist chains shared out as §2.2 describes.

    vertices (V, 3) metres, rest pose; umbrella (V, V); regions (V, J) bool in
    ``skeleton.joint_names`` order. Each twist chain's frames are merged into one column (the
    union of their regions), :func:`initial_weights` solves the merged problem, and each
    chain's weight g_i is split among its frames by hat functions of the vertex's twist
    fraction tau_i (its projection on the segment, scaled by 1 / t_full, clipped to [0, 1]):
    frame f gets g_i max(0, 1 - 2 |tau_i - fraction_f|), restricted to f's region and
    renormalised over the chain (a vertex whose hats all fall outside its chain regions goes to
    the allowed frame of nearest fraction). Sums, zeros outside regions and symmetry carry over.
    """
    rest = forward_kinematics(skeleton, skeleton.zero_pose()[None], skeleton.rest_bones())
    centres = joint_centres(rest)[0]
    chain_list = _chains(skeleton, chains)
    # Column map: every chain collapses onto its first frame's column.
    merged_of = np.arange(skeleton.n_joints)
    for frames, *_ in chain_list:
        merged_of[frames] = frames[0]
    kept = np.unique(merged_of)
    merged_regions = np.stack([regions[:, merged_of == k].any(axis=1) for k in kept], axis=1)
    merged = initial_weights(umbrella, merged_regions, nonnegative=nonnegative).toarray()

    dense = np.zeros(regions.shape)
    dense[:, kept] = merged
    for frames, start, end, t_full in chain_list:
        a, b = centres[start], centres[end]
        tau = np.clip((vertices - a) @ (b - a) / ((b - a) @ (b - a)) / t_full, 0.0, 1.0)
        allowed = regions[:, frames]
        distance = np.abs(tau[:, None] - TWIST_FRACTIONS[None, :])
        share = np.maximum(0.0, 1.0 - 2.0 * distance) * allowed
        nearest = np.where(allowed, distance, np.inf).argmin(axis=1)
        orphan = share.sum(axis=1) == 0
        share[orphan, nearest[orphan]] = 1.0
        # The chain's merged weight sits in its first frame's column until shared out.
        dense[:, frames] = dense[:, [frames[0]]] * share / share.sum(axis=1, keepdims=True)
    return sp.csr_matrix(dense * regions)


def normalised_regions(regions: np.ndarray) -> sp.csr_matrix:
    """(V, J) CSR: each vertex's regions weighted equally, 1 / (number of its regions)."""
    r = sp.csr_matrix(regions, dtype=np.float64)
    return (sp.diags(1.0 / np.asarray(r.sum(axis=1)).ravel()) @ r).tocsr()


def umbrella_energy(umbrella: sp.csr_matrix, weights) -> float:
    """The prior of eq. 10 without 1/(2σ²): sum_j ||U² s_j||², for weights (V, J) dense or sparse."""
    u2s = umbrella @ (umbrella @ weights)
    return float(u2s.multiply(u2s).sum() if sp.issparse(u2s) else np.sum(u2s**2))


def initial_weights(umbrella: sp.csr_matrix, regions: np.ndarray, nonnegative: bool = True
                    ) -> sp.csr_matrix:
    """Weights (V, J) CSR minimising sum_j ||U² s_j||², zero outside ``regions``, rows summing to 1.

    umbrella: (V, V) CSR uniform Laplacian U of a connected mesh; regions: (V, J) bool with at
    least one True per row and no column all True.

    Only region entries are unknowns, so zero-outside holds by construction. At each vertex
    the entry of its first region joint is eliminated as 1 minus the others, so sum-to-one
    holds to rounding; a vertex in one region only is thus fixed at weight 1. What remains is
    an unconstrained least-squares problem in the other entries, solved through its normal
    equations (P^T H P) x = -P^T H c with one sparse LU. Those have a condition number of
    about 1e10 (U² is fourth order, squared), so the minimiser is good to ~1e-7; the
    constraints, being built in, are exact whatever the solve's error.

    Well-posedness: H P is injective, so the system is positive definite and the minimiser
    unique. A change δ_j of one joint's weights that the energy does not see has U² δ_j = 0 on
    the whole mesh (rows outside the region included); on a connected mesh that makes δ_j
    constant, and as δ_j is zero outside its region (which covers not all the mesh) it is
    zero. So each overlap zone is pinned by the U² rows at its rim: the zeros just outside a
    joint's region and the fixed ones where a joint is alone. Two joints with identical
    regions are pinned only by symmetry, which splits them equally; :func:`skinning_weights`
    handles the twist frames, which have them.

    The minimiser may leave [0, 1] a little where a region ends inside an overlap (-0.004 on
    the template once twist chains are merged). ``nonnegative`` clamps negatives to 0 and
    rescales the rows (:func:`clamp_negatives`), which keeps both constraints exact.
    """
    regions = np.asarray(regions, dtype=bool)
    if not regions.any(axis=1).all():
        raise ValueError("every vertex needs at least one region")
    if regions.all(axis=0).any():
        raise ValueError("a region covering the whole mesh leaves its weights unpinned")
    u2 = (umbrella @ umbrella).tocsr()
    weights = _solve((u2.T @ u2).tocsr(), regions)
    return clamp_negatives(weights) if nonnegative else weights


def _solve(gram: sp.csr_matrix, regions: np.ndarray) -> sp.csr_matrix:
    """The equality-constrained minimiser of :func:`initial_weights`; gram = (U²)^T U² (V, V)."""
    n_v, n_j = regions.shape
    # Entries e in joint-major order, so that block j of H holds region j's vertices.
    joint, vertex = np.nonzero(regions.T)
    hessian = sp.block_diag([gram[r][:, r] for r in (np.flatnonzero(regions[:, j]) for j in range(n_j))],
                            format="csr")
    # Eliminate each vertex's first-joint entry: s_ref = 1 - sum of that vertex's other entries.
    is_ref = joint == np.argmax(regions, axis=1)[vertex]
    ref_entry = np.empty(n_v, dtype=np.int64)
    ref_entry[vertex[is_ref]] = np.flatnonzero(is_ref)
    free = np.flatnonzero(~is_ref)
    cols = np.arange(len(free))
    p = sp.csr_matrix((np.concatenate([np.ones(len(free)), -np.ones(len(free))]),
                       (np.concatenate([free, ref_entry[vertex[free]]]), np.concatenate([cols, cols]))),
                      shape=(len(joint), len(free)))
    values = is_ref.astype(np.float64)
    if len(free):
        system = (p.T @ hessian @ p).tocsc()
        # Symmetric positive definite: a symmetric ordering and diagonal pivots fill least.
        lu = splu(system, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                  options={"SymmetricMode": True})
        values += p @ lu.solve(-(p.T @ (hessian @ values)))
    return sp.csr_matrix((values, (vertex, joint)), shape=(n_v, n_j))


def clamp_negatives(weights: sp.csr_matrix) -> sp.csr_matrix:
    """Set negative weights to zero and rescale each row to sum to one (pattern kept).

    Zero-outside stays exact (only region entries change) and rows sum to one to rounding.
    """
    w = weights.copy()
    np.maximum(w.data, 0.0, out=w.data)
    return (sp.diags(1.0 / np.asarray(w.sum(axis=1)).ravel()) @ w).tocsr()


def weight_figures(weights: sp.csr_matrix, regions: np.ndarray, mirror: np.ndarray,
                   joint_mirror) -> dict[str, float]:
    """Constraint and shape figures of weights (V, J) against regions (V, J) bool.

    max_outside_region: largest |s_ij| outside the regions; max_sum_error: largest
    |sum_j s_ij - 1|; min_weight / max_weight; max_asymmetry: largest difference between
    s_ij and the weight of i's mirror vertex (mirror (V,)) for j's mirror joint (joint_mirror (J,)).
    """
    dense = weights.toarray()
    mirrored = dense[mirror][:, list(joint_mirror)]
    return {
        "max_outside_region": float(np.abs(dense[~regions]).max(initial=0.0)),
        "max_sum_error": float(np.abs(dense.sum(axis=1) - 1.0).max()),
        "min_weight": float(dense.min()),
        "max_weight": float(dense.max()),
        "max_asymmetry": float(np.abs(dense - mirrored).max()),
    }
