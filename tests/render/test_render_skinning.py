"""Linear blend skinning and the region → joint rotation conventions (no GL needed)."""
from __future__ import annotations

import pytest
import torch

from render.mesh import JOINT_NAMES, PARENTS, default_character
from render.skinning import ARMS_DOWN, LinearBlendSkinning, joint_transforms, lbs, pose_from_regions, skin_normals
from torchgesture.rotations import euler_to_matrix

J = {name: i for i, name in enumerate(JOINT_NAMES)}


def part(name: str) -> torch.Tensor:
    return torch.from_numpy(default_character().parts[name].copy())


def dist(x: torch.Tensor) -> torch.Tensor:
    return torch.cdist(x, x, compute_mode="donot_use_mm_for_euclid_dist")


@pytest.fixture(scope="module")
def skin():
    return LinearBlendSkinning(default_character())


def random_rotations(F: int, n_joints: int, seed: int = 0, dtype=torch.float32) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return euler_to_matrix((torch.rand(F, n_joints, 3, generator=g, dtype=dtype) - 0.5) * 180)


def test_rest_pose_gives_rest_vertices(skin):
    out = skin(pose_from_regions(torch.zeros(1, 3), torch.zeros(1, 12)))
    assert out.shape == (1, default_character().n_vertices, 3)
    assert torch.allclose(out[0], skin.rest_vertices, atol=1e-6)


def test_rigid_rotation_of_a_fully_weighted_part():
    # two joints; the second carried by the first; vertices fully on the second
    joints = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    v = torch.tensor([[1.5, 0.0, 0.0], [1.0, 0.5, 0.0], [1.2, 0.1, -0.3]])
    w = torch.tensor([[0.0, 1.0]] * 3)
    R = random_rotations(4, 2, seed=1)
    out = lbs(v, w, joints, [-1, 0], R)
    t1 = joints[0] + (R[:, 0] @ (joints[1] - joints[0]))  # where the second joint is carried
    expected = torch.einsum("fab,vb->fva", R[:, 1], v - joints[1]) + t1[:, None]
    assert torch.allclose(out, expected, atol=1e-5)
    # distances within the part are kept
    assert torch.allclose(dist(out), dist(v).expand(4, 3, 3), atol=1e-5)


def test_head_moves_rigidly_and_the_torso_stays(skin):
    c = default_character()
    head = part("head")
    torso_low = part("torso")[torch.from_numpy(c.vertices[c.parts["torso"], 1] < 1.3)]
    out = skin(pose_from_regions(torch.tensor([[35.0, -20.0, 10.0]]), torch.zeros(1, 12)))[0]
    rest = skin.rest_vertices
    assert torch.allclose(dist(out[head]), dist(rest[head]), atol=1e-5)
    assert torch.allclose(out[torso_low], rest[torso_low])
    assert (out[head] - rest[head]).norm(dim=1).max() > 0.03


def test_batch_consistency(skin):
    R = pose_from_regions(torch.randn(5, 3) * 30, torch.randn(5, 12) * 40)
    batched = skin(R)
    single = torch.stack([lbs(skin.rest_vertices, skin.weights, skin.joints, skin.parents, R[f]) for f in range(5)])
    assert torch.allclose(batched, single, atol=1e-5)
    assert torch.allclose(skin.normals(R), torch.stack([skin_normals(skin.rest_normals, skin.weights, R[f]) for f in range(5)]), atol=1e-5)


def test_module_matches_function(skin):
    R = pose_from_regions(n_frames=2)
    assert torch.equal(skin(R), lbs(skin.rest_vertices, skin.weights, skin.joints, skin.parents, R))


def test_normals_are_unit_and_follow_rigid_parts(skin):
    R = pose_from_regions(torch.tensor([[60.0, 0.0, 0.0]]))
    n = skin.normals(R)[0]
    assert torch.allclose(n.norm(dim=1), torch.ones(len(n)), atol=1e-5)
    head = part("nose")
    assert torch.allclose(n[head], skin.rest_normals[head] @ R[0, J["head"]].T, atol=1e-5)


