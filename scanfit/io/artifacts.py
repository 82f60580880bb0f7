"""Every HDF5 artifact scanfit writes: the single place that says what is on disk.

Each artifact is one HDF5 file whose root attributes carry

``schema``            the artifact kind (a key of :data:`SCHEMAS`)
``schema_version``    an int; readers refuse any other version
``template_hash``     sha256 of the template mesh the artifact refers to
``scanfit_version``   the version that wrote it
``parameters``        JSON of the parameters the stage ran with
``inputs``            JSON mapping each input file to its sha256

and whose datasets are listed in the schema below (nested names use ``/`` as HDF5 groups).
Writes are atomic: the file is written to a temporary name in the same folder and renamed into
place only when complete, so an interrupted stage never leaves a half-written artifact.
Units are metres and radians throughout.
"""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Mapping

import numpy as np

from scanfit import __version__
from scanfit.errors import ScanfitError


@dataclass(frozen=True)
class Schema:
    """What one artifact kind holds: its version and required datasets (name -> description)."""

    name: str
    version: int
    datasets: Mapping[str, str]
    description: str = ""


# The corrective keys, RBF interpolation and offset layout (scanfit.body.correctives.Correctives), as
# stored by both the character and the model artifacts.
_CORRECTIVE_LAYOUT = {
    "correctives/joints": "(D,) str: corrective joints (the template's deformation_names)",
    "correctives/width": "(D,) float64, rad: RBF widths",
    "correctives/key_joint": "(C,) int64: corrective joint of each key, zero key first",
    "correctives/key_rotations": "(C, 3, 3) float64: key rotations relative to the parent",
    "correctives/interpolation": ("(C, C) float64: the Gaussians' interpolation K^-1 (I - F L) per joint "
                                  "(block diagonal); beside it the optional correctives/linear, (1 + 9D, C) "
                                  "float64: the RBFs' linear part L on [1, vec(R_j - I)] (absent: Gaussians alone)"),
    "correctives/offset_vertex": "(N,) int64: vertex of each offset row",
    "correctives/offset_key": "(N,) int64: key of each offset row (never a zero key)",
    "correctives/offset_mirror": "(N,) int64: row holding each row's mirror image",
}

