"""BVH motion files and their retargeting to the skeleton's pose vector q (paper §6: driving the
model from motion capture).

A BVH file's HIERARCHY lists joints with their offset from the parent (at the file's rest
pose every rotation is the identity) and their channels; each MOTION line holds one frame's
channel values (positions in the file's units, rotations in degrees, each joint's rotation
the product of its rotation channels in the order listed). Axes are assumed y up, the body
facing +z (MakeHuman's and the CMU database's convention).

Retargeting: BVH joints are matched to skeleton joints by :data:`NAME_TABLE` (MakeHuman
game_engine, CMU and scanfit's own names) plus a caller's mapping; a BVH joint that is neither
mapped nor listed as having no counterpart is an error. Every mapped skeleton joint j takes
the BVH joint's world rotation G_j, turned by the constant rotation A_j that carries the
skeleton's rest bone direction onto the file's (so a T-pose file drives the A-pose template
correctly). The pose DOFs of the chain of skeleton joints between j and its nearest mapped
ancestor are then solved so that their relative rotation matches G_parent^T G_j: in closed
form for a single quaternion joint, by Levenberg-Marquardt otherwise (the shoulder's three
Euler angles; the elbow's flexion with the forearm twist; the knee's flexion, whose BVH twist
and abduction cannot be followed and show in the retarget error). The carrying angles are
taken as zero (they belong to the identity, not to the motion). Root translation: the
position of the file joint driving the root (below a ground bone such as MakeHuman's 'Root',
if any) times ``scale`` (default: the skeleton's rest height over the file's),
minus the skeleton's rest root position.

Shapes: F frames, G file joints, Q pose DOFs. Metres and radians.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np
from scipy.spatial.transform import Rotation

from scanfit.body.correctives import chordal_angles
from scanfit.body.skeleton import Skeleton, local_rotation_jacobian, local_rotations, rest_joint_centres
from scanfit.errors import ScanfitError

# Skeleton joints a BVH joint can drive, and the skinning frame that ends each one's chain
# (the shoulder's and the forearm's twist frames carry the whole rotation at that joint).
TARGETS = {"root": "root", "waist": "waist", "back": "back", "neck": "neck", "head": "head",
           **{f"{base}_{s}": frame.format(s=s) for s in "lr" for base, frame in
              (("clavicle", "clavicle_{s}"), ("shoulder", "shoulder_twist100_{s}"),
               ("elbow", "forearm_twist100_{s}"), ("wrist", "wrist_{s}"), ("hip", "hip_{s}"),
               ("knee", "knee_{s}"), ("ankle", "ankle_{s}"))}}
# The target each target's rest bone points to (for the rest alignment A_j).
_BONE_CHILD = {"waist": "back", "back": "neck", "neck": "head",
               **{f"{a}_{s}": f"{b}_{s}" for s in "lr" for a, b in
                  (("clavicle", "shoulder"), ("shoulder", "elbow"), ("elbow", "wrist"), ("hip", "knee"),
                   ("knee", "ankle"))}}


def _sided(table: dict[str, str | None]) -> dict[str, str | None]:
    """Expand '{S}' (Left/Right), '{s}' (l/r), '{x}' (L/R) in names and '{t}' (l/r) in targets."""
    out = {}
    for name, target in table.items():
        if not any(k in name for k in ("{S}", "{s}", "{x}")):
            out[name] = target
            continue
        for big, small, side in (("Left", "l", "l"), ("Right", "r", "r")):
            key = name.replace("{S}", big).replace("{s}", small).replace("{x}", small.upper())
            out[key] = None if target is None else target.replace("{t}", side)
    return out


# BVH joint name -> skeleton target, or None: a joint the skeleton has no
# counterpart for, whose rotation is kept in its descendants' world rotations (spine or hip
# links between two mapped joints) or dropped (fingers, toes, end joints).
NAME_TABLE: dict[str, str | None] = _sided({
    # scanfit's own names
    **{name: name for name in ("root", "waist", "back", "neck", "head")},
    **{f"{base}_{{s}}": f"{base}_{{t}}" for base in
       ("clavicle", "shoulder", "elbow", "wrist", "hip", "knee", "ankle")},
    # MakeHuman game_engine
    "Root": None, "pelvis": "root", "spine_01": None, "spine_02": "waist", "spine_03": "back",
    "neck_01": "neck", "clavicle_{s}": "clavicle_{t}", "upperarm_{s}": "shoulder_{t}",
    "lowerarm_{s}": "elbow_{t}", "hand_{s}": "wrist_{t}", "thigh_{s}": "hip_{t}", "calf_{s}": "knee_{t}",
    "foot_{s}": "ankle_{t}", "ball_{s}": None,
    **{f"{finger}_0{k}_{{s}}": None for finger in ("thumb", "index", "middle", "ring", "pinky") for k in (1, 2, 3)},
    # CMU (cgspeed conversion)
    "Hips": "root", "LowerBack": None, "Spine": "waist", "Spine1": "back", "Neck": "neck", "Neck1": None,
    "{x}HipJoint": None, "{S}UpLeg": "hip_{t}", "{S}Leg": "knee_{t}", "{S}Foot": "ankle_{t}",
    "{S}ToeBase": None, "{S}Shoulder": "clavicle_{t}", "{S}Arm": "shoulder_{t}", "{S}ForeArm": "elbow_{t}",
    "{S}Hand": "wrist_{t}", "{S}FingerBase": None, "{S}HandIndex1": None, "{x}Thumb": None,
})
# Names are matched exactly first, then ignoring case (the first entry of a spelling wins, so
# scanfit's 'root' is the pelvis while MakeHuman's 'Root' is its ground bone).
_LOWER: dict[str, str | None] = {}
for _name, _target in NAME_TABLE.items():
    _LOWER.setdefault(_name.lower(), _target)


@dataclass(frozen=True, eq=False)
class Motion:
    """A parsed BVH file.

    names (G,), parents (G,) (-1 for the root), offsets (G, 3) in file units, channels (G,)
    tuples of channel names, first_channel (G,) column of each joint's first channel in
    ``values`` (F, total channels), frame_time seconds.
    """

    path: Path
    names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    first_channel: tuple[int, ...]
    values: np.ndarray
    frame_time: float

    @property
    def n_frames(self) -> int:
        return len(self.values)

    def rest_positions(self) -> np.ndarray:
        """(G, 3) joint positions at the file's rest pose, file units."""
        pos = np.zeros((len(self.names), 3))
        for g, p in enumerate(self.parents):
            pos[g] = self.offsets[g] + (pos[p] if p >= 0 else 0.0)
        return pos

    def local_rotations(self) -> np.ndarray:
        """(F, G, 3, 3) each joint's rotation relative to its parent, every frame: its rotation
        channels as intrinsic Euler angles in the order listed."""
        out = np.broadcast_to(np.eye(3), (self.n_frames, len(self.names), 3, 3)).copy()
        for g, chans in enumerate(self.channels):
            cols = [self.first_channel[g] + k for k, c in enumerate(chans) if c.lower().endswith("rotation")]
            if cols:
                order = "".join(chans[c - self.first_channel[g]][0].upper() for c in cols)
                out[:, g] = Rotation.from_euler(order, self.values[:, cols], degrees=True).as_matrix()
        return out

    def world_rotations(self) -> np.ndarray:
        """(F, G, 3, 3) world rotations (parents come first in the file)."""
        local = self.local_rotations()
        world = np.empty_like(local)
        for g, p in enumerate(self.parents):
            world[:, g] = world[:, p] @ local[:, g] if p >= 0 else local[:, g]
        return world

    def root_positions(self) -> np.ndarray:
        """(F, 3) the root joint's position every frame, file units (offset plus its position
        channels)."""
        pos = np.broadcast_to(self.offsets[0], (self.n_frames, 3)).copy()
        for k, chan in enumerate(self.channels[0]):
            if chan.lower().endswith("position"):
                pos[:, "xyz".index(chan[0].lower())] += self.values[:, self.first_channel[0] + k]
        return pos

    def world_positions(self, joint: int, world: np.ndarray | None = None) -> np.ndarray:
        """(F, 3) one joint's position every frame, file units (other joints' position
        channels are ignored, as is usual); world: :meth:`world_rotations` if already known."""
        world = self.world_rotations() if world is None else world
        chain = [joint]
        while self.parents[chain[-1]] >= 0:
            chain.append(self.parents[chain[-1]])
        pos = self.root_positions()
        for child in reversed(chain[:-1]):
            pos = pos + world[:, self.parents[child]] @ self.offsets[child]
        return pos


