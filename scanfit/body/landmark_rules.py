"""Where each CAESAR landmark lies on the HM08 body in its rest pose: one geometric rule each.

A rule is an extreme point along an anatomical direction within a body region, a ray from a
joint centre to the skin, or the deepest point of a profile below its chord, using MakeHuman's
joint cubes and skinning weights to pick the regions. Only the midline and the body's left-side
landmarks have rules: :mod:`scanfit.body.landmark_placement` mirrors the left ones to the right.

Axes (MakeHuman's): metres, +y up, +z anterior (the body faces +z), +x the body's left.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from scanfit.body.hm08_body import ANTERIOR, LEFT, UP, HM08Body, perp, unit
from scanfit.body.source import BodySource
from scanfit.errors import ScanfitError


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

_Rule = Callable[[HM08Body], np.ndarray]
_RULES: dict[str, _Rule] = {}


def _rule(name: str):
    def register(fn: _Rule) -> _Rule:
        _RULES[name] = fn
        return fn
    return register


def _face_profile(b: HM08Body) -> np.ndarray:
    """Front midline profile from 12 cm below to 5 cm above the eyes, 1 mm steps, top first."""
    eye_y = b.j("l-eye")[1]
    return b.profile(np.arange(eye_y + 0.05, eye_y - 0.12, -0.001), +1.0)


def _pronasale(b: HM08Body) -> int:
    prof = _face_profile(b)
    eye_y = b.j("l-eye")[1]
    window = (prof[:, 1] < eye_y) & (prof[:, 1] > eye_y - 0.07)
    return int(np.nanargmax(np.where(window, prof[:, 2], np.nan)))


@_rule("Sellion")
def _sellion(b: HM08Body) -> np.ndarray:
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
def _supramenton(b: HM08Body) -> np.ndarray:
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
def _infraorbitale(b: HM08Body) -> np.ndarray:
    # The lowest point of the orbital rim lies below the pupil at about the eyeball's lower pole.
    eye = b.j("l-eye")
    return b.ray(eye + np.array([0.0, -b.eye_radius, 0.2]), -ANTERIOR)


def _ear_region(b: HM08Body) -> np.ndarray:
    """The left ear: the finely detailed patch of skin on the side of the head behind the eyes.

    HM08 models the ear's folds with edges under 3.5 mm, against 5-10 mm on the skull around it.
    """
    v = b.vertices
    eye = b.j("l-eye")
    window = (b.on_body & (v[:, 0] > eye[0] + 0.02)
              & (v[:, 2] < eye[2] - 0.04) & (np.abs(v[:, 1] - eye[1] + 0.02) < 0.04))
    return window & (b.mean_edge_length < 0.0035)


@_rule("Lt. Tragion")
def _tragion(b: HM08Body) -> np.ndarray:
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
def _gonion(b: HM08Body) -> np.ndarray:
    # The jaw angle: the head's extreme point down-and-back on its lateral side, below the ear
    # and in front of the neck.
    v = b.vertices
    tragion = _tragion(b)
    jaw = ((b.weight("head") > 0.95) & (v[:, 0] > 0.02) & (v[:, 1] < tragion[1] - 0.02)
           & (v[:, 2] > tragion[2] - 0.01))
    return b.extreme(jaw, unit(np.array([0.3, -1.0, -1.2])))


@_rule("Nuchale")
def _nuchale(b: HM08Body) -> np.ndarray:
    # Skull base at the back: behind the head joint (the atlanto-occipital joint of the rig).
    return b.ray(b.j("head"), -ANTERIOR)


@_rule("Cervicale")
def _cervicale(b: HM08Body) -> np.ndarray:
    # C7 spinous process: behind the neck bone's head at the base of the neck.
    return b.ray(b.j("neck"), -ANTERIOR)


@_rule("Suprasternale")
def _suprasternale(b: HM08Body) -> np.ndarray:
    # Jugular notch: the concave corner where the front of the neck meets the chest.
    neck = b.j("neck")
    clav = b.j("l-clavicle")
    prof = b.profile(np.arange(neck[1], clav[1] - 0.04, -0.001), +1.0)
    return _deepest_below_chord(prof[~np.isnan(prof[:, 2])], -ANTERIOR)


@_rule("Lt. Clavicale")
def _clavicale(b: HM08Body) -> np.ndarray:
    # Top of the medial end of the clavicle: skin above-and-in-front of the sternoclavicular joint.
    return b.ray(b.j("l-clavicle"), unit(UP + ANTERIOR))


_ARM_BONES = ("upperarm", "lowerarm", "hand", "thumb", "index", "middle", "ring", "pinky")


def _arm_weight(b: HM08Body) -> np.ndarray:
    """(19158,) total weight of both arms' bones, hands and fingers included."""
    return b.weight(*[bone for bone in b.bones if bone.startswith(_ARM_BONES)])


