"""Rotation conventions and conversions (torchgesture.rotations)."""
from __future__ import annotations

import math

import pytest
import torch

from torchgesture.rotations import (
    REGION_ORDER, align_vectors, axis_angle_to_matrix, change_basis, euler_to_matrix, matrix_to_axis_angle,
    matrix_to_euler, matrix_to_quaternion, quaternion_slerp, quaternion_to_matrix,
)

ORDERS = ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"]
F64 = torch.float64


def _angles(n: int, seed: int = 0, middle: float = 85.0, dtype=F64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    a = (torch.rand(n, 3, generator=g, dtype=F64) * 2 - 1) * torch.tensor([179.0, middle, 179.0], dtype=F64)
    return a.to(dtype)


def _rotations(n: int, seed: int = 0, dtype=F64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return quaternion_to_matrix(torch.randn(n, 4, generator=g, dtype=F64)).to(dtype)


def _elementary(axis: str, degrees: float) -> torch.Tensor:
    return axis_angle_to_matrix(torch.tensor({"X": [1.0, 0, 0], "Y": [0, 1.0, 0], "Z": [0, 0, 1.0]}[axis], dtype=F64)
                                * math.radians(degrees))


@pytest.mark.parametrize("order", ORDERS)
def test_euler_is_the_intrinsic_product(order):
    a = torch.tensor([25.0, -40.0, 70.0], dtype=F64)
    expected = _elementary(order[0], 25.0) @ _elementary(order[1], -40.0) @ _elementary(order[2], 70.0)
    torch.testing.assert_close(euler_to_matrix(a, order), expected)


@pytest.mark.parametrize("order", ORDERS)
def test_euler_round_trip(order):
    a = _angles(200, seed=ORDERS.index(order))
    R = euler_to_matrix(a, order)
    torch.testing.assert_close(matrix_to_euler(R, order), a, atol=1e-8, rtol=0)
    # radians too
    torch.testing.assert_close(matrix_to_euler(euler_to_matrix(a.deg2rad(), order, degrees=False), order, degrees=False),
                               a.deg2rad(), atol=1e-10, rtol=0)


@pytest.mark.parametrize("order", ORDERS)
def test_matrix_round_trip_incl_gimbal_lock(order):
    R = _rotations(100, seed=7)
    torch.testing.assert_close(euler_to_matrix(matrix_to_euler(R, order), order), R, atol=1e-9, rtol=0)
    locked = euler_to_matrix(torch.tensor([[30.0, 90.0, 20.0], [-50.0, -90.0, 10.0]], dtype=F64), order)
    e = matrix_to_euler(locked, order)
    assert torch.isfinite(e).all() and (e[:, 1].abs() - 90).abs().max() < 1e-3
    torch.testing.assert_close(euler_to_matrix(e, order), locked, atol=1e-6, rtol=0)


def test_region_order_semantics():
    """yaw + turns forward to the left (+X), pitch + turns forward down, roll + tilts up to the right."""
    assert REGION_ORDER == "YXZ"
    fwd, up = torch.tensor([0.0, 0, 1]), torch.tensor([0.0, 1, 0])
    assert (euler_to_matrix(torch.tensor([30.0, 0, 0])) @ fwd)[0] > 0.4
    assert (euler_to_matrix(torch.tensor([0.0, 30, 0])) @ fwd)[1] < -0.4
    assert (euler_to_matrix(torch.tensor([0.0, 0, 30])) @ up)[0] < -0.4


def test_euler_bad_order_and_shape():
    with pytest.raises(ValueError, match="permutation"):
        euler_to_matrix(torch.zeros(3), "XXY")
    with pytest.raises(ValueError, match="permutation"):
        matrix_to_euler(torch.eye(3), "XY")
    with pytest.raises(ValueError, match="last dimension of 3"):
        euler_to_matrix(torch.zeros(4), "XYZ")


def test_quaternion_round_trip_and_sign():
    R = _rotations(300, seed=1)
    q = matrix_to_quaternion(R)
    assert q.shape == (300, 4) and (q[:, 0] >= 0).all()
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(300, dtype=F64))
    torch.testing.assert_close(quaternion_to_matrix(q), R, atol=1e-10, rtol=0)
    # 180° rotations (trace = -1) take the other branches of the conversion
    flips = torch.stack([_elementary(ax, 180.0) for ax in "XYZ"])
    torch.testing.assert_close(quaternion_to_matrix(matrix_to_quaternion(flips)), flips, atol=1e-10, rtol=0)
    # q and -q are the same rotation; unnormalised input is normalised
    torch.testing.assert_close(quaternion_to_matrix(-3 * q), R, atol=1e-10, rtol=0)


def test_axis_angle_round_trip():
    g = torch.Generator().manual_seed(2)
    axis = torch.nn.functional.normalize(torch.randn(200, 3, generator=g, dtype=F64), dim=-1)
    angle = torch.rand(200, 1, generator=g, dtype=F64) * (math.pi - 1e-3)
    v = axis * angle
    R = axis_angle_to_matrix(v)
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=F64).expand(200, 3, 3), atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(200, dtype=F64))
    torch.testing.assert_close(matrix_to_axis_angle(R), v, atol=1e-9, rtol=0)
    torch.testing.assert_close(axis_angle_to_matrix(torch.zeros(3, dtype=F64)), torch.eye(3, dtype=F64))
    torch.testing.assert_close(matrix_to_axis_angle(torch.eye(3, dtype=F64)), torch.zeros(3, dtype=F64))
    # a 90° turn about +Z takes +X to +Y (right-handed)
    torch.testing.assert_close(axis_angle_to_matrix(torch.tensor([0, 0, math.pi / 2], dtype=F64)) @ torch.tensor([1.0, 0, 0], dtype=F64),
                               torch.tensor([0.0, 1, 0], dtype=F64), atol=1e-12, rtol=0)


