"""Identity-dependent soft tissue of the sample world: how a body's fat and muscle respond to pose.

Each identity gets soft-tissue parameters from its MakeHuman macro values (:func:`soft_tissue`),
and each pose a set of smooth displacement fields on the HM08 vertices, added in rest space
before skinning (:mod:`scanfit.world.posing`): field k moves vertex i along its rest normal n_i
(averaged over its neighbourhood, so that creases are not pinched) by

    d_i = a_k(θ) · m_k(identity) · w_i · p(t_i) · g(r_i · u) · n_i

* w_i: the vertex's MakeHuman ``game_engine`` skinning weight to the field's bones (a smooth
  region of influence that ignores the rig posing the truth);
* t_i: the vertex's position along the segment between two joint-cube centres of the subject
  (0 at the first, 1 at the second); p a flat-topped bump centred at c of half-width h (1 within
  h / 2, a smoothstep down to 0 at h);
* r_i: the unit radial direction from that segment to the vertex, u the side the field acts
  on (the flexor side, the back of the thigh, ...), g(x) = ((1 + x) / 2)^e, a smooth fall-off
  around the limb (e ≥ 1, or e = 0: the whole girth; a power below 1 would put a cusp on the
  far side), or |x|^e with e = 2 for fields acting on both flanks;
* a_k in [0, 1]: an ease-out ramp of the field's driving angle θ (``posing.joint_angles``,
  θ ≥ 0), a = 1 − (1 − θ/θ_full)² up to θ_full and 1 beyond: continuous in pose, zero in the
  rest pose, growing from the first degrees of flexion (a muscle thickens as it shortens) and
  levelling off smoothly (C¹) at full flexion;
* m_k: the peak displacement in metres (signed: positive bulges out, negative flattens), a
  linear function of the identity's soft-tissue parameters; the spatial part is scaled to a
  peak of 1, so m_k is the field's largest displacement.

Left and right fields use the same formulas on mirrored joints, so mirrored poses give mirrored
deformations.

Soft-tissue parameters (:class:`SoftTissue`), from the macro values:

* BMI ≈ 22 · (0.5 + weight): MakeHuman's weight macro spans 50 % to 150 % of the average
  weight for a body's height (its ``minweight`` / ``maxweight`` targets);
* body fat % from BMI, age and sex by Deurenberg, Weststrate & Seidell 1991 (Br J Nutr 65:105):
  BF = 1.2 BMI + 0.23 age − 10.8 sex − 5.4; ``fat`` = (BF − 10) / 35, clipped to [0, 1];
* its distribution: android (abdominal) in men, gynoid (hips, buttocks, thighs) in women
  (Vague 1956; Karastergiou et al. 2012, Biol Sex Differ 3:13): abdominal share 0.55 + 0.45 sex,
  gluteofemoral share 1 − 0.45 sex; upper-arm share 1 − 0.35 sex (women's triceps skinfold is
  nearly twice men's at the same BMI: NHANES reference data, Fryar et al. 2016, median ~22 vs
  ~12 mm);
* ``breast``: (1 − sex) · (cup size macro + fat) / 2: breast volume grows with cup size and
  with body fat (MakeHuman's own breast targets blend cup size with weight);
* ``muscle``: the muscle macro, scaled by sex (men carry ~40 % more upper-body skeletal muscle;
  Janssen et al. 2000, J Appl Physiol 89:81): muscle · (0.8 + 0.4 sex);
* ``scale``: limb size with stature, 0.85 + 0.3 · height macro (a displacement grows with the
  limb's radius).

Some fields take their spatial part from a MakeHuman local target instead (``Field.target``:
its offsets scaled to a peak of 1, e.g. ``legs/l-upperleg-scale-horiz-incr`` for a seated
thigh spreading sideways), broad shape changes of the same tissue.

Magnitudes (peak, at full activation; "fat" etc. are the parameters above) and their sources.
Where a field and a target act on the same tissue their peaks add; the sums are the figures
the sources bound:

* elbow flexion: biceps/brachialis bulge, 2 + 18 muscle mm, plus the arm deepening
  front-to-back (``upperarm-scale-depth-incr``), 0.5 + 8 muscle mm, and the whole girth,
  0.5 + 6 muscle mm: ~3 mm on a thin arm to ~2.5 cm on a muscular one. ISAK anthropometry's
  flexed-and-tensed minus relaxed arm girth is ~1 cm in lean untrained adults and 3–4 cm in
  muscular men (Norton & Olds 1996, *Anthropometrica*); a girth change Δ concentrated on the
  front of the arm is a peak displacement of about Δ / 2. The triceps stretched flat over the
  flexed elbow, −(1 + 5 muscle + 6 fat) mm; the forearm flexors bunching below the elbow,
  1 + 10 muscle mm;
* knee flexion: tissue pressed together behind the knee, 1 + 10 muscle + 14 fat mm; the calf
  thickening as gastrocnemius shortens, 0.5 + 5 muscle + 3 fat mm all round and 0.5 + 6
  muscle + 4 fat mm front-to-back (``lowerleg-scale-depth-incr``);
* seated (hip flexion): the back of the thigh flattened on the seat, −(2 + 26 gluteofemoral
  fat) mm with the whole thigh flattened front-to-back (``upperleg-scale-depth-decr``,
  1 + 14 gluteofemoral fat mm), and spread to the flanks, 1 + 14 plus, widening it
  (``upperleg-scale-horiz-incr``), 1 + 16 gluteofemoral fat mm; the hips widened
  (``hip-scale-horiz-incr``, both hips) 1 + 16 gluteofemoral fat mm; the buttocks flattened,
  −(3 + 36 gluteofemoral fat) mm; the groin fold deepened, −(1 + 18 abdominal fat) mm.
  Soft-tissue displacement at the thigh of 1–3 cm (Peters et al. 2010, Gait Posture 31:1;
  Camomilla et al. 2017, J Biomech 62:1) and sub-dermal tissue under the ischial tuberosities
  compressed to about half its thickness when seated (Linder-Ganz et al. 2007, J Biomech
  40:1443), on 1–4 cm of gluteal and thigh fat;
* trunk flexion (hips plus spine: seated or bent): the belly pushed forward, 1 + 26 abdominal
  fat mm along the normals plus the MakeHuman belly (``stomach-pregnant-incr``) 1 + 14
  abdominal fat mm, so up to ~3.5 cm in the heaviest subjects and 1–3 cm in high-BMI ones
  (seated waist girth exceeds standing girth by several centimetres in overweight adults: a
  design value checked against that, not one study's figure); the waist to the flanks,
  1 + 24 abdominal fat mm; the lower back stretched flat, −(1 + 14 abdominal fat) mm;
* bending sideways: the flank on the concave side bulging, 1 + 20 abdominal fat mm (design
  value, as the waist); neck flexion: the submental fat pushed out, 0.5 + 14 fat mm (design);
* raised arms: the fat of the back of the upper arm falling away from the humerus once the arm
  is above the shoulder, 1 + 22 arm fat mm, plus the upper arm's fat (``upperarm-fat-incr``)
  0.5 + 10 arm fat mm (up to about half the 10–40 mm triceps skinfolds of NHANES adults,
  Fryar et al. 2016; a design value, no study measures the sag itself); deltoid bunching over
  the shoulder, 2 + 12 muscle mm, latissimus, 1 + 10 muscle mm per side and, both arms, the
  MakeHuman ``torso-muscle-dorsi-incr`` 1 + 10 muscle mm (as the biceps, a contracting
  muscle's girth); the chest stretched and flattened below the clavicle, −(1 + 8 fat + 6
  muscle) mm; the tissue over the shoulder blade bunching as the scapula rotates upwards
  (teres major and latissimus with their fat), 1 + 8 muscle + 10 fat mm (design value); both
  breasts lifted as the pectoral fascia and the skin of the chest are pulled up
  (``breast-trans-up``, both arms), 1 + 30 breast mm: the breast's contour changes with the
  arms overhead (the clinical breast examination inspects it in that position for this
  reason), and posture-induced changes of breast shape grow with BMI and cup size (3-D
  tilt-table surface imaging, PMC4380553); the peak, up to ~3 cm on the largest breasts, is a
  design value below the breast's own vertical extent.
* deep elbow flexion, the elbow's counterpart of the tissue behind the knee: the soft tissue of
  arm and forearm meeting at the crease (flexion's soft-tissue end-feel) squeezed out to the
  elbow's flanks, 0.5 + 6 muscle + 14 arm fat mm (design value: up to the 10–20 mm fat layer
  of a 20–40 mm triceps skinfold, Fryar et al. 2016).
* the head turned to one side (``neck_twist``): the sternocleidomastoid of the other side
  contracting (it turns the head obliquely to the opposite side; StatPearls, *Anatomy, Head and
  Neck, Sternocleidomastoid Muscle*, NBK532881) and standing out on the side of the neck,
  0.5 + 6 muscle mm (design value: a contracting muscle's girth, as the biceps, on a muscle
  of about a centimetre's thickness; men's is larger, which ``muscle`` carries);
* raised arms: the upper trapezius bunching on the slope from the neck to the shoulder as it
  rotates the scapula upwards (its activity rises with elevation above the shoulder; Ekstrom,
  Donatelli & Soderberg 2003, J Orthop Sports Phys Ther 33:247), 1 + 8 muscle mm (design
  value, as the latissimus);
* the arm brought forward (``arm_forward``, flexion at the shoulder): the pectoralis major's
  clavicular head contracting on the front of the chest, 1 + 10 muscle mm (design value, as the
  latissimus), and both breasts pressed towards the midline as the pectorals and the upper
  arms close on them (``breast-dist-decr``, both arms), 1 + 20 breast mm (design value, two
  thirds of the lift);
* the trunk turned on the pelvis (``spine_twist``): the skin and fat of the waist folding on
  the side it turns towards, 1 + 16 abdominal fat mm (design value, below the flank's for a
  sideways bend);
* the trunk leaning forward (``spine_flex``): the breasts falling away from the chest wall as
  gravity's pull turns from along the chest to across it (``breast-point-incr``), 1 + 30
  breast mm at a horizontal trunk, the ramp's first part close to the sine of the lean (design
  value: posture-induced changes of breast shape grow with BMI and cup size, PMC4380553).
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from scanfit.io.assets import MakeHumanAssets
from scanfit.io.population import MacroIdentity, cached_target
from scanfit.world.tissue_shape import bump, quad_triangles, ramp, smoothed_normals, smoothstep

BODY_VERTICES = 13380  # HM08 `body` group: vertices 0..13379; the helpers get no soft tissue
MM = 1e-3


@dataclass(frozen=True)
class SoftTissue:
    """Soft-tissue parameters of one identity (module doc), derived from its macro values.

    bmi kg/m²; body_fat percent; fat, abdominal_fat, gluteofemoral_fat, arm_fat, breast, muscle in
    [0, ~1.2];
    scale: limb-size factor (~0.85–1.15).
    """

    bmi: float
    body_fat: float
    fat: float
    abdominal_fat: float
    gluteofemoral_fat: float
    arm_fat: float
    breast: float
    muscle: float
    scale: float


def soft_tissue(identity: MacroIdentity) -> SoftTissue:
    """The identity's :class:`SoftTissue` (module doc: the formulas and their sources)."""
    sex = float(np.clip(identity.gender, 0.0, 1.0))
    bmi = 22.0 * (0.5 + identity.weight)
    body_fat = float(np.clip(1.2 * bmi + 0.23 * identity.age_years - 10.8 * sex - 5.4, 3.0, 60.0))
    fat = float(np.clip((body_fat - 10.0) / 35.0, 0.0, 1.0))
    return SoftTissue(bmi=bmi, body_fat=body_fat, fat=fat, abdominal_fat=fat * (0.55 + 0.45 * sex),
                      gluteofemoral_fat=fat * (1.0 - 0.45 * sex), arm_fat=fat * (1.0 - 0.35 * sex),
                      breast=(1.0 - sex) * 0.5 * (float(identity.cupsize) + fat),
                      muscle=float(identity.muscle * (0.8 + 0.4 * sex)),
                      scale=0.85 + 0.3 * float(identity.height))


