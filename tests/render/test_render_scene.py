"""Offscreen rendering: frames, silhouettes that move with the features, the yaw sign in the
image, a reference silhouette, and renderer lifetime (many renderers, other threads)."""
from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from render.mesh import Character, default_character
from render.skinning import ARMS_DOWN

from render_reference import REFERENCE, SIZE, silhouette


def changed(a: np.ndarray, b: np.ndarray, threshold: int = 30) -> np.ndarray:
    return np.abs(a.astype(int) - b.astype(int)).max(axis=2) > threshold


def bbox(points: np.ndarray, margin: float) -> tuple[float, float, float, float]:
    return points[:, 0].min() - margin, points[:, 1].min() - margin, points[:, 0].max() + margin, points[:, 1].max() + margin


def inside(mask: np.ndarray, box) -> float:
    """Fraction of the mask's pixels whose centres fall inside the box."""
    ys, xs = np.nonzero(mask)
    x0, y0, x1, y1 = box
    return float(np.mean((xs + 0.5 >= x0) & (xs + 0.5 <= x1) & (ys + 0.5 >= y0) & (ys + 0.5 <= y1)))


def posed(renderer, head=None, hands=None) -> np.ndarray:
    """``(V, 3)`` posed vertices for one frame of features."""
    return renderer.skin(renderer.pose(head, hands, n_frames=1))[0].numpy()


def frame(renderer, head=None, hands=None) -> np.ndarray:
    return next(renderer.render_regions(head, hands, n_frames=1))


@pytest.fixture(scope="module")
def flat(gl):
    """A renderer with exact colours: unlit, white background, a grey body and a pure red nose."""
    from render.scene import Lighting, Renderer

    c = default_character()
    colors = np.full((c.n_vertices, 3), 0.5, np.float32)
    colors[c.parts["nose"]] = (1.0, 0.0, 0.0)
    plain = Character(c.vertices, c.faces, c.joints, c.parents, c.weights, colors, parts=c.parts)
    with Renderer(size=(200, 150), character=plain, background=(1.0, 1.0, 1.0), antialias=0,
                  lighting=Lighting(ambient=1.0, key=(0, 0, 0), fill=(0, 0, 0), specular=0.0)) as r:
        yield r


def nose_centroid(renderer, head, hands=None) -> np.ndarray:
    f = frame(renderer, head, hands).astype(int)
    mask = (f[..., 0] > 200) & (f[..., 1] < 60) & (f[..., 2] < 60)
    assert mask.sum() >= 3, "the nose is not visible"
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean() + 0.5, ys.mean() + 0.5])


def image_left(renderer, point) -> np.ndarray:
    """The image direction of the character's left (+X) at a point (depends on the camera)."""
    p = renderer.project([point, np.asarray(point) + [0.05, 0.0, 0.0]])
    return p[1] - p[0]


def test_frame_format(renderer):
    f = frame(renderer)
    assert f.shape == (120, 160, 3) and f.dtype == np.uint8 and f.flags.c_contiguous
    assert np.array_equal(f[0, 0], [240, 242, 247]) and np.array_equal(f[-1, -1], f[0, 0])  # background
    assert changed(f, np.broadcast_to(f[0, 0], f.shape)).mean() > 0.05  # the character is there


def test_head_silhouette_moves_with_yaw(renderer):
    c = renderer.character
    yaw = torch.tensor([[45.0, 0.0, 0.0]])
    diff = changed(frame(renderer), frame(renderer, head=yaw))
    assert diff.sum() > 20
    head = np.concatenate([renderer.project(posed(renderer, head=h)[c.parts[p]])
                           for h in (None, yaw) for p in ("head", "nose", "jaw", "l_ear", "r_ear", "neck")])
    assert inside(diff, bbox(head, margin=2)) > 0.97  # everything that changed is the head and its neck


def test_right_forearm_moves_with_the_elbow_angle(renderer):
    c = renderer.character
    rest = torch.tensor([ARMS_DOWN])
    bent = rest.clone()
    bent[0, 9] -= 70.0  # right forearm yaw
    diff = changed(frame(renderer, hands=rest), frame(renderer, hands=bent))
    assert diff.sum() > 20
    arm = np.concatenate([renderer.project(posed(renderer, hands=h)[c.parts[p]])
                          for h in (rest, bent) for p in ("r_forearm", "r_hand", "r_thumb")])
    assert inside(diff, bbox(arm, margin=3)) > 0.95
    left = renderer.project(posed(renderer, hands=rest)[c.parts["l_hand"]])
    assert inside(diff, bbox(left, margin=0)) == 0.0


def test_projection_matches_the_image(flat):
    c = flat.character
    seen = nose_centroid(flat, torch.zeros(1, 3))
    nose = flat.project(c.vertices[c.parts["nose"]])
    front = nose[c.vertices[c.parts["nose"], 2] > 0.115]  # the visible half of the nose
    assert np.linalg.norm(seen - front.mean(0)) < 3.0


def test_positive_yaw_turns_the_nose_toward_the_characters_left(flat):
    c = flat.character
    before = nose_centroid(flat, torch.zeros(1, 3))
    after = nose_centroid(flat, torch.tensor([[30.0, 0.0, 0.0]]))
    left = image_left(flat, c.vertices[c.parts["nose"]].mean(0))
    moved = after - before
    assert np.linalg.norm(moved) > 2
    assert moved @ left / (np.linalg.norm(moved) * np.linalg.norm(left)) > 0.7