@_rule("Lt. Thelion/Bustpoint")
def _thelion(b: HM08Body) -> np.ndarray:
    # The most anterior point of the chest on the mid-clavicular line (half-way out to the
    # shoulder joint): a neutral-gender chest is too flat for a free maximum to find the nipple.
    v = b.vertices
    strip = np.abs(v[:, 0] - 0.5 * b.j("l-shoulder")[0]) < 0.015
    chest = ((_arm_weight(b) < 0.05) & strip
             & (v[:, 1] > b.j("spine-2")[1]) & (v[:, 1] < b.j("l-clavicle")[1] - 0.05))
    return b.extreme(chest, ANTERIOR)


def _stature(b: HM08Body) -> float:
    return float(b.vertices[b.on_body, 1].max() - b.vertices[b.on_body, 1].min())


@_rule("Substernale")
def _substernale(b: HM08Body) -> np.ndarray:
    # No skin feature marks the xiphoid joint: go down the front midline from the jugular notch
    # by the sternum's length, taken as 11 % of stature (adult manubrium plus body, ~18 cm).
    y = _suprasternale(b)[1] - 0.11 * _stature(b)
    return b.profile(np.array([y]), +1.0)[0]


def _waist_height(b: HM08Body) -> float:
    """Height (m) of the narrowest torso section between the lumbar spine and the chest."""
    v = b.vertices
    torso = (_arm_weight(b) < 0.05) & b.on_body & (v[:, 0] >= 0)
    ys = np.arange(b.j("spine-4")[1], b.j("spine-1")[1], 0.005)
    width = np.array([v[torso & (np.abs(v[:, 1] - y) < 0.004), 0].max() for y in ys])
    return float(ys[np.argmin(width)])


def _rib10_height(b: HM08Body) -> float:
    # The subcostal plane (lowest point of the costal margin) lies at about L3, half-way between
    # the rig's spine-2 and spine-3 joints.
    return float(0.5 * (b.j("spine-2")[1] + b.j("spine-3")[1]))


def _torso_axis_at(b: HM08Body, y: float) -> np.ndarray:
    """Centre of the mid-plane section of the torso at height y."""
    front = b.profile(np.array([y]), +1.0)[0]
    back = b.profile(np.array([y]), -1.0)[0]
    return 0.5 * (front + back)


@_rule("Lt. 10th Rib")
def _rib10(b: HM08Body) -> np.ndarray:
    # The costal margin's lowest point is antero-lateral, about 30 degrees in front of the side.
    centre = _torso_axis_at(b, _rib10_height(b))
    return b.ray(centre, LEFT + 0.58 * ANTERIOR)


@_rule("10th Rib Midspine")
def _rib10_midspine(b: HM08Body) -> np.ndarray:
    return b.profile(np.array([_rib10_height(b)]), -1.0)[0]


@_rule("Waist, Preferred, Post.")
def _waist_post(b: HM08Body) -> np.ndarray:
    return b.profile(np.array([_waist_height(b)]), -1.0)[0]


@_rule("Lt. Iliocristale")
def _iliocristale(b: HM08Body) -> np.ndarray:
    # Top of the iliac crest on the side: the rig's pelvis bone ends (spine-4) at crest level.
    centre = _torso_axis_at(b, b.j("spine-4")[1])
    return b.ray(centre, LEFT)


def _asis_psis_height(b: HM08Body) -> float:
    hip, crest = b.j("l-upper-leg")[1], b.j("spine-4")[1]
    return float(hip + 0.6 * (crest - hip))


@_rule("Lt. ASIS")
def _asis(b: HM08Body) -> np.ndarray:
    # The iliac spine juts forward a little lateral of the hip joint, between it and the crest.
    hip = b.j("l-upper-leg")
    return b.ray(np.array([hip[0] * 0.9, _asis_psis_height(b), hip[2]]), ANTERIOR)


@_rule("Lt. PSIS")
def _psis(b: HM08Body) -> np.ndarray:
    # The dimples of Venus, about 40 % of the hip joints' half-spacing out from the midline.
    hip = b.j("l-upper-leg")
    return b.ray(np.array([hip[0] * 0.4, _asis_psis_height(b) - 0.01, hip[2]]), -ANTERIOR)


@_rule("Lt. Trochanterion")
def _trochanterion(b: HM08Body) -> np.ndarray:
    v = b.vertices
    hip = b.j("l-upper-leg")
    region = ((_arm_weight(b) < 0.01) & (v[:, 0] > 0) & b.band(hip, UP, -0.06, 0.02)
              & (np.abs(v[:, 2] - hip[2]) < 0.06))
    return b.extreme(region, LEFT)


