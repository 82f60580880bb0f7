"""BVH reading and retargeting to the skeleton's q: a hand-written file, a motion written from
known skeleton poses (retargeting must give the same rotations back), a T-pose file, and
the errors for unknown joints and malformed files."""
from __future__ import annotations

import fit_synthetic as fs
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from scanfit.body.skeleton import Skeleton, forward_kinematics, local_rotations
from scanfit.errors import ScanfitError
from scanfit.io import bvh
from scanfit.learning import fit

# A hand-written file: a root with position channels, one arm, a leg and the head.
SMALL = """HIERARCHY
ROOT Hips
{
  OFFSET 0.0 0.0 0.0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine
  {
    OFFSET 0.0 10.0 0.0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT Head
    {
      OFFSET 0.0 50.0 0.0
      CHANNELS 3 Zrotation Xrotation Yrotation
      End Site
      {
        OFFSET 0.0 20.0 0.0
      }
    }
  }
  JOINT LeftUpLeg
  {
    OFFSET 10.0 -5.0 0.0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT LeftLeg
    {
      OFFSET 0.0 -40.0 0.0
      CHANNELS 3 Zrotation Xrotation Yrotation
      End Site
      {
        OFFSET 0.0 -40.0 0.0
      }
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.04
0 90 0  0 0 0  0 0 0  0 0 0  0 0 0  0 0 0
1 90 2  90 0 0  0 30 0  0 0 0  0 0 0  10 20 30
"""


@pytest.fixture(scope="module")
def skeleton() -> Skeleton:
    return fs.template_bundle().skeleton


def test_hand_written_file_parses(tmp_path):
    path = tmp_path / "small.bvh"
    path.write_text(SMALL)
    motion = bvh.read_bvh(path)
    assert motion.names == ("Hips", "Spine", "Head", "LeftUpLeg", "LeftLeg")
    assert motion.parents == (-1, 0, 1, 0, 3)
    assert motion.n_frames == 2 and motion.frame_time == 0.04
    np.testing.assert_allclose(motion.rest_positions()[4], [10.0, -45.0, 0.0])
    np.testing.assert_allclose(motion.root_positions()[1], [1.0, 90.0, 2.0])
    rot = motion.local_rotations()
    np.testing.assert_allclose(rot[1, 0], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)   # Z 90
    expected = Rotation.from_euler("ZXY", [10, 20, 30], degrees=True).as_matrix()
    np.testing.assert_allclose(rot[1, 4], expected, atol=1e-15)
    np.testing.assert_allclose(motion.world_rotations()[1, 2], rot[1, 0] @ rot[1, 1] @ rot[1, 2], atol=1e-15)


def test_unknown_joint_is_named_and_can_be_mapped_or_dropped(tmp_path, skeleton):
    path = tmp_path / "tail.bvh"
    path.write_text(SMALL.replace("JOINT Head", "JOINT Tail"))
    motion = bvh.read_bvh(path)
    with pytest.raises(ScanfitError, match=r"tail.bvh: BVH joint 'Tail' has no joint in the skeleton; map it"):
        bvh.retarget(motion, skeleton)
    assert bvh.joint_mapping(motion, {"Tail": "head"})["Tail"] == "head"
    assert bvh.joint_mapping(motion, {"Tail": None})["Tail"] is None
    with pytest.raises(ScanfitError, match="'tail_bone' is not a skeleton joint"):
        bvh.joint_mapping(motion, {"Tail": "tail_bone"})
    with pytest.raises(ScanfitError, match="several BVH joints drive skeleton joint 'waist'"):
        bvh.joint_mapping(motion, {"Tail": "waist"})


@pytest.mark.parametrize("text, message", [
    (SMALL.replace("Frames: 2", "Frames: 3"), "MOTION has 36 values, expected 3 frames x 18 channels"),
    (SMALL.replace("CHANNELS 3 Zrotation Xrotation Yrotation\n    JOINT Head", "CHANNELS 3 Zrotation Xrotation Wrotation\n    JOINT Head"),
     r"line 9: unknown channel 'Wrotation' of joint 'Spine'"),
    (SMALL.replace("OFFSET 0.0 50.0 0.0", "OFFSET 0.0 fifty 0.0"), r"line 12: expected a number, found 'fifty'"),
    (SMALL[:SMALL.index("JOINT Head")], "unexpected end of file"),
])
def test_malformed_files_give_one_line_errors(tmp_path, text, message):
    path = tmp_path / "bad.bvh"
    path.write_text(text)
    with pytest.raises(ScanfitError, match=message) as info:
        bvh.read_bvh(path)
    assert "\n" not in str(info.value) and str(path) in str(info.value)


# --- a motion written from known skeleton poses ------------------------------------------
_FILE_JOINTS = ("root", "waist", "back", "neck", "head", "clavicle_l", "shoulder_l", "elbow_l", "wrist_l",
                "clavicle_r", "shoulder_r", "elbow_r", "wrist_r", "hip_l", "knee_l", "ankle_l",
                "hip_r", "knee_r", "ankle_r")