@dataclass(frozen=True)
class Field:
    """One displacement field's geometry and drive (module doc).

    bones: game_engine bones whose weights are its region; segment: two joint-cube names;
    centre, half_width: the bump along the segment; side: 'flexor' (towards the other bone of
    the joint: from the joint cube ``toward[0]`` to ``toward[1]``) or 'extensor' (away from it),
    'front', 'back', 'up', 'lateral' (both flanks, |x|: e = 2 keeps it smooth where x = 0),
    'around' (the whole girth); exponent e of g;
    angle: the driving angle's key in ``joint_angles`` (or 'trunk'); full: radians of full
    activation; magnitude: peak in metres as a function of :class:`SoftTissue`; target: a
    MakeHuman local target whose offsets, scaled to a peak of 1, are the spatial part instead
    (bones, segment, bump and side then unused); spread: the :class:`SoftTissue` attribute
    that widens the field's bump (:func:`spread`).
    """

    name: str
    bones: tuple[str, ...]
    segment: tuple[str, str]
    centre: float
    half_width: float
    side: str
    exponent: float
    angle: str
    full: float
    magnitude: Callable[[SoftTissue], float]
    toward: tuple[str, str] = ("", "")
    target: str = ""
    spread: str = ""


def _side_fields(s: str) -> list[Field]:
    """The fields of body side s ('l' or 'r'); joint cubes and bones of that side."""
    j = {k: f"joint-{s}-{k}" for k in ("shoulder", "elbow", "hand", "upper-leg", "knee", "ankle", "clavicle")}
    o = "r" if s == "l" else "l"
    r = np.radians
    return [
        Field(f"biceps_{s}", (f"upperarm_{s}",), (j["shoulder"], j["elbow"]), 0.6, 0.7, "flexor", 1.0,
              f"elbow_{s}", r(95), lambda t: (2 + 18 * t.muscle) * MM * t.scale, (j["elbow"], j["hand"])),
        Field(f"triceps_{s}", (f"upperarm_{s}",), (j["shoulder"], j["elbow"]), 0.55, 0.7, "extensor", 1.0,
              f"elbow_{s}", r(95), lambda t: -(1 + 5 * t.muscle + 6 * t.fat) * MM * t.scale,
              (j["elbow"], j["hand"])),
        Field(f"forearm_{s}", (f"lowerarm_{s}",), (j["elbow"], j["hand"]), 0.3, 0.6, "flexor", 1.0,
              f"elbow_{s}", r(95), lambda t: (1 + 10 * t.muscle) * MM * t.scale, (j["elbow"], j["shoulder"])),
        Field(f"elbow_fold_{s}", (f"upperarm_{s}", f"lowerarm_{s}"), (j["shoulder"], j["elbow"]), 1.0, 0.4, "lateral",
              2.0, f"elbow_{s}", r(95), lambda t: (0.5 + 6 * t.muscle + 14 * t.arm_fat) * MM * t.scale,
              spread="arm_fat"),
        Field(f"knee_back_{s}", (f"thigh_{s}", f"calf_{s}"), (j["upper-leg"], j["knee"]), 1.0, 0.45, "back", 1.0,
              f"knee_{s}", r(120), lambda t: (1 + 10 * t.muscle + 14 * t.fat) * MM * t.scale, spread="fat"),
        Field(f"thigh_seat_{s}", (f"thigh_{s}",), (j["upper-leg"], j["knee"]), 0.45, 0.75, "back", 1.0,
              f"hip_{s}", r(90), lambda t: -(2 + 26 * t.gluteofemoral_fat) * MM * t.scale, spread="gluteofemoral_fat"),
        Field(f"thigh_spread_{s}", (f"thigh_{s}",), (j["upper-leg"], j["knee"]), 0.4, 0.75, "lateral", 2.0,
              f"hip_{s}", r(90), lambda t: (1 + 14 * t.gluteofemoral_fat) * MM * t.scale, spread="gluteofemoral_fat"),
        Field(f"buttock_{s}", ("pelvis", f"thigh_{s}"), (j["upper-leg"], j["knee"]), -0.05, 0.5, "back", 1.0,
              f"hip_{s}", r(90), lambda t: -(3 + 36 * t.gluteofemoral_fat) * MM * t.scale, spread="gluteofemoral_fat"),
        Field(f"upperarm_girth_{s}", (f"upperarm_{s}",), (j["shoulder"], j["elbow"]), 0.5, 0.8, "around", 0.0,
              f"elbow_{s}", r(95), lambda t: (0.5 + 6 * t.muscle) * MM * t.scale),
        Field(f"calf_girth_{s}", (f"calf_{s}",), (j["knee"], j["ankle"]), 0.3, 0.6, "around", 0.0,
              f"knee_{s}", r(120), lambda t: (0.5 + 5 * t.muscle + 3 * t.fat) * MM * t.scale),
        Field(f"deltoid_{s}", (f"upperarm_{s}", f"clavicle_{s}"), (j["shoulder"], j["elbow"]), 0.1, 0.55, "up",
              0.5, f"arm_raise_{s}", r(110), lambda t: (2 + 12 * t.muscle) * MM * t.scale),
        Field(f"triceps_sag_{s}", (f"upperarm_{s}",), (j["shoulder"], j["elbow"]), 0.5, 0.7, "extensor", 1.0,
              f"arm_raise_{s}", r(110), lambda t: (1 + 22 * t.arm_fat) * MM * t.scale, (j["elbow"], j["hand"]), spread="arm_fat"),
        Field(f"groin_{s}", ("pelvis", f"thigh_{s}"), (j["upper-leg"], j["knee"]), 0.0, 0.35, "front", 1.0,
              f"hip_{s}", r(90), lambda t: -(1 + 18 * t.abdominal_fat) * MM * t.scale, spread="abdominal_fat"),
        Field(f"flank_{s}", ("spine_01", "spine_02", "pelvis"), ("joint-pelvis", "joint-spine-1"), 0.4, 0.5,
              "side", 2.0, f"spine_bend_{s}", r(15), lambda t: (1 + 20 * t.abdominal_fat) * MM * t.scale, spread="abdominal_fat"),
        Field(f"latissimus_{s}", ("spine_03", f"clavicle_{s}", f"upperarm_{s}"), (j["shoulder"], j["elbow"]), -0.1,
              0.45, "back", 1.0, f"arm_raise_{s}", r(110), lambda t: (1 + 10 * t.muscle) * MM * t.scale),
        Field(f"scapula_{s}", ("spine_03", f"clavicle_{s}"), (j["clavicle"], j["shoulder"]), 0.3, 0.8, "back", 1.0,
              f"arm_raise_{s}", r(110), lambda t: (1 + 8 * t.muscle + 10 * t.fat) * MM * t.scale, spread="fat"),
        # MakeHuman local targets (module doc): broad shape changes of the same tissue.
        Field(f"thigh_widen_{s}", (), ("", ""), 0, 1, "", 0, f"hip_{s}", r(90),
              lambda t: (1 + 16 * t.gluteofemoral_fat) * MM * t.scale, target=f"legs/{s}-upperleg-scale-horiz-incr"),
        Field(f"thigh_flatten_{s}", (), ("", ""), 0, 1, "", 0, f"hip_{s}", r(90),
              lambda t: (1 + 14 * t.gluteofemoral_fat) * MM * t.scale, target=f"legs/{s}-upperleg-scale-depth-decr"),
        Field(f"upperarm_depth_{s}", (), ("", ""), 0, 1, "", 0, f"elbow_{s}", r(95),
              lambda t: (0.5 + 8 * t.muscle) * MM * t.scale, target=f"arms/{s}-upperarm-scale-depth-incr"),
        Field(f"upperarm_fat_{s}", (), ("", ""), 0, 1, "", 0, f"arm_raise_{s}", r(110),
              lambda t: (0.5 + 10 * t.arm_fat) * MM * t.scale, target=f"arms/{s}-upperarm-fat-incr"),
        Field(f"calf_depth_{s}", (), ("", ""), 0, 1, "", 0, f"knee_{s}", r(120),
              lambda t: (0.5 + 6 * t.muscle + 4 * t.fat) * MM * t.scale, target=f"legs/{s}-lowerleg-scale-depth-incr"),
        Field(f"chest_{s}", ("spine_03", f"clavicle_{s}"), (j["clavicle"], j["shoulder"]), 0.7, 0.8, "front",
              1.0, f"arm_raise_{s}", r(110), lambda t: -(1 + 8 * t.fat + 6 * t.muscle) * MM * t.scale),
        Field(f"sternocleidomastoid_{s}", ("neck_01",), ("joint-neck", "joint-head"), 0.3, 0.8, "side", 2.0,
              f"neck_twist_{o}", r(70), lambda t: (0.5 + 6 * t.muscle) * MM * t.scale),
        Field(f"trapezius_{s}", ("neck_01", "spine_03", f"clavicle_{s}"), ("joint-neck", j["shoulder"]), 0.45, 0.6,
              "up", 1.0, f"arm_raise_{s}", r(110), lambda t: (1 + 8 * t.muscle) * MM * t.scale),
        Field(f"oblique_{s}", ("spine_01", "spine_02", "pelvis"), ("joint-pelvis", "joint-spine-1"), 0.5, 0.5,
              "side", 2.0, f"spine_twist_{s}", r(30), lambda t: (1 + 16 * t.abdominal_fat) * MM * t.scale,
              spread="abdominal_fat"),
        Field(f"pectoral_{s}", ("spine_03", f"clavicle_{s}"), (j["clavicle"], j["shoulder"]), 0.4, 0.55, "front",
              2.0, f"arm_forward_{s}", r(90), lambda t: (1 + 10 * t.muscle) * MM * t.scale),
    ]


