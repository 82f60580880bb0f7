"""MakeHuman bodies from macro parameters: sampling a population, blending its macro targets.

The sample world's subjects are drawn by :func:`sample_identity`; the bodies the eq. 9
joint-centre regressor is trained on (:func:`training_bodies`) are drawn apart from any world,
by :func:`sample_training_identity` (uniform over the macro ranges, a wider distribution than
the world's) from their own seed stream (:data:`TRAINING_STREAM`), so that the IK prior never
sees the world's body distribution or its draws. A body is a point in MakeHuman's macro space (gender, age, muscle, weight, height,
proportions, race mix, cup size, firmness; each in [0, 1]). Its rest mesh is the HM08 base
mesh plus a weighted sum of macro targets, blended the way MakeHuman blends them and as
``targets/macrodetails/macro.json`` describes:

* each macro variable has "parts", consecutive value intervals with a ``low`` and a ``high``
  target name; inside a part the two names get weights that fall / rise linearly with the
  value (so along the whole range every name has a hat-shaped weight). An empty name is
  MakeHuman's unnamed "average", which has no target of its own;
* a combination (e.g. ``genderagemuscleweight``) names target files by joining one name per
  variable; a file's weight is the product of its names' weights;
* race (african / asian / caucasian) is a mix of three weights summing to one, combined with
  gender and age.

Target files that MakeHuman does not ship (e.g. baby proportions) are skipped, as in MakeHuman.
"""
from __future__ import annotations

import itertools
import warnings
from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np

from scanfit.body.template import Template
from scanfit.io.assets import MakeHumanAssets, Target

RACES = ("african", "asian", "caucasian")
MACRO_VARIABLES = ("gender", "age", "muscle", "weight", "height", "proportions", "cupsize", "firmness")
# MakeHuman's age scale: 0 -> 1 year, 0.1875 -> 11, 0.5 -> 25, 1 -> 90 years.
_AGE_YEARS = ((0.0, 1.0), (0.1875, 11.0), (0.5, 25.0), (1.0, 90.0))

# combination name -> (folder of its files, variables in file-name order)
_COMBINATIONS = {
    "genderagemuscleweight": ("macrodetails/universal-", ("gender", "age", "muscle", "weight")),
    "genderagemuscleweightheight": ("macrodetails/height/", ("gender", "age", "muscle", "weight", "height")),
    "genderagemuscleweightproportions": ("macrodetails/proportions/",
                                         ("gender", "age", "muscle", "weight", "proportions")),
    "genderagemuscleweightcupsizefirmness": ("breast/",
                                             ("gender", "age", "muscle", "weight", "cupsize", "firmness")),
}


@dataclass(frozen=True)
class MacroIdentity:
    """MakeHuman macro parameters of one body, each in [0, 1]; ``race`` sums to 1."""

    gender: float  # 0 female, 1 male
    age: float  # MakeHuman scale, 0.5 = 25 years
    muscle: float
    weight: float
    height: float
    proportions: float
    cupsize: float
    firmness: float
    race: tuple[float, float, float]

    def as_dict(self) -> dict[str, float]:
        """Flat name -> value (race as ``race_african`` ...)."""
        out = {k: float(v) for k, v in asdict(self).items() if k != "race"}
        out.update({f"race_{r}": float(w) for r, w in zip(RACES, self.race)})
        return out

    @property
    def age_years(self) -> float:
        knots = np.asarray(_AGE_YEARS)
        return float(np.interp(self.age, knots[:, 0], knots[:, 1]))


def age_value(years: float) -> float:
    """MakeHuman's age value in [0, 1] for an age in years."""
    knots = np.asarray(_AGE_YEARS)
    return float(np.interp(years, knots[:, 1], knots[:, 0]))


