"""kinematic_features / KinematicFeatures: known poses, the skeleton's own geometry on real mocap,
symmetry, continuity through gimbal lock, batching, gradients; and the retriever's ``features`` option."""
from __future__ import annotations

import pytest
import torch

from torchgesture import functional as F
from torchgesture.features import KINEMATIC_CHANNELS, KinematicFeatures, kinematic_features
from torchgesture.rotations import euler_to_matrix


def _random_angles(*shape, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return ((torch.rand(*shape, generator=g, dtype=torch.float64) - 0.5) * 340).to(dtype)


def _arm(k: torch.Tensor, side: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(elbow, wrist, hand back) of one arm from (..., 18) features."""
    o = 0 if side == "l" else 9
    return k[..., o:o + 3], k[..., o + 3:o + 6], k[..., o + 6:o + 9]


def test_smoke_shapes_and_names():
    assert F.kinematic_features is kinematic_features
    for region, d_in, d_out in (("head", 3, 6), ("hands", 12, 18)):
        out = kinematic_features(_random_angles(4, 7, d_in), region)
        assert out.shape == (4, 7, d_out) and out.dtype == torch.float64
        assert len(KINEMATIC_CHANNELS[region]) == d_out == len(set(KINEMATIC_CHANNELS[region]))
    assert KINEMATIC_CHANNELS["hands"][:4] == ("l_elbow_x", "l_elbow_y", "l_elbow_z", "l_wrist_x")


def test_known_poses():
    pose = torch.zeros(12, dtype=torch.float64)
    pose[2], pose[8] = -90.0, 90.0  # both upper arms hanging (roll: left lowered is negative)
    left, right = _arm(kinematic_features(pose, "hands"), "l"), _arm(kinematic_features(pose, "hands"), "r")
    down = torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64)
    for elbow, wrist, _ in (left, right):
        torch.testing.assert_close(elbow, down)
        torch.testing.assert_close(wrist, 2 * down)
    pose = torch.zeros(12, dtype=torch.float64)
    pose[3], pose[9] = -90.0, 90.0  # elbows flexed 90 degrees from the T-pose: the forearms point forward
    k = kinematic_features(pose, "hands")
    torch.testing.assert_close(_arm(k, "l")[1], torch.tensor([1.0, 0.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(_arm(k, "r")[1], torch.tensor([-1.0, 0.0, 1.0], dtype=torch.float64))
    # a head pitched 90 degrees down faces the floor, its top points forward
    head = kinematic_features(torch.tensor([0.0, 90.0, 0.0], dtype=torch.float64), "head")
    torch.testing.assert_close(head, torch.tensor([0.0, -1.0, 0.0, 0.0, 0.0, 1.0], dtype=torch.float64))


def test_unit_bones_and_a_perpendicular_hand_back():
    k = kinematic_features(_random_angles(500, 12), "hands")
    for side in "lr":
        elbow, wrist, back = _arm(k, side)
        ones = torch.ones(500, dtype=torch.float64)
        torch.testing.assert_close(elbow.norm(dim=-1), ones)
        torch.testing.assert_close((wrist - elbow).norm(dim=-1), ones)
        torch.testing.assert_close(back.norm(dim=-1), ones)
        torch.testing.assert_close(((wrist - elbow) * back).sum(-1), torch.zeros(500, dtype=torch.float64))


def test_head_directions_are_the_rotation():
    angles = _random_angles(300, 3, seed=1)
    k = kinematic_features(angles, "head")
    forward, up = k[:, :3], k[:, 3:]
    R = torch.stack([torch.linalg.cross(up, forward), up, forward], -1)  # columns X = Y x Z, Y, Z
    torch.testing.assert_close(R, euler_to_matrix(angles))


def test_mirror_symmetry():
    """Mirroring a pose across the sagittal plane ((yaw, pitch, roll) -> (-yaw, pitch, -roll), the
    arms swapped) mirrors every point and direction (x -> -x)."""
    angles = _random_angles(200, 12, seed=2)
    mirrored = angles.view(200, 4, 3) * torch.tensor([-1.0, 1.0, -1.0], dtype=torch.float64)
    mirrored = torch.cat([mirrored[:, 2:], mirrored[:, :2]], 1).reshape(200, 12)
    flip = torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    k, km = kinematic_features(angles, "hands"), kinematic_features(mirrored, "hands")
    for a, b in zip(_arm(k, "r"), _arm(km, "l")):
        torch.testing.assert_close(a * flip, b)


def test_continuous_through_gimbal_lock():
    """Near pitch 90 degrees a smooth motion can make yaw and roll jump; the features do not."""
    pitch = torch.linspace(80, 100, 201, dtype=torch.float64)  # a smooth nod past straight down
    Rs = euler_to_matrix(torch.stack([torch.full_like(pitch, 30.0), pitch, torch.full_like(pitch, -20.0)], 1))
    from torchgesture.rotations import matrix_to_euler

    angles = matrix_to_euler(Rs)  # passes pitch 90: the angles jump
    assert torch.diff(angles, dim=0).abs().max() > 90
    k = kinematic_features(angles, "head")
    assert torch.diff(k, dim=0).abs().max() < 0.01  # 0.1 degree steps move a unit vector by 0.0017


def test_errors():
    with pytest.raises(ValueError, match="unknown region 'legs'"):
        kinematic_features(torch.zeros(3), "legs")
    with pytest.raises(ValueError, match="hands region has 12 angles"):
        kinematic_features(torch.zeros(5, 3), "hands")
    with pytest.raises(ValueError, match="head region has 3 angles"):
        kinematic_features(torch.zeros(5, 12), "head")
    with pytest.raises(ValueError, match="floating-point"):
        kinematic_features(torch.zeros(5, 3, dtype=torch.long), "head")
    with pytest.raises(ValueError, match="unknown region"):
        KinematicFeatures("feet")


def test_module_batch_consistency_and_dtypes():
    x = _random_angles(3, 40, 12, seed=3)
    module = KinematicFeatures("hands")
    assert repr(module) == "KinematicFeatures(region='hands')"
    batched = module(x)
    torch.testing.assert_close(batched, torch.stack([kinematic_features(xi, "hands") for xi in x]), rtol=0, atol=0)
    single = torch.stack([kinematic_features(x[0, t], "hands") for t in range(40)])
    torch.testing.assert_close(batched[0], single)
    low = module(x.float())
    assert low.dtype == torch.float32
    torch.testing.assert_close(low.double(), batched, rtol=0, atol=1e-5)


def test_gradcheck():
    for region, d in (("head", 3), ("hands", 12)):
        x = _random_angles(4, d, seed=4).requires_grad_()
        assert torch.autograd.gradcheck(lambda a: kinematic_features(a, region), (x,))


def test_the_skeletons_own_geometry_on_real_mocap(bandai1, bandai2):
    """On Bandai-Namco takes, the features are the skeleton's geometry seen from its chest: the
    directions of its upper-arm and forearm bones (forward kinematics of the BVH file itself) are
    the elbow and elbow-to-wrist vectors, up to one fixed rotation of the chest frame, and the hand
    back is one fixed axis of the forearm bone. Waves pass the arms' gimbal lock."""
    from torchgesture.io import read_motion
    from torchgesture.io.bvh import forward_kinematics, load_bvh

    files = [sorted(bandai2.glob("*wave-both-hands*.bvh"))[0], sorted(bandai2.glob("*wave-left*.bvh"))[0],
             sorted(bandai1.glob("*walk*.bvh"))[0]]
    pairs, backs = [], []
    for path in files:
        data = load_bvh(path)
        G, P = forward_kinematics(data)
        index = {j.name: i for i, j in enumerate(data.joints)}
        chest = G[:, index["Chest"]]
        k = kinematic_features(read_motion(path).region("hands").double(), "hands")
        for side in "lr":
            s = side.upper()
            shoulder, elbow, wrist = (P[:, index[f"{j}_{s}"]] for j in ("UpperArm", "LowerArm", "Hand"))
            upper, fore = (torch.einsum("tji,tj->ti", chest, v) for v in (elbow - shoulder, wrist - elbow))
            k_elbow, k_wrist, k_back = _arm(k, side)
            pairs += [(upper / upper.norm(dim=1, keepdim=True), k_elbow),
                      (fore / fore.norm(dim=1, keepdim=True), k_wrist - k_elbow)]
            backs.append((path.name, chest, G[:, index[f"LowerArm_{s}"]], k_back))
    # the one rotation B (BVH chest axes -> canonical) that fits every frame of every bone of every take
    bvh = torch.cat([b for b, _ in pairs])
    ours = torch.cat([o for _, o in pairs])
    U, _, Vt = torch.linalg.svd(ours.T @ bvh)
    B = U @ torch.diag(torch.tensor([1.0, 1.0, float(torch.det(U @ Vt))], dtype=U.dtype)) @ Vt
    assert (bvh @ B.T - ours).norm(dim=1).max() < 1e-4
    # the hand back in the forearm bone's own axes (G_fa^T chest B^T back) is one fixed vector per arm
    for name, chest, forearm, back in backs:
        world = torch.einsum("tij,tj->ti", chest, back @ B)
        local = torch.einsum("tji,tj->ti", forearm, world)
        assert local.std(0).max() < 1e-4, name