_CHANNELS = {"xposition", "yposition", "zposition", "xrotation", "yrotation", "zrotation"}


class _Tokens:
    """The whitespace-separated tokens of a BVH file, with their line numbers, read in order."""

    def __init__(self, path: Path, lines: list[str]):
        self.path = path
        self.items = [(n + 1, tok) for n, line in enumerate(lines) for tok in line.split()]
        self.pos = 0

    def fail(self, message: str, at: int | None = None) -> ScanfitError:
        """The error for ``message`` at token ``at`` (default the next one), naming file and line."""
        items = self.items
        line = items[min(self.pos if at is None else at, len(items) - 1)][0] if items else 0
        return ScanfitError(f"{self.path}: line {line}: {message}")

    def next_is(self, word: str) -> bool:
        """Whether the next token is ``word`` (upper case, compared case-insensitively)."""
        return self.pos < len(self.items) and self.items[self.pos][1].upper() == word

    def take(self, expected: str | None = None) -> str:
        if self.pos >= len(self.items):
            raise self.fail(f"unexpected end of file{f', expected {expected!r}' if expected else ''}")
        tok = self.items[self.pos][1]
        if expected is not None and tok.upper() != expected.upper():
            raise self.fail(f"expected {expected!r}, found {tok!r}")
        self.pos += 1
        return tok

    def number(self) -> float:
        tok = self.take()
        try:
            return float(tok)
        except ValueError:
            raise self.fail(f"expected a number, found {tok!r}", self.pos - 1) from None