FIELDS: tuple[Field, ...] = tuple(_side_fields("l") + _side_fields("r") + [
    Field("belly", ("pelvis", "spine_01", "spine_02"), ("joint-pelvis", "joint-spine-1"), 0.3, 0.6, "front", 1.0,
          "trunk", np.radians(95), lambda t: (1 + 26 * t.abdominal_fat) * MM * t.scale, spread="abdominal_fat"),
    Field("lower_back", ("pelvis", "spine_01", "spine_02"), ("joint-pelvis", "joint-spine-1"), 0.4, 0.6, "back",
          1.0, "trunk", np.radians(95), lambda t: -(1 + 14 * t.abdominal_fat) * MM * t.scale, spread="abdominal_fat"),
    Field("chin", ("neck_01", "head"), ("joint-neck", "joint-head"), -0.1, 0.6, "front", 1.0, "neck_flex",
          np.radians(35), lambda t: (0.5 + 14 * t.fat) * MM * t.scale, spread="fat"),
    Field("belly_target", (), ("", ""), 0, 1, "", 0, "trunk", np.radians(95),
          lambda t: (1 + 14 * t.abdominal_fat) * MM * t.scale, target="stomach/stomach-pregnant-incr"),
    Field("hips_widen", (), ("", ""), 0, 1, "", 0, "mean:hip", np.radians(90),
          lambda t: (1 + 16 * t.gluteofemoral_fat) * MM * t.scale, target="hip/hip-scale-horiz-incr"),
    Field("breast_lift", (), ("", ""), 0, 1, "", 0, "mean:arm_raise", np.radians(110),
          lambda t: (1 + 30 * t.breast) * MM * t.scale, target="breast/breast-trans-up"),
    Field("breast_press", (), ("", ""), 0, 1, "", 0, "mean:arm_forward", np.radians(90),
          lambda t: (1 + 20 * t.breast) * MM * t.scale, target="breast/breast-dist-decr"),
    Field("breast_fall", (), ("", ""), 0, 1, "", 0, "spine_flex", np.radians(90),
          lambda t: (1 + 30 * t.breast) * MM * t.scale, target="breast/breast-point-incr"),
    Field("dorsi", (), ("", ""), 0, 1, "", 0, "mean:arm_raise", np.radians(110),
          lambda t: (1 + 10 * t.muscle) * MM * t.scale, target="torso/torso-muscle-dorsi-incr"),
    Field("waist", ("pelvis", "spine_01", "spine_02"), ("joint-pelvis", "joint-spine-1"), 0.35, 0.5, "lateral", 2.0,
          "trunk", np.radians(95), lambda t: (1 + 24 * t.abdominal_fat) * MM * t.scale, spread="abdominal_fat")])


