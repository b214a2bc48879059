"""BVH parser, forward kinematics, skeleton profiles, region features and writer."""
from __future__ import annotations

import json
import math
import os
import time

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchgesture.errors import FormatError
from torchgesture.io import Session
from torchgesture.io.bvh import (
    BVHData, ForwardKinematics, bvh_region_features, default_skeleton, forward_kinematics, global_positions,
    global_rotations, load_bvh, parse_bvh, read_bvh, region_rig, rest_positions, save_bvh, write_bvh,
)
from torchgesture.io.skeletons import PROFILES, SkeletonProfile, detect_profile, resolve_profile
from torchgesture.rotations import euler_to_matrix

# A small CMU-style skeleton (cgspeed naming): root 6 channels, others 3, order Z Y X.
CMU_LIKE = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT LowerBack
  {
    OFFSET 0 2 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    JOINT Spine1
    {
      OFFSET 0 4 0
      CHANNELS 3 Zrotation Yrotation Xrotation
      JOINT Neck
      {
        OFFSET 0 3 0
        CHANNELS 3 Zrotation Yrotation Xrotation
        JOINT Head
        {
          OFFSET 0 2 0
          CHANNELS 3 Zrotation Yrotation Xrotation
          End Site
          {
            OFFSET 0 2 0.2
          }
        }
      }
      JOINT LeftShoulder
      {
        OFFSET 0 2.5 0
        CHANNELS 3 Zrotation Yrotation Xrotation
        JOINT LeftArm
        {
          OFFSET 3 0 0
          CHANNELS 3 Zrotation Yrotation Xrotation
          JOINT LeftForeArm
          {
            OFFSET 5 0 0
            CHANNELS 3 Zrotation Yrotation Xrotation
            JOINT LeftHand
            {
              OFFSET 4 0 0
              CHANNELS 3 Zrotation Yrotation Xrotation
              End Site
              {
                OFFSET 1 0 0
              }
            }
          }
        }
      }
      JOINT RightShoulder
      {
        OFFSET 0 2.5 0
        CHANNELS 3 Zrotation Yrotation Xrotation
        JOINT RightArm
        {
          OFFSET -3 0 0
          CHANNELS 3 Zrotation Yrotation Xrotation
          JOINT RightForeArm
          {
            OFFSET -5 0 0
            CHANNELS 3 Zrotation Yrotation Xrotation
            JOINT RightHand
            {
              OFFSET -4 0 0
              CHANNELS 3 Zrotation Yrotation Xrotation
              End Site
              {
                OFFSET -1 0 0
              }
            }
          }
        }
      }
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.008333
"""
N_CHANNELS = 6 + 12 * 3


def _cmu_text(frames: np.ndarray | None = None) -> str:
    if frames is None:
        frames = np.arange(3 * N_CHANNELS, dtype=np.float64).reshape(3, N_CHANNELS) % 37 - 18
    return CMU_LIKE + "\n".join(" ".join(f"{v:g}" for v in row) for row in frames) + "\n"


@pytest.fixture
def cmu_file(tmp_path):
    path = tmp_path / "cmu_like.bvh"
    path.write_text(_cmu_text())
    return path


def _bandai(bandai1, name: str):
    path = bandai1 / f"dataset-1_{name}.bvh"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    return path


# --------------------------------------------------------------------------------------- parser

def test_load_small_skeleton(cmu_file):
    d = load_bvh(cmu_file)
    assert d.names[:3] == ["Hips", "LowerBack", "Spine1"]
    assert len(d.joints) == 13 and d.n_channels == N_CHANNELS and d.motion.shape == (3, N_CHANNELS)
    assert d.parents[d.index("LeftArm")] == d.index("LeftShoulder") and d.parents[0] == -1
    assert d.joints[0].channels == ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
    assert d.joints[1].rotation_order == "ZYX"
    np.testing.assert_allclose(d.joints[d.index("Head")].offset, [0, 2, 0])
    np.testing.assert_allclose(d.joints[d.index("Head")].end_site, [0, 2, 0.2])
    assert d.joints[d.index("Neck")].end_site is None
    assert d.frame_time == pytest.approx(0.008333) and d.fps == pytest.approx(120.0)
    assert d.motion.dtype == np.float64 and d.motion[1, 0] == (N_CHANNELS % 37) - 18


def test_parse_layout_variants():
    """Braces on the JOINT line, tabs, CRLF, lower-case channel names, 'Frames:' spacing."""
    text = ("HIERARCHY\r\nROOT Hips {\r\n\tOFFSET 0 0 0\r\n\tCHANNELS 3 xposition YPOSITION zposition\r\n"
            "\tJOINT Spine {\r\n\t\tOFFSET 0 1 0\r\n\t\tCHANNELS 2 Xrotation Zrotation\r\n\t\tEnd Site {\r\n"
            "\t\t\tOFFSET 0 1 0\r\n\t\t}\r\n\t}\r\n}\r\nMOTION\r\nFrames : 1\r\nFrame Time:\t0.5\r\n1 2 3 90 0\r\n\r\n")
    d = parse_bvh(text)
    assert d.joints[0].channels == ("Xposition", "Yposition", "Zposition")
    assert d.joints[1].rotation_order == "XZ" and d.fps == 2.0
    G, P = forward_kinematics(d)
    # the 2-channel joint: R_X(90) R_Z(0); its End-Site-less position is the translation + offset
    torch.testing.assert_close(G[0, 1], euler_to_matrix(torch.tensor([90.0, 0.0, 0.0], dtype=torch.float64), "XZY"))
    torch.testing.assert_close(P[0, 1], torch.tensor([1.0, 3.0, 3.0], dtype=torch.float64))


def test_load_real_bandai_fast(bandai1):
    path = _bandai(bandai1, "bye_normal_001")
    d = load_bvh(path)
    assert len(d.joints) == 22 and d.n_channels == 132 and d.motion.shape == (111, 132)
    assert all(j.rotation_order == "ZXY" for j in d.joints)
    assert d.fps == 30.0
    best = min(_timed(lambda: load_bvh(path)) for _ in range(5))
    assert best < 0.05, f"loading a 140 KB take took {best * 1000:.1f} ms"


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


# ----------------------------------------------------------------------------------- bad input

def _lines(text: str) -> list[str]:
    return text.split("\n")


def _line_of(text: str, needle: str) -> int:
    """1-based number of the first line containing ``needle``."""
    return next(i + 1 for i, line in enumerate(_lines(text)) if needle in line)


def _expect(tmp_path, text: str, match: str, line: int | None = None):
    path = tmp_path / "bad.bvh"
    path.write_text(text)
    with pytest.raises(FormatError, match=match) as info:
        load_bvh(path)
    assert info.value.path == os.fspath(path)
    if line is not None:
        assert info.value.line == line, str(info.value)
    return info.value


def test_truncated_file(tmp_path):
    text = _cmu_text()
    _expect(tmp_path, text[: text.index("JOINT RightArm")], "ends inside the hierarchy")
    _expect(tmp_path, text[: text.index("MOTION")], "no MOTION")
    _expect(tmp_path, text[: len(text) - 20], "value")  # cut inside the last motion line


def test_missing_frames_and_frame_time(tmp_path):
    text = _cmu_text()
    motion_line = _lines(text).index("MOTION") + 1
    _expect(tmp_path, text.replace("Frames: 3\n", ""), "Frames", line=motion_line + 1)
    _expect(tmp_path, text.replace("Frame Time: 0.008333\n", ""), "Frame Time", line=motion_line + 2)
    _expect(tmp_path, text.replace("Frame Time: 0.008333", "Frame Time: 0"), "positive", line=motion_line + 2)
    _expect(tmp_path, text.replace("Frames: 3", "Frames: three"), "whole number", line=motion_line + 1)


def test_wrong_value_count_names_the_line(tmp_path):
    lines = _lines(_cmu_text())
    first = lines.index("Frame Time: 0.008333") + 1
    lines[first + 1] = " ".join(lines[first + 1].split()[:-1])
    err = _expect(tmp_path, "\n".join(lines), f"{N_CHANNELS - 1} value", line=first + 2)
    assert f"{N_CHANNELS} channel" in err.message


def test_non_numeric_value_names_the_line(tmp_path):
    lines = _lines(_cmu_text())
    first = lines.index("Frame Time: 0.008333") + 1
    values = lines[first + 2].split()
    values[5] = "12.x"
    lines[first + 2] = " ".join(values)
    _expect(tmp_path, "\n".join(lines), "'12.x' is not a number", line=first + 3)
    offset_line = _line_of(_cmu_text(), "OFFSET 3 0 0")
    _expect(tmp_path, _cmu_text().replace("OFFSET 3 0 0", "OFFSET 3 zero 0"), "OFFSET", line=offset_line)
    values[5] = "nan"
    lines[first + 2] = " ".join(values)
    _expect(tmp_path, "\n".join(lines), "not finite", line=first + 3)


def test_unbalanced_braces(tmp_path):
    text = _cmu_text()
    # drop the brace that closes LeftHand's End Site: MOTION arrives inside the hierarchy
    lines = _lines(text)
    k = lines.index("                OFFSET 1 0 0") + 1
    del lines[k]
    _expect(tmp_path, "\n".join(lines), "unbalanced")
    _expect(tmp_path, text.replace("MOTION", "}\nMOTION", 1), "unexpected '}'", line=_lines(text).index("MOTION") + 1)


def test_unknown_channel_and_bad_channel_lists(tmp_path):
    text = _cmu_text()
    line = _line_of(text, "CHANNELS 3 Zrotation Yrotation Xrotation")
    _expect(tmp_path, text.replace("CHANNELS 3 Zrotation Yrotation Xrotation", "CHANNELS 3 Zrotation Yrotation Wrotation", 1),
            "unknown channel 'Wrotation'", line=line)
    _expect(tmp_path, text.replace("CHANNELS 3 Zrotation Yrotation Xrotation", "CHANNELS 3 Zrotation Zrotation Xrotation", 1),
            "repeated channel", line=line)
    _expect(tmp_path, text.replace("CHANNELS 3 Zrotation Yrotation Xrotation", "CHANNELS 4 Zrotation Yrotation Xrotation", 1),
            "lists 3", line=line)


def test_frames_count_mismatch(tmp_path):
    text = _cmu_text()
    frames_line = _lines(text).index("Frames: 3") + 1
    _expect(tmp_path, text.replace("Frames: 3", "Frames: 4"), "Frames: 4 but the file has 3", line=frames_line)
    err = _expect(tmp_path, text.replace("Frames: 3", "Frames: 2"), "more motion lines")
    assert err.line == frames_line + 4  # the third motion line is the extra one


def test_structure_errors(tmp_path):
    text = _cmu_text()
    _expect(tmp_path, text.replace("HIERARCHY", "HIERACHY"), "starts with HIERARCHY", line=1)
    _expect(tmp_path, text.replace("JOINT LeftArm", "JOINT LeftForeArm"), "duplicate joint name")
    _expect(tmp_path, text.replace("  OFFSET 0 2 0\n    CHANNELS", "    CHANNELS", 1), "no OFFSET")
    _expect(tmp_path, "", "empty file")
    with pytest.raises(FormatError, match="cannot read"):
        load_bvh(tmp_path / "missing.bvh")


# hypothesis: mutate a small valid file; only FormatError may escape the readers
_SMALL = _cmu_text()


@st.composite
def _mutations(draw):
    data = bytearray(_SMALL.encode())
    kind = draw(st.sampled_from(["truncate", "flip", "delete", "duplicate", "mixed"]))
    if kind in ("truncate", "mixed"):
        data = data[: draw(st.integers(0, len(data)))]
    if kind in ("flip", "mixed") and data:
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(data) - 1))
            data[i] = draw(st.integers(0, 255))
    if kind in ("delete", "duplicate"):
        lines = bytes(data).split(b"\n")
        i = draw(st.integers(0, len(lines) - 1))
        if kind == "delete":
            del lines[i]
        else:
            lines.insert(i, lines[i])
        data = bytearray(b"\n".join(lines))
    return bytes(data)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(blob=_mutations())
def test_fuzzed_files_raise_only_format_error(tmp_path, blob):
    path = tmp_path / "fuzz.bvh"
    path.write_bytes(blob)
    for reader in (load_bvh, read_bvh):
        try:
            reader(path)
        except FormatError:
            pass


# ---------------------------------------------------------------------------- forward kinematics

def _random_motion(d: BVHData, frames: int, seed: int = 0, scale: float = 60.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(frames, d.n_channels, generator=g, dtype=torch.float64) * 2 - 1) * scale


def test_fk_zero_rotations_every_frame_equals_the_root(cmu_file):
    d = load_bvh(cmu_file)
    motion = torch.zeros(2, d.n_channels, dtype=torch.float64)
    motion[:, 3:6] = torch.tensor([[30.0, -20.0, 10.0], [0.0, 45.0, 90.0]])
    G, P = forward_kinematics(d, motion)
    assert G.shape == (2, 13, 3, 3) and P.shape == (2, 13, 3)
    torch.testing.assert_close(G, G[:, :1].expand_as(G))
    # zero channels everywhere: positions are the rest pose
    G0, P0 = forward_kinematics(d, torch.zeros(d.n_channels, dtype=torch.float64))
    torch.testing.assert_close(P0, rest_positions(d))


def test_fk_matches_hand_composition(cmu_file):
    d = load_bvh(cmu_file)
    motion = _random_motion(d, 4)
    G, P = forward_kinematics(d, motion)
    start = d.channel_start
    spine1, neck, head = (d.index(n) for n in ("Spine1", "Neck", "Head"))

    def local(j):
        return euler_to_matrix(motion[:, start[j]:start[j] + 3], "ZYX")

    root = euler_to_matrix(motion[:, 3:6], "ZYX")
    expected = root @ local(1) @ local(spine1) @ local(neck) @ local(head)
    torch.testing.assert_close(G[:, head], expected)
    offset = torch.as_tensor(d.joints[head].offset)
    torch.testing.assert_close(P[:, head], P[:, neck] + (G[:, neck] @ offset[:, None])[..., 0])
    torch.testing.assert_close(P[:, 0], motion[:, :3])  # the root's translation is its position channels


def test_fk_position_channels_replace_offsets(bandai1):
    d = load_bvh(_bandai(bandai1, "bye_normal_001"))
    motion = torch.as_tensor(d.motion[:2]).clone()
    spine = d.index("Spine")
    G, P = forward_kinematics(d, motion)
    motion[:, d.channel_start[spine]:d.channel_start[spine] + 3] += torch.tensor([0.0, 5.0, 0.0], dtype=torch.float64)
    G2, P2 = forward_kinematics(d, motion)
    moved = P2[:, spine] - P[:, spine]
    torch.testing.assert_close(moved, (G[:, d.index("Hips")] @ torch.tensor([0.0, 5.0, 0.0], dtype=torch.float64)))
    torch.testing.assert_close(G2, G)


def test_fk_batch_consistency_module_and_dtype(cmu_file):
    d = load_bvh(cmu_file)
    motion = _random_motion(d, 6).reshape(2, 3, -1)
    G, P = forward_kinematics(d, motion)
    for b in range(2):
        Gb, Pb = forward_kinematics(d, motion[b])
        torch.testing.assert_close(G[b], Gb)
        torch.testing.assert_close(P[b], Pb)
    Gm, Pm = ForwardKinematics(d)(motion)
    torch.testing.assert_close(Gm, G)
    torch.testing.assert_close(global_rotations(d, motion), G)
    torch.testing.assert_close(global_positions(d, motion), P)
    assert global_rotations(d).shape == (3, 13, 3, 3)  # the file's own motion
    G32, _ = forward_kinematics(d, motion.float())
    assert G32.dtype == torch.float32
    torch.testing.assert_close(G32, G.float(), atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="channels"):
        forward_kinematics(d, motion[..., :-1])


def test_fk_gradcheck(cmu_file):
    d = load_bvh(cmu_file)
    motion = _random_motion(d, 1, seed=3).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda m: forward_kinematics(d, m)[1][..., -1, :], (motion,))
    rig = region_rig(d)
    assert torch.autograd.gradcheck(lambda m: bvh_region_features(d, rig, m)["hands"], (motion,))


# ------------------------------------------------------------------------------------- profiles

BANDAI_NAMES = ["joint_Root", "Hips", "Spine", "Chest", "Neck", "Head", "Shoulder_L", "UpperArm_L", "LowerArm_L", "Hand_L",
                "Shoulder_R", "UpperArm_R", "LowerArm_R", "Hand_R", "UpperLeg_L"]
CMU_NAMES = ["Hips", "LHipJoint", "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head", "LeftShoulder", "LeftArm",
             "LeftForeArm", "LeftHand", "LeftFingerBase", "RightShoulder", "RightArm", "RightForeArm", "RightHand"]
GENEA_NAMES = ["Hips", "Spine", "Spine1", "Spine2", "Spine3", "Neck", "Neck1", "Head", "RightShoulder", "RightArm",
               "RightForeArm", "RightHand", "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand"]
TWH_NAMES = ["body_world", "b_root", "b_spine0", "b_spine1", "b_spine2", "b_spine3", "b_neck0", "b_head", "b_l_shoulder",
             "p_l_scap", "b_l_arm", "b_l_arm_twist", "b_l_forearm", "b_l_wrist_twist", "b_l_wrist", "b_r_shoulder",
             "p_r_scap", "b_r_arm", "b_r_arm_twist", "b_r_forearm", "b_r_wrist_twist", "b_r_wrist"]
MIXAMO_NAMES = [f"mixamorig:{n}" for n in ["Hips", "Spine", "Spine1", "Spine2", "Neck", "Head", "LeftShoulder", "LeftArm",
                                           "LeftForeArm", "LeftHand", "RightShoulder", "RightArm", "RightForeArm", "RightHand"]]


@pytest.mark.parametrize("names, expected, torso", [
    (BANDAI_NAMES, "bandai", "Chest"), (CMU_NAMES, "cmu", "Spine1"), (GENEA_NAMES, "genea", "Spine3"),
    (TWH_NAMES, "twh", "b_spine3"), (MIXAMO_NAMES, "genea", "mixamorig:Spine2"), (default_skeleton().names, "torchgesture", "Chest"),
])
def test_detect_profile(names, expected, torso):
    profile = detect_profile(names)
    assert profile.name == expected
    mapping = profile.resolve(names)
    assert mapping["torso"] == torso
    assert set(mapping) >= {"head", "l_upperarm", "l_forearm", "l_hand", "r_upperarm", "r_forearm", "r_hand"}


def test_detect_profile_failure_lists_what_is_missing():
    with pytest.raises(FormatError, match="no skeleton profile fits") as info:
        detect_profile(["Root", "Torso", "Skull"], "odd.bvh")
    assert info.value.path == "odd.bvh" and "bandai lacks torso" in info.value.message


def test_missing_mapped_joint_names_file_and_joints(cmu_file):
    d = load_bvh(cmu_file)
    with pytest.raises(FormatError, match="missing joint") as info:
        read_bvh(cmu_file, profile="bandai")
    assert info.value.path == os.fspath(cmu_file)
    assert "torso (Chest)" in info.value.message and "l_hand (Hand_L)" in info.value.message
    with pytest.raises(FormatError, match="unknown skeleton profile 'nope'"):
        resolve_profile("nope", d.names, cmu_file)


def test_profile_from_yaml_and_json(tmp_path, cmu_file):
    mapping = {"name": "mine", "torso": "Spine1", "head": "Head", "neck": "Neck", "l_upperarm": "LeftArm",
               "l_forearm": "LeftForeArm", "l_hand": ["LeftWrist", "LeftHand"], "r_upperarm": "RightArm",
               "r_forearm": "RightForeArm", "r_hand": "RightHand"}
    yml = tmp_path / "mine.yaml"
    yml.write_text("\n".join(f"{k}: {json.dumps(v)}" for k, v in mapping.items()))
    js = tmp_path / "mine.json"
    js.write_text(json.dumps(mapping))
    for path in (yml, js):
        profile = SkeletonProfile.from_file(path)
        assert profile.name == "mine" and profile.l_hand == ("LeftWrist", "LeftHand")
        _, resolved = resolve_profile(str(path), load_bvh(cmu_file).names)
        assert resolved["l_hand"] == "LeftHand"
    by_file = read_bvh(cmu_file, profile=yml).regions["hands"]
    torch.testing.assert_close(by_file, read_bvh(cmu_file, profile="cmu").regions["hands"])
    torch.testing.assert_close(read_bvh(cmu_file, profile=mapping).regions["hands"], by_file)


def test_profile_file_errors(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("torso: Spine1\nhead: [Head\n")
    with pytest.raises(FormatError, match="invalid YAML") as info:
        SkeletonProfile.from_file(bad)
    assert info.value.line is not None
    unknown = tmp_path / "unknown.json"
    unknown.write_text(json.dumps({"torso": "a", "elbow": "b"}))
    with pytest.raises(FormatError, match="unknown key.*elbow"):
        SkeletonProfile.from_file(unknown)
    partial = tmp_path / "partial.yml"
    partial.write_text("torso: Spine1\nhead: Head\n")
    with pytest.raises(FormatError, match="required role.*l_upperarm"):
        SkeletonProfile.from_file(partial)
    with pytest.raises(FormatError, match="does not exist"):
        resolve_profile(tmp_path / "nothing.yaml", ["Head"])


def test_profile_out_of_chain_is_rejected(cmu_file):
    swapped = {**{r: n[0] for r, n in PROFILES["cmu"].roles().items()}, "l_forearm": "RightForeArm", "r_forearm": "LeftForeArm"}
    with pytest.raises(FormatError, match="is not below"):
        read_bvh(cmu_file, profile=swapped)


# ------------------------------------------------------------------------------ region features

def test_cmu_like_canonical_frame_and_alignment(cmu_file):
    d = load_bvh(cmu_file)
    rig = region_rig(d)
    assert rig.profile.name == "cmu"
    torch.testing.assert_close(rig.basis, torch.eye(3, dtype=torch.float64))
    torch.testing.assert_close(rig.align["l_upperarm"], torch.eye(3, dtype=torch.float64))
    # zero channels → T-pose: the arm features are zero; the head bone leans forward in the rest
    # pose (End Site 0 2 0.2), and its alignment to +Y reads that lean as a forward pitch
    f = bvh_region_features(d, rig, torch.zeros(d.n_channels, dtype=torch.float64))
    lean = math.degrees(math.atan2(0.2, 2.0))
    torch.testing.assert_close(f["head"], torch.tensor([0.0, lean, 0.0], dtype=torch.float64), atol=1e-9, rtol=0)
    torch.testing.assert_close(f["hands"], torch.zeros(12, dtype=torch.float64), atol=1e-9, rtol=0)


def test_collar_is_composed_into_the_upper_arm(cmu_file):
    """A rotation moved from the upper arm to the clavicle leaves the features unchanged."""
    d = load_bvh(cmu_file)
    rig = region_rig(d)
    start = d.channel_start
    motion = torch.zeros(d.n_channels, dtype=torch.float64)
    motion[start[d.index("LeftArm")]] = -70.0  # Zrotation: the arm hangs
    moved = torch.zeros_like(motion)
    moved[start[d.index("LeftShoulder")]] = -70.0
    torch.testing.assert_close(bvh_region_features(d, rig, motion)["hands"], bvh_region_features(d, rig, moved)["hands"])
    assert bvh_region_features(d, rig, motion)["hands"][2] == pytest.approx(-70.0)


def test_bandai_rest_pose_needs_alignment(bandai1):
    d = load_bvh(_bandai(bandai1, "bye_normal_001"))
    rig = region_rig(d)
    assert rig.profile.name == "bandai"
    # Bandai's rest pose is a straight line along +X: up = +X, left = +Z, forward = +Y
    torch.testing.assert_close(rig.basis, torch.tensor([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]], dtype=torch.float64), atol=1e-3, rtol=0)
    assert not torch.allclose(rig.align["l_upperarm"], torch.eye(3, dtype=torch.float64))
    # the rest pose (all channels zero) reads as the left arm straight up, the right one down
    f = bvh_region_features(d, rig, torch.zeros(d.n_channels, dtype=torch.float64))
    up = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    l_dir = euler_to_matrix(f["hands"][0:3]) @ torch.tensor([1.0, 0, 0], dtype=torch.float64)
    r_dir = euler_to_matrix(f["hands"][6:9]) @ torch.tensor([-1.0, 0, 0], dtype=torch.float64)
    assert float(l_dir @ up) > 0.99 and float(r_dir @ up) < -0.99


@pytest.mark.parametrize("take", ["bye_normal_001", "bow_normal_001", "guide_normal_001"])
def test_bandai_idle_arms_hang(bandai1, take):
    s = read_bvh(_bandai(bandai1, take))
    assert isinstance(s, Session) and s.fps == 30.0 and s.source.name.endswith(".bvh")
    assert s.regions["head"].shape == (s.n_frames, 3) and s.regions["hands"].shape == (s.n_frames, 12)
    first = s.regions["hands"][:5]
    assert ((first[:, 2] > -100) & (first[:, 2] < -55)).all(), first[:, 2]   # left upper-arm roll
    assert ((first[:, 8] > 55) & (first[:, 8] < 100)).all(), first[:, 8]     # right upper-arm roll
    # elbows a little bent: flexion is the forearm yaw, negative on the left, positive on the right
    assert (first[:, 3] < -5).all() and (first[:, 9] > 5).all()
    assert s.regions["head"][:5].abs().max() < 30


def test_bandai_elbow_hinge_reads_as_forearm_yaw(bandai1):
    """Bandai's elbow turns about one local axis; the twist of the preset puts it in the yaw."""
    h = read_bvh(_bandai(bandai1, "bye_normal_001")).regions["hands"]
    assert h[:, [4, 5, 10, 11]].abs().max() < 1.0
    assert h[:, 9].max() - h[:, 9].min() > 60  # the right hand waves: a large flexion range
    assert h[:, 3].max() - h[:, 3].min() < 20  # the left one rests


def test_bandai_bye_ranges(bandai1):
    s = read_bvh(_bandai(bandai1, "bye_normal_001"))
    yaw = s.regions["head"][:, 0]
    assert 2.0 < float(yaw.max() - yaw.min()) < 60.0
    hands = s.regions["hands"]
    right = hands[:, 6:12].max(0).values - hands[:, 6:12].min(0).values
    left = hands[:, 0:6].max(0).values - hands[:, 0:6].min(0).values
    assert right.max() > 60 and right.max() > 2 * left.max()


def test_bandai_wave_side_is_not_swapped(bandai2):
    for side, moving, still in (("right", 9, 3), ("left", 3, 9)):
        files = sorted(bandai2.glob(f"dataset-2_wave-{side}-hand_normal_*.bvh"))[:2]
        if not files:
            pytest.skip("no wave takes")
        for f in files:
            h = read_bvh(f).regions["hands"]
            rng = h.max(0).values - h.min(0).values
            assert rng[moving] > 50 and rng[still] < 25, (f.name, rng)


def test_head_yaw_turns_the_face_to_the_left(bandai1):
    """+yaw = the head's forward turns toward the character's left (checked by FK geometry)."""
    d = load_bvh(_bandai(bandai1, "bye_normal_001"))
    rig = region_rig(d)
    motion = torch.as_tensor(d.motion[:1]).clone()
    head = rig.joints["head"]
    col = d.channel_start[head] + d.joints[head].channels.index("Xrotation")  # the rest up axis
    turned = motion.clone()
    turned[:, col] += 20.0
    fwd = torch.tensor([0.0, 0, 1], dtype=torch.float64)
    left = torch.tensor([1.0, 0, 0], dtype=torch.float64)

    def facing(m):
        G, _ = forward_kinematics(d, m)
        return (G[0, head] @ rig.basis.T @ rig.align["head"] @ fwd), (G[0, rig.joints["torso"]] @ rig.basis.T @ left)

    before, torso_left = facing(motion)
    after, _ = facing(turned)
    assert float((after - before) @ torso_left) > 0.2
    yaw0 = bvh_region_features(d, rig, motion)["head"][0, 0]
    yaw1 = bvh_region_features(d, rig, turned)["head"][0, 0]
    assert 15.0 < float(yaw1 - yaw0) < 25.0


@pytest.mark.parametrize("take, along, across", [("walk_normal_001", 1, None), ("walk-back_normal_001", -1, None),
                                                   ("walk-left_normal_001", 1, 1), ("walk-right_normal_001", 1, -1)])
def test_canonical_frame_matches_walking_direction(bandai1, take, along, across):
    d = load_bvh(_bandai(bandai1, take))
    rig = region_rig(d)
    G, P = forward_kinematics(d)
    torso = rig.joints["torso"]
    axes = G[:, torso] @ rig.basis.T  # columns: the torso's left, up, forward in the world
    step = P[-1, torso] - P[0, torso]
    step = step / step.norm()
    assert float(axes[:, :, 2].mean(0) @ step) * along > 0.8
    assert float(axes[:, :, 1].mean(0)[1]) > 0.9  # the torso's up is the world's +Y
    if across is not None:
        assert float(axes[:, :, 0].mean(0) @ step) * across > 0.2


# -------------------------------------------------------------------------------------- writer

def _random_regions(T: int, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)

    def u(lo, hi, n=T):
        return lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)

    head = torch.stack([u(-70, 70), u(-60, 60), u(-45, 45)], 1)
    hands = torch.cat([torch.stack([u(-120, 120), u(-75, 75), u(-110, 110)], 1) for _ in range(4)], 1)
    return {"head": head, "hands": hands}


def test_write_default_skeleton_round_trip(tmp_path):
    regions = _random_regions(40, seed=1)
    out = write_bvh(tmp_path / "take.bvh", regions, fps=25)
    s = read_bvh(out)
    assert s.fps == 25.0 and s.n_frames == 40
    for k in regions:
        torch.testing.assert_close(s.regions[k].double(), regions[k], atol=1e-3, rtol=0)
    text = out.read_text()
    assert text.startswith("HIERARCHY\nROOT Hips\n{")
    assert "\nMOTION\nFrames: 40\nFrame Time: 0.04\n" in text and "End Site" in text
    assert [p.name for p in tmp_path.iterdir()] == ["take.bvh"]


def test_write_on_bandai_reference_round_trip(tmp_path, bandai1):
    ref_path = _bandai(bandai1, "bye_normal_001")
    ref = load_bvh(ref_path)
    regions = _random_regions(30, seed=2)
    out = write_bvh(tmp_path / "on_bandai.bvh", regions, fps=30, reference=ref_path)
    s = read_bvh(out)
    for k in regions:
        torch.testing.assert_close(s.regions[k].double(), regions[k], atol=1e-3, rtol=0)
    back = load_bvh(out)
    assert back.names == ref.names and [j.channels for j in back.joints] == [j.channels for j in ref.joints]
    np.testing.assert_allclose(back.offsets, ref.offsets, atol=1e-6)
    # unmapped joints (the legs, the spine, the root) keep the reference's first frame
    for name in ("Hips", "UpperLeg_L", "Spine", "Neck", "Shoulder_R", "Hand_L"):
        j = back.index(name)
        cols = slice(back.channel_start[j], back.channel_start[j] + len(back.joints[j].channels))
        np.testing.assert_allclose(back.motion[:, cols], np.broadcast_to(ref.motion[0, cols], (30, cols.stop - cols.start)), atol=1e-5)


def test_missing_region_keeps_the_neutral_pose(tmp_path, bandai1):
    head = _random_regions(10, seed=3)["head"]
    s = read_bvh(write_bvh(tmp_path / "head.bvh", {"head": head}, fps=30))
    torch.testing.assert_close(s.regions["head"].double(), head, atol=1e-3, rtol=0)
    neutral = bvh_region_features(default_skeleton())["hands"][0]
    torch.testing.assert_close(s.regions["hands"].double(), neutral.expand(10, 12), atol=1e-3, rtol=0)
    assert neutral[2] < -60 and neutral[8] > 60  # arms down, not a T-pose
    ref_path = _bandai(bandai1, "bow_normal_001")
    hands = _random_regions(10, seed=4)["hands"]
    s = read_bvh(write_bvh(tmp_path / "hands.bvh", {"hands": hands}, fps=30, reference=ref_path))
    first = read_bvh(ref_path).regions["head"][0]
    torch.testing.assert_close(s.regions["head"], first.expand(10, 3), atol=1e-3, rtol=0)


def test_write_errors_leave_the_target_untouched(tmp_path):
    target = tmp_path / "keep.bvh"
    target.write_text("old")
    with pytest.raises(ValueError, match=r"\(T, 12\)"):
        write_bvh(target, {"hands": torch.zeros(5, 11)}, fps=30)
    with pytest.raises(ValueError, match="different frame counts"):
        write_bvh(target, {"head": torch.zeros(5, 3), "hands": torch.zeros(4, 12)}, fps=30)
    with pytest.raises(ValueError, match="fps"):
        write_bvh(target, {"head": torch.zeros(5, 3)}, fps=0)
    with pytest.raises(ValueError, match="unknown region"):
        write_bvh(target, {"legs": torch.zeros(5, 3)}, fps=30)
    assert target.read_text() == "old" and len(list(tmp_path.iterdir())) == 1


def test_write_needs_three_rotation_channels(tmp_path):
    ref = default_skeleton()
    j = ref.index("Head")
    ref.joints[j].channels = ("Zrotation", "Xrotation")
    ref.motion = np.delete(ref.motion, ref.channel_start[j] + 2, axis=1)
    with pytest.raises(FormatError, match="'Head'.*2 rotation"):
        write_bvh(tmp_path / "x.bvh", {"head": torch.zeros(2, 3)}, fps=30, reference=ref)


def test_save_bvh_round_trips_the_data(tmp_path, cmu_file):
    d = load_bvh(cmu_file)
    out = save_bvh(tmp_path / "copy.bvh", d)
    back = load_bvh(out)
    assert back.names == d.names and back.parents == d.parents
    np.testing.assert_allclose(back.motion, d.motion, atol=1e-6)
    np.testing.assert_allclose(back.joints[d.index("Head")].end_site, d.joints[d.index("Head")].end_site)
    assert math.isclose(back.frame_time, d.frame_time, rel_tol=1e-9)