def _write_motion(path, skeleton: Skeleton, q: np.ndarray, names=None, rest_turn=None) -> None:
    """A BVH file of poses q (F, Q) with a joint per motion target at the skeleton's rest
    centres (in centimetres), ZXY channels, root position channels. ``names``: file name of
    each target; ``rest_turn``: target -> rotation applied to the file's rest bone below it
    (the file's joint rotations are adjusted so that every posed bone is unchanged)."""
    names = names or {t: t for t in _FILE_JOINTS}
    rest_turn = rest_turn or {}
    frames = {t: skeleton.index(bvh.TARGETS[t]) for t in _FILE_JOINTS}
    world_frames = forward_kinematics(skeleton, q, skeleton.rest_bones())
    rest = forward_kinematics(skeleton, skeleton.zero_pose()[None], skeleton.rest_bones())[0, :, :3, 3]
    parent_of = {"root": None, "waist": "root", "back": "waist", "neck": "back", "head": "neck",
                 "hip_l": "root", "hip_r": "root",
                 **{f"{a}_{s}": f"{b}_{s}" if b != "back" else "back" for s in "lr" for a, b in
                    (("clavicle", "back"), ("shoulder", "clavicle"), ("elbow", "shoulder"), ("wrist", "elbow"),
                     ("knee", "hip"), ("ankle", "knee"))}}
    # File rest positions: the skeleton's, except bones below a turned joint, which turn with it.
    file_rest = {}
    for t in _FILE_JOINTS:
        p = parent_of[t]
        if p is None:
            file_rest[t] = rest[frames[t]]
            continue
        bone = rest[frames[t]] - rest[frames[p]]
        file_rest[t] = file_rest[p] + rest_turn.get(p, np.eye(3)) @ bone
    lines = []

    def emit(t, depth):
        pad = "  " * depth
        off = 100 * (file_rest[t] - (file_rest[parent_of[t]] if parent_of[t] else 0))
        lines.append(f"{pad}{'ROOT' if depth == 0 else 'JOINT'} {names[t]}\n{pad}{{")
        lines.append(f"{pad}  OFFSET {off[0]:.12f} {off[1]:.12f} {off[2]:.12f}")
        chans = "6 Xposition Yposition Zposition Zrotation Xrotation Yrotation" if depth == 0 else "3 Zrotation Xrotation Yrotation"
        lines.append(f"{pad}  CHANNELS {chans}")
        kids = [c for c in _FILE_JOINTS if parent_of[c] == t]
        for c in kids:
            emit(c, depth + 1)
        if not kids:
            lines.append(f"{pad}  End Site\n{pad}  {{\n{pad}    OFFSET 0 1 0\n{pad}  }}")
        lines.append(f"{pad}}}")

    emit("root", 0)
    rows = []
    for p in range(len(q)):
        world = {t: world_frames[p, frames[t], :3, :3] @ rest_turn.get(t, np.eye(3)).T for t in _FILE_JOINTS}
        values = list(100 * (world_frames[p, frames["root"], :3, 3] - file_rest["root"]))  # offset + channels
        order = []

        def collect(t):
            order.append(t)
            for c in _FILE_JOINTS:
                if parent_of[c] == t:
                    collect(c)

        collect("root")
        for t in order:
            local = world[t] if parent_of[t] is None else world[parent_of[t]].T @ world[t]
            values += list(Rotation.from_matrix(local).as_euler("ZXY", degrees=True))
        rows.append(" ".join(f"{v:.12f}" for v in values))
    path.write_text("HIERARCHY\n" + "\n".join(lines) + f"\nMOTION\nFrames: {len(q)}\nFrame Time: 0.033333\n"
                    + "\n".join(rows) + "\n")


