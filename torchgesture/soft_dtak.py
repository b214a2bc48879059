"""Soft DTAK: a differentiable dynamic time alignment kernel (soft-max over alignments).

:mod:`torchgesture.dtak` scores two sequences by the best alignment,
``U[i, j] = max(U[i-1, j] + K, U[i-1, j-1] + 2 K, U[i, j-1] + K)``. Here the max is replaced by
its temperature-``gamma`` smooth version ``gamma * logsumexp(. / gamma)`` (as soft-DTW does for
DTW, Cuturi & Blondel 2017), with the same boundary rules as ``dtak``:

- ``U[0, 0] = 2 K[0, 0]``, first row ``U[0, j] = U[0, j-1] + w K[0, j]``, first column
  ``U[i, 0] = U[i-1, 0] + w K[i, 0]`` (single-direction steps, no smoothing);
- ``U[i, j] = softmax_gamma(U[i-1, j] + w K, U[i-1, j-1] + 2 K, U[i, j-1] + w K)``;
- ``tau = U[lx-1, ly-1] / (lx + ly)``,

where ``w`` is ``warp_weight`` (1: Zhou's weights, warping is free; 0: only the diagonal steps
earn the kernel, as the retriever scores; see ``docs/dtak.md#warp-weight``).

``softmax_gamma`` lies between the max and the max plus ``gamma * ln 3``, and ``U`` is built from
at most ``lx + ly - 2`` smoothed cells along any chain, so
``0 <= soft_tau - dtak_tau <= gamma * ln 3 * (lx + ly - 2) / (lx + ly) < gamma * ln 3``:
``gamma -> 0`` recovers DTAK. The gradient is a soft alignment: ``d tau / d K[i, j]`` is the
expected weight (``w`` or 2) of cell ``(i, j)`` under the Gibbs distribution over alignments.

The DP runs as an anti-diagonal wavefront (every cell of diagonal ``i + j`` depends only on the two
diagonals before it), vectorised over all pairs of the batch; the backward pass is the same
wavefront in reverse (a hand-written autograd function, so memory is a few ``(B, Lx + Ly, Lx)``
tensors, not one graph node per cell). Gradients flow to the frames and to ``sigma`` through the
Gaussian frame kernel. Device-agnostic, float32 / float64. See ``docs/learned-retrieval.md``.
"""
from __future__ import annotations

import contextlib
import math

import torch
from torch import nn

from .dtak import _check_lengths, _check_pair, _check_seq, _check_sigma, _check_warp, _gamma, _gauss

__all__ = ["SoftDTAK", "soft_cdist_dtak", "soft_dtak", "soft_dtak_from_kernel"]


def _check_gamma(gamma) -> float:
    if isinstance(gamma, bool) or not isinstance(gamma, (int, float)):
        raise ValueError(f"gamma must be a positive number, got {gamma!r}")
    if not (math.isfinite(gamma) and gamma > 0):
        raise ValueError(f"gamma must be a positive finite number, got {gamma}")
    return float(gamma)