def test_slerp_endpoints_midpoint_and_shortest_path():
    q0 = matrix_to_quaternion(_elementary("Y", 10.0))
    q1 = matrix_to_quaternion(_elementary("Y", 70.0))
    torch.testing.assert_close(quaternion_slerp(q0, q1, 0.0), q0)
    torch.testing.assert_close(quaternion_slerp(q0, q1, 1.0), q1)
    torch.testing.assert_close(quaternion_to_matrix(quaternion_slerp(q0, q1, 0.5)), _elementary("Y", 40.0))
    # -q1 is the same rotation: slerp still takes the short way
    torch.testing.assert_close(quaternion_to_matrix(quaternion_slerp(q0, -q1, 0.25)), _elementary("Y", 25.0))
    # identical inputs (the near branch) and a batch of weights
    t = torch.tensor([0.0, 0.3, 1.0], dtype=F64)
    same = quaternion_slerp(q0.expand(3, 4), q0.expand(3, 4), t)
    torch.testing.assert_close(same, q0.expand(3, 4))
    batch = quaternion_slerp(q0.expand(3, 4), q1.expand(3, 4), t)
    for i in range(3):
        torch.testing.assert_close(batch[i], quaternion_slerp(q0, q1, float(t[i])))


def test_align_vectors_general_parallel_and_antiparallel():
    g = torch.Generator().manual_seed(3)
    a = torch.randn(50, 3, generator=g, dtype=F64)
    b = torch.randn(50, 3, generator=g, dtype=F64) * 4
    R = align_vectors(a, b)
    torch.testing.assert_close(torch.nn.functional.normalize(R @ a[..., None], dim=-2)[..., 0],
                               torch.nn.functional.normalize(b, dim=-1), atol=1e-10, rtol=0)
    # minimal: the rotation axis is perpendicular to both vectors
    axis = matrix_to_axis_angle(R)
    assert ((axis * a).sum(-1).abs() < 1e-8).all() and ((axis * b).sum(-1).abs() < 1e-8).all()
    x = torch.tensor([1.0, 0, 0], dtype=F64)
    torch.testing.assert_close(align_vectors(x, 3 * x), torch.eye(3, dtype=F64))
    for v in (x, torch.tensor([0.0, 1, 0], dtype=F64), torch.tensor([0.3, -0.2, 0.9], dtype=F64)):
        R = align_vectors(v, -v)
        torch.testing.assert_close(R @ v, -v, atol=1e-10, rtol=0)
        torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=F64), atol=1e-10, rtol=0)
        torch.testing.assert_close(torch.linalg.det(R), torch.tensor(1.0, dtype=F64))