@_rule("Crotch")
def _crotch(b: HM08Body) -> np.ndarray:
    mid = b.on_body & (b.vertices[:, 0] == 0)
    return b.extreme(mid, -UP)


# arms


def _arm_frame(b: HM08Body) -> dict[str, np.ndarray]:
    shoulder, elbow, wrist = b.j("l-shoulder"), b.j("l-elbow"), b.j("l-hand")
    upper = unit(elbow - shoulder)
    fore = unit(wrist - elbow)
    # Elbow flexion axis, signed to point laterally: the arms are abducted in the HM08 rest pose,
    # so lateral to the upper arm is up-and-out.
    axis = unit(np.cross(upper, fore))
    if np.dot(axis, LEFT + UP) < 0:
        axis = -axis
    radial = perp(b.j("l-finger-1-1") - wrist, fore)  # towards the thumb
    return {"upper": upper, "fore": fore, "elbow_axis": axis, "radial": radial}


@_rule("Lt. Acromion")
def _acromion(b: HM08Body) -> np.ndarray:
    # The top of the shoulder, slightly lateral of straight above the shoulder joint.
    return b.ray(b.j("l-shoulder"), UP + 0.3 * LEFT)


def _axilla_band(b: HM08Body) -> np.ndarray:
    """Skin of the arm-torso crease below the shoulder (upper-arm weight in transition)."""
    w = b.weight("upperarm_l")
    shoulder = b.j("l-shoulder")
    return (w > 0.25) & (w < 0.75) & (b.vertices[:, 1] < shoulder[1] - 0.04) & (b.vertices[:, 0] > 0)


@_rule("Lt. Axilla, Ant.")
def _axilla_ant(b: HM08Body) -> np.ndarray:
    return b.extreme(_axilla_band(b), ANTERIOR)


@_rule("Lt. Axilla, Post.")
def _axilla_post(b: HM08Body) -> np.ndarray:
    return b.extreme(_axilla_band(b), -ANTERIOR)


@_rule("Lt. Olecranon")
def _olecranon(b: HM08Body) -> np.ndarray:
    # The elbow tip points away from the bend: along upper-arm direction minus forearm direction.
    f = _arm_frame(b)
    return b.extreme(b.near(b.j("l-elbow"), 0.05), unit(f["upper"] - f["fore"]))


def _epicondyle_band(b: HM08Body) -> np.ndarray:
    f = _arm_frame(b)
    return b.near(b.j("l-elbow"), 0.06) & b.band(b.j("l-elbow"), f["upper"], -0.015, 0.01)


@_rule("Lt. Humeral Lateral Epicn")
def _humeral_lateral(b: HM08Body) -> np.ndarray:
    return b.extreme(_epicondyle_band(b), _arm_frame(b)["elbow_axis"])


@_rule("Lt. Humeral Medial Epicn")
def _humeral_medial(b: HM08Body) -> np.ndarray:
    return b.extreme(_epicondyle_band(b), -_arm_frame(b)["elbow_axis"])


@_rule("Lt. Radiale")
def _radiale(b: HM08Body) -> np.ndarray:
    # Head of the radius: lateral elbow skin 1.5-3 cm down the forearm from the joint.
    f = _arm_frame(b)
    region = b.near(b.j("l-elbow"), 0.06) & b.band(b.j("l-elbow"), f["fore"], 0.015, 0.03)
    return b.extreme(region, f["elbow_axis"])


def _wrist_band(b: HM08Body) -> np.ndarray:
    f = _arm_frame(b)
    return b.near(b.j("l-hand"), 0.05) & b.band(b.j("l-hand"), f["fore"], -0.02, 0.0)


@_rule("Lt. Radial Styloid")
def _radial_styloid(b: HM08Body) -> np.ndarray:
    return b.extreme(_wrist_band(b), _arm_frame(b)["radial"])


@_rule("Lt. Ulnar Styloid")
def _ulnar_styloid(b: HM08Body) -> np.ndarray:
    return b.extreme(_wrist_band(b), -_arm_frame(b)["radial"])


@_rule("Lt. Metacarpal-Phal. II")
def _mcp2(b: HM08Body) -> np.ndarray:
    # Hand breadth is taken across the knuckles: index knuckle on the thumb side.
    return b.extreme(b.near(b.j("l-finger-2-1"), 0.015), _arm_frame(b)["radial"])


@_rule("Lt. Metacarpal-Phal. V")
def _mcp5(b: HM08Body) -> np.ndarray:
    return b.extreme(b.near(b.j("l-finger-5-1"), 0.015), -_arm_frame(b)["radial"])


@_rule("Lt. Dactylion")
def _dactylion(b: HM08Body) -> np.ndarray:
    tip = b.weight("middle_03_l") > 0.5
    return b.extreme(tip, unit(b.j("l-finger-3-4") - b.j("l-finger-3-3")))