_CENTRAL = {"pelvis", "spine_01", "spine_02", "spine_03", "neck_01", "head"}
_FIXED_SIDES = {"front": (0.0, 0.0, 1.0), "back": (0.0, 0.0, -1.0), "up": (0.0, 1.0, 0.0)}


def _side_direction(field: Field, axis: np.ndarray, cubes: dict[str, np.ndarray], sign_x: float) -> np.ndarray:
    """(3,) unit direction (perpendicular to the segment ``axis``) the field acts towards."""
    if field.side in ("flexor", "extensor"):
        # The concave side of the joint's rest bend: towards the joint's other bone.
        hinge, other = field.toward
        side = cubes[other] - cubes[hinge]
        side = side if field.side == "flexor" else -side
    elif field.side == "around":
        return np.zeros(3)
    elif field.side in ("lateral", "side"):
        side = np.array([sign_x, 0.0, 0.0])
    else:
        side = np.asarray(_FIXED_SIDES[field.side])
    side = side - axis * (side @ axis)
    return side / np.linalg.norm(side)


@dataclass(frozen=True)
class TissueFields:
    """The spatial parts of :data:`FIELDS` on one subject's rest mesh: names (K,), bases (K, N, 3)
    unit-peak displacements (N = 19158 HM08 vertices, zero off the body)."""

    names: tuple[str, ...]
    bases: np.ndarray


