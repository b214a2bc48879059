"""Region features → joint rotations → skinned vertices (linear blend skinning), batched in torch.

Conventions (:mod:`torchgesture.rotations`, ``docs/architecture.md``): a region feature is the
Euler ``"YXZ"`` angles, in degrees, of a *relative* joint rotation expressed in the canonical
frame, with zero = the T-pose. The torso is the fixed root, so the *global* rotations are::

    head        = E(head)                        neck = half of E(head) (same axis, half angle)
    l_upperarm  = E(l_upperarm)                  l_forearm = E(l_upperarm) @ E(l_forearm)
    r_upperarm  = E(r_upperarm)                  r_forearm = E(r_upperarm) @ E(r_forearm)
    l_hand, r_hand = their forearm's             torso, shoulders = identity

where ``E = euler_to_matrix(·, "YXZ")``. Splitting the head rotation over the neck (half) and the
head (all of it) bends the neck smoothly; the head's orientation is exactly ``E(head)``.

A missing region is posed at rest: the head upright; the arms, which would otherwise stand out
in a T, hang down with the elbows a little bent (:data:`ARMS_DOWN`: upper-arm roll -80° left /
+80° right, forearm roll -20° / +20°; roll + tilts toward the character's right, so the left arm
(+X) goes down with a negative roll). This is the neutral pose ``torchgesture.io.bvh.write_bvh``
keeps for a region it is not given, so both agree.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from torchgesture.rotations import euler_to_matrix, matrix_to_quaternion, quaternion_to_matrix

from .mesh import JOINT_NAMES, PARENTS

__all__ = ["ARMS_DOWN", "pose_from_regions", "joint_transforms", "lbs", "skin_normals", "LinearBlendSkinning"]

#: The hands features of the rest pose used when a motion has no hands region (arms down).
ARMS_DOWN = (0.0, 0.0, -80.0, 0.0, 0.0, -20.0, 0.0, 0.0, 80.0, 0.0, 0.0, 20.0)


def _frames(head, hands, n_frames) -> int:
    lengths = {x.shape[0] for x in (head, hands) if x is not None}
    if len(lengths) > 1:
        raise ValueError(f"head and hands have different frame counts: {sorted(lengths)}")
    if lengths:
        return lengths.pop()
    if n_frames is None:
        raise ValueError("give head, hands or n_frames")
    return int(n_frames)


def pose_from_regions(head: torch.Tensor | None = None, hands: torch.Tensor | None = None, *,
                      joint_names: Sequence[str] = JOINT_NAMES, parents: Sequence[int] = PARENTS,
                      n_frames: int | None = None, rest_hands: Sequence[float] = ARMS_DOWN) -> torch.Tensor:
    """Global joint rotations from the region features.

    Args:
        head: ``(F, 3)`` yaw, pitch, roll of the head relative to the torso (degrees), or None.
        hands: ``(F, 12)`` ``l_upperarm, l_forearm, r_upperarm, r_forearm`` × (yaw, pitch, roll),
            or None (then ``rest_hands`` for every frame).
        joint_names: the skeleton's joints; those named as in :data:`~render.mesh.JOINT_NAMES`
            are driven, any other joint takes its parent's rotation (it follows rigidly).
        parents: parent index per joint (-1 for the root), parents first.
        n_frames: the frame count when both regions are None.

    Returns:
        ``(F, J, 3, 3)`` rotations in the canonical frame (identity = the T-pose).

    >>> R = pose_from_regions(torch.tensor([[90.0, 0.0, 0.0]]), torch.zeros(1, 12))
    >>> (R[0, JOINT_NAMES.index("head")] @ torch.tensor([0.0, 0.0, 1.0])).round(decimals=4) + 0.0  # +yaw: nose to +X
    tensor([1., 0., 0.])
    >>> pose_from_regions(n_frames=5).shape
    torch.Size([5, 11, 3, 3])
    """
    F = _frames(head, hands, n_frames)
    names = list(joint_names)
    if len(parents) != len(names):
        raise ValueError(f"parents ({len(parents)}) and joint_names ({len(names)}) differ in length")
    ref = next((x for x in (head, hands) if x is not None), None)
    dtype = ref.dtype if ref is not None and ref.is_floating_point() else torch.float32
    device = ref.device if ref is not None else None
    if head is not None and (head.ndim != 2 or head.shape[1] != 3):
        raise ValueError(f"head must be (F, 3), got {tuple(head.shape)}")
    if hands is not None and (hands.ndim != 2 or hands.shape[1] != 12):
        raise ValueError(f"hands must be (F, 12), got {tuple(hands.shape)}")
    if hands is None:
        hands = torch.as_tensor(rest_hands, dtype=dtype, device=device).expand(F, 12)
    head = torch.zeros(F, 3, dtype=dtype, device=device) if head is None else head.to(dtype)
    hands = hands.to(dtype)

    E = euler_to_matrix(torch.cat([head[:, None], hands.reshape(F, 4, 3)], dim=1), "YXZ")  # (F, 5, 3, 3)
    driven = {
        "head": E[:, 0],
        # half the rotation: the quaternion (1 + q)/|1 + q| (q has w >= 0, so this never degenerates)
        "neck": quaternion_to_matrix(matrix_to_quaternion(E[:, 0]) + E.new_tensor([1.0, 0.0, 0.0, 0.0])),
        "l_upperarm": E[:, 1], "l_forearm": E[:, 1] @ E[:, 2],
        "r_upperarm": E[:, 3], "r_forearm": E[:, 3] @ E[:, 4],
    }
    driven["l_hand"], driven["r_hand"] = driven["l_forearm"], driven["r_forearm"]
    eye = torch.eye(3, dtype=dtype, device=device).expand(F, 3, 3)
    out: list[torch.Tensor] = []
    for j, name in enumerate(names):
        p = int(parents[j])
        if name in driven:
            out.append(driven[name])
        elif name in JOINT_NAMES or p < 0:  # torso, shoulders, or an unnamed root
            out.append(eye)
        else:
            if p >= j:
                raise ValueError(f"joint {name!r} comes before its parent {p}")
            out.append(out[p])
    return torch.stack(out, dim=1)


def _check_parents(parents, J: int) -> list[int]:
    parents = [int(p) for p in parents]
    if len(parents) != J:
        raise ValueError(f"parents has {len(parents)} entries for {J} joints")
    for j, p in enumerate(parents):
        if p >= j or (p < 0 and j != 0):
            raise ValueError(f"parents must list the root first and each parent before its child; joint {j} has parent {p}")
    return parents


def joint_transforms(joint_rest_positions: torch.Tensor, parents: Sequence[int],
                     global_rotations: torch.Tensor) -> torch.Tensor:
    """``(F, J, 3, 4)`` affine maps ``x → R_j x + b_j`` taking rest positions to posed ones.

    Each joint is carried by its parent: ``t_j = t_p + R_p (p_j - p_p)``, ``b_j = t_j - R_j p_j``.
    """
    p = joint_rest_positions.to(global_rotations.dtype)
    R = global_rotations
    J = p.shape[0]
    parents = _check_parents(parents, J)
    if R.shape[-3:] != (J, 3, 3):
        raise ValueError(f"global_rotations must be (F, {J}, 3, 3), got {tuple(R.shape)}")
    t: list[torch.Tensor] = []
    for j, parent in enumerate(parents):
        if parent < 0:
            t.append(p[j].expand(R.shape[:-3] + (3,)))
        else:
            t.append(t[parent] + (R[..., parent, :, :] @ (p[j] - p[parent])[:, None])[..., 0])
    t = torch.stack(t, dim=-2)  # (F, J, 3)
    b = t - (R @ p[:, :, None])[..., 0]
    return torch.cat([R, b[..., None]], dim=-1)


def lbs(rest_vertices: torch.Tensor, weights: torch.Tensor, joint_rest_positions: torch.Tensor,
        parents: Sequence[int], global_rotations: torch.Tensor) -> torch.Tensor:
    """Linear blend skinning: ``v' = Σ_j w_vj (R_j (v - p_j) + t_j)``.

    Args:
        rest_vertices: ``(V, 3)`` rest positions.
        weights: ``(V, J)`` skin weights (rows sum to 1).
        joint_rest_positions: ``(J, 3)``.
        parents: ``J`` parent indices (-1 for the root), parents first.
        global_rotations: ``(F, J, 3, 3)`` (or ``(J, 3, 3)`` for one frame), e.g. from
            :func:`pose_from_regions`.

    Returns:
        ``(F, V, 3)`` posed vertices (``(V, 3)`` for unbatched rotations).

    >>> v = torch.tensor([[1.0, 0.0, 0.0]]); w = torch.ones(1, 1)
    >>> R = euler_to_matrix(torch.tensor([[[0.0, 0.0, 90.0]]]))  # one frame, one joint at the origin
    >>> lbs(v, w, torch.zeros(1, 3), [-1], R).round(decimals=4) + 0.0  # + 0.0: no negative zeros
    tensor([[[0., 1., 0.]]])
    """
    single = global_rotations.ndim == 3
    R = global_rotations[None] if single else global_rotations
    if rest_vertices.ndim != 2 or rest_vertices.shape[1] != 3:
        raise ValueError(f"rest_vertices must be (V, 3), got {tuple(rest_vertices.shape)}")
    V, J = rest_vertices.shape[0], joint_rest_positions.shape[0]
    if weights.shape != (V, J):
        raise ValueError(f"weights must be (V, J) = ({V}, {J}), got {tuple(weights.shape)}")
    A = joint_transforms(joint_rest_positions, parents, R)  # (F, J, 3, 4)
    F = A.shape[0]
    M = (weights.to(A.dtype) @ A.reshape(F, J, 12)).reshape(F, V, 3, 4)  # blended per-vertex affine map
    v = rest_vertices.to(A.dtype)
    out = torch.einsum("fvab,vb->fva", M[..., :3], v) + M[..., 3]
    return out[0] if single else out


def skin_normals(rest_normals: torch.Tensor, weights: torch.Tensor, global_rotations: torch.Tensor) -> torch.Tensor:
    """Normals under LBS: the blended rotation ``Σ_j w_vj R_j`` applied to each normal, renormalised.

    Args:
        rest_normals: ``(V, 3)``; weights ``(V, J)``; global_rotations ``(F, J, 3, 3)`` or ``(J, 3, 3)``.

    Returns:
        ``(F, V, 3)`` unit normals (``(V, 3)`` for unbatched rotations).

    >>> n = skin_normals(torch.tensor([[0.0, 0.0, 1.0]]), torch.ones(1, 1), torch.eye(3)[None])
    >>> n
    tensor([[0., 0., 1.]])
    """
    single = global_rotations.ndim == 3
    R = global_rotations[None] if single else global_rotations
    F, J = R.shape[:2]
    V = rest_normals.shape[0]
    B = (weights.to(R.dtype) @ R.reshape(F, J, 9)).reshape(F, V, 3, 3)
    n = torch.einsum("fvab,vb->fva", B, rest_normals.to(R.dtype))
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return n[0] if single else n


class LinearBlendSkinning(nn.Module):
    """:func:`lbs` (and :func:`skin_normals`) for one character, its arrays held as buffers.

    >>> from render.mesh import default_character
    >>> skin = LinearBlendSkinning(default_character())
    >>> skin(pose_from_regions(n_frames=2)).shape == (2, default_character().n_vertices, 3)
    True
    """

    def __init__(self, character):
        super().__init__()
        self.register_buffer("rest_vertices", torch.as_tensor(character.vertices.copy()))
        self.register_buffer("rest_normals", torch.as_tensor(character.normals.copy()))
        self.register_buffer("weights", torch.as_tensor(character.weights.copy()))
        self.register_buffer("joints", torch.as_tensor(character.joints.copy()))
        self.parents = [int(p) for p in character.parents]
        self.joint_names = tuple(character.joint_names)

    def pose(self, head: torch.Tensor | None = None, hands: torch.Tensor | None = None, **kwargs) -> torch.Tensor:
        """:func:`pose_from_regions` for this character's skeleton."""
        return pose_from_regions(head, hands, joint_names=self.joint_names, parents=self.parents, **kwargs)

    def forward(self, global_rotations: torch.Tensor) -> torch.Tensor:
        return lbs(self.rest_vertices, self.weights, self.joints, self.parents, global_rotations)

    def normals(self, global_rotations: torch.Tensor) -> torch.Tensor:
        return skin_normals(self.rest_normals, self.weights, global_rotations)