# legs


def _leg_frame(b: HM08Body) -> dict[str, np.ndarray]:
    hip, knee, ankle = b.j("l-upper-leg"), b.j("l-knee"), b.j("l-ankle")
    thigh, shank = unit(knee - hip), unit(ankle - knee)
    return {"thigh": thigh, "shank": shank, "thigh_lateral": perp(LEFT, thigh),
            "shank_lateral": perp(LEFT, shank), "thigh_posterior": perp(-ANTERIOR, thigh)}


@_rule("Lt. Knee Crease")
def _knee_crease(b: HM08Body) -> np.ndarray:
    return b.ray(b.j("l-knee"), _leg_frame(b)["thigh_posterior"])


def _femoral_band(b: HM08Body) -> np.ndarray:
    # The epicondyles are the widest part of the femur, just above the knee joint line.
    knee = b.j("l-knee")
    return b.near(knee, 0.08) & b.band(knee, _leg_frame(b)["thigh"], -0.03, 0.0)


@_rule("Lt. Femoral Lateral Epicn")
def _femoral_lateral(b: HM08Body) -> np.ndarray:
    return b.extreme(_femoral_band(b), _leg_frame(b)["thigh_lateral"])


@_rule("Lt. Femoral Medial Epicn")
def _femoral_medial(b: HM08Body) -> np.ndarray:
    return b.extreme(_femoral_band(b), -_leg_frame(b)["thigh_lateral"])


def _ankle_band(b: HM08Body, lo: float, hi: float) -> np.ndarray:
    ankle = b.j("l-ankle")
    # Keep the ankle's own section: the instep lies in front at the same height.
    return (b.near(ankle, 0.06) & b.band(ankle, _leg_frame(b)["shank"], lo, hi)
            & (np.abs(b.vertices[:, 2] - ankle[2]) < 0.03))


@_rule("Lt. Lateral Malleolus")
def _lateral_malleolus(b: HM08Body) -> np.ndarray:
    # The fibula's malleolus reaches about 1 cm lower than the tibia's.
    return b.extreme(_ankle_band(b, -0.005, 0.015), _leg_frame(b)["shank_lateral"])


@_rule("Lt. Medial Malleolus")
def _medial_malleolus(b: HM08Body) -> np.ndarray:
    return b.extreme(_ankle_band(b, -0.015, 0.005), -_leg_frame(b)["shank_lateral"])


@_rule("Lt. Sphyrion")
def _sphyrion(b: HM08Body) -> np.ndarray:
    # The lower tip of the medial malleolus, where the inner ankle turns into the foot.
    return b.extreme(_ankle_band(b, 0.015, 0.03), -_leg_frame(b)["shank_lateral"])


@_rule("Lt. Metatarsal-Phal. I")
def _mtp1(b: HM08Body) -> np.ndarray:
    # Foot breadth is taken across the balls of the foot: big-toe joint on the medial side.
    return b.extreme(b.near(b.j("l-toe-1-1"), 0.025), -LEFT)


@_rule("Lt. Metatarsal-Phal. V")
def _mtp5(b: HM08Body) -> np.ndarray:
    return b.extreme(b.near(b.j("l-toe-5-1"), 0.025), LEFT)


@_rule("Lt. Calcaneous, Post.")
def _calcaneous(b: HM08Body) -> np.ndarray:
    ankle = b.j("l-ankle")
    heel = (b.weight("foot_l") > 0.5) & (b.vertices[:, 1] < ankle[1] - 0.02)
    return b.extreme(heel, -ANTERIOR)


def _foot_forward(b: HM08Body) -> np.ndarray:
    return perp(b.j("l-foot-2") - b.j("l-ankle"), UP)


@_rule("Lt. Digit II")
def _digit2(b: HM08Body) -> np.ndarray:
    # The second toe's skin: vertices whose nearest toe joint belongs to toe 2.
    toes = [name for name in b.joints if name.startswith("joint-l-toe-")]
    centres = np.array([b.joints[n] for n in toes])
    v = b.vertices
    near_toes = b.near(b.j("l-toe-3-1"), 0.1) & (v[:, 1] < b.j("l-ankle")[1])
    nearest = np.argmin(np.linalg.norm(v[:, None, :] - centres[None], axis=2), axis=1)
    is_toe2 = np.array([n.startswith("joint-l-toe-2-") for n in toes])[nearest]
    return b.extreme(near_toes & is_toe2 & (b.weight("ball_l") > 0.5), _foot_forward(b))


def hm08_landmarks(assets: BodySource) -> dict[str, np.ndarray]:
    """Midline and left-side landmark positions (3,) on the HM08 rest-pose body, metres."""
    body = HM08Body(assets)
    return {name: np.asarray(rule(body), dtype=np.float64) for name, rule in _RULES.items()}