def test_bvh_head_turn_moves_the_nose_as_in_the_source_skeleton(flat, bandai1):
    """A Bandai take whose head is turned with one of its BVH rotation channels: the rendered nose
    moves to the same side (the character's left or right) as the face of the source skeleton."""
    bvh = pytest.importorskip("torchgesture.io.bvh")
    data = bvh.load_bvh(sorted(bandai1.glob("*bye_normal*.bvh"))[0])
    rig = bvh.region_rig(data)
    motion = torch.as_tensor(data.motion[:1].copy())
    h = rig.joints["head"]
    G0, P0 = bvh.forward_kinematics(data, motion)
    left = P0[0, rig.joints["l_upperarm"]] - P0[0, rig.joints["r_upperarm"]]
    up = P0[0, rig.joints["head"]] - P0[0, rig.joints["torso"]]
    face = torch.linalg.cross(left, up)  # left × up = forward in a right-handed frame
    face_in_head = G0[0, h].T @ face

    def turned(channel: str) -> tuple[torch.Tensor, float]:
        m = motion.clone()
        m[0, data.channel_start[h] + data.joints[h].channels.index(channel)] += 25.0
        G1, _ = bvh.forward_kinematics(data, m)
        return m, float((G1[0, h] @ face_in_head - face) @ left / (left.norm() * face.norm()))

    # the channel that turns the face sideways the most is this skeleton's head yaw (or its negative)
    m, sideways = max((turned(c) for c in ("Xrotation", "Yrotation", "Zrotation")), key=lambda t: abs(t[1]))
    assert abs(sideways) > 0.2
    feats = [bvh.bvh_region_features(data, rig, x) for x in (motion, m)]
    before, after = (nose_centroid(flat, f["head"].float(), f["hands"].float()) for f in feats)
    nose = posed(flat, feats[0]["head"].float())[flat.character.parts["nose"]].mean(0)
    rendered = float((after - before) @ image_left(flat, nose))
    assert np.sign(rendered) == np.sign(sideways)


def test_reference_silhouette(gl):
    """Compare with a stored mask, tolerant of back-end anti-aliasing differences (IoU)."""
    from PIL import Image

    from render.scene import Renderer

    reference = np.asarray(Image.open(REFERENCE)).astype(bool)
    with Renderer(size=SIZE) as r:
        mask = silhouette(r)
    assert mask.shape == reference.shape
    iou = (mask & reference).sum() / (mask | reference).sum()
    assert iou > 0.93, f"silhouette IoU {iou:.3f} (regenerate with tests/render/render_reference.py after an intended change)"


def test_many_renderers_in_one_process(renderer, gl):
    from render.scene import Renderer

    before = frame(renderer)
    others = []
    for k in range(6):
        r = Renderer(size=(64 + 8 * k, 48))
        assert frame(r).shape == (48, 64 + 8 * k, 3)
        if k % 2:
            others.append(r)  # some stay open while later ones are created and closed
        else:
            r.close()
    a = frame(others[0])
    for r in others:
        r.close()
    with Renderer(size=(64 + 8, 48)) as again:
        assert np.array_equal(frame(again), a)
    assert np.array_equal(frame(renderer), before)  # the shared renderer survived it all


def test_render_from_another_thread(renderer):
    here = frame(renderer)
    out = {}
    thread = threading.Thread(target=lambda: out.setdefault("frame", frame(renderer)))
    thread.start()
    thread.join(timeout=60)
    assert np.array_equal(out["frame"], here)
    assert np.array_equal(frame(renderer), here)


def test_antialiasing_softens_edges(gl):
    from render.scene import Renderer

    frames = []
    for samples in (0, 4):
        with Renderer(size=(96, 72), antialias=samples) as r:
            frames.append(frame(r))
    sharp, smooth = (len(np.unique(f.reshape(-1, 3), axis=0)) for f in frames)
    assert smooth > sharp
    with pytest.raises(ValueError, match="MSAA"):
        Renderer(size=(32, 24), antialias=3)


def test_batches_and_bad_input(renderer):
    feats = torch.tensor([[0.0, 0.0, 0.0], [30.0, 0.0, 0.0], [0.0, 20.0, 0.0]])
    batched = list(renderer.render_regions(feats, batch=2))
    assert len(batched) == 3
    assert all(np.array_equal(b, frame(renderer, feats[i:i + 1])) for i, b in enumerate(batched))
    with pytest.raises(ValueError, match="vertex data"):
        renderer.render_data(np.zeros((5, 7), np.float32))
    with pytest.raises(ValueError, match="size"):
        type(renderer)(size=(0, 10))


def test_shader_programs_are_reused(renderer):
    """One compiled program for all frames (with OSMesa, a cache keyed on a ctypes pointer missed
    every frame and leaked a program per frame until render.compat patched the context id)."""
    for _ in range(3):
        frame(renderer)
    programs = renderer._offscreen._renderer._program_cache._program_cache
    assert len(programs) == 1
    assert isinstance(renderer.gl_renderer, str) and renderer.gl_renderer


def test_closed_renderer_raises(gl):
    from render.scene import Renderer

    r = Renderer(size=(32, 24))
    r.close()
    r.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        frame(r)
