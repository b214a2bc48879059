"""Rotation conventions and conversions (Euler ↔ matrix ↔ quaternion ↔ axis-angle, slerp).

All functions are batched over leading dimensions and work on float32/float64 tensors.

Conventions used throughout torchgesture
-----------------------------------------
* The **canonical character frame** is right-handed: ``+X`` = the character's left,
  ``+Y`` = up, ``+Z`` = forward (the direction the character faces). SMPL-X uses this frame.
* An Euler order string such as ``"ZXY"`` means the *intrinsic* product
  ``R = R_Z(a0) @ R_X(a1) @ R_Y(a2)`` — the BVH convention, where the channels
  ``Zrotation Xrotation Yrotation`` give ``a0, a1, a2``.
* Region features are Euler angles in the canonical frame in the order ``"YXZ"``:
  **yaw** about up (+ = turn to the character's left), **pitch** about the left axis
  (+ = chin/limb down, i.e. forward-down), **roll** about forward (+ = tilt to the character's
  right). They are in **degrees** on disk and in :class:`~torchgesture.io.Session`.
"""
from __future__ import annotations

import torch

__all__ = [
    "REGION_ORDER",
    "euler_to_matrix",
    "matrix_to_euler",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "matrix_to_quaternion",
    "quaternion_to_matrix",
    "quaternion_slerp",
    "align_vectors",
    "change_basis",
]

#: Euler order of every region feature (yaw, pitch, roll).
REGION_ORDER = "YXZ"

_AXIS = {"X": 0, "Y": 1, "Z": 2}


def _check_order(order: str) -> tuple[int, int, int]:
    order = order.upper()
    if len(order) != 3 or sorted(order) != ["X", "Y", "Z"]:
        raise ValueError(f"Euler order must be a permutation of 'XYZ', got {order!r}")
    return tuple(_AXIS[c] for c in order)  # type: ignore[return-value]