SCHEMAS: dict[str, Schema] = {
    s.name: s
    for s in (
        Schema(
            "template",
            3,  # 3: the acromions ride on the clavicles in ik/marker_joint (5fe51b7)
            {
                "mesh/vertices": "(V, 3) float64, metres: dress-pose template vertices",
                "mesh/faces": "(F, 3) int64: triangles",
                "mesh/mirror": "(V,) int64: left-right mirror vertex of each vertex",
                "mesh/source_vertex": "(V,) int64: index of each vertex in MakeHuman's HM08 base mesh",
                "markers/names": "(M,) str: marker names, the 73 CAESAR landmarks first",
                "markers/face": "(M,) int64: template triangle holding each marker",
                "markers/bary": "(M, 3) float64: barycentric coordinates in that triangle",
                "skeleton/joint_centre_names": "(C,) str: MakeHuman joint-cube names",
                "skeleton/joint_centres": "(C, 3) float64, metres: dress-pose joint centres",
                "regions/influence_names": "(R,) str: skinning frames with an influence region",
                "regions/influence": "(V, R) bool: joint-influence regions (paper Fig. 2a)",
                "regions/deformation_names": "(D,) str: joints that carry pose correctives",
                "regions/deformation": "(V, D) bool: pose-deformation regions (paper Fig. 2c)",
                "ik/marker_joint": "(M,) str: skeleton joint each marker rides on in marker IK",
                "ik/regressor_joints": "(C,) str: MakeHuman joint cubes predicted for the eq. 9 prior",
                "ik/regressor_weights": "(C, M) float64: joint centre = weights @ marker positions (rows sum to 1)",
                "ik/regressor_rms": "(C,) float64, metres: cross-validated 3-D error of each prediction",
                "ik/regressor_noise": "() float64, metres: landmark noise the regressor is regularised for",
                "ik/train_landmarks": "(N, M, 3) float64, metres: markers of the MakeHuman training bodies",
                "ik/train_centres": "(N, C, 3) float64, metres: their joint-cube centres",
            },
            "The canonical template mesh M and everything derived from it once: markers, "
            "the skeleton's dress-pose joint centres, influence and deformation regions, "
            "the markers' joints and the joint-centre regressor of marker IK.",
        ),
        Schema(
            "skeletons",
            1,
            {
                "joint_names": "(J,) str: skeleton joints", "pose_dof_names": "(Q,) str",
                "bone_dof_names": "(B,) str", "marker_names": "(M,) str: the template's markers",
                "marker_joint": "(M,) int64: joint each marker rides on",
                "subjects/ids": "(S,) str",
                "subjects/bones": "(S, B) float64, metres / radians: bone DOFs b",
                "subjects/marker_offsets": "(S, M, 3) float64, metres: markers in their joint's frame",
                "subjects/prior_joints": "(S, C) bool: regressed joint centres used by eq. 9",
                "subjects/cost": "(S,) float64: final energy (negative log-posterior)",
                "subjects/iterations": "(S,) int64: Levenberg-Marquardt iterations",
                "subjects/converged": "(S,) bool: the last solve met its tolerance",
                "scans/ids": "(N,) str", "scans/subject": "(N,) int64: row in subjects/",
                "scans/standard": "(N,) bool: the subject's standard standing scan",
                "scans/poses": "(N, Q) float64: pose DOFs q",
                "scans/joint_centres": "(N, J, 3) float64, metres: M_{q,b,j} origins",
                "scans/marker_residuals": "(N, M, 3) float64, metres: fitted minus measured, NaN if absent",
                "scans/marker_status": "(N, M) int8: 0 absent, 1 used, 2 rejected as mislabelled",
                "scans/marker_rms": "(N,) float64, metres: RMS residual of the used markers",
            },
            "Marker IK (paper §4.1.1): bones per subject, pose per scan, marker offsets and "
            "residuals; scans refused for too few markers are listed in the 'skipped' attribute.",
        ),
        Schema(
            "weights",
            1,
            {
                "weights/data": "(N,) float64: non-zero enveloping weights s_ij, CSR values",
                "weights/indices": "(N,) int64: joint (column) of each value",
                "weights/indptr": "(V + 1,) int64: CSR row pointers, one row per template vertex",
                "weights/joint_names": "(J,) str: skinning frames (columns), the template's influence_names",
            },
            "Enveloping weights s (V, J) of eq. 1, zero outside the influence regions, rows "
            "summing to one (paper §4.1.2).",
        ),
        Schema(
            "matched",
            1,
            {
                "vertices": "(V, 3) float64, metres: e_i, the template matched to the scan, in the scan's frame",
                "confidence": "(V,) float64 in [0, 1]: scan confidence at the vertex's final compatible "
                              "closest point, 0 where none (holes, rims, disagreeing normals)",
                "initial_vertices": "(V, 3) float64, metres: the template the match started from "
                                    "(skinned or standard initialisation)",
            },
            "One scan matched by Allen 2003 template fitting (paper §3, Fig. 4); root attributes "
            "scan_id, init, energy_* (final terms), iterations, seconds.",
        ),
        Schema(
            "character",
            1,
            {
                "dress": "(V, 3) float64, metres: dress shape v̄ (without correctives)",
                "bones": "(B,) float64, metres / radians: bone DOFs b",
                "scans/ids": "(S,) str: the matched scans fitted", "scans/poses": "(S, Q) float64: q per scan",
                "weights/data": "(Z,) float64: enveloping weights s on the influence pattern (zeros kept)",
                "weights/indices": "(Z,) int64", "weights/indptr": "(V + 1,) int64",
                "weights/joint_names": "(J,) str: skinning frames, the template's influence_names",
                **_CORRECTIVE_LAYOUT,
                "correctives/offsets": "(N, 3) float64, metres: corrective offsets k",
                "variances": "(4,) float64: sigma_v^2 (m^2), sigma_b^2 (m^2), sigma_s^2, sigma_k^2 (m^2)",
                "fit/stage": "() int64: schedule stages completed (4 when complete)",
                "fit/spent": "() int64: L-BFGS-B iterations spent in the current stage",
                "fit/log": "(L, 4) float64: per round stage, iterations, energy, RMS mm",
            },
            "One character fitted to its matched scans (paper §4.1, eq. 8): c = (v̄, b, k), s and "
            "q per scan. Root attribute 'status' is 'complete', or 'checkpoint' for a fit in "
            "progress (the same datasets hold the optimiser state between rounds; rerunning "
            "'scanfit fit' continues it).",
        ),
        Schema(
            "model",
            1,
            {
                "skeleton/joint_centre_names": "(C,) str: MakeHuman joint-cube names",
                "skeleton/joint_centres": "(C, 3) float64, metres: the template's dress-pose joint centres",
                "faces": "(F, 3) int64: template triangles",
                "weights/data": "(Z,) float64: enveloping weights s shared by every identity, CSR values",
                "weights/indices": "(Z,) int64", "weights/indptr": "(V + 1,) int64",
                "weights/joint_names": "(J,) str: skinning frames, the template's influence_names",
                **_CORRECTIVE_LAYOUT,
                "mean": "(L,) float64, metres / radians: c̄ = [dress v̄ (V, 3) raveled | bones b (B,) | "
                        "offsets k (N, 3) raveled], L = 3V + B + 3N",
                "components": "(L, K) float64: W in the units of c̄ (K = 0 allowed)",
                "offset_components": "() int64: leading columns of W whose offset rows may be non-zero",
                "variances": "(4,) float64: sigma_v^2 (m^2), sigma_b^2 (m^2), sigma_s^2, sigma_k^2 (m^2)",
                "subjects/ids": "(S,) str: training subjects",
                "subjects/latents": "(S, K) float64: x of each training subject",
                "subjects/height": "(S,) float64, metres: metadata height, NaN if unknown",
                "subjects/weight": "(S,) float64, kg: metadata weight, NaN if unknown",
            },
            "The correlated body model of eq. 13 (paper §4.2): c = W x + c̄ with shared weights s, "
            "skeleton and correctives' keys, and the training subjects' x; everything 'scanfit pose' "
            "needs. Root attribute 'status' is 'complete', or 'checkpoint' while 'scanfit ppca' is "
            "in progress, whose optional datasets under 'ppca/' hold the EM state needed to resume.",
        ),
        Schema(
            "subject_fit",
            1,
            {
                "x": "(K,) float64: the new subject's latent x",
                "bones": "(B,) float64, metres / radians: its bone DOFs b = W_b x + b̄",
                "scans/ids": "(S,) str: the subject's scans",
                "scans/standard": "() int64: row of the standard standing scan (eq. 9's)",
                "scans/poses": "(S, Q) float64: pose DOFs q of each scan",
                "scans/vertices": "(S, V, 3) float64, metres: the model at x and each scan's pose",
                "scans/rms": "(S,) float64, metres: RMS distance to the matched scan over its observed vertices",
                "faces": "(F, 3) int64: template triangles",
            },
            "A new subject fitted by 'scanfit fit-subject' (paper §5): x and a pose per scan "
            "optimised against its matched scans with the model's W, c̄, s and keys fixed, with "
            "the eq. 9 prior on the standard scan; root attribute 'model' the model file's sha256.",
        ),
        Schema(
            "posed_sequence",
            1,
            {
                "vertices": "(P, V, 3) float64, metres: the posed mesh of every frame",
                "faces": "(F, 3) int64: template triangles",
                "poses": "(P, Q) float64: pose DOFs q of every frame",
                "pose_dof_names": "(Q,) str: the skeleton's pose DOFs",
                "identity": "(K,) float64: the latent x posed",
                "frame_time": "() float64, seconds between frames (NaN for poses not from a motion)",
                "retarget_error": "(P,) float64, rad: largest rotation a BVH joint misses by (NaN without a motion)",
            },
            "Meshes made by 'scanfit pose' from a model: one identity at a sequence of poses (a q file "
            "or a BVH motion retargeted to the skeleton); root attribute 'subject' when x is a training "
            "subject's.",
        ),
    )
}