def tissue_fields(assets: MakeHumanAssets, rest_vertices: np.ndarray, tissue: SoftTissue | None = None
                  ) -> TissueFields:
    """Spatial parts of every field on a subject's (19158, 3) rest vertices, metres (module doc),
    shaped by the subject's ``tissue`` (:func:`spread`; None: an average build's shape)."""
    body = rest_vertices[:BODY_VERTICES]
    normals = smoothed_normals(body, quad_triangles(assets))
    cubes = assets.joint_cube_centres(rest_vertices)
    skin = assets.skinning_weights("game_engine")
    bases = np.zeros((len(FIELDS), len(rest_vertices), 3))
    for k, field in enumerate(FIELDS):
        if field.target:
            target = cached_target(assets, field.target)
            np.add.at(bases[k], target.indices, target.offsets)
            bases[k, BODY_VERTICES:] = 0.0
            bases[k] /= np.linalg.norm(bases[k], axis=1).max()
            continue
        region = np.zeros(len(rest_vertices))
        for bone in field.bones:
            idx, w = skin[bone]
            np.add.at(region, idx, w)
        region = region[:BODY_VERTICES]
        sign_x = -1.0 if field.name.endswith("_r") else 1.0
        if field.name.endswith(("_l", "_r")) and set(field.bones) & _CENTRAL:
            # A central bone is shared by both sides: keep this side's half, blended across 5 cm.
            region = region * smoothstep(0.5 + sign_x * body[:, 0] / 0.05)
        start, end = cubes[field.segment[0]], cubes[field.segment[1]]
        axis = (end - start) / np.linalg.norm(end - start)
        rel = body - start
        t = rel @ axis / np.linalg.norm(end - start)
        radial = rel - np.outer(rel @ axis, axis)
        radial /= np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-9)
        facing = radial @ _side_direction(field, axis, cubes, sign_x)
        # Both flanks for 'lateral'; otherwise a smooth fall-off around the limb, zero only
        # on the far side: ((1 + cos) / 2)^e.
        facing = np.abs(facing) if field.side == "lateral" else np.clip(0.5 * (1.0 + facing), 0.0, 1.0)
        centre, half_width = spread(field, tissue)
        spatial = region * bump(t, centre, half_width) * facing**field.exponent
        peak = spatial.max()
        if peak > 0:
            bases[k, :BODY_VERTICES] = (spatial / peak)[:, None] * normals
    return TissueFields(tuple(f.name for f in FIELDS), bases)


