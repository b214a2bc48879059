"""The procedural character and bringing one's own mesh (no GL needed)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from render.mesh import JOINT_NAMES, Character, default_character, load_character, save_character
from render.skinning import LinearBlendSkinning, pose_from_regions
from torchgesture.errors import FormatError


@pytest.fixture(scope="module")
def character():
    return default_character()


def test_size_skeleton_and_weights(character):
    c = character
    assert 10_000 <= len(c.faces) <= 20_000
    assert c.joint_names == JOINT_NAMES and c.n_joints == 11
    assert c.weights.shape == (c.n_vertices, 11)
    assert (c.weights >= 0).all() and np.allclose(c.weights.sum(1), 1, atol=1e-6)
    assert c.colors.shape == (c.n_vertices, 4) and c.colors.dtype == np.float32
    assert 0 <= c.colors.min() and c.colors.max() <= 1


def test_canonical_t_pose(character):
    c = character
    v = c.vertices
    # faces +Z: the nose is the most forward part of the head; +X is the character's left hand
    assert v[c.parts["nose"], 2].max() > v[c.parts["head"], 2].max()
    assert v[c.parts["l_hand"], 0].min() > 0.7 and v[c.parts["r_hand"], 0].max() < -0.7
    # T-pose: the hands at shoulder height; the head on top
    assert abs(v[c.parts["l_hand"], 1].mean() - 1.42) < 0.02
    assert v[c.parts["head"], 1].max() == v[:, 1].max()
    # rigid parts are fully bound to their bone, the forearm mid-way to the forearm joint
    assert np.all(c.weights[c.parts["nose"], JOINT_NAMES.index("head")] == 1)
    assert np.all(c.weights[c.parts["r_forearm"], JOINT_NAMES.index("r_forearm")] > 0.99)


def test_normals_point_outwards(character):
    c = character
    for name, centre_axis in (("torso", (0, None, 0)), ("head", None)):
        idx = c.parts[name]
        p = c.vertices[idx].astype(np.float64)
        if centre_axis is None:
            d = p - p.mean(0)
        else:  # radial from the vertical axis
            d = p * np.array([1.0, 0.0, 1.0])
        cos = np.einsum("ij,ij->i", d, c.normals[idx]) / np.maximum(np.linalg.norm(d, axis=1), 1e-9)
        assert np.median(cos) > 0.8, name


def test_elbow_and_neck_bend_without_tearing(character):
    """Smooth weights spread a 90° bend over the blend band: no edge stretches much."""
    c = character
    skin = LinearBlendSkinning(c)
    hands = torch.tensor([[0, 0, 0, 0, 0, 0, 0, 0, 0, -90.0, 0, 0]])  # right elbow bent 90°
    head = torch.tensor([[0.0, 40.0, 0.0]])
    posed = skin(pose_from_regions(head, hands))[0].numpy()
    edges = np.concatenate([c.faces[:, [0, 1]], c.faces[:, [1, 2]], c.faces[:, [2, 0]]])
    rest_len = np.linalg.norm(c.vertices[edges[:, 0]] - c.vertices[edges[:, 1]], axis=1)
    posed_len = np.linalg.norm(posed[edges[:, 0]] - posed[edges[:, 1]], axis=1)
    assert (posed_len / np.maximum(rest_len, 1e-6)).max() < 2.0
    # ... and it did move the forearm a lot
    fore = c.parts["r_forearm"]
    assert np.linalg.norm(posed[fore] - c.vertices[fore], axis=1).mean() > 0.1


def test_save_load_round_trip(character, tmp_path):
    mesh, skin = save_character(character, tmp_path / "me.ply")
    assert skin.name == "me.skin.npz" and mesh.is_file()
    back = load_character(mesh)
    assert np.allclose(back.vertices, character.vertices, atol=1e-6)
    assert np.array_equal(back.faces, character.faces)
    assert np.allclose(back.weights, character.weights, atol=1e-6)
    assert back.joint_names == character.joint_names
    assert np.allclose(back.colors, character.colors, atol=1e-6)
    assert not list(tmp_path.glob(".*tmp"))  # no temporary files left


def test_load_without_colours_uses_the_mesh_colours(character, tmp_path):
    mesh, skin = save_character(character, tmp_path / "me.ply")
    data = dict(np.load(skin))
    del data["colors"]
    np.savez(skin, **data)
    back = load_character(mesh)
    assert np.allclose(back.colors, character.colors, atol=1 / 255)


def test_load_errors(character, tmp_path):
    mesh, skin = save_character(character, tmp_path / "me.ply")
    with pytest.raises(FormatError, match="skin weights npz"):
        load_character(mesh, skin=tmp_path / "missing.npz")
    data = dict(np.load(skin))
    np.savez(tmp_path / "short.npz", **{**data, "weights": data["weights"][:-5]})
    with pytest.raises(FormatError, match="weights must be"):
        load_character(mesh, skin=tmp_path / "short.npz")
    np.savez(tmp_path / "nojoints.npz", weights=data["weights"])
    with pytest.raises(FormatError, match="missing keys"):
        load_character(mesh, skin=tmp_path / "nojoints.npz")
    (tmp_path / "bad.ply").write_text("not a mesh")
    with pytest.raises(FormatError):
        load_character(tmp_path / "bad.ply", skin=skin)


def test_character_validation():
    v, f = np.zeros((3, 3)), np.array([[0, 1, 2]])
    ok = dict(vertices=v, faces=f, joints=np.zeros((1, 3)), parents=[-1], weights=np.ones((3, 1)),
              colors=np.full((3, 3), 200, np.uint8), joint_names=["root"])
    c = Character(**ok)
    assert np.allclose(c.colors[:, :3], 200 / 255) and np.all(c.colors[:, 3] == 1)
    assert np.allclose(Character(**{**ok, "weights": np.full((3, 1), 3.0)}).weights, 1)  # normalised
    for change, message in ((dict(faces=np.array([[0, 1, 3]])), "faces index"),
                            (dict(weights=np.zeros((3, 1))), "no skin weight"),
                            (dict(weights=-np.ones((3, 1))), "non-negative"),
                            (dict(parents=[0]), "parents"),
                            (dict(colors=np.zeros((2, 3))), "colors"),
                            (dict(joint_names=None), "joint_names")):
        with pytest.raises(ValueError, match=message):
            Character(**{**ok, **change})