def _elementary(axis: int, angle: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(angle), torch.zeros_like(angle)
    if axis == 0:
        rows = (one, zero, zero, zero, c, -s, zero, s, c)
    elif axis == 1:
        rows = (c, zero, s, zero, one, zero, -s, zero, c)
    else:
        rows = (c, -s, zero, s, c, zero, zero, zero, one)
    return torch.stack(rows, dim=-1).reshape(angle.shape + (3, 3))


def euler_to_matrix(angles: torch.Tensor, order: str = REGION_ORDER, degrees: bool = True) -> torch.Tensor:
    """Intrinsic Euler angles to rotation matrices.

    Args:
        angles: ``(..., 3)`` angles ``a0, a1, a2`` for the axes of ``order``.
        order: e.g. ``"ZXY"`` for ``R = R_Z(a0) R_X(a1) R_Y(a2)``.
        degrees: angles in degrees (default) or radians.

    Returns:
        ``(..., 3, 3)`` rotation matrices.

    >>> R = euler_to_matrix(torch.tensor([90.0, 0.0, 0.0]), "YXZ")
    >>> (R @ torch.tensor([0.0, 0.0, 1.0])).round(decimals=4)  # yaw +90: forward turns to the left
    tensor([1., 0., 0.])
    """
    axes = _check_order(order)
    if angles.shape[-1] != 3:
        raise ValueError(f"angles must have a last dimension of 3, got shape {tuple(angles.shape)}")
    a = torch.deg2rad(angles) if degrees else angles
    R = _elementary(axes[0], a[..., 0])
    R = R @ _elementary(axes[1], a[..., 1])
    return R @ _elementary(axes[2], a[..., 2])


def matrix_to_euler(R: torch.Tensor, order: str = REGION_ORDER, degrees: bool = True) -> torch.Tensor:
    """Rotation matrices to intrinsic Euler angles, the inverse of :func:`euler_to_matrix`.

    The middle angle lies in ``[-90°, 90°]``; the outer two in ``(-180°, 180°]``.

    Args:
        R: ``(..., 3, 3)`` rotation matrices.
        order: Euler order (see :func:`euler_to_matrix`).

    Returns:
        ``(..., 3)`` angles.

    >>> a = torch.tensor([[10.0, -20.0, 30.0]], dtype=torch.float64)
    >>> matrix_to_euler(euler_to_matrix(a, "ZXY"), "ZXY")
    tensor([[ 10., -20.,  30.]], dtype=torch.float64)
    """
    i, j, k = _check_order(order)
    # parity of the permutation (i, j, k) of (0, 1, 2)
    sign = 1.0 if (i, j, k) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1.0
    middle = torch.asin(torch.clamp(sign * R[..., i, k], -1.0, 1.0))
    first = torch.atan2(-sign * R[..., j, k], R[..., k, k])
    last = torch.atan2(-sign * R[..., i, j], R[..., i, i])
    # gimbal lock: cos(middle) ~ 0, put all of the rotation into the first angle
    locked = R[..., i, k].abs() > 1.0 - 1e-7
    if locked.any():
        first_locked = torch.atan2(sign * R[..., k, j], R[..., j, j])
        first = torch.where(locked, first_locked, first)
        last = torch.where(locked, torch.zeros_like(last), last)
    out = torch.stack([first, middle, last], dim=-1)
    return torch.rad2deg(out) if degrees else out


def axis_angle_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """Axis-angle vectors (radians, as in SMPL-X) to rotation matrices (Rodrigues).

    ``R = I + a K + b K²`` with ``K`` the cross-product matrix of ``rotvec`` itself,
    ``a = sin θ / θ`` and ``b = (1 - cos θ) / θ²``; near ``θ = 0`` their Taylor series keep the
    result and its gradient exact (the identity's gradient is the rotation generators, not zero).

    >>> axis_angle_to_matrix(torch.zeros(2, 3)).shape
    torch.Size([2, 3, 3])
    """
    theta2 = (rotvec * rotvec).sum(-1, keepdim=True)
    small = theta2 < 1e-8
    # sqrt of a placeholder where small, so no inf gradient leaks through torch.where
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, 2 * (torch.sin(theta / 2) / theta) ** 2)
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(rotvec.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand_as(K)
    return eye + a[..., None] * K + b[..., None] * (K @ K)


def matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices to unit quaternions ``(w, x, y, z)`` with ``w >= 0``.

    >>> matrix_to_quaternion(torch.eye(3))
    tensor([1., 0., 0., 0.])
    """
    m = R
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    # four candidate forms; pick the numerically largest denominator per element
    cand = torch.stack(
        [
            torch.stack([1 + trace, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            torch.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
            torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], m[..., 1, 2] + m[..., 2, 1]], -1),
            torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1),
        ],
        dim=-2,
    )
    diag = torch.stack([1 + trace, 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                        1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1)
    best = diag.argmax(dim=-1)
    q = torch.gather(cand, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Quaternions ``(w, x, y, z)`` (normalised here) to rotation matrices.

    >>> quaternion_to_matrix(torch.tensor([1.0, 0.0, 0.0, 0.0]))
    tensor([[1., 0., 0.],
            [0., 1., 0.],
            [0., 0., 1.]])
    """
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    R = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices to axis-angle vectors (radians), the inverse of :func:`axis_angle_to_matrix`.

    >>> v = torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)
    >>> torch.allclose(matrix_to_axis_angle(axis_angle_to_matrix(v)), v)
    True
    """
    q = matrix_to_quaternion(R)
    sin_half = q[..., 1:].norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(sin_half, q[..., :1])
    scale = torch.where(sin_half < 1e-12, torch.full_like(sin_half, 2.0), angle / sin_half.clamp_min(1e-12))
    return q[..., 1:] * scale


def quaternion_slerp(q0: torch.Tensor, q1: torch.Tensor, t: torch.Tensor | float) -> torch.Tensor:
    """Spherical linear interpolation between unit quaternions (shortest path).

    Args:
        q0, q1: ``(..., 4)`` unit quaternions ``(w, x, y, z)``.
        t: interpolation weight(s), broadcastable to ``(...,)``; 0 gives ``q0``, 1 gives ``q1``.

    >>> q0 = torch.tensor([1.0, 0.0, 0.0, 0.0]); q1 = torch.tensor([0.0, 0.0, 1.0, 0.0])
    >>> quaternion_slerp(q0, q1, 0.5).round(decimals=4)
    tensor([0.7071, 0.0000, 0.7071, 0.0000])
    """
    t = torch.as_tensor(t, dtype=q0.dtype, device=q0.device)
    dot = (q0 * q1).sum(-1)
    q1 = torch.where(dot[..., None] < 0, -q1, q1)
    dot = dot.abs().clamp(max=1.0)
    theta = torch.acos(dot)
    sin_theta = torch.sin(theta)
    near = sin_theta < 1e-6
    safe = torch.where(near, torch.ones_like(sin_theta), sin_theta)
    w0 = torch.where(near, 1 - t, torch.sin((1 - t) * theta) / safe)
    w1 = torch.where(near, t * torch.ones_like(theta), torch.sin(t * theta) / safe)
    q = w0[..., None] * q0 + w1[..., None] * q1
    return q / q.norm(dim=-1, keepdim=True)


def align_vectors(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The minimal rotation ``R`` with ``R @ a ∝ b`` (both ``(..., 3)``, any length).

    >>> R = align_vectors(torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]))
    >>> (R @ torch.tensor([1.0, 0.0, 0.0])).round(decimals=4)
    tensor([0., 1., 0.])
    """
    a = a / a.norm(dim=-1, keepdim=True)
    b = b / b.norm(dim=-1, keepdim=True)
    axis = torch.cross(a, b, dim=-1)
    sin = axis.norm(dim=-1, keepdim=True)
    cos = (a * b).sum(-1, keepdim=True)
    angle = torch.atan2(sin, cos)
    # antiparallel: rotate by pi about any axis orthogonal to a
    ortho = torch.cross(a, torch.tensor([1.0, 0.0, 0.0], dtype=a.dtype, device=a.device).expand_as(a), dim=-1)
    ortho = torch.where(ortho.norm(dim=-1, keepdim=True) < 1e-6,
                        torch.cross(a, torch.tensor([0.0, 1.0, 0.0], dtype=a.dtype, device=a.device).expand_as(a), dim=-1), ortho)
    axis = torch.where(sin < 1e-8, ortho, axis)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    return axis_angle_to_matrix(axis * angle)


def change_basis(R: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """Express rotations ``R`` given in a source frame in the frame whose axes are the rows of ``B``.

    ``B`` is ``(3, 3)`` orthonormal; row 0/1/2 are the target frame's x/y/z axes in source
    coordinates. Returns ``B @ R @ B.T``.

    >>> change_basis(torch.eye(3), torch.eye(3)).shape
    torch.Size([3, 3])
    """
    return B @ R @ B.transpose(-1, -2)
