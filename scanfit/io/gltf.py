"""glTF 2.0 documents of a skinned body with morph targets and a baked motion, from plain arrays.

The body is linear blend skinning of a dress shape with per-vertex weights over a joint tree,
plus offsets added in the dress pose before skinning and weighted per frame: glTF's skin
(joint nodes, inverse bind matrices, ``JOINTS_n``/``WEIGHTS_n``) and morph targets (applied
before skinning, weights animated). Given the joints' rigid world frames M_j and the dress
frames D_j, a conforming player computes sum_j s_ij M_j D_j^-1 (v̄_i + sum_t w_t k_ti), exactly
the model's eq. 1-2, in float32.

Every non-zero weight is kept: ceil(influences / 4) sets of four. Morph targets are sparse
accessors (the vertex indices a target moves and their offsets, no dense zeros), since each
corrective key moves only its joint's deformation region. Buffers go into one GLB binary chunk
or, for ``.gltf``, one base64 data URI, so either format is a single self-contained file.

Shapes: V vertices, F faces, J joints, T morph targets, P frames. Metres, seconds.
"""
from __future__ import annotations

import base64
import os
from dataclasses import dataclass

import numpy as np
import pygltflib as gl
import scipy.sparse as sp
from scipy.spatial.transform import Rotation

from scanfit.geometry.mesh import vertex_normals
from scanfit.io.artifacts import atomic_output

FORMATS = ("glb", "gltf")
_FLOAT, _UINT, _USHORT, _UBYTE = gl.FLOAT, gl.UNSIGNED_INT, gl.UNSIGNED_SHORT, gl.UNSIGNED_BYTE
_DTYPES = {_FLOAT: np.float32, _UINT: np.uint32, _USHORT: np.uint16, _UBYTE: np.uint8}


@dataclass(frozen=True)
class SkinnedBody:
    """A body at its dress pose: vertices (V, 3) metres; faces (F, 3); joint_names (J,) and
    parents (J,) (-1 for the root, parents before children); rest_local (J, 4, 4) each joint's
    rigid transform relative to its parent at rest (the root's in the scene); inverse_bind
    (J, 4, 4) D_j^-1; weights (V, J) CSR, rows summing to one; targets (T, V, 3) offsets,
    metres, with target_names (T,); rest_weights (T,) the morph weights at rest."""

    vertices: np.ndarray
    faces: np.ndarray
    joint_names: tuple[str, ...]
    parents: tuple[int, ...]
    rest_local: np.ndarray
    inverse_bind: np.ndarray
    weights: sp.csr_matrix
    targets: np.ndarray
    target_names: tuple[str, ...]
    rest_weights: np.ndarray


@dataclass(frozen=True)
class Motion:
    """A baked motion: times (P,) seconds, strictly increasing; local rotations (P, J, 3, 3)
    of every joint; root_translation (P, 3) metres (the root's local translation);
    morph_weights (P, T)."""

    times: np.ndarray
    rotations: np.ndarray
    root_translation: np.ndarray
    morph_weights: np.ndarray


class _Binary:
    """The one buffer of a document: 4-byte aligned views, and accessors on them."""

    def __init__(self, doc: gl.GLTF2):
        self.doc, self.chunks, self.length = doc, [], 0

    def view(self, data: np.ndarray, target: int | None = None) -> int:
        raw = np.ascontiguousarray(data).tobytes()
        self.doc.bufferViews.append(gl.BufferView(buffer=0, byteOffset=self.length, byteLength=len(raw),
                                                  target=target))
        pad = (-len(raw)) % 4
        self.chunks.append(raw + b"\0" * pad)
        self.length += len(raw) + pad
        return len(self.doc.bufferViews) - 1

    def accessor(self, data: np.ndarray, kind: str, component: int, target: int | None = None,
                 bounds: bool = False) -> int:
        """An accessor of rows ``data`` (n, width) or (n,) cast to ``component``; min/max with ``bounds``."""
        data = np.asarray(data).astype(_DTYPES[component])
        acc = gl.Accessor(bufferView=self.view(data, target), componentType=component, count=len(data), type=kind)
        if bounds:
            rows = data.reshape(len(data), -1)
            acc.min, acc.max = rows.min(axis=0).tolist(), rows.max(axis=0).tolist()
        self.doc.accessors.append(acc)
        return len(self.doc.accessors) - 1

    def sparse_offsets(self, offsets: np.ndarray) -> int:
        """A VEC3 accessor of (V, 3) ``offsets`` storing only the rows that are non-zero."""
        values = offsets.astype(np.float32)
        rows = np.flatnonzero(np.any(values != 0, axis=1))
        index_type = _USHORT if len(values) <= 65535 else _UINT
        bounds = np.vstack([values[rows], np.zeros((1, 3), np.float32)]) if len(rows) < len(values) else values[rows]
        acc = gl.Accessor(byteOffset=None, componentType=_FLOAT, count=len(values), type=gl.VEC3,
                          min=bounds.min(axis=0).tolist(), max=bounds.max(axis=0).tolist(),
                          sparse=gl.Sparse(count=len(rows),
                                           indices=gl.AccessorSparseIndices(bufferView=self.view(
                                               rows.astype(_DTYPES[index_type])), componentType=index_type),
                                           values=gl.AccessorSparseValues(bufferView=self.view(values[rows]))))
        self.doc.accessors.append(acc)
        return len(self.doc.accessors) - 1

    def blob(self) -> bytes:
        return b"".join(self.chunks)