def _poses(skeleton: Skeleton, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = rng.normal(scale=0.4, size=(n, skeleton.n_pose_dofs))
    q[:, :3] = rng.normal(scale=0.1, size=(n, 3))
    return fit.normalised_quaternions(skeleton, q)


def test_retargeting_a_motion_of_the_skeleton_gives_its_rotations_back(tmp_path, skeleton):
    q = _poses(skeleton, 4)
    path = tmp_path / "own.bvh"
    _write_motion(path, skeleton, q)
    out = bvh.retarget(bvh.read_bvh(path), skeleton, scale=0.01)
    assert out.q.shape == q.shape and out.error.max() < 1e-7
    np.testing.assert_allclose(local_rotations(skeleton, out.q), local_rotations(skeleton, q), atol=1e-7)
    np.testing.assert_allclose(out.q[:, :3], q[:, :3], atol=1e-9)
    # The default scale matches the file's rest height to the skeleton's: here 1 cm per unit.
    assert bvh.retarget(bvh.read_bvh(path), skeleton).scale == pytest.approx(0.01, rel=1e-9)


def test_cmu_names_and_a_turned_rest_pose_give_the_same_posed_bones(tmp_path, skeleton):
    """A T-pose file (rest left arm horizontal) under CMU names: the rest alignment puts the
    skeleton's bones where the file's are, so joint centres agree."""
    q = _poses(skeleton, 3, seed=1)
    cmu = {"root": "Hips", "waist": "Spine", "back": "Spine1", "neck": "Neck", "head": "Head",
           **{f"{a}_{s}": f"{side}{b}" for s, side in (("l", "Left"), ("r", "Right")) for a, b in
              (("clavicle", "Shoulder"), ("shoulder", "Arm"), ("elbow", "ForeArm"), ("wrist", "Hand"),
               ("hip", "UpLeg"), ("knee", "Leg"), ("ankle", "Foot"))}}
    # The file's rest humerus horizontal (a T-pose): the smallest rotation onto +x, as the
    # rest alignment assumes (a twist about the bone is not recoverable from rest positions).
    rest = forward_kinematics(skeleton, skeleton.zero_pose()[None], skeleton.rest_bones())[0, :, :3, 3]
    humerus = rest[skeleton.index("elbow_l")] - rest[skeleton.index("shoulder_l")]
    raise_arm = Rotation.align_vectors([[1.0, 0.0, 0.0]], [humerus])[0].as_matrix()
    path = tmp_path / "cmu.bvh"
    _write_motion(path, skeleton, q, names=cmu, rest_turn={"shoulder_l": raise_arm})
    out = bvh.retarget(bvh.read_bvh(path), skeleton, scale=0.01)
    centres = forward_kinematics(skeleton, out.q, skeleton.rest_bones())[:, :, :3, 3]
    truth = forward_kinematics(skeleton, q, skeleton.rest_bones())[:, :, :3, 3]
    np.testing.assert_allclose(centres, truth, atol=1e-6)


def _chain_bvh(names: list[str], offsets: list[str], frame: str) -> str:
    """A one-frame BVH of a single chain: ``names[0]`` is the root (6 channels), each joint
    offset by ``offsets[k]`` from its parent, ending in a 10-unit end site."""
    head = ["HIERARCHY"]
    for depth, (name, offset) in enumerate(zip(names, offsets)):
        pad = "  " * depth
        kind, channels = ("ROOT", "6 Xposition Yposition Zposition") if depth == 0 else ("JOINT", "3")
        head += [f"{pad}{kind} {name}", f"{pad}{{", f"{pad}  OFFSET {offset}",
                 f"{pad}  CHANNELS {channels} Zrotation Xrotation Yrotation"]
    pad = "  " * len(names)
    head += [f"{pad}End Site", f"{pad}{{", f"{pad}  OFFSET 0 10 0", f"{pad}}}"]
    head += ["  " * depth + "}" for depth in reversed(range(len(names)))]
    return "\n".join(head + ["MOTION", "Frames: 1", "Frame Time: 0.04", frame, ""])


FOLDED = _chain_bvh(["Hips", "LowerBack", "Spine"], ["0 0 0", "0 5 0", "0 5 0"],
                    "0 90 0 5 -10 20 10 20 30 -15 5 25")


def test_a_joint_without_counterpart_is_folded_into_the_next_mapped_one(tmp_path, skeleton):
    """CMU's LowerBack has no skeleton joint: the waist takes LowerBack's and Spine's rotations."""
    path = tmp_path / "folded.bvh"
    path.write_text(FOLDED)
    out = bvh.retarget(bvh.read_bvh(path), skeleton)
    zxy = [Rotation.from_euler("ZXY", a, degrees=True).as_matrix() for a in ([5, -10, 20], [10, 20, 30], [-15, 5, 25])]
    rot = local_rotations(skeleton, out.q)[0]
    np.testing.assert_allclose(rot[skeleton.index("root")], zxy[0], atol=1e-12)
    np.testing.assert_allclose(rot[skeleton.index("waist")], zxy[1] @ zxy[2], atol=1e-12)
    assert out.mapping == {"Hips": "root", "LowerBack": None, "Spine": "waist"} and out.error.max() < 1e-9


GROUND = _chain_bvh(["Root", "pelvis", "spine_01"], ["0 0 0", "0 100 0", "0 10 0"],
                    "10 0 -20 0 0 90 30 0 0 0 0 0")


def test_the_root_follows_the_pelvis_below_a_ground_bone(tmp_path, skeleton):
    """MakeHuman's 'Root' is a ground bone (no skeleton counterpart); the skeleton's root takes
    the position and rotation of 'pelvis', turned by the ground bone's 90 degrees about y."""
    path = tmp_path / "ground.bvh"
    path.write_text(GROUND)
    out = bvh.retarget(bvh.read_bvh(path), skeleton, scale=0.01)
    turn, tilt = (Rotation.from_euler("ZXY", a, degrees=True).as_matrix() for a in ([0, 0, 90], [30, 0, 0]))
    pelvis = 0.01 * (np.array([10.0, 0.0, -20.0]) + turn @ [0.0, 100.0, 0.0])
    np.testing.assert_allclose(out.q[0, :3] + skeleton.root_position, pelvis, atol=1e-12)
    np.testing.assert_allclose(local_rotations(skeleton, out.q)[0, skeleton.index("root")], turn @ tilt, atol=1e-12)
    assert out.mapping["Root"] is None and out.mapping["spine_01"] is None
