"""SMPL-X / SMPL-H / SMPL npz reader (torchgesture.io.smplx)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchgesture.errors import FormatError
from torchgesture.io import read_motion
from torchgesture.io.skeletons import region_features
from torchgesture.io.smplx import SMPL_JOINTS, read_smplx, smplx_region_features
from torchgesture.rotations import axis_angle_to_matrix, euler_to_matrix, matrix_to_axis_angle

F64 = torch.float64


def _poses(T: int = 4, width: int = 165, seed: int = 0, scale: float = 0.6) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(T, width, generator=g, dtype=F64) * 2 - 1) * scale


def _set(poses: torch.Tensor, joint: str, rotvec) -> None:
    i = SMPL_JOINTS[joint]
    poses[..., 3 * i:3 * i + 3] = torch.as_tensor(rotvec, dtype=poses.dtype)


def test_rest_pose_is_zero_and_shapes():
    f = smplx_region_features(torch.zeros(5, 165, dtype=F64))
    assert f["head"].shape == (5, 3) and f["hands"].shape == (5, 12)
    assert f["head"].abs().max() == 0 and f["hands"].abs().max() == 0


def test_neck_and_head_are_composed():
    poses = torch.zeros(1, 165, dtype=F64)
    _set(poses, "neck", [math.radians(10.0), 0, 0])
    _set(poses, "head", [math.radians(15.0), 0, 0])
    _set(poses, "spine3", [0, math.radians(40.0), 0])  # the torso turns: the head feature does not see it
    torch.testing.assert_close(smplx_region_features(poses)["head"], torch.tensor([[0.0, 25.0, 0.0]], dtype=F64))


def test_collar_is_composed_into_the_upper_arm_and_forearm_is_relative():
    poses = torch.zeros(1, 165, dtype=F64)
    _set(poses, "l_collar", [0, 0, math.radians(-20.0)])
    _set(poses, "l_shoulder", [0, 0, math.radians(-50.0)])
    _set(poses, "r_elbow", [0, math.radians(70.0), 0])
    h = smplx_region_features(poses)["hands"][0]
    torch.testing.assert_close(h[0:3], torch.tensor([0.0, 0.0, -70.0], dtype=F64))   # left arm lowered 70°
    torch.testing.assert_close(h[9:12], torch.tensor([70.0, 0.0, 0.0], dtype=F64))   # right elbow flexed forward


def test_matches_the_shared_feature_function():
    poses = _poses(6, seed=1)
    R = axis_angle_to_matrix(poses.unflatten(-1, (-1, 3)))
    j = SMPL_JOINTS
    # full forward kinematics along the spine (pelvis 0, spine1 3, spine2 6, spine3 9) gives the same features
    chain = R[:, 0] @ R[:, 3] @ R[:, 6] @ R[:, 9]
    l_up = chain @ R[:, j["l_collar"]] @ R[:, j["l_shoulder"]]
    r_up = chain @ R[:, j["r_collar"]] @ R[:, j["r_shoulder"]]
    G = {"torso": chain, "head": chain @ R[:, j["neck"]] @ R[:, j["head"]], "l_upperarm": l_up,
         "l_forearm": l_up @ R[:, j["l_elbow"]], "r_upperarm": r_up, "r_forearm": r_up @ R[:, j["r_elbow"]]}
    expected = region_features(G)
    got = smplx_region_features(poses)
    for k in expected:
        torch.testing.assert_close(got[k], expected[k])


def test_body_models_agree_and_batch_dtype_gradcheck():
    poses = _poses(3, seed=2)
    x = smplx_region_features(poses)
    h = smplx_region_features(poses[:, :156])
    s = smplx_region_features(poses[:, :72])
    for k in x:
        torch.testing.assert_close(h[k], x[k])
        torch.testing.assert_close(s[k], x[k])
    batched = smplx_region_features(poses.reshape(1, 3, 165))
    torch.testing.assert_close(batched["hands"][0], x["hands"])
    assert smplx_region_features(poses.float())["head"].dtype == torch.float32
    small = _poses(2, width=66, seed=3).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: smplx_region_features(p)["hands"], (small,))
    with pytest.raises(ValueError, match="22 joints"):
        smplx_region_features(torch.zeros(2, 60))


def test_beat2_take(beat2):
    path = beat2 / "2_scott_0_1_1.npz"
    s = read_smplx(path)
    assert s.fps == 30.0 and s.name == "2_scott_0_1_1" and s.source == path
    assert s.regions["head"].shape == (1906, 3) and s.regions["hands"].shape == (1906, 12)
    assert s.regions["head"].dtype == torch.float32
    head, hands = s.regions["head"], s.regions["hands"]
    assert head.abs().max() < 60  # a speaker's head stays within ±60° of the torso
    # the elbow flexion is the forearm yaw: negative on the left, positive on the right, and the
    # forearm channel that moves most
    l_fore, r_fore = hands[:, 3:6], hands[:, 9:12]
    assert l_fore[:, 0].median() < -10 and r_fore[:, 0].median() > 10
    assert l_fore.std(0).argmax() == 0 and r_fore.std(0).argmax() == 0
    assert l_fore[:, 0].max() < 5 and r_fore[:, 0].min() > -5  # elbows do not hyperextend
    # arms mostly lowered: left upper-arm roll negative, right positive (as in BVH)
    assert hands[:, 2].median() < -30 and hands[:, 8].median() > 30
    assert read_motion(path).regions["hands"].shape == (1906, 12)


def _write(tmp_path, name="take.npz", **arrays):
    path = tmp_path / name
    np.savez(path, **arrays)
    return path


def test_amass_keys_and_smplh(tmp_path):
    poses = _poses(7, width=156, seed=4).numpy().astype(np.float32)
    s = read_smplx(_write(tmp_path, poses=poses, mocap_framerate=np.array(120.0), trans=np.zeros((7, 3)), gender=np.array("male")))
    assert s.fps == 120.0 and s.n_frames == 7
    torch.testing.assert_close(s.regions["hands"], smplx_region_features(torch.from_numpy(poses).double())["hands"].float())


def test_bad_files(tmp_path):
    with pytest.raises(FormatError, match="no 'poses'"):
        read_smplx(_write(tmp_path, fps=30))
    with pytest.raises(FormatError, match=r"\(T, 165\)"):
        read_smplx(_write(tmp_path, poses=np.zeros((5, 100)), mocap_frame_rate=30))
    with pytest.raises(FormatError, match="no frame rate"):
        read_smplx(_write(tmp_path, poses=np.zeros((5, 165))))
    with pytest.raises(FormatError, match="positive"):
        read_smplx(_write(tmp_path, poses=np.zeros((5, 165)), mocap_frame_rate=0))
    bad = np.zeros((5, 165))
    bad[2, 7] = np.nan
    with pytest.raises(FormatError, match="non-finite"):
        read_smplx(_write(tmp_path, poses=bad, mocap_frame_rate=30))
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip at all")
    with pytest.raises(FormatError, match="cannot read") as info:
        read_smplx(junk)
    assert info.value.path == str(junk)


def test_euler_convention_matches_the_bvh_side():
    """The same relative rotation gives the same numbers through both readers' algebra."""
    angles = torch.tensor([[25.0, -15.0, 40.0]], dtype=F64)
    R = euler_to_matrix(angles)
    poses = torch.zeros(1, 165, dtype=F64)
    _set(poses, "head", matrix_to_axis_angle(R[0]))
    torch.testing.assert_close(smplx_region_features(poses)["head"], angles)