def test_conventions_head_and_arms():
    head = torch.tensor([[20.0, -10.0, 5.0]])
    hands = torch.tensor([[10.0, 20.0, -30.0, 40.0, 0.0, 10.0, -15.0, 5.0, 25.0, 0.0, -50.0, 5.0]])
    R = pose_from_regions(head, hands)[0]
    E = lambda a: euler_to_matrix(torch.tensor(a), "YXZ")  # noqa: E731
    assert torch.allclose(R[J["head"]], E([20.0, -10.0, 5.0]), atol=1e-6)
    assert torch.allclose(R[J["neck"]] @ R[J["neck"]], R[J["head"]], atol=1e-5)  # half the head rotation
    assert torch.allclose(R[J["l_upperarm"]], E([10.0, 20.0, -30.0]), atol=1e-6)
    assert torch.allclose(R[J["l_forearm"]], E([10.0, 20.0, -30.0]) @ E([40.0, 0.0, 10.0]), atol=1e-6)
    assert torch.allclose(R[J["r_forearm"]], E([-15.0, 5.0, 25.0]) @ E([0.0, -50.0, 5.0]), atol=1e-6)
    assert torch.equal(R[J["l_hand"]], R[J["l_forearm"]]) and torch.equal(R[J["r_hand"]], R[J["r_forearm"]])
    for name in ("torso", "l_shoulder", "r_shoulder"):
        assert torch.equal(R[J[name]], torch.eye(3))


def test_positive_yaw_turns_the_nose_to_the_characters_left(skin):
    nose = part("nose")
    out = skin(pose_from_regions(torch.tensor([[0.0, 0.0, 0.0], [30.0, 0.0, 0.0], [0.0, 20.0, 0.0]])))
    tip = out[:, nose][:, out[0, nose, 2].argmax()]
    assert tip[1, 0] > tip[0, 0] + 0.03  # +yaw: toward +X, the character's left
    assert tip[2, 1] < tip[0, 1] - 0.02  # +pitch: chin down


def test_missing_hands_hang_down_and_missing_head_is_upright(skin):
    R = pose_from_regions(head=torch.zeros(3, 3))
    assert torch.allclose(R, pose_from_regions(torch.zeros(3, 3), torch.tensor(ARMS_DOWN).expand(3, 12)))
    out = skin(R)[0]
    for side in ("l_hand", "r_hand"):
        hand = out[part(side)].mean(0)
        assert hand[1] < 1.0  # below the waist line of the T-pose shoulders (y = 1.42)
    assert torch.allclose(pose_from_regions(hands=torch.zeros(2, 12))[:, J["head"]], torch.eye(3).expand(2, 3, 3))


def test_unknown_joints_follow_their_parent():
    names = ("torso", "neck", "head", "jaw")
    R = pose_from_regions(torch.tensor([[30.0, 0.0, 0.0]]), joint_names=names, parents=(-1, 0, 1, 2))
    assert R.shape == (1, 4, 3, 3)
    assert torch.equal(R[0, 3], R[0, 2])


def test_bad_input_raises():
    with pytest.raises(ValueError, match="head must be"):
        pose_from_regions(torch.zeros(2, 4))
    with pytest.raises(ValueError, match="hands must be"):
        pose_from_regions(hands=torch.zeros(2, 3))
    with pytest.raises(ValueError, match="different frame counts"):
        pose_from_regions(torch.zeros(2, 3), torch.zeros(3, 12))
    with pytest.raises(ValueError, match="n_frames"):
        pose_from_regions()
    with pytest.raises(ValueError, match="weights"):
        lbs(torch.zeros(3, 3), torch.ones(3, 2), torch.zeros(1, 3), [-1], torch.eye(3)[None, None])
    with pytest.raises(ValueError, match="parent"):
        joint_transforms(torch.zeros(2, 3), [1, -1], torch.eye(3).expand(1, 2, 3, 3))


def test_gradcheck():
    joints = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    v = torch.tensor([[1.5, 0.0, 0.0], [0.5, 0.2, 0.1]], dtype=torch.float64)
    w = torch.tensor([[0.2, 0.8], [0.7, 0.3]], dtype=torch.float64)
    angles = torch.tensor([[[10.0, 20.0, 30.0], [-5.0, 15.0, 40.0]]], dtype=torch.float64, requires_grad=True)
    torch.autograd.gradcheck(lambda a: lbs(v, w, joints, [-1, 0], euler_to_matrix(a)), (angles,))
    head = torch.tensor([[12.0, -7.0, 3.0]], dtype=torch.float64, requires_grad=True)
    hands = torch.randn(1, 12, dtype=torch.float64).mul(30).requires_grad_()
    torch.autograd.gradcheck(lambda h, a: pose_from_regions(h, a), (head, hands))


def test_parents_of_the_default_skeleton():
    assert len(PARENTS) == len(JOINT_NAMES)
    assert [JOINT_NAMES[p] for p in PARENTS[1:]] == ["torso", "neck", "torso", "l_shoulder", "l_upperarm", "l_forearm",
                                                     "torso", "r_shoulder", "r_upperarm", "r_forearm"]