def test_change_basis():
    B = euler_to_matrix(torch.tensor([0.0, 0, 90.0], dtype=F64), "XYZ")  # rows: the target axes
    R = _elementary("X", 30.0)
    C = change_basis(R, B)
    v = torch.tensor([0.2, -0.5, 0.7], dtype=F64)
    torch.testing.assert_close(C @ (B @ v), B @ (R @ v))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtypes_are_kept(dtype):
    a = _angles(20, middle=75.0, dtype=dtype)
    R = euler_to_matrix(a, "ZXY")
    assert R.dtype == dtype
    for out in (matrix_to_euler(R, "ZXY"), matrix_to_quaternion(R), matrix_to_axis_angle(R), axis_angle_to_matrix(a.deg2rad()),
                quaternion_to_matrix(matrix_to_quaternion(R)), align_vectors(a, a.flip(-1)),
                quaternion_slerp(matrix_to_quaternion(R), matrix_to_quaternion(R.flip(0)), 0.3)):
        assert out.dtype == dtype
    tol = 1e-2 if dtype == torch.float32 else 1e-8
    torch.testing.assert_close(matrix_to_euler(R, "ZXY"), a, atol=tol, rtol=0)


def test_batch_consistency():
    a = _angles(24, seed=5).reshape(2, 3, 4, 3)
    R = euler_to_matrix(a, "YZX")
    assert R.shape == (2, 3, 4, 3, 3)
    torch.testing.assert_close(R[1, 2], euler_to_matrix(a[1, 2], "YZX"))
    torch.testing.assert_close(matrix_to_euler(R, "YZX")[0, 1], matrix_to_euler(R[0, 1], "YZX"))
    q = matrix_to_quaternion(R)
    assert q.shape == (2, 3, 4, 4)
    torch.testing.assert_close(q[1, 0], matrix_to_quaternion(R[1, 0]))
    torch.testing.assert_close(matrix_to_axis_angle(R)[0, 2], matrix_to_axis_angle(R[0, 2]))
    v = a.deg2rad() / 3
    torch.testing.assert_close(axis_angle_to_matrix(v)[1], axis_angle_to_matrix(v[1]))
    torch.testing.assert_close(align_vectors(a, a.roll(1, -1))[0, 0], align_vectors(a[0, 0], a[0, 0].roll(1, -1)))


def test_gradcheck():
    a = _angles(3, seed=9, middle=70.0).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: euler_to_matrix(x, "ZXY"), (a,))
    assert torch.autograd.gradcheck(lambda x: matrix_to_euler(euler_to_matrix(x, "YXZ"), "YXZ"), (a,))
    v = (a.detach() / 100).requires_grad_(True)
    assert torch.autograd.gradcheck(axis_angle_to_matrix, (v,))
    # at and near the identity (the SMPL-X rest pose) the gradient is the rotation generators
    tiny = torch.tensor([[0.0, 0.0, 0.0], [1e-5, -2e-5, 3e-6]], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(axis_angle_to_matrix, (tiny,))
    q = torch.randn(3, 4, dtype=F64, generator=torch.Generator().manual_seed(1)).requires_grad_(True)
    assert torch.autograd.gradcheck(quaternion_to_matrix, (q,))
