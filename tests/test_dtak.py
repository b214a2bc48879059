"""DTAK against a literal transcription of Zhou's dtakFord (Python double loop, float64)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchgesture import dtak as dtak_mod
from torchgesture.dtak import (
    DTAK,
    MultiScaleDTAK,
    adaptive_sigma,
    cdist_dtak,
    consistency_weights,
    dtak,
    gaussian_frame_kernel,
    multiscale_dtak,
)

BACKENDS = ["torch", "numba"]


def ref_dtak(x, y, sigma, warp=1.0, weights=None) -> float:
    """dtakFord (unit frame weights, no local constraint), one cell at a time; ``warp`` weighs
    the vertical and horizontal steps (1: Zhou's); ``weights`` the dimensions in the kernel."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    w = np.ones(x.shape[1]) if weights is None else np.asarray(weights, dtype=np.float64)
    lx, ly = len(x), len(y)
    u = np.zeros((lx, ly))
    for i in range(lx):
        for j in range(ly):
            k = math.exp(-float((w * (x[i] - y[j]) ** 2).sum()) / (2 * sigma ** 2))
            if i == 0 and j == 0:
                u[i, j] = 2 * k
            elif i == 0:
                u[i, j] = u[i, j - 1] + warp * k
            elif j == 0:
                u[i, j] = u[i - 1, j] + warp * k
            else:
                u[i, j] = max(u[i - 1, j] + warp * k, u[i - 1, j - 1] + 2 * k, u[i, j - 1] + warp * k)
    return u[-1, -1] / (lx + ly)


def ref_cdist(x, xl, y, yl, sigma, warp=1.0, weights=None) -> np.ndarray:
    return np.array([[ref_dtak(x[n, :xl[n]], y[m, :yl[m]], sigma, warp, weights) for m in range(len(y))]
                     for n in range(len(x))])


def _batch(gen, n, lmax, d, lmin=1, dtype=torch.float64):
    lengths = torch.randint(lmin, lmax + 1, (n,), generator=gen)
    lengths[0] = lmax
    lengths[-1] = lmin
    return torch.randn(n, lmax, d, generator=gen, dtype=dtype), lengths


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(0)


# ------------------------------------------------------------------ values


@pytest.mark.parametrize("backend", BACKENDS)
def test_cdist_matches_reference_with_lx_ly_1(gen, backend):
    x, xl = _batch(gen, 5, 7, 3)
    y, yl = _batch(gen, 4, 6, 3)
    out = cdist_dtak(x, y, 0.9, xl, yl, backend=backend)
    assert out.shape == (5, 4) and out.dtype == torch.float64
    np.testing.assert_allclose(out.numpy(), ref_cdist(x, xl, y, yl, 0.9), rtol=0, atol=1e-12)
    assert (xl == 1).any() and (yl == 1).any()


@pytest.mark.parametrize("backend", BACKENDS)
def test_single_frame_closed_form(backend):
    # lx = ly = 1: tau = 2 K / 2 = K
    x, y = torch.tensor([[0.0, 1.0]]), torch.tensor([[1.0, 1.0]])
    assert dtak(x, y, 2.0, backend=backend).item() == pytest.approx(math.exp(-1 / 8), abs=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_padding_is_ignored(gen, backend):
    x, xl = _batch(gen, 4, 8, 2, lmin=2)
    y, yl = _batch(gen, 3, 5, 2, lmin=2)
    a = cdist_dtak(x, y, 1.0, xl, yl, backend=backend)
    xp, yp = x.clone(), y.clone()
    for n in range(4):
        xp[n, xl[n]:] = float("nan") if n % 2 else 1e6
    for m in range(3):
        yp[m, yl[m]:] = float("inf") if m % 2 else -3.0
    b = cdist_dtak(xp, yp, 1.0, xl, yl, backend=backend)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_symmetry_identity_and_range(gen, backend):
    x, xl = _batch(gen, 4, 9, 3)
    y, yl = _batch(gen, 5, 6, 3)
    a = cdist_dtak(x, y, 0.7, xl, yl, backend=backend)
    b = cdist_dtak(y, x, 0.7, yl, xl, backend=backend)
    torch.testing.assert_close(a, b.T, rtol=0, atol=1e-12)
    assert (a >= 0).all() and (a <= 1).all()
    self_sim = cdist_dtak(x, x, 0.7, xl, xl, backend=backend).diagonal()
    torch.testing.assert_close(self_sim, torch.ones(4, dtype=torch.float64), rtol=0, atol=1e-12)
    # a time-stretched copy still scores 1: warping is free
    stretched = x[0].repeat_interleave(2, dim=0)
    assert dtak(x[0], stretched, 0.7, backend=backend).item() == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_cdist_entries_equal_single_calls(gen, backend):
    x, xl = _batch(gen, 3, 6, 2)
    y, yl = _batch(gen, 2, 5, 2)
    out = cdist_dtak(x, y, 1.3, xl, yl, backend=backend)
    for n in range(3):
        for m in range(2):
            single = dtak(x[n, :xl[n]], y[m, :yl[m]], 1.3, backend=backend)
            assert single.ndim == 0
            assert single.item() == pytest.approx(out[n, m].item(), abs=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_multiscale_equals_dtak_of_segments(gen, backend):
    stream = torch.randn(40, 3, generator=gen, dtype=torch.float64)
    starts = torch.tensor([5, 0, 12, 3, 30, 5])  # unsorted, duplicated
    lengths = torch.tensor([4, 1, 10, 6, 4])  # unsorted, duplicated, includes 1
    ex, el = _batch(gen, 3, 6, 3)
    out = multiscale_dtak(stream, starts, lengths, ex, el, 0.8, backend=backend)
    assert out.shape == (6, 5, 3) and out.dtype == torch.float64
    expect = np.array([[[ref_dtak(stream[s:s + ln], ex[e, :el[e]], 0.8) for e in range(3)]
                        for ln in lengths.tolist()] for s in starts.tolist()])
    np.testing.assert_allclose(out.numpy(), expect, rtol=0, atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("warp", [0.0, 0.4])
def test_warp_weight_matches_reference(gen, backend, warp):
    x, xl = _batch(gen, 4, 7, 3)
    y, yl = _batch(gen, 3, 6, 3)
    out = cdist_dtak(x, y, 0.9, xl, yl, backend=backend, warp_weight=warp)
    np.testing.assert_allclose(out.numpy(), ref_cdist(x, xl, y, yl, 0.9, warp), rtol=0, atol=1e-12)
    stream = torch.randn(30, 3, generator=gen, dtype=torch.float64)
    starts, lengths = torch.tensor([7, 0, 15]), torch.tensor([5, 1, 12])
    ms = multiscale_dtak(stream, starts, lengths, y, yl, 0.9, backend=backend, warp_weight=warp)
    expect = np.array([[[ref_dtak(stream[s:s + ln], y[e, :yl[e]], 0.9, warp) for e in range(3)]
                        for ln in lengths.tolist()] for s in starts.tolist()])
    np.testing.assert_allclose(ms.numpy(), expect, rtol=0, atol=1e-12)
    # warping now costs: a time-stretched copy scores below 1, an identical one still 1
    assert dtak(x[0], x[0], 0.9, backend=backend, warp_weight=warp).item() == pytest.approx(1.0, abs=1e-12)
    stretched = dtak(x[0], x[0].repeat_interleave(2, dim=0), 0.9, backend=backend, warp_weight=warp).item()
    lx = int(xl[0])
    assert stretched == pytest.approx((2 * lx + warp * lx) / (3 * lx), abs=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_dimension_weights_match_reference(gen, backend):
    """A weighted Gaussian kernel, exp(-sum_d w_d (x_d - y_d)^2 / 2 sigma^2), in all three functions."""
    x, xl = _batch(gen, 4, 7, 3)
    y, yl = _batch(gen, 3, 6, 3)
    w = torch.tensor([0.2, 1.5, 0.0], dtype=torch.float64)
    got = cdist_dtak(x, y, 0.8, xl, yl, backend=backend, warp_weight=0.5, weights=w)
    expect = ref_cdist(x.numpy(), xl.numpy(), y.numpy(), yl.numpy(), 0.8, 0.5, w.numpy())
    np.testing.assert_allclose(got.numpy(), expect, rtol=0, atol=1e-6)
    assert float(dtak(x[0], y[0, :yl[0]], 0.8, backend=backend, warp_weight=0.5, weights=w)) == pytest.approx(
        expect[0, 0], abs=1e-6)
    stream = torch.randn(20, 3, generator=gen, dtype=torch.float64)
    starts, lengths = torch.tensor([0, 5, 9]), torch.tensor([2, 6, 11])
    ms = multiscale_dtak(stream, starts, lengths, y, yl, 0.8, backend=backend, weights=w)
    for si, a in enumerate(starts.tolist()):
        for li, n in enumerate(lengths.tolist()):
            for e in range(3):
                expect = ref_dtak(stream[a:a + n], y[e, :yl[e]], 0.8, 1.0, w)
                assert float(ms[si, li, e]) == pytest.approx(expect, abs=1e-6)


def test_zero_weight_ignores_a_dimension_and_ones_change_nothing(gen):
    x, xl = _batch(gen, 3, 6, 2)
    y, yl = _batch(gen, 2, 5, 2)
    plain = cdist_dtak(x, y, 0.7, xl, yl)
    torch.testing.assert_close(cdist_dtak(x, y, 0.7, xl, yl, weights=torch.ones(2, dtype=torch.float64)), plain)
    w = torch.tensor([1.0, 0.0], dtype=torch.float64)
    noisy = x.clone()
    noisy[..., 1] += 100 * torch.randn(noisy.shape[:2], generator=gen, dtype=torch.float64)
    torch.testing.assert_close(cdist_dtak(noisy, y, 0.7, xl, yl, weights=w),
                               cdist_dtak(x[..., :1], y[..., :1], 0.7, xl, yl))


def test_weights_gradcheck_torch_backend(gen):
    x = torch.randn(2, 4, 2, generator=gen, dtype=torch.float64)
    y = torch.randn(2, 3, 2, generator=gen, dtype=torch.float64)
    w = torch.tensor([0.7, 1.3], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: cdist_dtak(x, y, 0.9, warp_weight=0.5, weights=v), (w,))


def test_weighted_modules_and_batch_consistency(gen):
    """MultiScaleDTAK with weights: the batched call equals one call per example, and the
    retriever's pairwise scores of it (leave-one-out, examples-only threshold) equal cdist_dtak
    with the same kernel."""
    from torchgesture.retrieval import pairwise_dtak

    y, yl = _batch(gen, 4, 6, 3)
    w = torch.tensor([0.5, 2.0, 0.5], dtype=torch.float64)
    ms = MultiScaleDTAK(0.9, backend="torch", warp_weight=0.0, weights=w)
    stream = torch.randn(30, 3, generator=gen, dtype=torch.float64)
    starts, lengths = torch.tensor([0, 7, 13]), torch.tensor([3, 8])
    batched = ms(stream, starts, lengths, y, yl)
    single = torch.cat([ms(stream, starts, lengths, y[e:e + 1, :yl[e]]) for e in range(4)], -1)
    torch.testing.assert_close(batched, single)
    torch.testing.assert_close(pairwise_dtak(ms, y, y, yl, yl), cdist_dtak(y, y, 0.9, yl, yl, warp_weight=0.0, weights=w))
    assert "weights=[0.50, 2.00, 0.50]" in repr(ms) and "weights" in dict(ms.named_buffers())
    assert MultiScaleDTAK(0.9).weights is None
    torch.testing.assert_close(DTAK(0.9, weights=w)(y, y, yl, yl), cdist_dtak(y, y, 0.9, yl, yl, weights=w))


def test_warp_weight_numba_matches_torch_float32(gen):
    stream = torch.randn(80, 4, generator=gen)
    ex, el = _batch(gen, 9, 20, 4, lmin=3, dtype=torch.float32)  # more examples than one SIMD group
    args = (stream, torch.arange(0, 50, 3), torch.tensor([8, 20, 30]), ex, el, 1.1)
    a = multiscale_dtak(*args, backend="torch", warp_weight=0.3)
    b = multiscale_dtak(*args, backend="numba", warp_weight=0.3)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-5)


@pytest.mark.parametrize("backend", BACKENDS)
def test_multiscale_chunked_plan_matches_single_chunk(gen, backend, monkeypatch):
    stream = torch.randn(300, 2, generator=gen)
    starts = torch.cat([torch.arange(0, 40, 3), torch.tensor([150, 151, 260, 100])])
    lengths = torch.arange(5, 21, 5)
    ex, el = _batch(gen, 4, 9, 2, dtype=torch.float32)
    whole = multiscale_dtak(stream, starts, lengths, ex, el, 1.0, backend=backend)
    monkeypatch.setattr(dtak_mod, "_TORCH_BUDGET", 64)
    monkeypatch.setattr(dtak_mod, "_NUMBA_BUDGET", 64)
    chunked = multiscale_dtak(stream, starts, lengths, ex, el, 1.0, backend=backend)
    torch.testing.assert_close(whole, chunked, rtol=0, atol=1e-6)


def test_torch_threads_restores_the_thread_setting():
    from torchgesture._runtime import torch_threads

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with pytest.raises(RuntimeError):
            with torch_threads(1):
                assert torch.get_num_threads() == 1
                raise RuntimeError
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_plan_covers_every_segment():
    starts = np.array([0, 2, 3, 50, 51, 200])
    lmax = 10
    seen = 0
    for k0, k1, frames, pos in dtak_mod._plan(starts, lmax, max_rows=25, max_starts=100):
        assert frames.size <= 25 and np.all(np.diff(frames) > 0)
        for k in range(k0, k1):
            np.testing.assert_array_equal(frames[pos[k - k0] + np.arange(lmax)], starts[k] + np.arange(lmax))
        seen += k1 - k0
    assert seen == starts.size


def test_torch_cdist_chunks_agree(gen, monkeypatch):
    x, xl = _batch(gen, 7, 6, 2)
    y, yl = _batch(gen, 3, 4, 2)
    whole = cdist_dtak(x, y, 1.0, xl, yl, backend="torch")
    monkeypatch.setattr(dtak_mod, "_TORCH_BUDGET", 1)
    torch.testing.assert_close(whole, cdist_dtak(x, y, 1.0, xl, yl, backend="torch"), rtol=0, atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_float32_matches_float64_at_small_sigma(gen, backend):
    # sigma = 0.1 on z-scores, as in the paper: the regime where ||x||^2 + ||y||^2 - 2xy would fail
    x, xl = _batch(gen, 6, 40, 12, lmin=20)
    y = (x[:3, :30] + 0.05 * torch.randn(3, 30, 12, generator=gen, dtype=torch.float64))
    yl = torch.tensor([30, 25, 20])
    hi = cdist_dtak(x, y, 0.1, xl, yl, backend=backend)
    lo = cdist_dtak(x.float(), y.float(), 0.1, xl, yl, backend=backend)
    assert lo.dtype == torch.float32
    assert hi.max() > 0.1  # the near copies give a signal, not just exp(-large)
    torch.testing.assert_close(lo.double(), hi, rtol=0, atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_numba_matches_torch(gen, dtype):
    x, xl = _batch(gen, 30, 50, 12, lmin=20, dtype=dtype)
    y, yl = _batch(gen, 10, 40, 12, lmin=15, dtype=dtype)
    x, y = 0.3 * x, 0.3 * y
    a = cdist_dtak(x, y, 0.5, xl, yl, backend="torch")
    b = cdist_dtak(x, y, 0.5, xl, yl, backend="numba")
    torch.testing.assert_close(a, b, rtol=0, atol=1e-5)
    stream = 0.3 * torch.randn(80, 12, generator=gen, dtype=dtype)
    args = (stream, torch.arange(0, 40, 7), torch.arange(10, 41, 10), y, yl, 0.5)
    torch.testing.assert_close(multiscale_dtak(*args, backend="torch"),
                               multiscale_dtak(*args, backend="numba"), rtol=0, atol=1e-5)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_compiled_exp_accuracy(dtype):
    nb = pytest.importorskip("torchgesture._dtak_numba")
    z = np.concatenate([-np.linspace(0, 80, 5001), [-1e-30, -1e-8, -0.3465, -0.3466]]).astype(dtype)
    frames = np.zeros((1, 1), dtype=dtype)
    yflat = np.sqrt(-z)[None, :].astype(dtype)  # ||0 - y||^2 = -z
    out = np.empty((1, z.size), dtype=dtype)
    nb.frame_kernel_rows(frames, yflat, dtype(1.0), *nb.exp_constants(dtype), out)
    expect = np.exp(-(yflat[0] * yflat[0]).astype(np.float64))  # the argument as the kernel rounds it
    ulp = np.finfo(dtype).eps
    assert np.max(np.abs(out[0] / expect - 1)) < 4 * ulp
    assert out[0, 0] == 1.0


def test_gradcheck_torch_backend(gen):
    x = torch.randn(2, 4, 2, generator=gen, dtype=torch.float64, requires_grad=True)
    y = torch.randn(2, 3, 2, generator=gen, dtype=torch.float64, requires_grad=True)
    sigma = torch.tensor(0.9, dtype=torch.float64, requires_grad=True)
    xl, yl = torch.tensor([4, 2]), torch.tensor([3, 1])
    assert torch.autograd.gradcheck(lambda a, b, s: cdist_dtak(a, b, s, xl, yl), (x, y, sigma))
    assert torch.autograd.gradcheck(lambda a, b, s: cdist_dtak(a, b, s, xl, yl, warp_weight=0.5), (x, y, sigma))
    stream = torch.randn(8, 2, generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda s: multiscale_dtak(s, torch.tensor([0, 3]), torch.tensor([2, 4]), y, yl, 0.9), (stream,))


def test_auto_backend_keeps_gradients(gen):
    x = torch.randn(3, 2, generator=gen, requires_grad=True)
    out = dtak(x, torch.randn(4, 2, generator=gen), 1.0)
    out.backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(gen):
    x, xl = _batch(gen, 6, 20, 3, dtype=torch.float32)
    y, yl = _batch(gen, 4, 15, 3, dtype=torch.float32)
    cpu = cdist_dtak(x, y, 0.8, xl, yl)
    gpu = cdist_dtak(x.cuda(), y.cuda(), 0.8, xl.cuda(), yl.cuda())
    assert gpu.device.type == "cuda"
    torch.testing.assert_close(gpu.cpu(), cpu, rtol=0, atol=1e-5)
    stream = torch.randn(50, 3, generator=gen)
    args = (torch.arange(0, 25, 4), torch.tensor([5, 12, 20]))
    cpu = multiscale_dtak(stream, *args, y, yl, 0.8)
    gpu = multiscale_dtak(stream.cuda(), args[0].cuda(), args[1].cuda(), y.cuda(), yl.cuda(), 0.8)
    torch.testing.assert_close(gpu.cpu(), cpu, rtol=0, atol=1e-5)


# ------------------------------------------------------------------ API surface


def test_gaussian_frame_kernel_broadcasts():
    x, y = torch.randn(2, 4, 3), torch.randn(1, 5, 3)
    k = gaussian_frame_kernel(x, y, 0.5)
    assert k.shape == (2, 4, 5)
    expect = torch.exp(-torch.cdist(x.double(), y.double()).square() / 0.5)
    torch.testing.assert_close(k.double(), expect, rtol=0, atol=1e-6)


def test_empty_batches():
    assert cdist_dtak(torch.zeros(0, 3, 2), torch.zeros(4, 2, 2), 1.0).shape == (0, 4)
    out = multiscale_dtak(torch.zeros(5, 2), torch.zeros(0, dtype=torch.long), torch.tensor([2]),
                          torch.zeros(3, 2, 2), None, 1.0)
    assert out.shape == (0, 1, 3)


def test_modules_call_the_functions(gen):
    x, xl = _batch(gen, 3, 5, 2)
    y, yl = _batch(gen, 2, 4, 2)
    mod = DTAK(sigma=0.6)
    torch.testing.assert_close(mod(x, y, xl, yl), cdist_dtak(x, y, 0.6, xl, yl))
    assert "sigma=0.6" in repr(mod)
    stream = torch.randn(12, 2, generator=gen, dtype=torch.float64)
    ms = MultiScaleDTAK(sigma=0.6, backend="torch")
    args = (stream, torch.tensor([0, 4]), torch.tensor([3, 6]), y, yl)
    torch.testing.assert_close(ms(*args), multiscale_dtak(*args, 0.6, backend="torch"))
    with pytest.raises(ValueError, match="sigma"):
        DTAK(sigma=0.0)
    with pytest.raises(ValueError, match="backend"):
        MultiScaleDTAK(sigma=1.0, backend="cuda")
    warped = MultiScaleDTAK(sigma=0.6, backend="torch", warp_weight=0.5)
    torch.testing.assert_close(warped(*args), multiscale_dtak(*args, 0.6, backend="torch", warp_weight=0.5))
    assert "warp_weight=0.5" in repr(warped) and DTAK(0.6, warp_weight=0.25).warp_weight == 0.25
    with pytest.raises(ValueError, match="warp_weight"):
        MultiScaleDTAK(sigma=1.0, warp_weight=1.5)


@pytest.mark.parametrize("call, match", [
    (lambda: dtak(torch.zeros(3), torch.zeros(2, 1), 1.0), r"x must have shape \(Lx, D\)"),
    (lambda: dtak(torch.zeros(3, 2), torch.zeros(2, 3), 1.0), "frame dimensions D"),
    (lambda: dtak(torch.zeros(3, 2), torch.zeros(2, 2, dtype=torch.float64), 1.0), "same dtype"),
    (lambda: dtak(torch.zeros(3, 2, dtype=torch.int64), torch.zeros(2, 2), 1.0), "float32 or float64"),
    (lambda: dtak(torch.zeros(0, 2), torch.zeros(2, 2), 1.0), "at least one frame"),
    (lambda: dtak(torch.zeros(3, 2), torch.zeros(2, 2), 0.0), "sigma"),
    (lambda: dtak(torch.zeros(3, 2), torch.zeros(2, 2), -1.0), "sigma"),
    (lambda: dtak(torch.zeros(3, 2), torch.zeros(2, 2), float("nan")), "sigma"),
    (lambda: dtak(torch.zeros(3, 2), torch.zeros(2, 2), "1"), "sigma"),
    (lambda: dtak(torch.zeros(3, 2), torch.zeros(2, 2), 1.0, backend="gpu"), "backend"),
    (lambda: dtak(torch.zeros(3, 2), torch.zeros(2, 2), 1.0, warp_weight=-0.1), r"warp_weight must lie in \[0, 1\]"),
    (lambda: multiscale_dtak(torch.zeros(10, 2), torch.tensor([0]), torch.tensor([3]),
                             torch.zeros(1, 3, 2), None, 1.0, warp_weight=float("nan")), "warp_weight"),
    (lambda: cdist_dtak(torch.zeros(2, 3, 1), torch.zeros(1, 2, 1), 1.0, x_lengths=torch.tensor([4, 1])),
     r"x_lengths must lie in \[1, 3\]"),
    (lambda: cdist_dtak(torch.zeros(2, 3, 1), torch.zeros(1, 2, 1), 1.0, y_lengths=torch.tensor([0])),
     "y_lengths must lie"),
    (lambda: cdist_dtak(torch.zeros(2, 3, 1), torch.zeros(1, 2, 1), 1.0, x_lengths=torch.tensor([1])),
     r"x_lengths must have shape \(2,\)"),
    (lambda: cdist_dtak(torch.zeros(2, 3, 1), torch.zeros(1, 2, 1), 1.0, x_lengths=torch.tensor([1.0, 2.0])),
     "x_lengths must be an integer tensor"),
    (lambda: cdist_dtak(torch.zeros(2, 3, 1, requires_grad=True), torch.zeros(1, 2, 1), 1.0, backend="numba"),
     "not differentiable"),
    (lambda: multiscale_dtak(torch.zeros(10, 2), torch.tensor([0, 6]), torch.tensor([3, 5]),
                             torch.zeros(1, 3, 2), None, 1.0), "runs past the end of the stream"),
    (lambda: multiscale_dtak(torch.zeros(10, 2), torch.tensor([-1]), torch.tensor([3]),
                             torch.zeros(1, 3, 2), None, 1.0), "starts must be >= 0"),
    (lambda: multiscale_dtak(torch.zeros(10, 2), torch.tensor([0]), torch.tensor([0, 3]),
                             torch.zeros(1, 3, 2), None, 1.0), "lengths must be >= 1"),
    (lambda: multiscale_dtak(torch.zeros(10, 2), torch.tensor([0.0]), torch.tensor([3]),
                             torch.zeros(1, 3, 2), None, 1.0), "starts must be an integer tensor"),
    (lambda: multiscale_dtak(torch.zeros(10, 2), torch.tensor([0]), torch.tensor([3]),
                             torch.zeros(1, 3, 3), None, 1.0), "frame dimensions D"),
    (lambda: multiscale_dtak(torch.zeros(10, 2), torch.tensor([0]), torch.tensor([3]),
                             torch.zeros(2, 3, 2), torch.tensor([3, 4]), 1.0), "example_lengths must lie"),
    (lambda: dtak(torch.zeros(3, 2), torch.zeros(2, 2), 1.0, weights=torch.ones(3)), r"weights must be a \(2,\)"),
    (lambda: dtak(torch.zeros(3, 2), torch.zeros(2, 2), 1.0, weights=[1.0, 1.0]), r"weights must be a \(2,\)"),
    (lambda: dtak(torch.zeros(3, 2), torch.zeros(2, 2), 1.0, weights=torch.tensor([1.0, -1.0])), "finite and >= 0"),
    (lambda: cdist_dtak(torch.zeros(1, 3, 2), torch.zeros(1, 2, 2), 1.0, weights=torch.tensor([1.0, float("nan")])),
     "finite and >= 0"),
    (lambda: multiscale_dtak(torch.zeros(10, 2), torch.tensor([0]), torch.tensor([3]), torch.zeros(1, 3, 2), None, 1.0,
                             weights=torch.zeros(2)), "all 0"),
])
def test_errors(call, match):
    with pytest.raises(ValueError, match=match):
        call()


# ------------------------------------------------------------------ adaptive sigma


def test_adaptive_sigma_rules(gen):
    ex, el = _batch(gen, 3, 6, 2, lmin=3)
    frames = np.concatenate([ex[e, :el[e]].numpy() for e in range(3)])
    d = np.sqrt(((frames[:, None] - frames[None]) ** 2).sum(-1))
    n = len(frames)
    # Zhou's bandG: column-wise sort of the (squared) distance matrix, m smallest, mean sqrt
    m = min(max(1, math.floor(n * 0.2)), n)
    zhou = np.sort(d ** 2, axis=0)[:m].clip(0) ** 0.5
    assert adaptive_sigma(ex, el, "zhou", nei=0.2) == pytest.approx(zhou.mean(), rel=1e-9)
    iu = np.triu_indices(n, 1)
    assert adaptive_sigma(ex, el, "mean") == pytest.approx(d[iu].mean(), rel=1e-9)
    assert adaptive_sigma(ex, el, "median", factor=2.0) == pytest.approx(2 * np.sort(d[iu])[(len(iu[0]) - 1) // 2], rel=1e-9)
    nn = np.where(np.eye(n, dtype=bool), np.inf, d).min(0).mean()
    assert adaptive_sigma(ex, el, "nn") == pytest.approx(nn, rel=1e-9)
    # padding is ignored, subsampling keeps the scale
    ex2 = ex.clone()
    ex2[1, el[1]:] = 1e3
    assert adaptive_sigma(ex2, el, "mean") == pytest.approx(d[iu].mean(), rel=1e-9)
    assert adaptive_sigma(ex, el, "mean", max_frames=n - 2) == pytest.approx(d[iu].mean(), rel=0.3)


def test_adaptive_sigma_errors():
    with pytest.raises(ValueError, match="rule"):
        adaptive_sigma(torch.randn(2, 3, 1), rule="max")
    with pytest.raises(ValueError, match="nei"):
        adaptive_sigma(torch.randn(2, 3, 1), nei=0.0)
    with pytest.raises(ValueError, match="do not vary"):
        adaptive_sigma(torch.ones(2, 3, 2), rule="median")


# ------------------------------------------------------------------ consistency weights


def test_consistency_weights_formula(gen):
    ex, el = _batch(gen, 4, 9, 3, lmin=4)
    seqs = [ex[e, :el[e]].numpy() for e in range(4)]
    within = np.mean([s.var(0) for s in seqs], 0)
    between = np.var([s.mean(0) for s in seqs], 0)
    c = within / (within + between)
    np.testing.assert_allclose(consistency_weights(ex, el).numpy(), c / c.mean(), rtol=1e-12)
    padded = ex.clone()
    padded[0, el[0]:] = 1e3  # padding is ignored
    torch.testing.assert_close(consistency_weights(padded, el), consistency_weights(ex, el))
    one = consistency_weights(ex[:1, :el[0]])  # a single example: nothing varies between examples
    torch.testing.assert_close(one, torch.ones(3, dtype=torch.float64))


def test_consistency_weights_drop_posture_offsets(gen):
    """Dim 0 moves alike in every example; dim 1 sits still at a different posture in each; dim 2
    moves and drifts a little: the weights order them 0 > 2 > 1, and dim 1 gets ~0."""
    t = torch.linspace(0, 2 * math.pi, 30, dtype=torch.float64)
    ex = torch.stack([torch.stack([t.sin(), torch.full_like(t, 3.0 * k), t.cos() + 0.3 * k], 1) for k in range(5)])
    w = consistency_weights(ex)
    assert w[1] == 0.0 and w[0] > w[2] > 0.5 and float(w.mean()) == pytest.approx(1.0)


def test_consistency_weights_errors():
    with pytest.raises(ValueError, match="do not move"):
        consistency_weights(torch.ones(3, 4, 2))
    # tiny but consistent motion is consistent: the ratio, not the size, decides
    t = torch.linspace(0, 1, 10, dtype=torch.float64)
    w = consistency_weights(torch.stack([torch.stack([t, 0.3 + 1e-6 * t, torch.full_like(t, 0.3)], 1)] * 2))
    assert w.tolist() == pytest.approx([1.5, 1.5, 0.0])
    with pytest.raises(ValueError, match="at least one example"):
        consistency_weights(torch.zeros(0, 4, 2))
    with pytest.raises(ValueError, match=r"\(E, Ly, D\)"):
        consistency_weights(torch.zeros(4, 2))