def sample_identity(rng: np.random.Generator) -> MacroIdentity:
    """Draw a plausible adult: 18-70 years, either gender, muscle and weight correlated.

    Muscle and weight are drawn from a correlated Gaussian (fitter people tend to be a bit
    heavier in MakeHuman's weight scale, which mixes fat and mass); both are kept away from the
    extremes, where MakeHuman's targets look caricatural.
    """
    gender = float(rng.random() < 0.5) * 0.9 + 0.05 + rng.normal(0, 0.03)
    years = float(np.clip(rng.gamma(4.0, 4.5) + 18.0, 18.0, 70.0))
    cov = np.array([[1.0, 0.3], [0.3, 1.0]]) * 0.17**2
    muscle, weight = np.clip(rng.multivariate_normal([0.5, 0.5], cov), 0.08, 0.92)
    height = float(np.clip(rng.normal(0.5, 0.17), 0.1, 0.9))
    proportions = float(np.clip(rng.normal(0.55, 0.15), 0.2, 0.95))
    cupsize = float(np.clip(rng.normal(0.5, 0.15), 0.15, 0.85))
    firmness = float(np.clip(rng.normal(0.5, 0.15), 0.15, 0.85))
    race = tuple(float(x) for x in rng.dirichlet([1.5, 1.5, 1.5]))
    return MacroIdentity(float(np.clip(gender, 0, 1)), age_value(years), float(muscle), float(weight),
                    height, proportions, cupsize, firmness, race)


def sample_training_identity(rng: np.random.Generator) -> MacroIdentity:
    """Draw a training body for the joint-centre regressor: every macro parameter uniform.

    Unlike :func:`sample_identity` (the world's adults), gender, muscle, weight, height,
    proportions, cup size and firmness are independent and uniform over [0.02, 0.98] of
    MakeHuman's ranges, age uniform over 18-80 years and the race mix uniform on the simplex
    (Dirichlet(1, 1, 1)): a wider, flat distribution covering any adult a project may scan.
    """
    lo, hi = 0.02, 0.98
    gender, muscle, weight, height, proportions, cupsize, firmness = rng.uniform(lo, hi, 7)
    years = float(rng.uniform(18.0, 80.0))
    race = tuple(float(x) for x in rng.dirichlet([1.0, 1.0, 1.0]))
    return MacroIdentity(float(gender), age_value(years), float(muscle), float(weight), float(height),
                         float(proportions), float(cupsize), float(firmness), race)


# Entropy tag of the training bodies' seed stream: SeedSequence([TRAINING_STREAM, seed]) never
# equals a world's stream (a world's subjects use children of SeedSequence(world_seed)).
TRAINING_STREAM = 0x1A2B_0009


def training_rng(seed: int) -> np.random.Generator:
    """The training bodies' generator for ``seed``: its own stream, apart from every world's."""
    return np.random.default_rng(np.random.SeedSequence([TRAINING_STREAM, seed]))


def _part_weights(parts: list[dict], value: float) -> dict[str, float]:
    """Name -> weight of one macro variable at ``value`` (names from macro.json's parts).

    Parts overlap or leave tiny gaps at their shared ends in macro.json (e.g. 0.49998 / 0.49999,
    or 0.49 / 0.51 around height's unnamed average); the breakpoint between two parts is taken
    as the midpoint of that seam, and the outer ends (-0.01, 1.01) as 0 and 1.
    """
    knots = [0.0]
    for left, right in zip(parts[:-1], parts[1:]):
        knots.append(0.5 * (left["highest"] + right["lowest"]))
    knots.append(1.0)
    value = float(np.clip(value, 0.0, 1.0))
    weights: dict[str, float] = {}
    for part, lo, hi in zip(parts, knots[:-1], knots[1:]):
        if lo <= value <= hi:
            t = (value - lo) / (hi - lo)
            for name, w in ((part["low"], 1.0 - t), (part["high"], t)):
                if w > 0:
                    weights[name] = weights.get(name, 0.0) + w
            break
    return weights