def spread(field: Field, tissue: SoftTissue | None) -> tuple[float, float]:
    """The bump's centre and half-width along the segment for this build: a field of fat spreads
    further on more fat, half-width × (0.75 + 0.5 f) for f its ``spread`` parameter (0.5 for
    an average build), and the belly hangs lower (centre − 0.15 (f − 0.5))."""
    if tissue is None or not field.spread:
        return field.centre, field.half_width
    f = float(getattr(tissue, field.spread))
    centre = field.centre - (0.15 * (f - 0.5) if field.name == "belly" else 0.0)
    return centre, field.half_width * (0.75 + 0.5 * f)


def trunk_flexion(angles: dict[str, float]) -> float:
    """Radians the trunk folds onto the thighs: mean hip flexion plus spine flexion (≥ 0)."""
    return max(0.0, 0.5 * (angles["hip_l"] + angles["hip_r"]) + angles.get("spine_flex", 0.0))


def _angle(angles: dict[str, float], key: str) -> float:
    """A field's driving angle: ``trunk`` (:func:`trunk_flexion`), ``mean:<joint>`` (the mean of
    both sides, for a target spanning both), or a key of ``joint_angles``."""
    if key == "trunk":
        return trunk_flexion(angles)
    if key.startswith("mean:"):
        return 0.5 * (angles[f"{key[5:]}_l"] + angles[f"{key[5:]}_r"])
    return angles[key]


def field_weights(tissue: SoftTissue, angles: dict[str, float]) -> dict[str, float]:
    """Field name -> a_k(θ) · m_k (metres, signed) for a subject in a pose (``joint_angles``)."""
    out = {}
    for field in FIELDS:
        theta = _angle(angles, field.angle)
        out[field.name] = float(ramp(theta / field.full)) * float(field.magnitude(tissue))
    return out


def soft_tissue_offsets(fields: TissueFields, tissue: SoftTissue, angles: dict[str, float]
                        ) -> tuple[np.ndarray, dict[str, float]]:
    """Rest-space offsets (19158, 3) metres of every field, and each field's weight (metres)."""
    weights = field_weights(tissue, angles)
    coefficients = np.array([weights[n] for n in fields.names])
    return np.einsum("k,kna->na", coefficients, fields.bases), weights