def _skew_index(lx: int, ly: int, device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Index maps of the skewed layout ``S[b, d, i']`` = cell ``(i' - 1, d - i' - 1)``.

    ``i' = i + 1`` and ``d = i + j + 2`` count the virtual row / column in front (``U[-1, -1] = 0``,
    the rest of them ``-inf``), so the boundary rules become the interior update. Returns
    ``(rows, cols, valid)`` of shape ``(Lx + Ly + 1, Lx)`` for ``i' = 1..Lx``: the kernel cell each
    skewed entry reads (clamped) and whether it is a real cell.
    """
    d = torch.arange(lx + ly + 1, device=device)[:, None]
    i = torch.arange(1, lx + 1, device=device)[None, :]
    j = d - i
    valid = (j >= 1) & (j <= ly)
    return (i - 1).expand(lx + ly + 1, lx), (j - 1).clamp(0, ly - 1), valid


#: Elements per wavefront step below which the DP runs on one thread: each step is a handful of
#: small ops, and waking torch's other threads for them costs more than the work (milliseconds
#: per op on a busy machine, measured 10x slower overall on the shared 2-core VM).
_SERIAL_ELEMENTS = 1 << 17


@contextlib.contextmanager
def _serial_if_small(elements: int):
    threads = torch.get_num_threads()
    if threads > 1 and elements < _SERIAL_ELEMENTS:
        torch.set_num_threads(1)
        try:
            yield
        finally:
            torch.set_num_threads(threads)
    else:
        yield


class _SoftDTAKFunction(torch.autograd.Function):
    """kernel (B, Lx, Ly), lengths (B,) x2, gamma, warp weight -> tau (B,); backward to the kernel only."""

    @staticmethod
    def forward(ctx, kernel, xl, yl, gamma, warp):
        with _serial_if_small(3 * kernel.shape[0] * (kernel.shape[1] + 1)):
            return _SoftDTAKFunction._forward(ctx, kernel, xl, yl, gamma, warp)

    @staticmethod
    def _forward(ctx, kernel, xl, yl, gamma, warp):
        b, lx, ly = kernel.shape
        rows, cols, valid = _skew_index(lx, ly, kernel.device)
        ks = torch.where(valid, kernel[:, rows, cols], 0.0)  # (B, D, Lx): diagonal d's kernel
        s = kernel.new_full((b, lx + ly + 1, lx + 1), -math.inf)
        s[:, 0, 0] = 0.0
        for d in range(2, lx + ly + 1):
            k = ks[:, d]
            kw = k if warp == 1.0 else warp * k
            cand = torch.stack([s[:, d - 1, :-1] + kw, s[:, d - 2, :-1] + 2 * k, s[:, d - 1, 1:] + kw])
            m = cand.amax(0)
            # invalid cells have m = -inf (NaN below); the where discards them
            u = m + gamma * torch.exp((cand - m) / gamma).sum(0).log()
            s[:, d, 1:] = torch.where(valid[d], u, -math.inf)
        ar = torch.arange(b, device=kernel.device)
        tau = s[ar, xl + yl, xl] / (xl + yl).to(kernel.dtype)
        ctx.save_for_backward(s, ks, xl, yl)
        ctx.gamma, ctx.warp, ctx.shape = gamma, warp, (b, lx, ly)
        return tau

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        b, lx, _ = ctx.shape
        with _serial_if_small(3 * b * (lx + 2)):
            return _SoftDTAKFunction._backward(ctx, grad)

    @staticmethod
    def _backward(ctx, grad):
        s, ks, xl, yl = ctx.saved_tensors
        gamma, warp, (b, lx, ly) = ctx.gamma, ctx.warp, ctx.shape
        nd = lx + ly + 1
        cur = s[:, 2:, 1:]
        ok = torch.isfinite(cur)

        def prob(prev, w):
            # probability of the move from prev into each cell; 0 for unreachable / invalid cells
            return torch.where(ok, torch.exp((prev + w * ks[:, 2:] - cur) / gamma), 0.0)

        # P[b, d, i'] of every real cell, zero-padded by two diagonals and one column at the end
        # so that the successors (d + 1, i' + 1), (d + 2, i' + 1), (d + 1, i') always exist
        pu, pd, pl = (s.new_zeros(b, nd + 2, lx + 2) for _ in range(3))
        pu[:, 2:nd, 1:lx + 1] = prob(s[:, 1:-1, :-1], warp)
        pd[:, 2:nd, 1:lx + 1] = prob(s[:, :-2, :-1], 2.0)
        pl[:, 2:nd, 1:lx + 1] = prob(s[:, 1:-1, 1:], warp)
        e = s.new_zeros(b, nd + 2, lx + 2)
        ar = torch.arange(b, device=s.device)
        e[ar, xl + yl, xl] = grad / (xl + yl).to(s.dtype)
        for d in range(nd - 1, 1, -1):
            e[:, d, 1:lx + 1] += (e[:, d + 1, 2:] * pu[:, d + 1, 2:] + e[:, d + 2, 2:] * pd[:, d + 2, 2:]
                                  + e[:, d + 1, 1:lx + 1] * pl[:, d + 1, 1:lx + 1])
        # d U / d K of a cell = the expected weight of its incoming move
        gs = e * (warp * (pu + pl) + 2 * pd)
        i = torch.arange(lx, device=s.device)[:, None]
        j = torch.arange(ly, device=s.device)[None, :]
        return gs[:, i + j + 2, (i + 1).expand(lx, ly)], None, None, None, None


def soft_dtak_from_kernel(kernel: torch.Tensor, gamma: float, x_lengths: torch.Tensor | None = None,
                          y_lengths: torch.Tensor | None = None, warp_weight: float = 1.0) -> torch.Tensor:
    """Soft DTAK of a batch of precomputed frame kernels.

    Args:
        kernel: ``(B, Lx, Ly)`` frame similarities (e.g. :func:`~torchgesture.dtak.gaussian_frame_kernel`),
            padded; entries past a pair's lengths are ignored.
        gamma: soft-max temperature (> 0); ``gamma -> 0`` is DTAK.
        x_lengths, y_lengths: ``(B,)`` integer lengths in ``[1, Lx]`` / ``[1, Ly]``; None = full.
        warp_weight: the kernel's weight ``w`` in ``[0, 1]`` on vertical and horizontal steps
            (1: Zhou's DTAK; 0: only matched frame pairs count).

    Returns:
        ``(B,)`` soft tau, differentiable with respect to ``kernel``.

    >>> soft_dtak_from_kernel(torch.ones(1, 2, 3), gamma=1e-3)
    tensor([1.])
    >>> soft_dtak_from_kernel(torch.ones(1, 2, 3), gamma=1e-3, warp_weight=0.0)  # 2 diagonal steps of 2 / 5
    tensor([0.8000])
    """
    if not isinstance(kernel, torch.Tensor) or kernel.ndim != 3 or kernel.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"kernel must be a float32/float64 tensor of shape (B, Lx, Ly), "
                         f"got {getattr(kernel, 'shape', type(kernel).__name__)}")
    b, lx, ly = kernel.shape
    if lx < 1 or ly < 1:
        raise ValueError(f"kernel must have at least one row and one column, got {tuple(kernel.shape)}")
    gamma = _check_gamma(gamma)
    warp = _check_warp(warp_weight)
    xl = _check_lengths("x_lengths", x_lengths, b, lx, kernel.device)
    yl = _check_lengths("y_lengths", y_lengths, b, ly, kernel.device)
    if b == 0:
        return kernel.new_zeros(0)
    # padding must not leak NaN/inf into the DP (it is reachable) or into the gradient
    pad = (torch.arange(lx, device=kernel.device)[None, :, None] >= xl[:, None, None]) | \
          (torch.arange(ly, device=kernel.device)[None, None, :] >= yl[:, None, None])
    kernel = kernel.masked_fill(pad, 0.0)
    return _SoftDTAKFunction.apply(kernel, xl, yl, gamma, warp)


def _masked(x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Zero the padding frames (so NaN / inf padding reaches neither the value nor the gradient)."""
    keep = torch.arange(x.shape[1], device=x.device)[None, :, None] < lengths[:, None, None]
    return torch.where(keep, x, 0.0)


def soft_cdist_dtak(x: torch.Tensor, y: torch.Tensor, sigma: float | torch.Tensor, gamma: float,
                    x_lengths: torch.Tensor | None = None, y_lengths: torch.Tensor | None = None,
                    warp_weight: float = 1.0) -> torch.Tensor:
    """Soft DTAK of every pair of two padded batches of sequences.

    Memory is ``O(N M (Lx + Ly) Lx)``: meant for training batches (tens of sequences a side),
    not for searching streams (use :func:`~torchgesture.dtak.multiscale_dtak` there).

    Args:
        x: ``(N, Lx, D)`` padded sequences; y: ``(M, Ly, D)``.
        sigma: Gaussian frame-kernel width (> 0), a number or a one-element tensor (then
            differentiable).
        gamma: soft-max temperature (> 0).
        x_lengths: ``(N,)`` lengths in ``[1, Lx]``; y_lengths: ``(M,)``; None = full.
        warp_weight: see :func:`soft_dtak_from_kernel`.

    Returns:
        ``(N, M)`` soft tau in the input dtype and device.

    >>> x = torch.tensor([[[0.0], [1.0], [2.0]]])
    >>> round(float(soft_cdist_dtak(x, x, sigma=1.0, gamma=1e-4)[0, 0]), 3)
    1.0
    """
    _check_seq("x", x, 3, "(N, Lx, D)")
    _check_seq("y", y, 3, "(M, Ly, D)")
    _check_pair("x", x, "y", y)
    sigma = _check_sigma(sigma)
    gamma = _check_gamma(gamma)
    warp = _check_warp(warp_weight)
    n, lx, dim = x.shape
    m, ly, _ = y.shape
    xl = _check_lengths("x_lengths", x_lengths, n, lx, x.device)
    yl = _check_lengths("y_lengths", y_lengths, m, ly, y.device)
    if n == 0 or m == 0:
        return x.new_zeros(n, m)
    k = _gauss(_masked(x, xl).reshape(n * lx, dim), _masked(y, yl).reshape(m * ly, dim), _gamma(sigma))
    k = k.view(n, lx, m, ly).transpose(1, 2).reshape(n * m, lx, ly)
    tau = soft_dtak_from_kernel(k, gamma, xl.repeat_interleave(m), yl.repeat(n), warp)
    return tau.view(n, m)


def soft_dtak(x: torch.Tensor, y: torch.Tensor, sigma: float | torch.Tensor, gamma: float,
              warp_weight: float = 1.0) -> torch.Tensor:
    """Soft DTAK of two sequences ``(Lx, D)`` and ``(Ly, D)`` -> 0-dim tensor (``warp_weight``:
    see :func:`soft_dtak_from_kernel`).

    >>> from torchgesture.dtak import dtak
    >>> x = torch.tensor([[0.0], [1.0], [2.0]])
    >>> hard = float(dtak(x[:2], x, sigma=1.0, backend="torch"))
    >>> soft = float(soft_dtak(x[:2], x, sigma=1.0, gamma=0.01))
    >>> 0 <= soft - hard < 0.01 * math.log(3)
    True
    """
    _check_seq("x", x, 2, "(Lx, D)")
    _check_seq("y", y, 2, "(Ly, D)")
    return soft_cdist_dtak(x[None], y[None], sigma, gamma, warp_weight=warp_weight)[0, 0]


class SoftDTAK(nn.Module):
    """:func:`soft_cdist_dtak` as a module: ``forward(x, y, x_lengths=None, y_lengths=None)`` -> (N, M).

    ``learn_sigma=True`` makes the kernel width a parameter (stored as its log, so it stays
    positive); otherwise ``sigma`` is a plain float. ``warp_weight``: see
    :func:`soft_dtak_from_kernel`.

    >>> m = SoftDTAK(sigma=1.0, gamma=0.1)
    >>> m(torch.zeros(2, 3, 4), torch.zeros(5, 2, 4)).shape
    torch.Size([2, 5])
    """

    def __init__(self, sigma: float, gamma: float, learn_sigma: bool = False, warp_weight: float = 1.0):
        super().__init__()
        sigma = float(_check_sigma(sigma))
        self.gamma = _check_gamma(gamma)
        self.warp_weight = _check_warp(warp_weight)
        if learn_sigma:
            self.log_sigma = nn.Parameter(torch.tensor(math.log(sigma)))
        else:
            self.log_sigma = None
            self._sigma = sigma

    @property
    def sigma(self) -> float | torch.Tensor:
        return self.log_sigma.exp() if self.log_sigma is not None else self._sigma

    def forward(self, x: torch.Tensor, y: torch.Tensor, x_lengths: torch.Tensor | None = None,
                y_lengths: torch.Tensor | None = None) -> torch.Tensor:
        sigma = self.sigma
        if isinstance(sigma, torch.Tensor):
            sigma = sigma.to(x.dtype)
        return soft_cdist_dtak(x, y, sigma, self.gamma, x_lengths, y_lengths, self.warp_weight)

    def extra_repr(self) -> str:
        sigma = self.sigma.detach() if isinstance(self.sigma, torch.Tensor) else self.sigma
        return (f"sigma={float(sigma):g}, gamma={self.gamma:g}, learn_sigma={self.log_sigma is not None}"
                + ("" if self.warp_weight == 1.0 else f", warp_weight={self.warp_weight:g}"))