def influence_sets(weights: sp.csr_matrix) -> tuple[np.ndarray, np.ndarray]:
    """Every non-zero weight of (V, J) CSR ``weights`` in sets of four, largest first: joints
    (n, V, 4) uint8/uint16 and weights (n, V, 4) float32 renormalised to sum to one in float32,
    n = ceil(largest influence count / 4); unused slots have joint 0 and weight 0."""
    w = weights.tocsr().copy()
    w.eliminate_zeros()
    counts = np.diff(w.indptr)
    slots = 4 * max(1, -(-int(counts.max(initial=1)) // 4))
    joints = np.zeros((w.shape[0], slots), np.int64)
    values = np.zeros((w.shape[0], slots))
    for i in range(w.shape[0]):
        lo, hi = w.indptr[i], w.indptr[i + 1]
        order = np.argsort(-w.data[lo:hi], kind="stable")
        joints[i, :hi - lo] = w.indices[lo:hi][order]
        values[i, :hi - lo] = w.data[lo:hi][order]
    values = (values / values.sum(axis=1, keepdims=True)).astype(np.float32)
    values[:, 0] += np.float32(1) - values.sum(axis=1, dtype=np.float32)   # the float32 sum is one
    joint_type = np.uint8 if w.shape[1] <= 256 else np.uint16
    return (joints.astype(joint_type).reshape(len(joints), -1, 4).transpose(1, 0, 2),
            values.reshape(len(values), -1, 4).transpose(1, 0, 2))


def limit_influences(weights: sp.csr_matrix, count: int) -> sp.csr_matrix:
    """(V, J) CSR keeping each vertex's ``count`` largest weights, renormalised to sum to one."""
    w = weights.tocsr().copy()
    for i in range(w.shape[0]):
        row = w.data[w.indptr[i]:w.indptr[i + 1]]
        if len(row) > count:
            row[np.argsort(-row, kind="stable")[count:]] = 0.0
        row /= row.sum()
    w.eliminate_zeros()
    return w


def _trs(matrix: np.ndarray) -> tuple[list[float], list[float]]:
    """Rotation quaternion (x, y, z, w) and translation of a rigid (4, 4) transform."""
    return Rotation.from_matrix(matrix[:3, :3]).as_quat().tolist(), matrix[:3, 3].tolist()


def _continuous_quaternions(rotations: np.ndarray) -> np.ndarray:
    """(P, J, 4) quaternions (x, y, z, w) of (P, J, 3, 3) rotations, each joint's sign chosen
    to stay on the hemisphere of its previous frame (so players interpolate the short way)."""
    n_p, n_j = rotations.shape[:2]
    quat = Rotation.from_matrix(rotations.reshape(-1, 3, 3)).as_quat().reshape(n_p, n_j, 4)
    flips = np.sign(np.einsum("pjk,pjk->pj", quat[1:], quat[:-1]))
    flips[flips == 0] = 1.0
    quat[1:] *= np.cumprod(flips, axis=0)[..., None]
    return quat


def _mesh(doc: gl.GLTF2, binary: _Binary, body: SkinnedBody) -> gl.Mesh:
    normals = vertex_normals(body.vertices, body.faces)
    normals[~np.any(normals != 0, axis=1)] = (0.0, 1.0, 0.0)          # unused vertices: any unit normal
    attributes = gl.Attributes(POSITION=binary.accessor(body.vertices, gl.VEC3, _FLOAT, gl.ARRAY_BUFFER, True),
                               NORMAL=binary.accessor(normals, gl.VEC3, _FLOAT, gl.ARRAY_BUFFER))
    joints, weights = influence_sets(body.weights)
    joint_type = _UBYTE if joints.dtype == np.uint8 else _USHORT
    for n in range(len(joints)):
        setattr(attributes, f"JOINTS_{n}", binary.accessor(joints[n], gl.VEC4, joint_type, gl.ARRAY_BUFFER))
        setattr(attributes, f"WEIGHTS_{n}", binary.accessor(weights[n], gl.VEC4, _FLOAT, gl.ARRAY_BUFFER))
    index_type = _USHORT if len(body.vertices) <= 65535 else _UINT
    primitive = gl.Primitive(attributes=attributes, mode=gl.TRIANGLES,
                             indices=binary.accessor(body.faces.reshape(-1), gl.SCALAR, index_type,
                                                     gl.ELEMENT_ARRAY_BUFFER, True),
                             targets=[{"POSITION": binary.sparse_offsets(t)} for t in body.targets])
    extras = {"targetNames": list(body.target_names)} if len(body.targets) else {}
    return gl.Mesh(name="body", primitives=[primitive], extras=extras,
                   weights=np.asarray(body.rest_weights, np.float32).tolist() if len(body.targets) else None)


def _animation(binary: _Binary, motion: Motion, joint_nodes: list[int], root: int, mesh_node: int,
               n_targets: int) -> gl.Animation:
    samplers, channels = [], []
    times = binary.accessor(motion.times, gl.SCALAR, _FLOAT, bounds=True)

    def channel(node: int, path: str, values: np.ndarray, kind: str) -> None:
        samplers.append(gl.AnimationSampler(input=times, output=binary.accessor(values, kind, _FLOAT),
                                            interpolation=gl.ANIM_LINEAR))
        channels.append(gl.AnimationChannel(sampler=len(samplers) - 1,
                                            target=gl.AnimationChannelTarget(node=node, path=path)))

    quat = _continuous_quaternions(motion.rotations)
    for j, node in enumerate(joint_nodes):
        channel(node, gl.ROTATION, quat[:, j], gl.VEC4)
    channel(root, gl.TRANSLATION, motion.root_translation, gl.VEC3)
    if n_targets:
        channel(mesh_node, gl.WEIGHTS, motion.morph_weights.reshape(-1), gl.SCALAR)
    return gl.Animation(name="motion", samplers=samplers, channels=channels)


def document(body: SkinnedBody, motion: Motion | None = None) -> tuple[gl.GLTF2, bytes]:
    """The glTF document of ``body`` (with one animation for ``motion``) and its binary buffer."""
    doc = gl.GLTF2(asset=gl.Asset(version="2.0", generator="scanfit"), scene=0)
    binary = _Binary(doc)
    n_j = len(body.joint_names)
    for j, name in enumerate(body.joint_names):
        rotation, translation = _trs(body.rest_local[j])
        children = [k for k in range(n_j) if body.parents[k] == j]
        doc.nodes.append(gl.Node(name=name, rotation=rotation, translation=translation, children=children or None))
    root = body.parents.index(-1)
    doc.meshes.append(_mesh(doc, binary, body))
    doc.skins.append(gl.Skin(name="skeleton", joints=list(range(n_j)), skeleton=root,
                             inverseBindMatrices=binary.accessor(
                                 np.transpose(body.inverse_bind, (0, 2, 1)).reshape(n_j, 16), gl.MAT4, _FLOAT)))
    doc.nodes.append(gl.Node(name="body", mesh=0, skin=0))
    mesh_node = len(doc.nodes) - 1
    doc.scenes.append(gl.Scene(name="scanfit", nodes=[root, mesh_node]))
    if motion is not None:
        doc.animations.append(_animation(binary, motion, list(range(n_j)), root, mesh_node, len(body.targets)))
    blob = binary.blob()
    doc.buffers.append(gl.Buffer(byteLength=len(blob)))
    return doc, blob


def save(doc: gl.GLTF2, blob: bytes, path: str | os.PathLike, fmt: str) -> None:
    """Write ``doc`` with buffer ``blob`` atomically as ``fmt`` 'glb' (binary chunk) or 'gltf'
    (JSON with the buffer as a base64 data URI)."""
    if fmt not in FORMATS:
        raise ValueError(f"glTF format must be one of {FORMATS}, not {fmt!r}")
    with atomic_output(path) as tmp:
        if fmt == "glb":
            doc.set_binary_blob(blob)
            tmp.write_bytes(b"".join(doc.save_to_bytes()))
        else:
            doc.buffers[0].uri = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
            tmp.write_text(doc.to_json())