def macro_target_weights(identity: MacroIdentity, macro: dict, available: set[str]) -> dict[str, float]:
    """Target relpath (under ``targets/``, no suffix) -> blend weight for this identity.

    macro: the parsed macro.json; available: relpaths of the target files that exist.
    """
    values = asdict(identity)
    per_var = {v: _part_weights(macro["macrotargets"][v]["parts"], values[v]) for v in MACRO_VARIABLES}
    per_var["race"] = {r: w for r, w in zip(RACES, identity.race) if w > 0}
    out: dict[str, float] = {}

    def add(prefix: str, variables: tuple[str, ...]) -> None:
        for combo in itertools.product(*(per_var[v].items() for v in variables)):
            names = [name for name, _ in combo]
            if any(n == "" for n in names):
                continue  # the unnamed average has no target
            weight = float(np.prod([w for _, w in combo]))
            path = prefix + "-".join(names)
            if weight > 1e-6 and path in available:
                out[path] = out.get(path, 0.0) + weight

    add("macrodetails/", ("race", "gender", "age"))
    for name, (prefix, variables) in _COMBINATIONS.items():
        if name in macro["combinations"]:
            add(prefix, variables)
    return out


@lru_cache(maxsize=4)
def available_targets(assets: MakeHumanAssets) -> frozenset[str]:
    """Relpaths (under ``targets/``, no suffix) of every target file in the assets."""
    files = assets.list_files("targets/")
    return frozenset(f[len("targets/"):-len(".target.gz")] for f in files if f.endswith(".target.gz"))


def morph(assets: MakeHumanAssets, identity: MacroIdentity) -> np.ndarray:
    """(19158, 3) float64 rest vertices of this identity, metres, MakeHuman axes.

    Joint cubes and helpers move with the targets too, so joint-cube centres of the result are
    this subject's rest joint centres.
    """
    weights = macro_target_weights(identity, assets.macro_definition, set(available_targets(assets)))
    out = assets.vertices.copy()
    for path, w in sorted(weights.items()):
        target = cached_target(assets, path)
        np.add.at(out, target.indices, w * target.offsets)
    return out


@lru_cache(maxsize=512)
def cached_target(assets: MakeHumanAssets, relpath: str) -> Target:
    """:meth:`MakeHumanAssets.target`, memoised: a world build reuses the same few hundred."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # empty targets (the average itself) are legitimate
        return assets.target(relpath)


def training_bodies(assets: MakeHumanAssets, template: Template, joints: tuple[str, ...], n_bodies: int,
                    seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Landmarks (N, M, 3) and true joint-cube centres (N, C, 3) of sampled MakeHuman bodies.

    joints: (C,) joint-cube names. Identities come from :func:`sample_training_identity` on
    :func:`training_rng` of ``seed``, not from the world's generator; landmarks are the template markers on each morphed HM08 body. As in :func:`morph`,
    a body is the base mesh plus its weighted targets, but only on the HM08 vertices the
    markers and joint cubes use, and all bodies at once: one (N, T) x (T, K*3) product instead
    of N full-mesh morphs.
    """
    rng = training_rng(seed)
    m = template.markers
    corners = template.source_vertex[m.mesh_faces[m.face]]                 # (M, 3) HM08 vertices
    groups = [assets.vertex_groups[c] for c in joints]
    needed = np.unique(np.concatenate([corners.ravel()] + [np.asarray(g) for g in groups]))
    column = np.full(len(assets.vertices), -1)
    column[needed] = np.arange(len(needed))
    available = set(available_targets(assets))
    weights = [macro_target_weights(sample_training_identity(rng), assets.macro_definition, available)
               for _ in range(n_bodies)]
    paths = sorted(set().union(*weights))
    offsets = np.zeros((len(paths), len(needed), 3))
    for t, path in enumerate(paths):
        target = cached_target(assets, path)
        keep = column[target.indices] >= 0
        np.add.at(offsets[t], column[target.indices[keep]], target.offsets[keep])
    w = np.array([[body.get(path, 0.0) for path in paths] for body in weights])    # (N, T)
    bodies = assets.vertices[needed] + np.einsum("nt,tka->nka", w, offsets)        # (N, K, 3)
    landmarks = np.einsum("mk,nmka->nma", m.bary, bodies[:, column[corners]])
    centres = np.stack([bodies[:, column[g]].mean(axis=1) for g in groups], axis=1)
    return landmarks, centres
