"""The 73 CAESAR landmarks and their placement on the template.

Each landmark is found on the full-resolution HM08 body in its rest pose by a geometric rule
(an extreme point along an anatomical direction within a body region, a ray from a joint
centre to the skin, or the deepest point of a profile below its chord), using MakeHuman's joint
cubes and skinning weights to pick the regions. The point is then projected onto the template
surface. Only the midline and the body's left-side landmarks are computed: right-side ones are
the exact mirror images through the template's mirror map, and midline ones are snapped onto
the template's mid-plane, so the marker set is exactly symmetric.

Axes (MakeHuman's): metres, +y up, +z anterior (the body faces +z), +x the body's left.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Callable

import numpy as np

from scanfit.errors import ScanfitError
from scanfit.geometry import mesh

if TYPE_CHECKING:
    import trimesh

    from scanfit.body.template import Template
    from scanfit.io.assets import MakeHumanAssets

CAESAR_LANDMARKS: tuple[str, ...] = (
    "Sellion", "Rt. Infraorbitale", "Lt. Infraorbitale", "Supramenton", "Rt. Tragion",
    "Rt. Gonion", "Lt. Tragion", "Lt. Gonion", "Nuchale", "Rt. Clavicale", "Suprasternale",
    "Lt. Clavicale", "Rt. Thelion/Bustpoint", "Lt. Thelion/Bustpoint", "Substernale",
    "Rt. 10th Rib", "Rt. ASIS", "Lt. 10th Rib", "Lt. ASIS", "Rt. Iliocristale",
    "Rt. Trochanterion", "Lt. Iliocristale", "Lt. Trochanterion", "Cervicale",
    "10th Rib Midspine", "Rt. PSIS", "Lt. PSIS", "Waist, Preferred, Post.", "Rt. Acromion",
    "Rt. Axilla, Ant.", "Rt. Radial Styloid", "Rt. Axilla, Post.", "Rt. Olecranon",
    "Rt. Humeral Lateral Epicn", "Rt. Humeral Medial Epicn", "Rt. Radiale",
    "Rt. Metacarpal-Phal. II", "Rt. Dactylion", "Rt. Ulnar Styloid", "Rt. Metacarpal-Phal. V",
    "Lt. Acromion", "Lt. Axilla, Ant.", "Lt. Radial Styloid", "Lt. Axilla, Post.",
    "Lt. Olecranon", "Lt. Humeral Lateral Epicn", "Lt. Humeral Medial Epicn", "Lt. Radiale",
    "Lt. Metacarpal-Phal. II", "Lt. Dactylion", "Lt. Ulnar Styloid", "Lt. Metacarpal-Phal. V",
    "Rt. Knee Crease", "Rt. Femoral Lateral Epicn", "Rt. Femoral Medial Epicn",
    "Rt. Metatarsal-Phal. V", "Rt. Lateral Malleolus", "Rt. Medial Malleolus", "Rt. Sphyrion",
    "Rt. Metatarsal-Phal. I", "Rt. Calcaneous, Post.", "Rt. Digit II", "Lt. Knee Crease",
    "Lt. Femoral Lateral Epicn", "Lt. Femoral Medial Epicn", "Lt. Metatarsal-Phal. V",
    "Lt. Lateral Malleolus", "Lt. Medial Malleolus", "Lt. Sphyrion", "Lt. Metatarsal-Phal. I",
    "Lt. Calcaneous, Post.", "Lt. Digit II", "Crotch",
)


def mirror_name(name: str) -> str:
    """``Rt. X`` <-> ``Lt. X``; midline names map to themselves."""
    if name.startswith("Rt. "):
        return "Lt. " + name[4:]
    if name.startswith("Lt. "):
        return "Rt. " + name[4:]
    return name


def mirror_indices(names: tuple[str, ...] = CAESAR_LANDMARKS) -> np.ndarray:
    """(M,) int64: position in ``names`` of each name's mirror partner (itself on the midline)."""
    where = {n: i for i, n in enumerate(names)}
    try:
        return np.array([where[mirror_name(n)] for n in names], dtype=np.int64)
    except KeyError as exc:
        raise ScanfitError(f"landmark {exc.args[0]!r} has no mirror partner in the set") from exc