@dataclass
class _Hierarchy:
    """The HIERARCHY section as read so far: per joint its name, parent, offset, channels and
    first channel column."""

    names: list[str] = field(default_factory=list)
    parents: list[int] = field(default_factory=list)
    offsets: list[list[float]] = field(default_factory=list)
    channels: list[tuple[str, ...]] = field(default_factory=list)
    first: list[int] = field(default_factory=list)
    n_channels: int = 0


def _read_channels(tokens: _Tokens, joint: str) -> tuple[str, ...]:
    """A joint's CHANNELS line, if it has one (an End-Site-like joint may have none)."""
    if not tokens.next_is("CHANNELS"):
        return ()
    tokens.take()
    count = tokens.number()
    if count != int(count) or count < 0:
        raise tokens.fail(f"bad channel count {count}")
    chans = tuple(tokens.take() for _ in range(int(count)))
    bad = [k for k, c in enumerate(chans) if c.lower() not in _CHANNELS]
    if bad:
        raise tokens.fail(f"unknown channel {chans[bad[0]]!r} of joint {joint!r}",
                          tokens.pos - len(chans) + bad[0])
    return chans


def _read_joint(tokens: _Tokens, h: _Hierarchy, parent: int) -> None:
    """One joint (its name already announced by ROOT or JOINT) and, recursively, its children."""
    h.names.append(tokens.take())
    index = len(h.names) - 1
    h.parents.append(parent)
    tokens.take("{")
    tokens.take("OFFSET")
    h.offsets.append([tokens.number(), tokens.number(), tokens.number()])
    chans = _read_channels(tokens, h.names[index])
    h.channels.append(chans)
    h.first.append(h.n_channels)
    h.n_channels += len(chans)
    while True:
        tok = tokens.take().upper()
        if tok == "JOINT":
            _read_joint(tokens, h, index)
        elif tok == "END":
            tokens.take("Site")
            tokens.take("{")
            tokens.take("OFFSET")
            tokens.number(), tokens.number(), tokens.number()
            tokens.take("}")
        elif tok == "}":
            return
        else:
            raise tokens.fail(f"expected JOINT, End Site or '}}' in joint {h.names[index]!r}, found {tok!r}",
                              tokens.pos - 1)