def file_hash(path: str | os.PathLike) -> str:
    """sha256 hex digest of a file's bytes."""
    from scanfit.io.assets import sha256_of

    return sha256_of(Path(path))


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only on success.

    The temporary file lives in the destination folder so the final ``os.replace`` is atomic
    on the same file system. On any exception it is removed and ``path`` is left untouched.
    """
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        # mkstemp creates 0600; the artifact gets the permissions a plain open() would give.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, final)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _encode(value) -> np.ndarray:
    array = np.asarray(value)
    if array.dtype.kind == "U" or (array.dtype == object and array.size and isinstance(array.flat[0], str)):
        import h5py

        return np.asarray(array, dtype=h5py.string_dtype())
    return array


def write_artifact(
    path: str | os.PathLike,
    schema: str,
    datasets: Mapping[str, object],
    *,
    template_hash: str,
    parameters: Mapping[str, object] | None = None,
    inputs: Mapping[str, str] | None = None,
    attributes: Mapping[str, object] | None = None,
) -> Path:
    """Write one artifact atomically and return its path.

    datasets: name -> array; must include every dataset the schema requires (extra ones are
    allowed, e.g. a stage's diagnostics). inputs: input file -> sha256. attributes: extra
    scalar root attributes (e.g. final energies).
    """
    spec = SCHEMAS[schema]
    missing = sorted(set(spec.datasets) - set(datasets))
    if missing:
        raise ValueError(f"{schema} artifact lacks datasets {missing}")
    import h5py

    with atomic_output(path) as tmp:
        with h5py.File(tmp, "w") as h5:
            h5.attrs["schema"] = spec.name
            h5.attrs["schema_version"] = spec.version
            h5.attrs["template_hash"] = template_hash
            h5.attrs["scanfit_version"] = __version__
            h5.attrs["parameters"] = json.dumps(dict(parameters or {}), sort_keys=True, default=str)
            h5.attrs["inputs"] = json.dumps(dict(inputs or {}), sort_keys=True)
            for key, value in (attributes or {}).items():
                h5.attrs[key] = value
            for name, value in datasets.items():
                h5.create_dataset(name, data=_encode(value))
    return Path(path)


@dataclass
class Artifact:
    """An artifact read into memory: root attributes and every dataset as a numpy array."""

    path: Path
    schema: str
    schema_version: int
    template_hash: str
    scanfit_version: str
    parameters: dict
    inputs: dict
    attributes: dict = field(default_factory=dict)
    datasets: dict[str, np.ndarray] = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.datasets[name]
        except KeyError:
            raise ScanfitError(f"{self.path}: {self.schema} artifact has no dataset {name!r}") from None

    def names(self, name: str) -> tuple[str, ...]:
        """A string dataset as a tuple of plain ``str`` (not numpy's ``str_``)."""
        return tuple(str(v) for v in self[name])


_ROOT_ATTRS = ("schema", "schema_version", "template_hash", "scanfit_version", "parameters", "inputs")


def _decode(value: np.ndarray) -> np.ndarray:
    if value.dtype.kind in "OS":
        return np.asarray([v.decode() if isinstance(v, bytes) else v for v in value.ravel()],
                          dtype=object).reshape(value.shape).astype(str)
    return value


def read_artifact(path: str | os.PathLike, schema: str, template_hash: str | None = None) -> Artifact:
    """Read and validate an artifact; refuse a missing, foreign, truncated or mismatched file.

    Raises :class:`ScanfitError` with a one-line message naming the file when it does not
    exist, is not a readable HDF5 file, is not a scanfit artifact, is of another schema or
    schema version, lacks a required dataset, or (when ``template_hash`` is given) was made
    for another template.
    """
    import h5py

    path = Path(path)
    spec = SCHEMAS[schema]
    if not path.is_file():
        raise ScanfitError(f"{path}: no such {schema} artifact")
    try:
        h5 = h5py.File(path, "r")
    except OSError as exc:
        raise ScanfitError(f"{path}: not a readable HDF5 file (truncated or corrupt?): {exc}") from None
    with h5:
        attrs = dict(h5.attrs)
        if "schema" not in attrs:
            raise ScanfitError(f"{path}: not a scanfit artifact (no 'schema' attribute)")
        if attrs["schema"] != spec.name:
            raise ScanfitError(f"{path}: is a {attrs['schema']!r} artifact, expected {spec.name!r}")
        if int(attrs.get("schema_version", -1)) != spec.version:
            raise ScanfitError(
                f"{path}: {spec.name} schema version {attrs.get('schema_version')} is not the "
                f"supported version {spec.version}; re-run the stage that made it"
            )
        if template_hash is not None and attrs.get("template_hash") != template_hash:
            raise ScanfitError(
                f"{path}: made for template {str(attrs.get('template_hash'))[:12]}, "
                f"not the current template {template_hash[:12]}"
            )
        datasets: dict[str, np.ndarray] = {}
        try:
            h5.visititems(lambda name, obj: datasets.__setitem__(name, _decode(obj[()]))
                          if isinstance(obj, h5py.Dataset) else None)
        except (OSError, RuntimeError) as exc:
            raise ScanfitError(f"{path}: damaged HDF5 data: {exc}") from None
        missing = sorted(set(spec.datasets) - set(datasets))
        if missing:
            raise ScanfitError(f"{path}: {spec.name} artifact lacks datasets {', '.join(missing)}")
    return Artifact(
        path=path,
        schema=spec.name,
        schema_version=spec.version,
        template_hash=str(attrs.get("template_hash", "")),
        scanfit_version=str(attrs.get("scanfit_version", "")),
        parameters=json.loads(attrs.get("parameters", "{}")),
        inputs=json.loads(attrs.get("inputs", "{}")),
        attributes={k: v for k, v in attrs.items() if k not in _ROOT_ATTRS},
        datasets=datasets,
    )


def describe_schemas() -> str:
    """Human-readable listing of every schema (for ``scanfit schemas`` and the docs)."""
    lines = []
    for spec in SCHEMAS.values():
        lines.append(f"{spec.name} (version {spec.version}): {spec.description}")
        lines.extend(f"  {name}: {desc}" for name, desc in spec.datasets.items())
    return "\n".join(lines)


# --- the template artifact <-> library objects ------------------------------------------------

@dataclass(frozen=True, eq=False)
class TemplateBundle:
    """Everything the template artifact holds, as library objects.

    template: :class:`scanfit.body.template.Template` with its markers; skeleton: the dress-pose
    :class:`scanfit.body.skeleton.Skeleton`; influence (V, R) bool with names (R,);
    deformation (V, D) bool with names (D,); markers: the marker IK attachment and joint-centre
    regressor (:class:`scanfit.learning.ik.MarkerModel`).
    """

    path: Path | None
    template: object
    skeleton: object
    influence: np.ndarray
    influence_names: tuple[str, ...]
    deformation: np.ndarray
    deformation_names: tuple[str, ...]
    markers: object

    @property
    def hash(self) -> str:
        return self.template.hash


def template_datasets(bundle: TemplateBundle) -> dict[str, np.ndarray]:
    """The datasets of a template artifact for ``bundle`` (see ``SCHEMAS['template']``)."""
    template, skeleton = bundle.template, bundle.skeleton
    from scanfit.body.skeleton import forward_kinematics, joint_centres

    rest = joint_centres(forward_kinematics(skeleton, skeleton.zero_pose()[None], skeleton.rest_bones()))[0]
    return {
        "mesh/vertices": template.vertices,
        "mesh/faces": template.faces,
        "mesh/mirror": template.mirror,
        "mesh/source_vertex": template.source_vertex,
        "markers/names": list(template.markers.names),
        "markers/face": template.markers.face,
        "markers/bary": template.markers.bary,
        "skeleton/joint_centre_names": list(skeleton.cube_names),
        "skeleton/joint_centres": rest,
        "regions/influence_names": list(bundle.influence_names),
        "regions/influence": bundle.influence,
        "regions/deformation_names": list(bundle.deformation_names),
        "regions/deformation": bundle.deformation,
        **bundle.markers.datasets(skeleton),
    }


def weights_datasets(weights, joint_names) -> dict[str, np.ndarray]:
    """The datasets of a weights artifact for a (V, J) sparse matrix and its J joint names."""
    import scipy.sparse as sp

    w = sp.csr_matrix(weights)
    return {"weights/data": w.data.astype(np.float64), "weights/indices": w.indices.astype(np.int64),
            "weights/indptr": w.indptr.astype(np.int64), "weights/joint_names": list(joint_names)}


def load_weights(path: str | os.PathLike, bundle: TemplateBundle):
    """Read a weights artifact made for ``bundle``'s template: (V, J) CSR float64 in the
    order of ``bundle.influence_names``; refuses another template or joint set."""
    import scipy.sparse as sp

    art = read_artifact(path, "weights", template_hash=bundle.hash)
    names = art.names("weights/joint_names")
    if names != bundle.influence_names:
        raise ScanfitError(f"{art.path}: weights are for joints {', '.join(names[:3])}..., "
                           f"not the template's {len(bundle.influence_names)} skinning frames")
    shape = (bundle.template.n_vertices, len(names))
    try:
        return sp.csr_matrix((art["weights/data"], art["weights/indices"], art["weights/indptr"]), shape=shape)
    except ValueError as exc:
        raise ScanfitError(f"{art.path}: damaged weights: {exc}") from None


def load_template(path: str | os.PathLike) -> TemplateBundle:
    """Read a template artifact back into library objects; the hash is checked against the mesh."""
    from scanfit.body.landmarks import Markers
    from scanfit.body.skeleton import Skeleton
    from scanfit.body.template import Template
    from scanfit.learning.ik import MarkerModel

    art = read_artifact(path, "template")
    faces = art["mesh/faces"].astype(np.int64)
    markers = Markers(art.names("markers/names"), art["markers/face"].astype(np.int64),
                      art["markers/bary"].astype(np.float64), faces)
    template = Template(art["mesh/vertices"].astype(np.float64), faces,
                        art["mesh/mirror"].astype(np.int64), art["mesh/source_vertex"].astype(np.int64),
                        markers)
    if template.hash != art.template_hash:
        raise ScanfitError(f"{art.path}: template mesh does not match its recorded hash (file altered?)")
    centres = dict(zip(art["skeleton/joint_centre_names"], art["skeleton/joint_centres"]))
    skeleton = Skeleton.from_joint_centres(centres)
    return TemplateBundle(
        path=art.path,
        template=template,
        skeleton=skeleton,
        influence=art["regions/influence"].astype(bool),
        influence_names=art.names("regions/influence_names"),
        deformation=art["regions/deformation"].astype(bool),
        deformation_names=art.names("regions/deformation_names"),
        markers=MarkerModel.from_datasets(art.datasets, skeleton),
    )


# --- the character artifact <-> library objects -----------------------------------------------

_CORRECTIVE_FIELDS = ("width", "key_joint", "key_rotations", "interpolation", "offset_vertex",
                      "offset_key", "offset_mirror")
# Optional: artifacts written before the RBFs had a linear part hold Gaussians alone.
_CORRECTIVE_LINEAR = "correctives/linear"


def _corrective_datasets(corr) -> dict[str, np.ndarray]:
    """The ``correctives/`` datasets of :class:`scanfit.body.correctives.Correctives` ``corr``."""
    out = {"correctives/joints": list(corr.joints)}
    out.update({f"correctives/{name}": getattr(corr, name) for name in _CORRECTIVE_FIELDS})
    if corr.linear is not None:
        out[_CORRECTIVE_LINEAR] = corr.linear
    return out


def _read_correctives(art: "Artifact", skeleton):
    """The :class:`scanfit.body.correctives.Correctives` of an artifact's ``correctives/`` datasets,
    on ``skeleton``'s joints (ValueError or IndexError if they do not fit together)."""
    from scanfit.body.correctives import Correctives

    joints = art.names("correctives/joints")
    linear = art.datasets.get(_CORRECTIVE_LINEAR)
    corr = Correctives(joints, np.array([skeleton.index(j) for j in joints], dtype=np.int64),
                       **{name: art[f"correctives/{name}"] for name in _CORRECTIVE_FIELDS},
                       linear=None if linear is None else linear.astype(np.float64))
    if corr.linear is not None and corr.linear.shape != (1 + 9 * len(joints), corr.n_keys):
        raise ValueError(f"{_CORRECTIVE_LINEAR} has shape {corr.linear.shape}, not {(1 + 9 * len(joints), corr.n_keys)}")
    return corr


def character_datasets(correctives, state, scan_ids, pattern, joint_names) -> dict[str, np.ndarray]:
    """Datasets of a character artifact: ``correctives`` (:class:`scanfit.body.correctives.Correctives`),
    ``state`` (:class:`scanfit.learning.fit.FitState`), scan ids (S,), the weight ``pattern`` (V, J) CSR
    and its J joint names."""
    char = state.char
    out = {"dress": char.dress, "bones": char.bones, "scans/ids": list(scan_ids), "scans/poses": char.poses,
           "weights/data": char.weights, "weights/indices": pattern.indices.astype(np.int64),
           "weights/indptr": pattern.indptr.astype(np.int64), "weights/joint_names": list(joint_names),
           **_corrective_datasets(correctives), "correctives/offsets": char.offsets,
           "variances": state.var.as_array(), "fit/stage": np.int64(state.stage),
           "fit/spent": np.int64(state.spent), "fit/log": np.asarray(state.log, dtype=np.float64).reshape(-1, 4)}
    return out


def load_character(path: str | os.PathLike, bundle: TemplateBundle):
    """Read a character artifact made for ``bundle``'s template.

    Returns (correctives, state, scan ids, status) with status 'complete' or 'checkpoint';
    raises :class:`ScanfitError` for another template, joint set or inconsistent arrays.
    """
    from scanfit.learning.fit import Character, FitState, Variances

    art = read_artifact(path, "character", template_hash=bundle.hash)
    if art.names("weights/joint_names") != bundle.influence_names:
        raise ScanfitError(f"{art.path}: character weights are not on the template's skinning frames")
    try:
        correctives = _read_correctives(art, bundle.skeleton)
        char = Character(art["dress"].astype(np.float64), art["bones"].astype(np.float64),
                         art["scans/poses"].astype(np.float64), art["weights/data"].astype(np.float64),
                         art["correctives/offsets"].astype(np.float64))
        n_v = bundle.template.n_vertices
        if (char.dress.shape != (n_v, 3) or char.offsets.shape != (len(correctives.offset_vertex), 3)
                or len(art["weights/indptr"]) != n_v + 1 or len(char.poses) != len(art["scans/ids"])):
            raise ValueError("array shapes disagree")
    except (ValueError, IndexError) as exc:
        raise ScanfitError(f"{art.path}: damaged character artifact: {exc}") from None
    log = [tuple(row) for row in art["fit/log"].tolist()]
    state = FitState(int(art["fit/stage"]), int(art["fit/spent"]), char, Variances(*art["variances"].tolist()),
                     [(int(a), int(b), c, d) for a, b, c, d in log])
    return correctives, state, art.names("scans/ids"), str(art.attributes.get("status", "complete"))


# --- the model artifact <-> library objects ---------------------------------------------------

def model_datasets(model) -> dict[str, np.ndarray]:
    """The datasets of a model artifact for ``model`` (:class:`scanfit.body.model.BodyModel`);
    write it with ``write_artifact(path, "model", ..., attributes={"status": ...})``."""
    from scanfit.body.skeleton import forward_kinematics, joint_centres

    skel, corr = model.skeleton, model.correctives
    rest = joint_centres(forward_kinematics(skel, skel.zero_pose()[None], skel.rest_bones()))[0]
    out = {"skeleton/joint_centre_names": list(skel.cube_names), "skeleton/joint_centres": rest,
           "faces": np.asarray(model.faces, dtype=np.int64),
           **weights_datasets(model.weights, model.joint_names),
           **_corrective_datasets(corr),
           "mean": model.mean, "components": model.components,
           "offset_components": np.int64(model.offset_components), "variances": model.variances,
           "subjects/ids": list(model.subject_ids), "subjects/latents": model.subject_latents,
           "subjects/height": model.subject_height, "subjects/weight": model.subject_weight}
    return out


def load_model(path: str | os.PathLike, template_hash: str | None = None):
    """Read a model artifact into a :class:`scanfit.body.model.BodyModel` (the skeleton rebuilt
    from its joint centres as :func:`load_template` does). template_hash: refuse a model made
    for another template. Raises :class:`ScanfitError` for damaged or inconsistent arrays."""
    import scipy.sparse as sp

    from scanfit.body.model import BodyModel
    from scanfit.body.skeleton import Skeleton

    art = read_artifact(path, "model", template_hash=template_hash)
    try:
        skeleton = Skeleton.from_joint_centres(dict(zip(art["skeleton/joint_centre_names"],
                                                        art["skeleton/joint_centres"].astype(np.float64))))
        correctives = _read_correctives(art, skeleton)
        n_v = len(art["weights/indptr"]) - 1
        names = art.names("weights/joint_names")
        weights = sp.csr_matrix((art["weights/data"].astype(np.float64), art["weights/indices"],
                                 art["weights/indptr"]), shape=(n_v, len(names)))
        faces = art["faces"].astype(np.int64)
        if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= n_v:
            raise ValueError("faces do not index the model's vertices")
        components = art["components"].astype(np.float64)
        return BodyModel(skeleton, faces, weights, names, correctives, art["mean"].astype(np.float64),
                         components.reshape(len(components), -1), int(art["offset_components"]),
                         art["variances"].astype(np.float64), art.names("subjects/ids"),
                         art["subjects/latents"].astype(np.float64).reshape(len(art["subjects/ids"]), -1),
                         art["subjects/height"].astype(np.float64), art["subjects/weight"].astype(np.float64),
                         art.template_hash)
    except (ValueError, IndexError, KeyError) as exc:
        raise ScanfitError(f"{art.path}: damaged model artifact: {exc}") from None
