"""Soft DTAK: the gamma -> 0 limit is DTAK, exact gradients, batches, padding, errors."""
from __future__ import annotations

import itertools
import math

import pytest
import torch

from torchgesture.dtak import cdist_dtak, dtak, gaussian_frame_kernel
from torchgesture.soft_dtak import (
    SoftDTAK,
    soft_cdist_dtak,
    soft_dtak,
    soft_dtak_from_kernel,
)


def _batch(seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(5, 9, 3, generator=g, dtype=dtype).cumsum(1) / 3
    y = torch.randn(4, 7, 3, generator=g, dtype=dtype).cumsum(1) / 3
    return x, y, torch.tensor([9, 4, 1, 6, 8]), torch.tensor([7, 1, 5, 3])


@pytest.mark.parametrize("gamma", [1.0, 0.1, 0.01, 1e-3, 1e-5])
def test_bounded_by_dtak_and_converges(gamma):
    x, y, xl, yl = _batch()
    hard = cdist_dtak(x, y, 0.8, xl, yl, backend="torch")
    soft = soft_cdist_dtak(x, y, 0.8, gamma, xl, yl)
    gap = soft - hard
    # each smoothed cell adds at most gamma ln 3, at most lx + ly - 2 of them on any chain
    bound = gamma * math.log(3) * (xl[:, None] + yl[None, :] - 2) / (xl[:, None] + yl[None, :])
    assert (gap >= -1e-12).all()
    assert (gap <= bound + 1e-12).all()
    # single-frame pairs have no smoothed cell at all
    assert torch.allclose(soft[2], hard[2], atol=1e-14) and torch.allclose(soft[:, 1], hard[:, 1], atol=1e-14)


@pytest.mark.parametrize("warp", [0.0, 0.25, 0.5])
@pytest.mark.parametrize("gamma", [0.1, 1e-3, 1e-6])
def test_warp_weight_bounded_by_dtak_of_the_same_weight(warp, gamma):
    x, y, xl, yl = _batch(11)
    hard = cdist_dtak(x, y, 0.8, xl, yl, backend="torch", warp_weight=warp)
    soft = soft_cdist_dtak(x, y, 0.8, gamma, xl, yl, warp_weight=warp)
    gap = soft - hard
    bound = gamma * math.log(3) * (xl[:, None] + yl[None, :] - 2) / (xl[:, None] + yl[None, :])
    assert (gap >= -1e-12).all() and (gap <= bound + 1e-12).all()
    # a lower warp weight scores every pair lower than Zhou's weights do (the pairs here have warping steps)
    assert (soft[xl != 1][:, yl != 1] < soft_cdist_dtak(x, y, 0.8, gamma, xl, yl)[xl != 1][:, yl != 1]).all()


def test_warp_weight_zero_counts_only_matched_pairs():
    x, _, _, _ = _batch(12)
    a = x[0]
    # a time-stretched copy: each of a's frames matched once (2 K = 2 each), the repeats unpaid
    s = soft_dtak(a, a.repeat_interleave(2, 0), 1.0, 1e-6, warp_weight=0.0)
    assert abs(float(s) - 2 * 9 / 27) < 1e-5
    k = torch.ones(1, 2, 3, dtype=torch.float64)
    assert abs(float(soft_dtak_from_kernel(k, 1e-6, warp_weight=0.5)) - (2 * 2 + 0.5) / 5) < 1e-5


def test_gap_shrinks_with_gamma():
    x, y, xl, yl = _batch(1)
    hard = cdist_dtak(x, y, 0.5, xl, yl, backend="torch")
    gaps = [float((soft_cdist_dtak(x, y, 0.5, g, xl, yl) - hard).abs().max()) for g in (1.0, 0.1, 0.01, 0.001)]
    assert all(a > b for a, b in itertools.pairwise(gaps))
    assert gaps[-1] < 1e-3


def test_pair_matches_dtak_and_is_symmetric():
    x, y, _, _ = _batch(2)
    a, b = x[0], y[0]
    assert abs(float(soft_dtak(a, b, 1.0, 1e-6)) - float(dtak(a, b, 1.0, backend="torch"))) < 1e-5
    assert torch.allclose(soft_dtak(a, b, 1.0, 0.3), soft_dtak(b, a, 1.0, 0.3), atol=1e-12)
    # a sequence and a time-stretched copy: hard tau is 1, soft tau a little above
    s = soft_dtak(a, a.repeat_interleave(2, 0), 1.0, 1e-4)
    assert 1.0 <= float(s) < 1.0 + 1e-4 * math.log(3)


@pytest.mark.parametrize("warp", [1.0, 0.0])
def test_batch_consistency_and_padding_ignored(warp):
    x, y, xl, yl = _batch(3)
    out = soft_cdist_dtak(x, y, 0.7, 0.2, xl, yl, warp_weight=warp)
    for i in range(len(x)):
        for j in range(len(y)):
            one = soft_dtak(x[i, : xl[i]], y[j, : yl[j]], 0.7, 0.2, warp_weight=warp)
            assert torch.allclose(out[i, j], one, atol=1e-12)
    # NaN / inf padding reaches neither the values nor the gradients
    xp = x.clone()
    for i, n in enumerate(xl.tolist()):
        xp[i, n:] = math.nan
    xp.requires_grad_()
    out2 = soft_cdist_dtak(xp, y, 0.7, 0.2, xl, yl, warp_weight=warp)
    assert torch.allclose(out2, out, atol=1e-12)
    out2.sum().backward()
    assert torch.isfinite(xp.grad).all()
    assert (xp.grad[1, 4:] == 0).all()


def test_float32_agrees_with_float64():
    x, y, xl, yl = _batch(4)
    a = soft_cdist_dtak(x, y, 0.6, 0.05, xl, yl)
    b = soft_cdist_dtak(x.float(), y.float(), 0.6, 0.05, xl, yl)
    assert b.dtype == torch.float32
    assert torch.allclose(a, b.double(), atol=1e-5)


def test_gradcheck_frames_and_sigma():
    g = torch.Generator().manual_seed(5)
    x = torch.randn(3, 4, 2, generator=g, dtype=torch.float64, requires_grad=True)
    y = torch.randn(2, 5, 2, generator=g, dtype=torch.float64, requires_grad=True)
    sigma = torch.tensor(0.9, dtype=torch.float64, requires_grad=True)
    xl, yl = torch.tensor([4, 2, 1]), torch.tensor([5, 3])
    assert torch.autograd.gradcheck(lambda a, b, s: soft_cdist_dtak(a, b, s, 0.3, xl, yl), (x, y, sigma))
    assert torch.autograd.gradcheck(lambda a: soft_dtak(a, a.flip(0), 1.0, 0.05), (x[0].detach().requires_grad_(),))


def test_gradcheck_kernel_and_soft_alignment():
    g = torch.Generator().manual_seed(6)
    k = torch.rand(3, 4, 5, generator=g, dtype=torch.float64, requires_grad=True)
    xl, yl = torch.tensor([4, 3, 2]), torch.tensor([5, 2, 4])
    assert torch.autograd.gradcheck(lambda t: soft_dtak_from_kernel(t, 0.2, xl, yl), (k,))
    # d tau / d K is the expected path weight / (lx + ly): it sums to 1 for any gamma
    for gamma in (1.0, 0.1, 1e-4):
        k.grad = None
        soft_dtak_from_kernel(k, gamma, xl, yl).sum().backward()
        assert torch.allclose(k.grad.sum((1, 2)), torch.ones(3, dtype=torch.float64), atol=1e-10)
        assert (k.grad[1, 3:] == 0).all() and (k.grad[1, :, 2:] == 0).all()
    # gamma -> 0: the gradient is the hard best path (weights 1 or 2), here the diagonal
    eye = torch.eye(4, dtype=torch.float64)[None].requires_grad_()
    soft_dtak_from_kernel(eye, 1e-6).sum().backward()
    assert torch.allclose(eye.grad[0], 2 * torch.eye(4, dtype=torch.float64) / 8, atol=1e-6)


@pytest.mark.parametrize("warp", [0.0, 0.5])
def test_gradcheck_with_warp_weight(warp):
    g = torch.Generator().manual_seed(13)
    k = torch.rand(3, 4, 5, generator=g, dtype=torch.float64, requires_grad=True)
    xl, yl = torch.tensor([4, 3, 2]), torch.tensor([5, 2, 4])
    assert torch.autograd.gradcheck(lambda t: soft_dtak_from_kernel(t, 0.2, xl, yl, warp), (k,))
    x = torch.randn(2, 4, 2, generator=g, dtype=torch.float64, requires_grad=True)
    y = torch.randn(3, 3, 2, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: soft_cdist_dtak(a, b, 0.9, 0.3, warp_weight=warp), (x, y))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gradient_finite_for_small_gamma(dtype):
    x, y, xl, yl = _batch(7, dtype)
    x.requires_grad_()
    sigma = torch.tensor(0.3, dtype=dtype, requires_grad=True)
    soft_cdist_dtak(x, y, sigma, 1e-7, xl, yl).sum().backward()
    assert torch.isfinite(x.grad).all() and torch.isfinite(sigma.grad)
    assert x.grad.abs().sum() > 0


def test_kernel_entry_point_matches_cdist():
    x, y, xl, yl = _batch(8)
    k = gaussian_frame_kernel(x[:, None], y[None], 0.9).reshape(20, 9, 7)
    out = soft_dtak_from_kernel(k, 0.1, xl.repeat_interleave(4), yl.repeat(5)).view(5, 4)
    assert torch.allclose(out, soft_cdist_dtak(x, y, 0.9, 0.1, xl, yl), atol=1e-12)


def test_module_and_learnable_sigma():
    x, y, xl, yl = _batch(9)
    m = SoftDTAK(0.5, 0.1)
    assert torch.allclose(m(x, y, xl, yl), soft_cdist_dtak(x, y, 0.5, 0.1, xl, yl))
    assert list(m.parameters()) == [] and "gamma=0.1" in repr(m) and "warp_weight" not in repr(m)
    m = SoftDTAK(0.5, 0.1, warp_weight=0.0)
    assert torch.equal(m(x, y, xl, yl), soft_cdist_dtak(x, y, 0.5, 0.1, xl, yl, warp_weight=0.0))
    assert "warp_weight=0" in repr(m)
    m = SoftDTAK(0.5, 0.1, learn_sigma=True)
    assert abs(float(m.sigma.detach()) - 0.5) < 1e-6 and "learn_sigma=True" in repr(m)
    m(x, y, xl, yl).sum().backward()
    assert m.log_sigma.grad is not None and torch.isfinite(m.log_sigma.grad)


def test_empty_batches():
    x, y, _, _ = _batch()
    assert soft_cdist_dtak(x[:0], y, 1.0, 0.1).shape == (0, 4)
    assert soft_cdist_dtak(x, y[:0], 1.0, 0.1).shape == (5, 0)


@pytest.mark.parametrize("call, match", [
    (lambda x, y: soft_cdist_dtak(x, y, 1.0, 0.0), "gamma"),
    (lambda x, y: soft_cdist_dtak(x, y, 1.0, math.nan), "gamma"),
    (lambda x, y: soft_cdist_dtak(x, y, 1.0, True), "gamma"),
    (lambda x, y: soft_cdist_dtak(x, y, -1.0, 0.1), "sigma"),
    (lambda x, y: soft_cdist_dtak(x, y[..., :2], 1.0, 0.1), "frame dimensions"),
    (lambda x, y: soft_cdist_dtak(x, y.float(), 1.0, 0.1), "dtype"),
    (lambda x, y: soft_cdist_dtak(x, y, 1.0, 0.1, x_lengths=torch.tensor([1, 2, 3, 4, 10])), "x_lengths"),
    (lambda x, y: soft_cdist_dtak(x, y, 1.0, 0.1, y_lengths=torch.tensor([0, 2, 3, 4])), "y_lengths"),
    (lambda x, y: soft_cdist_dtak(x[0], y, 1.0, 0.1), "shape"),
    (lambda x, y: soft_dtak(x, y, 1.0, 0.1), "shape"),
    (lambda x, y: soft_dtak_from_kernel(x[0], 0.1), "kernel"),
    (lambda x, y: soft_dtak_from_kernel(x.long(), 0.1), "kernel"),
    (lambda x, y: SoftDTAK(1.0, -0.1), "gamma"),
    (lambda x, y: soft_cdist_dtak(x, y, 1.0, 0.1, warp_weight=1.5), "warp_weight"),
    (lambda x, y: soft_dtak_from_kernel(x, 0.1, warp_weight=-0.1), "warp_weight"),
    (lambda x, y: SoftDTAK(1.0, 0.1, warp_weight=2.0), "warp_weight"),
])
def test_errors(call, match):
    x, y, _, _ = _batch()
    with pytest.raises(ValueError, match=match):
        call(x, y)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    x, y, xl, yl = _batch(10)
    cpu = soft_cdist_dtak(x, y, 0.6, 0.1, xl, yl)
    xc = x.cuda().requires_grad_()
    gpu = soft_cdist_dtak(xc, y.cuda(), 0.6, 0.1, xl.cuda(), yl.cuda())
    assert torch.allclose(gpu.cpu(), cpu, atol=1e-10)
    gpu.sum().backward()
    xr = x.clone().requires_grad_()
    soft_cdist_dtak(xr, y, 0.6, 0.1, xl, yl).sum().backward()
    assert torch.allclose(xc.grad.cpu(), xr.grad, atol=1e-10)