@dataclass(frozen=True, eq=False)
class Markers:
    """Named points on a mesh surface.

    names: (M,) landmark names; face: (M,) int64 face indices; bary: (M, 3) float64 barycentric
    weights (each row >= 0, summing to 1) of the face's three corners; mesh_faces: (F, 3) int64
    faces of the mesh the markers live on (the template's), so that any deformation of it given
    by its vertices alone places the markers.
    """

    names: tuple[str, ...]
    face: np.ndarray
    bary: np.ndarray
    mesh_faces: np.ndarray

    def __post_init__(self):
        if len(self.names) != len(self.face) or self.bary.shape != (len(self.face), 3):
            raise ScanfitError("markers: names, face and bary lengths differ")
        for arr in (self.face, self.bary, self.mesh_faces):
            arr.setflags(write=False)

    def positions(self, vertices: np.ndarray) -> np.ndarray:
        """(M, 3) marker positions given the (V, 3) vertices of the (deformed) template."""
        return mesh.points_from_barycentric(vertices, self.mesh_faces, self.face, self.bary)

    def index(self, name: str) -> int:
        """Row of ``name``."""
        try:
            return self.names.index(name)
        except ValueError as exc:
            raise ScanfitError(f"unknown marker {name!r}") from exc


# --- the HM08 body and its geometric helpers ---------------------------------------------------