def _read_motion(tokens: _Tokens, n_channels: int) -> tuple[np.ndarray, float]:
    """The MOTION section: (frames, n_channels) channel values and the frame time, seconds."""
    path = tokens.path
    tokens.take("MOTION")
    tokens.take("Frames:")
    n_frames = tokens.number()
    tokens.take("Frame")
    tokens.take("Time:")
    frame_time = tokens.number()
    if n_frames != int(n_frames) or n_frames < 1:
        raise tokens.fail(f"bad frame count {n_frames}")
    values = tokens.items[tokens.pos:]
    if len(values) != int(n_frames) * n_channels:
        raise ScanfitError(f"{path}: MOTION has {len(values)} values, expected {int(n_frames)} frames x "
                           f"{n_channels} channels = {int(n_frames) * n_channels}")
    try:
        data = np.array([float(v) for _, v in values], dtype=np.float64).reshape(int(n_frames), n_channels)
    except ValueError:
        bad = next(n for n, v in values if not _is_number(v))
        raise ScanfitError(f"{path}: line {bad}: non-numeric motion value") from None
    return data, frame_time


def read_bvh(path: str | os.PathLike) -> Motion:
    """Parse a BVH file; :class:`ScanfitError` naming the file and line for anything malformed."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ScanfitError(f"{path}: cannot read BVH file: {exc}") from None
    tokens = _Tokens(path, lines)
    h = _Hierarchy()
    tokens.take("HIERARCHY")
    tokens.take("ROOT")
    _read_joint(tokens, h, -1)
    data, frame_time = _read_motion(tokens, h.n_channels)
    if len(set(h.names)) != len(h.names):
        raise ScanfitError(f"{path}: joint names repeat")
    return Motion(path, tuple(h.names), tuple(h.parents), np.asarray(h.offsets, dtype=np.float64),
                  tuple(h.channels), tuple(h.first), data, float(frame_time))


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


@dataclass(frozen=True)
class Retargeted:
    """q (F, Q) poses, one per frame; error (F,) rad the largest rotation a mapped joint misses
    by (joints the skeleton cannot follow, e.g. a knee's twist); scale: metres per file unit;
    frame_time seconds; mapping: file joint -> skeleton target (None: no counterpart)."""

    q: np.ndarray
    error: np.ndarray
    scale: float
    frame_time: float
    mapping: dict[str, str | None]


def joint_mapping(motion: Motion, extra: Mapping[str, str | None] | None = None,
                  ignore_unmapped: bool = False) -> dict[str, str | None]:
    """File joint -> skeleton target (a key of :data:`TARGETS`) or None, from ``extra`` (the
    caller's, first) and :data:`NAME_TABLE`. Raises :class:`ScanfitError` for a joint found in
    neither (unless ``ignore_unmapped``), an unknown target, or two joints on one target."""
    extra = {k: v for k, v in (extra or {}).items()}
    bad = [v for v in extra.values() if v is not None and v not in TARGETS]
    if bad:
        raise ScanfitError(f"bvh mapping: {bad[0]!r} is not a skeleton joint a motion can drive "
                           f"(one of {', '.join(TARGETS)})")
    unknown = [k for k in extra if k not in motion.names]
    if unknown:
        raise ScanfitError(f"{motion.path}: no joint {unknown[0]!r} to map (joints: {', '.join(motion.names)})")
    mapping = {}
    for name in motion.names:
        if name in extra:
            mapping[name] = extra[name]
        elif name in NAME_TABLE:
            mapping[name] = NAME_TABLE[name]
        elif name.lower() in _LOWER:
            mapping[name] = _LOWER[name.lower()]
        elif ignore_unmapped:
            mapping[name] = None
        else:
            raise ScanfitError(f"{motion.path}: BVH joint {name!r} has no joint in the skeleton; map it "
                               f"(--map {name}=JOINT, JOINT one of {', '.join(TARGETS)}) or drop it "
                               f"(--map {name}=-)")
    targets = [t for t in mapping.values() if t is not None]
    twice = sorted({t for t in targets if targets.count(t) > 1})
    if twice:
        raise ScanfitError(f"{motion.path}: several BVH joints drive skeleton joint {twice[0]!r}")
    if "root" not in targets:
        raise ScanfitError(f"{motion.path}: no BVH joint drives the skeleton's root")
    return mapping


def retarget(motion: Motion, skeleton: Skeleton, mapping: Mapping[str, str | None] | None = None,
             ignore_unmapped: bool = False, scale: float | None = None, iterations: int = 30) -> Retargeted:
    """Every frame of ``motion`` as a pose q of ``skeleton`` (see the module doc)."""
    names = joint_mapping(motion, mapping, ignore_unmapped)
    driven = {TARGETS[t]: motion.names.index(n) for n, t in names.items() if t is not None}
    frame_target = {TARGETS[t]: t for t in TARGETS}
    rest_file = motion.rest_positions()
    rest_ours = rest_joint_centres(skeleton)
    if scale is None:
        rows = list(driven.values())
        ours = [skeleton.index(j) for j in driven]
        extent = np.ptp(rest_file[rows, 1])
        scale = float(np.ptp(rest_ours[ours, 1]) / extent) if extent > 0 else 1.0
    world = motion.world_rotations()
    n_f = motion.n_frames
    q = np.zeros((n_f, skeleton.n_pose_dofs))
    # The skeleton's root follows the file joint driving it (below a ground bone, if any).
    q[:, :3] = scale * motion.world_positions(driven["root"], world) - skeleton.root_position
    solved_world = {}
    error = np.zeros(n_f)
    for j in range(skeleton.n_joints):
        name = skeleton.joint_names[j]
        if name not in driven:
            continue
        target = world[:, driven[name]] @ _rest_alignment(name, frame_target, driven, skeleton, rest_ours, rest_file)
        chain = [j]
        while skeleton.parents[chain[0]] >= 0 and skeleton.joint_names[skeleton.parents[chain[0]]] not in driven:
            chain.insert(0, skeleton.parents[chain[0]])
        parent = skeleton.parents[chain[0]]
        parent_world = _world_rotation(skeleton, q, parent, solved_world)
        relative = np.swapaxes(parent_world, -1, -2) @ target
        _solve_chain(skeleton, q, chain, relative, iterations)
        achieved = _chain_rotation(skeleton, q, chain)
        error = np.maximum(error, chordal_angles(achieved, relative))
        solved_world[j] = parent_world @ achieved
    return Retargeted(q, error, scale, motion.frame_time, names)


def _rest_alignment(frame: str, frame_target: dict, driven: dict, skeleton: Skeleton,
                    rest_ours: np.ndarray, rest_file: np.ndarray) -> np.ndarray:
    """A_j (3, 3): the smallest rotation turning the skeleton's rest bone at ``frame`` onto the
    file's rest bone (identity for a joint with no mapped bone child)."""
    child = _BONE_CHILD.get(frame_target[frame])
    child_frame = TARGETS.get(child) if child else None
    if child_frame not in driven:
        return np.eye(3)
    ours = rest_ours[skeleton.index(child_frame)] - rest_ours[skeleton.index(frame)]
    theirs = rest_file[driven[child_frame]] - rest_file[driven[frame]]
    return _smallest_rotation(ours, theirs)


def _smallest_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation by the smallest angle taking direction a (3,) onto direction b (3,)."""
    return Rotation.align_vectors(b[None], a[None])[0].as_matrix()


def _world_rotation(skeleton: Skeleton, q: np.ndarray, joint: int, solved: dict) -> np.ndarray:
    """(F, 3, 3) world rotation of ``joint`` from the poses solved so far (carrying angles 0)."""
    if joint < 0:
        return np.broadcast_to(np.eye(3), (len(q), 3, 3))
    if joint in solved:
        return solved[joint]
    return _world_rotation(skeleton, q, skeleton.parents[joint], solved) @ local_rotations(skeleton, q)[:, joint]


def _chain_rotation(skeleton: Skeleton, q: np.ndarray, chain: list[int]) -> np.ndarray:
    local = local_rotations(skeleton, q)
    out = local[:, chain[0]]
    for j in chain[1:]:
        out = out @ local[:, j]
    return out


def _chain_dofs(skeleton: Skeleton, chain: list[int]) -> np.ndarray:
    """Rotation pose DOFs of the joints on ``chain`` (the root's translation excluded)."""
    dofs = sorted({d for j in chain for f in skeleton.rotations[j] if not f.bone for d in f.dofs})
    return np.asarray(dofs, dtype=np.int64)


def _solve_chain(skeleton: Skeleton, q: np.ndarray, chain: list[int], relative: np.ndarray,
                 iterations: int) -> None:
    """Set the chain's pose DOFs in q (F, Q) in place so that the product of its local rotations
    best matches ``relative`` (F, 3, 3) in the Frobenius norm."""
    factors = skeleton.rotations[chain[0]]
    if len(chain) == 1 and len(factors) == 1 and factors[0].axis is None:
        dofs = list(factors[0].dofs)
        xyzw = Rotation.from_matrix(relative).as_quat()
        q[:, dofs] = np.roll(xyzw, 1, axis=1) * np.sign(xyzw[:, 3:] + (xyzw[:, 3:] == 0)) - [1.0, 0.0, 0.0, 0.0]
        return
    dofs = _chain_dofs(skeleton, chain)
    damping = np.full(len(q), 1e-3)

    def cost_of(qq):
        return ((_chain_rotation(skeleton, qq, chain) - relative) ** 2).sum(axis=(1, 2))

    cost = cost_of(q)
    for _ in range(iterations):
        rots, jacs = zip(*(local_rotation_jacobian(skeleton, q, j) for j in chain))
        # d(R_1 ... R_n)/dq = sum_k R_1 .. dR_k .. R_n.
        jac = np.zeros((len(q), len(dofs), 3, 3))
        for k in range(len(chain)):
            before = _product(rots[:k], len(q))
            after = _product(rots[k + 1:], len(q))
            jac += before[:, None] @ jacs[k][:, dofs] @ after[:, None]
        residual = (_product(rots, len(q)) - relative).reshape(len(q), 9)
        jmat = jac.reshape(len(q), len(dofs), 9)
        normal = jmat @ np.swapaxes(jmat, 1, 2)
        grad = np.einsum("fdk,fk->fd", jmat, residual)
        step = -np.linalg.solve(normal + damping[:, None, None] * np.eye(len(dofs)), grad[..., None])[..., 0]
        trial = q.copy()
        trial[:, dofs] += step
        new_cost = cost_of(trial)
        better = new_cost < cost
        q[better] = trial[better]
        cost = np.where(better, new_cost, cost)
        damping = np.where(better, damping / 3.0, damping * 4.0)
        if np.all(np.abs(step).max(axis=1) < 1e-12):
            break


def _product(rots, n: int) -> np.ndarray:
    """(n, 3, 3) product of a sequence of (n, 3, 3) rotations (the identity if empty)."""
    out = np.broadcast_to(np.eye(3), (n, 3, 3))
    for r in rots:
        out = out @ r
    return out