UP = np.array([0.0, 1.0, 0.0])
ANTERIOR = np.array([0.0, 0.0, 1.0])
LEFT = np.array([1.0, 0.0, 0.0])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _perp(v: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Unit component of v orthogonal to the unit vector ``axis``."""
    return _unit(v - np.dot(v, axis) * axis)


class _Body:
    """The HM08 body in its rest pose, with the look-ups the landmark rules need."""

    def __init__(self, assets: MakeHumanAssets):
        from scanfit.body.template import triangulate_quads

        self.vertices = assets.vertices
        self.faces = triangulate_quads(assets.vertices, assets.body_faces)
        self.on_body = np.zeros(len(self.vertices), dtype=bool)
        self.on_body[assets.body_vertices] = True
        self.joints = assets.joint_cube_centres()
        self.eye_radius = float(np.linalg.norm(
            self.vertices[assets.vertex_groups["helper-l-eye"]] - self.joints["joint-l-eye"],
            axis=1).mean())
        self._weights = assets.skinning_weights("game_engine")

    @property
    def bones(self) -> list[str]:
        return sorted(self._weights)

    @cached_property
    def mean_edge_length(self) -> np.ndarray:
        """(19158,) mean length (m) of the body edges at each vertex (0 off the body)."""
        e = mesh.edges(self.faces)
        length = np.linalg.norm(self.vertices[e[:, 0]] - self.vertices[e[:, 1]], axis=1)
        total = np.bincount(e.ravel(), np.repeat(length, 2), minlength=len(self.vertices))
        count = np.bincount(e.ravel(), minlength=len(self.vertices))
        return total / np.maximum(count, 1)

    @cached_property
    def trimesh(self) -> trimesh.Trimesh:
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    def j(self, name: str) -> np.ndarray:
        return self.joints["joint-" + name]

    def weight(self, *bones: str) -> np.ndarray:
        """(19158,) summed skinning weight of the given bones."""
        out = np.zeros(len(self.vertices))
        for bone in bones:
            idx, w = self._weights[bone]
            out[idx] += w
        return out

    def extreme(self, mask: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """The body vertex in ``mask`` (V,) bool farthest along ``direction`` (3,)."""
        idx = np.nonzero(mask & self.on_body)[0]
        if len(idx) == 0:
            raise ScanfitError("landmark rule selected no HM08 vertices")
        return self.vertices[idx[np.argmax(self.vertices[idx] @ direction)]]

    def near(self, centre: np.ndarray, radius: float) -> np.ndarray:
        return np.linalg.norm(self.vertices - centre, axis=1) < radius

    def band(self, centre: np.ndarray, axis: np.ndarray, lo: float, hi: float) -> np.ndarray:
        """Vertices whose coordinate along ``axis`` from ``centre`` lies in [lo, hi] (metres)."""
        t = (self.vertices - centre) @ axis
        return (t >= lo) & (t <= hi)

    def ray(self, origin: np.ndarray, direction: np.ndarray, last: bool = False) -> np.ndarray:
        """Nearest (or, with ``last``, farthest) surface hit of a ray from origin along direction."""
        loc, _, _ = self.trimesh.ray.intersects_location(
            origin[None], _unit(direction)[None], multiple_hits=True)
        if len(loc) == 0:
            raise ScanfitError(f"landmark ray from {origin} misses the HM08 body")
        dist = (loc - origin) @ _unit(direction)
        return loc[np.argmax(dist) if last else np.argmin(dist)]

    def profile(self, y: np.ndarray, side: float) -> np.ndarray:
        """(len(y), 3) outer midline profile points, front (side=+1) or back (side=-1), NaN if none.

        Rays in the mid-plane from outside the body keep only the outer skin (the closed mouth and
        nostrils are modelled inside the head on the mid-plane as well).
        """
        origins = np.stack([np.zeros_like(y), y, np.full_like(y, side * 2.0)], axis=1)
        dirs = np.tile([0.0, 0.0, -side], (len(y), 1))
        loc, ray_idx, _ = self.trimesh.ray.intersects_location(origins, dirs, multiple_hits=True)
        z = np.full(len(y), np.nan)
        order = np.argsort(side * loc[:, 2])  # innermost first, so the outermost write wins
        z[ray_idx[order]] = loc[order, 2]
        return np.stack([np.zeros_like(y), y, z], axis=1)


def _deepest_below_chord(points: np.ndarray, inward: np.ndarray) -> np.ndarray:
    """Of a profile polyline (K, 3), the point farthest along ``inward`` from its end-to-end chord."""
    a, b = points[0], points[-1]
    t = np.clip((points - a) @ (b - a) / np.dot(b - a, b - a), 0.0, 1.0)
    chord = a + t[:, None] * (b - a)
    return points[np.argmax((points - chord) @ inward)]


def _local_maxima(values: np.ndarray) -> np.ndarray:
    inner = (values[1:-1] >= values[:-2]) & (values[1:-1] > values[2:])
    return np.nonzero(inner)[0] + 1


# --- the rules (midline and left side) --------------------------------------------------------

_Rule = Callable[[_Body], np.ndarray]
_RULES: dict[str, _Rule] = {}


def _rule(name: str):
    def register(fn: _Rule) -> _Rule:
        _RULES[name] = fn
        return fn
    return register


def _face_profile(b: _Body) -> np.ndarray:
    """Front midline profile from 12 cm below to 5 cm above the eyes, 1 mm steps, top first."""
    eye_y = b.j("l-eye")[1]
    return b.profile(np.arange(eye_y + 0.05, eye_y - 0.12, -0.001), +1.0)


def _pronasale(b: _Body) -> int:
    prof = _face_profile(b)
    eye_y = b.j("l-eye")[1]
    window = (prof[:, 1] < eye_y) & (prof[:, 1] > eye_y - 0.07)
    return int(np.nanargmax(np.where(window, prof[:, 2], np.nan)))


@_rule("Sellion")
def _sellion(b: _Body) -> np.ndarray:
    # Deepest point of the nasal root: the most posterior profile point between the nose tip and
    # the glabella (the brow's most anterior point above the eyes).
    prof = _face_profile(b)
    eye_y = b.j("l-eye")[1]
    tip = _pronasale(b)
    brow = (prof[:, 1] >= eye_y) & (prof[:, 1] <= eye_y + 0.04)
    glabella = int(np.nanargmax(np.where(brow, prof[:, 2], np.nan)))
    seg = prof[glabella:tip + 1]
    return seg[np.nanargmin(seg[:, 2])]


@_rule("Supramenton")
def _supramenton(b: _Body) -> np.ndarray:
    # Below the nose the profile has three bumps (upper lip, lower lip, chin) and ends where the
    # rays fall off the chin underneath; the chin-lip groove is the hollow between the last two.
    prof = _face_profile(b)[_pronasale(b):]
    drop = np.nonzero(np.diff(prof[:, 2]) < -0.01)[0]
    if len(drop):
        prof = prof[:drop[0] + 1]
    peaks = _local_maxima(prof[:, 2])
    if len(peaks) < 2:
        raise ScanfitError("HM08 face profile: cannot find the lower lip and the chin")
    lip, chin = peaks[-2], peaks[-1]
    return _deepest_below_chord(prof[lip:chin + 1], -ANTERIOR)


@_rule("Lt. Infraorbitale")
def _infraorbitale(b: _Body) -> np.ndarray:
    # The lowest point of the orbital rim lies below the pupil at about the eyeball's lower pole.
    eye = b.j("l-eye")
    return b.ray(eye + np.array([0.0, -b.eye_radius, 0.2]), -ANTERIOR)


def _ear_region(b: _Body) -> np.ndarray:
    """The left ear: the finely detailed patch of skin on the side of the head behind the eyes.

    HM08 models the ear's folds with edges under 3.5 mm, against 5-10 mm on the skull around it.
    """
    v = b.vertices
    eye = b.j("l-eye")
    window = (b.on_body & (v[:, 0] > eye[0] + 0.02)
              & (v[:, 2] < eye[2] - 0.04) & (np.abs(v[:, 1] - eye[1] + 0.02) < 0.04))
    return window & (b.mean_edge_length < 0.0035)


@_rule("Lt. Tragion")
def _tragion(b: _Body) -> np.ndarray:
    # The notch above the tragus is a dent in the ear's front outline (side view) between the
    # tragus below and the root of the helix above; take the dent nearest the ear's mid-height.
    ear = np.nonzero(_ear_region(b))[0]
    v = b.vertices[ear]
    lo, hi = v[:, 1].min(), v[:, 1].max()
    edges = np.arange(lo, hi + 0.003, 0.003)
    slot = np.digitize(v[:, 1], edges) - 1
    front = np.full(len(edges), -1)
    for k in range(len(edges)):
        members = np.nonzero(slot == k)[0]
        if len(members):
            front[k] = members[np.argmax(v[members, 2])]
    front = front[front >= 0]
    z = v[front, 2]
    dents = np.nonzero((z[1:-1] < z[:-2]) & (z[1:-1] < z[2:]))[0] + 1
    mid = 0.5 * (lo + hi)
    if len(dents) == 0:
        return v[front[np.argmin(np.abs(v[front, 1] - mid))]]
    return v[front[dents[np.argmin(np.abs(v[front[dents], 1] - mid))]]]


@_rule("Lt. Gonion")
def _gonion(b: _Body) -> np.ndarray:
    # The jaw angle: the head's extreme point down-and-back on its lateral side, below the ear
    # and in front of the neck.
    v = b.vertices
    tragion = _tragion(b)
    jaw = ((b.weight("head") > 0.95) & (v[:, 0] > 0.02) & (v[:, 1] < tragion[1] - 0.02)
           & (v[:, 2] > tragion[2] - 0.01))
    return b.extreme(jaw, _unit(np.array([0.3, -1.0, -1.2])))


@_rule("Nuchale")
def _nuchale(b: _Body) -> np.ndarray:
    # Skull base at the back: behind the head joint (the atlanto-occipital joint of the rig).
    return b.ray(b.j("head"), -ANTERIOR)


@_rule("Cervicale")
def _cervicale(b: _Body) -> np.ndarray:
    # C7 spinous process: behind the neck bone's head at the base of the neck.
    return b.ray(b.j("neck"), -ANTERIOR)


@_rule("Suprasternale")
def _suprasternale(b: _Body) -> np.ndarray:
    # Jugular notch: the concave corner where the front of the neck meets the chest.
    neck = b.j("neck")
    clav = b.j("l-clavicle")
    prof = b.profile(np.arange(neck[1], clav[1] - 0.04, -0.001), +1.0)
    return _deepest_below_chord(prof[~np.isnan(prof[:, 2])], -ANTERIOR)


@_rule("Lt. Clavicale")
def _clavicale(b: _Body) -> np.ndarray:
    # Top of the medial end of the clavicle: skin above-and-in-front of the sternoclavicular joint.
    return b.ray(b.j("l-clavicle"), _unit(UP + ANTERIOR))


_ARM_BONES = ("upperarm", "lowerarm", "hand", "thumb", "index", "middle", "ring", "pinky")


def _arm_weight(b: _Body) -> np.ndarray:
    """(19158,) total weight of both arms' bones, hands and fingers included."""
    return b.weight(*[bone for bone in b.bones if bone.startswith(_ARM_BONES)])


@_rule("Lt. Thelion/Bustpoint")
def _thelion(b: _Body) -> np.ndarray:
    # The most anterior point of the chest on the mid-clavicular line (half-way out to the
    # shoulder joint): a neutral-gender chest is too flat for a free maximum to find the nipple.
    v = b.vertices
    strip = np.abs(v[:, 0] - 0.5 * b.j("l-shoulder")[0]) < 0.015
    chest = ((_arm_weight(b) < 0.05) & strip
             & (v[:, 1] > b.j("spine-2")[1]) & (v[:, 1] < b.j("l-clavicle")[1] - 0.05))
    return b.extreme(chest, ANTERIOR)


def _stature(b: _Body) -> float:
    return float(b.vertices[b.on_body, 1].max() - b.vertices[b.on_body, 1].min())


@_rule("Substernale")
def _substernale(b: _Body) -> np.ndarray:
    # No skin feature marks the xiphoid joint: go down the front midline from the jugular notch
    # by the sternum's length, taken as 11 % of stature (adult manubrium plus body, ~18 cm).
    y = _suprasternale(b)[1] - 0.11 * _stature(b)
    return b.profile(np.array([y]), +1.0)[0]


def _waist_height(b: _Body) -> float:
    """Height (m) of the narrowest torso section between the lumbar spine and the chest."""
    v = b.vertices
    torso = (_arm_weight(b) < 0.05) & b.on_body & (v[:, 0] >= 0)
    ys = np.arange(b.j("spine-4")[1], b.j("spine-1")[1], 0.005)
    width = np.array([v[torso & (np.abs(v[:, 1] - y) < 0.004), 0].max() for y in ys])
    return float(ys[np.argmin(width)])


def _rib10_height(b: _Body) -> float:
    # The subcostal plane (lowest point of the costal margin) lies at about L3, half-way between
    # the rig's spine-2 and spine-3 joints.
    return float(0.5 * (b.j("spine-2")[1] + b.j("spine-3")[1]))


def _torso_axis_at(b: _Body, y: float) -> np.ndarray:
    """Centre of the mid-plane section of the torso at height y."""
    front = b.profile(np.array([y]), +1.0)[0]
    back = b.profile(np.array([y]), -1.0)[0]
    return 0.5 * (front + back)


@_rule("Lt. 10th Rib")
def _rib10(b: _Body) -> np.ndarray:
    # The costal margin's lowest point is antero-lateral, about 30 degrees in front of the side.
    centre = _torso_axis_at(b, _rib10_height(b))
    return b.ray(centre, LEFT + 0.58 * ANTERIOR)


@_rule("10th Rib Midspine")
def _rib10_midspine(b: _Body) -> np.ndarray:
    return b.profile(np.array([_rib10_height(b)]), -1.0)[0]


@_rule("Waist, Preferred, Post.")
def _waist_post(b: _Body) -> np.ndarray:
    return b.profile(np.array([_waist_height(b)]), -1.0)[0]


@_rule("Lt. Iliocristale")
def _iliocristale(b: _Body) -> np.ndarray:
    # Top of the iliac crest on the side: the rig's pelvis bone ends (spine-4) at crest level.
    centre = _torso_axis_at(b, b.j("spine-4")[1])
    return b.ray(centre, LEFT)


def _asis_psis_height(b: _Body) -> float:
    hip, crest = b.j("l-upper-leg")[1], b.j("spine-4")[1]
    return float(hip + 0.6 * (crest - hip))


@_rule("Lt. ASIS")
def _asis(b: _Body) -> np.ndarray:
    # The iliac spine juts forward a little lateral of the hip joint, between it and the crest.
    hip = b.j("l-upper-leg")
    return b.ray(np.array([hip[0] * 0.9, _asis_psis_height(b), hip[2]]), ANTERIOR)


@_rule("Lt. PSIS")
def _psis(b: _Body) -> np.ndarray:
    # The dimples of Venus, about 40 % of the hip joints' half-spacing out from the midline.
    hip = b.j("l-upper-leg")
    return b.ray(np.array([hip[0] * 0.4, _asis_psis_height(b) - 0.01, hip[2]]), -ANTERIOR)


@_rule("Lt. Trochanterion")
def _trochanterion(b: _Body) -> np.ndarray:
    v = b.vertices
    hip = b.j("l-upper-leg")
    region = ((_arm_weight(b) < 0.01) & (v[:, 0] > 0) & b.band(hip, UP, -0.06, 0.02)
              & (np.abs(v[:, 2] - hip[2]) < 0.06))
    return b.extreme(region, LEFT)


@_rule("Crotch")
def _crotch(b: _Body) -> np.ndarray:
    mid = b.on_body & (b.vertices[:, 0] == 0)
    return b.extreme(mid, -UP)


# arms


def _arm_frame(b: _Body) -> dict[str, np.ndarray]:
    shoulder, elbow, wrist = b.j("l-shoulder"), b.j("l-elbow"), b.j("l-hand")
    upper = _unit(elbow - shoulder)
    fore = _unit(wrist - elbow)
    # Elbow flexion axis, signed to point laterally: the arms are abducted in the HM08 rest pose,
    # so lateral to the upper arm is up-and-out.
    axis = _unit(np.cross(upper, fore))
    if np.dot(axis, LEFT + UP) < 0:
        axis = -axis
    radial = _perp(b.j("l-finger-1-1") - wrist, fore)  # towards the thumb
    return {"upper": upper, "fore": fore, "elbow_axis": axis, "radial": radial}


@_rule("Lt. Acromion")
def _acromion(b: _Body) -> np.ndarray:
    # The top of the shoulder, slightly lateral of straight above the shoulder joint.
    return b.ray(b.j("l-shoulder"), UP + 0.3 * LEFT)


def _axilla_band(b: _Body) -> np.ndarray:
    """Skin of the arm-torso crease below the shoulder (upper-arm weight in transition)."""
    w = b.weight("upperarm_l")
    shoulder = b.j("l-shoulder")
    return (w > 0.25) & (w < 0.75) & (b.vertices[:, 1] < shoulder[1] - 0.04) & (b.vertices[:, 0] > 0)


@_rule("Lt. Axilla, Ant.")
def _axilla_ant(b: _Body) -> np.ndarray:
    return b.extreme(_axilla_band(b), ANTERIOR)


@_rule("Lt. Axilla, Post.")
def _axilla_post(b: _Body) -> np.ndarray:
    return b.extreme(_axilla_band(b), -ANTERIOR)


@_rule("Lt. Olecranon")
def _olecranon(b: _Body) -> np.ndarray:
    # The elbow tip points away from the bend: along upper-arm direction minus forearm direction.
    f = _arm_frame(b)
    return b.extreme(b.near(b.j("l-elbow"), 0.05), _unit(f["upper"] - f["fore"]))


def _epicondyle_band(b: _Body) -> np.ndarray:
    f = _arm_frame(b)
    return b.near(b.j("l-elbow"), 0.06) & b.band(b.j("l-elbow"), f["upper"], -0.015, 0.01)


@_rule("Lt. Humeral Lateral Epicn")
def _humeral_lateral(b: _Body) -> np.ndarray:
    return b.extreme(_epicondyle_band(b), _arm_frame(b)["elbow_axis"])


@_rule("Lt. Humeral Medial Epicn")
def _humeral_medial(b: _Body) -> np.ndarray:
    return b.extreme(_epicondyle_band(b), -_arm_frame(b)["elbow_axis"])


@_rule("Lt. Radiale")
def _radiale(b: _Body) -> np.ndarray:
    # Head of the radius: lateral elbow skin 1.5-3 cm down the forearm from the joint.
    f = _arm_frame(b)
    region = b.near(b.j("l-elbow"), 0.06) & b.band(b.j("l-elbow"), f["fore"], 0.015, 0.03)
    return b.extreme(region, f["elbow_axis"])


def _wrist_band(b: _Body) -> np.ndarray:
    f = _arm_frame(b)
    return b.near(b.j("l-hand"), 0.05) & b.band(b.j("l-hand"), f["fore"], -0.02, 0.0)


@_rule("Lt. Radial Styloid")
def _radial_styloid(b: _Body) -> np.ndarray:
    return b.extreme(_wrist_band(b), _arm_frame(b)["radial"])


@_rule("Lt. Ulnar Styloid")
def _ulnar_styloid(b: _Body) -> np.ndarray:
    return b.extreme(_wrist_band(b), -_arm_frame(b)["radial"])


@_rule("Lt. Metacarpal-Phal. II")
def _mcp2(b: _Body) -> np.ndarray:
    # Hand breadth is taken across the knuckles: index knuckle on the thumb side.
    return b.extreme(b.near(b.j("l-finger-2-1"), 0.015), _arm_frame(b)["radial"])


@_rule("Lt. Metacarpal-Phal. V")
def _mcp5(b: _Body) -> np.ndarray:
    return b.extreme(b.near(b.j("l-finger-5-1"), 0.015), -_arm_frame(b)["radial"])


@_rule("Lt. Dactylion")
def _dactylion(b: _Body) -> np.ndarray:
    tip = b.weight("middle_03_l") > 0.5
    return b.extreme(tip, _unit(b.j("l-finger-3-4") - b.j("l-finger-3-3")))


# legs


def _leg_frame(b: _Body) -> dict[str, np.ndarray]:
    hip, knee, ankle = b.j("l-upper-leg"), b.j("l-knee"), b.j("l-ankle")
    thigh, shank = _unit(knee - hip), _unit(ankle - knee)
    return {"thigh": thigh, "shank": shank, "thigh_lateral": _perp(LEFT, thigh),
            "shank_lateral": _perp(LEFT, shank), "thigh_posterior": _perp(-ANTERIOR, thigh)}


@_rule("Lt. Knee Crease")
def _knee_crease(b: _Body) -> np.ndarray:
    return b.ray(b.j("l-knee"), _leg_frame(b)["thigh_posterior"])


def _femoral_band(b: _Body) -> np.ndarray:
    # The epicondyles are the widest part of the femur, just above the knee joint line.
    knee = b.j("l-knee")
    return b.near(knee, 0.08) & b.band(knee, _leg_frame(b)["thigh"], -0.03, 0.0)


@_rule("Lt. Femoral Lateral Epicn")
def _femoral_lateral(b: _Body) -> np.ndarray:
    return b.extreme(_femoral_band(b), _leg_frame(b)["thigh_lateral"])


@_rule("Lt. Femoral Medial Epicn")
def _femoral_medial(b: _Body) -> np.ndarray:
    return b.extreme(_femoral_band(b), -_leg_frame(b)["thigh_lateral"])


def _ankle_band(b: _Body, lo: float, hi: float) -> np.ndarray:
    ankle = b.j("l-ankle")
    # Keep the ankle's own section: the instep lies in front at the same height.
    return (b.near(ankle, 0.06) & b.band(ankle, _leg_frame(b)["shank"], lo, hi)
            & (np.abs(b.vertices[:, 2] - ankle[2]) < 0.03))


@_rule("Lt. Lateral Malleolus")
def _lateral_malleolus(b: _Body) -> np.ndarray:
    # The fibula's malleolus reaches about 1 cm lower than the tibia's.
    return b.extreme(_ankle_band(b, -0.005, 0.015), _leg_frame(b)["shank_lateral"])


@_rule("Lt. Medial Malleolus")
def _medial_malleolus(b: _Body) -> np.ndarray:
    return b.extreme(_ankle_band(b, -0.015, 0.005), -_leg_frame(b)["shank_lateral"])


@_rule("Lt. Sphyrion")
def _sphyrion(b: _Body) -> np.ndarray:
    # The lower tip of the medial malleolus, where the inner ankle turns into the foot.
    return b.extreme(_ankle_band(b, 0.015, 0.03), -_leg_frame(b)["shank_lateral"])


@_rule("Lt. Metatarsal-Phal. I")
def _mtp1(b: _Body) -> np.ndarray:
    # Foot breadth is taken across the balls of the foot: big-toe joint on the medial side.
    return b.extreme(b.near(b.j("l-toe-1-1"), 0.025), -LEFT)


@_rule("Lt. Metatarsal-Phal. V")
def _mtp5(b: _Body) -> np.ndarray:
    return b.extreme(b.near(b.j("l-toe-5-1"), 0.025), LEFT)


@_rule("Lt. Calcaneous, Post.")
def _calcaneous(b: _Body) -> np.ndarray:
    ankle = b.j("l-ankle")
    heel = (b.weight("foot_l") > 0.5) & (b.vertices[:, 1] < ankle[1] - 0.02)
    return b.extreme(heel, -ANTERIOR)


def _foot_forward(b: _Body) -> np.ndarray:
    return _perp(b.j("l-foot-2") - b.j("l-ankle"), UP)


@_rule("Lt. Digit II")
def _digit2(b: _Body) -> np.ndarray:
    # The second toe's skin: vertices whose nearest toe joint belongs to toe 2.
    toes = [name for name in b.joints if name.startswith("joint-l-toe-")]
    centres = np.array([b.joints[n] for n in toes])
    v = b.vertices
    near_toes = b.near(b.j("l-toe-3-1"), 0.1) & (v[:, 1] < b.j("l-ankle")[1])
    nearest = np.argmin(np.linalg.norm(v[:, None, :] - centres[None], axis=2), axis=1)
    is_toe2 = np.array([n.startswith("joint-l-toe-2-") for n in toes])[nearest]
    return b.extreme(near_toes & is_toe2 & (b.weight("ball_l") > 0.5), _foot_forward(b))


# --- placement on the template ----------------------------------------------------------------


def hm08_landmarks(assets: MakeHumanAssets) -> dict[str, np.ndarray]:
    """Midline and left-side landmark positions (3,) on the HM08 rest-pose body, metres."""
    body = _Body(assets)
    return {name: np.asarray(rule(body), dtype=np.float64) for name, rule in _RULES.items()}


def _snap_to_midplane(template: Template, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest points on the template's mid-plane edges (x = 0), as (face, bary) per point."""
    on_plane = template.mirror == np.arange(template.n_vertices)
    f = template.faces
    face_idx, corner = [], []
    for k in range(3):
        both = on_plane[f[:, k]] & on_plane[f[:, (k + 1) % 3]]
        face_idx.append(np.nonzero(both)[0])
        corner.append(np.full(both.sum(), k))
    face_idx, corner = np.concatenate(face_idx), np.concatenate(corner)
    a = template.vertices[f[face_idx, corner]]
    b = template.vertices[f[face_idx, (corner + 1) % 3]]
    ab = b - a
    t = np.clip(np.einsum("pij,ij->pi", points[:, None, :] - a[None], ab) / np.einsum("ij,ij->i", ab, ab),
                0.0, 1.0)
    dist = np.linalg.norm(a[None] + t[..., None] * ab[None] - points[:, None, :], axis=2)
    best = np.argmin(dist, axis=1)
    bary = np.zeros((len(points), 3))
    rows = np.arange(len(points))
    bary[rows, corner[best]] = 1.0 - t[rows, best]
    bary[rows, (corner[best] + 1) % 3] = t[rows, best]
    return face_idx[best], bary


def mirror_markers(template: Template, face: np.ndarray, bary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mirror images (face (M,), bary (M, 3)) of surface points through the template's mirror."""
    g = template.face_mirror[face]
    src = template.mirror[template.faces[face]]  # (M, 3): where each original corner goes
    tgt = template.faces[g]
    # Corner k of the mirror face is the image of the original corner j with src[j] == tgt[k].
    match = tgt[:, :, None] == src[:, None, :]
    return g, np.einsum("mkj,mj->mk", match.astype(np.float64), bary)


def place_landmarks(template: Template, assets: MakeHumanAssets) -> Markers:
    """All 73 CAESAR landmarks on the template surface, exactly left-right symmetric."""
    points = hm08_landmarks(assets)
    names = CAESAR_LANDMARKS
    face = np.zeros(len(names), dtype=np.int64)
    bary = np.zeros((len(names), 3))
    mid = [i for i, n in enumerate(names) if mirror_name(n) == n]
    left = [i for i, n in enumerate(names) if n.startswith("Lt. ")]
    face[mid], bary[mid] = _snap_to_midplane(template, np.array([points[names[i]] for i in mid]))
    _, face[left], bary[left] = mesh.closest_points(
        template.vertices, template.faces, np.array([points[names[i]] for i in left]))
    right = mirror_indices(names)[left]
    face[right], bary[right] = mirror_markers(template, face[left], bary[left])
    return Markers(names=names, face=face, bary=bary, mesh_faces=np.asarray(template.faces))
