"""Temporal reduction (paper Section 4.1): LBG vector quantisation, run collapse, index maps.

Each trajectory (one session's ``(T, D)`` region features) is quantised with a Linde-Buzo-Gray
codebook of 32 codewords; consecutive frames with the same codeword are dropped except the first
of each run, and a frame is kept every ``max_gap + 1`` frames inside long runs so that at most
``max_gap`` consecutive frames are ever dropped (Zhou et al.'s setting, five). The search then
runs on the kept frames; :func:`reduce_span` and :func:`original_span` map spans between the two
time bases. The rules are written out in ``docs/stages.md``.
"""
from __future__ import annotations

import dataclasses
from typing import Literal, Sequence

import numpy as np
import torch
from torch import nn

from ._runtime import torch_threads

__all__ = [
    "Reduction", "lbg_vq", "collapse_runs", "temporal_reduction", "reduce_span", "original_span",
    "TemporalReducer",
]

Backend = Literal["auto", "torch", "numba"]

# Rows per distance block: bounds the (rows, K) float64 score matrix to a few MiB.
_CHUNK = 1 << 16


def _check_frames(x: torch.Tensor, what: str) -> None:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{what} expects a torch.Tensor, got {type(x).__name__}")
    if x.ndim != 2:
        raise ValueError(f"{what} expects a (T, D) tensor, got shape {tuple(x.shape)}")
    if x.shape[0] == 0 or x.shape[1] == 0:
        raise ValueError(f"{what} needs at least one frame and one dimension, got shape {tuple(x.shape)}")
    if not x.is_floating_point():
        raise ValueError(f"{what} expects a floating-point tensor, got {x.dtype}")
    if not torch.isfinite(x).all():
        raise ValueError(f"{what}: the input contains NaN or infinite values")


def _assign(x: torch.Tensor, xn: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest codeword of every row of ``x`` (``xn`` = its squared norms): ``(codes, sq. distance)``."""
    cn = (c * c).sum(1)
    codes, dist = [], []
    for i in range(0, x.shape[0], _CHUNK):
        v, k = torch.addmm(cn, x[i:i + _CHUNK], c.T, alpha=-2.0).min(1)   # ||c||^2 - 2 x.c
        codes.append(k)
        dist.append(v.add_(xn[i:i + _CHUNK]).clamp_min_(0.0))
    return torch.cat(codes), torch.cat(dist)


def _cell_stats(x, codes, dist, k):
    """Per cell: distortion (sum of squared distances) and whether its frames are not all equal."""
    distortion = x.new_zeros(k).index_add_(0, codes, dist)
    idx = codes.unsqueeze(1).expand_as(x)
    hi = x.new_full((k, x.shape[1]), -torch.inf).scatter_reduce_(0, idx, x, "amax")
    lo = x.new_full((k, x.shape[1]), torch.inf).scatter_reduce_(0, idx, x, "amin")
    return distortion, (hi > lo).any(1)


def _reseed_empty(x, c, codes, dist):
    """Move every empty codeword onto the farthest frame of the highest-distortion splittable cell.

    This splits that cell deterministically; a cell never gives away its last frame. Empty
    codewords that cannot be placed (every cell holds identical frames) are dropped, and the
    codes relabelled. Returns ``(codebook, codes, dist, changed)``.
    """
    k = c.shape[0]
    counts = torch.bincount(codes, minlength=k)
    empty = (counts == 0).nonzero().flatten().tolist()
    if not empty:
        return c, codes, dist, False
    c, codes, dist = c.clone(), codes.clone(), dist.clone()
    distortion, splittable = _cell_stats(x, codes, dist, k)
    distortion = torch.where(splittable, distortion, torch.zeros_like(distortion))
    for e in empty:
        j = int(distortion.argmax())
        if distortion[j] <= 0:
            break
        p = int(torch.where(codes == j, dist, torch.full_like(dist, -1.0)).argmax())
        c[e] = x[p]
        codes[p] = e
        distortion[j] -= dist[p]
        dist[p] = 0.0
        counts[e] = 1
        counts[j] -= 1
        if counts[j] == 1:  # its last frame stays: an emptied cell would get a NaN mean
            distortion[j] = 0.0
    keep = counts > 0
    if not keep.all():
        relabel = torch.cumsum(keep, 0) - 1
        c, codes = c[keep], relabel[codes]
    return c, codes, dist, True


def _lloyd(x, c, n_iter: int, tol: float):
    """Lloyd refinement until the relative distortion decrease is at most ``tol``."""
    xn = x.square().sum(1)
    prev, prev_codes = torch.inf, None
    for _ in range(n_iter):
        codes, dist = _assign(x, xn, c)
        c, codes, dist, reseeded = _reseed_empty(x, c, codes, dist)
        d = float(dist.mean())
        if not reseeded and (prev - d <= tol * d or (prev_codes is not None and torch.equal(codes, prev_codes))):
            return c, codes, dist
        prev, prev_codes = d, codes
        sums = torch.zeros_like(c).index_add_(0, codes, x)
        c = sums / torch.bincount(codes, minlength=c.shape[0]).unsqueeze(1).to(x.dtype)
    codes, dist = _assign(x, xn, c)
    return _reseed_empty(x, c, codes, dist)[:3]


def _assign_numba(xt: np.ndarray, xn: np.ndarray, c: torch.Tensor):
    """:func:`_assign` plus the cells' sums and counts, compiled: ``(codes, dist, sums, counts)``
    as numpy arrays, the same numbers as the torch ops (see
    :func:`torchgesture._dtak_numba.vq_assign`)."""
    from .dtak import _nb

    k, d = c.shape
    codes, dist = np.empty(xn.size, dtype=np.int64), np.empty(xn.size)
    sums, counts = np.empty((k, d)), np.empty(k, dtype=np.int64)
    _nb().vq_assign(xt, xn, c.numpy(), (c * c).sum(1).numpy(), codes, dist, sums, counts)
    return codes, dist, sums, counts


def _lloyd_numba(x, c, n_iter: int, tol: float):
    """:func:`_lloyd` with the assignment pass compiled (:func:`_assign_numba`: one sweep instead
    of a (T, K) score matrix and five (T,)-sized ops) and the per-step bookkeeping in numpy. The
    empty-cell reseed, which is rare, runs the torch code. The mean distortion of the stopping
    test is summed by numpy, so it may differ from torch's in the last bit: only a decrease lying
    exactly at ``tol`` could stop differently (no corpus tried showed a difference)."""
    xt, xn = np.ascontiguousarray(x.numpy().T), x.square().sum(1).numpy()
    prev, prev_codes = np.inf, None
    for _ in range(n_iter):
        codes, dist, sums, counts = _assign_numba(xt, xn, c)
        reseeded = not counts.all()
        if reseeded:
            c, codes, dist, _ = _reseed_empty(x, c, torch.from_numpy(codes), torch.from_numpy(dist))
            sums = torch.zeros_like(c).index_add_(0, codes, x).numpy()
            counts = torch.bincount(codes, minlength=c.shape[0]).numpy()
            codes, dist = codes.numpy(), dist.numpy()
        d = float(dist.mean())
        if not reseeded and (prev - d <= tol * d or (prev_codes is not None and np.array_equal(codes, prev_codes))):
            return c, torch.from_numpy(codes), torch.from_numpy(dist)
        prev, prev_codes = d, codes
        c = torch.from_numpy(sums / counts[:, None].astype(np.float64))
    codes, dist, _, _ = _assign_numba(xt, xn, c)
    return _reseed_empty(x, c, torch.from_numpy(codes), torch.from_numpy(dist))[:3]


def _use_numba(backend: str, x: torch.Tensor) -> bool:
    """Resolve ``backend`` for ``x``: numba for CPU tensors when it imports (``"auto"``)."""
    from .dtak import _nb

    if backend not in ("auto", "torch", "numba"):
        raise ValueError(f"backend must be 'auto', 'torch' or 'numba', got {backend!r}")
    if backend == "numba":
        if _nb() is None:
            raise ValueError("backend='numba' needs numba (pip install numba)")
        if x.device.type != "cpu":
            raise ValueError("backend='numba' runs on CPU tensors only; use backend='torch' on other devices")
        return True
    return backend == "auto" and x.device.type == "cpu" and _nb() is not None


def lbg_vq(x: torch.Tensor, n_codes: int = 32, n_iter: int = 100, tol: float = 1e-3,
           eps: float = 1e-2, backend: Backend = "auto") -> tuple[torch.Tensor, torch.Tensor]:
    """Linde-Buzo-Gray vector quantisation of a ``(T, D)`` trajectory.

    Starts from the global mean; each round splits the cells with the highest distortion into two
    (codeword ± ``eps`` × the per-dimension standard deviation of ``x``), doubling the codebook
    until it reaches ``n_codes`` (the last round splits only as many cells as needed), and runs
    Lloyd iterations after every split until the relative decrease of the mean distortion is at
    most ``tol`` (or ``n_iter`` iterations). A codeword left without frames is moved onto the
    farthest frame of the highest-distortion cell. Cells whose frames are all identical are never
    split, so a trajectory with fewer distinct frames than ``n_codes`` gets one codeword per
    distinct frame. There is no randomness: the result depends only on ``x``.

    Distances are computed in float64 on mean-centred data, in blocks of rows.
    ``backend="torch"`` runs every step in torch (any device; the reference). ``"numba"`` compiles
    the assignment pass (nearest codeword, cell sums and counts in one sweep, with the same
    arithmetic, so the same codes and codebook), does the per-iteration bookkeeping in numpy and
    the few remaining torch ops on one thread: 2-15x less CPU time than torch, the more so the
    busier the machine (a small op that wakes torch's other threads then costs milliseconds).
    ``"auto"`` (the default) picks numba for CPU tensors when it imports.

    Args:
        x: ``(T, D)`` floating-point frames.
        n_codes: codebook size ``K`` (32 in the paper).
        n_iter: the most Lloyd iterations after each split.
        tol: relative distortion decrease that ends the Lloyd iterations.
        eps: split perturbation, in units of the per-dimension standard deviation.
        backend: ``"auto"``, ``"torch"`` or ``"numba"``.

    Returns:
        ``codebook (K', D)`` in ``x``'s dtype, ``K' = min(n_codes, distinct frames)``, and
        ``codes (T,)`` long, the nearest codeword of each frame.

    >>> x = torch.tensor([[0.0], [0.1], [10.0], [10.2], [20.0]])
    >>> codebook, codes = lbg_vq(x, n_codes=3)
    >>> codebook.squeeze(1).sort().values
    tensor([ 0.0500, 10.1000, 20.0000])
    >>> codes.tolist() == codes[[0, 0, 2, 2, 4]].tolist()
    True
    """
    if int(n_codes) != n_codes or n_codes < 1:
        raise ValueError(f"n_codes must be a positive integer, got {n_codes}")
    if n_iter < 1 or tol < 0 or not eps > 0:
        raise ValueError(f"need n_iter >= 1, tol >= 0 and eps > 0, got {n_iter}, {tol}, {eps}")
    _check_frames(x, "lbg_vq")
    if _use_numba(backend, x):
        with torch_threads(1):  # what is left in torch is a series of small ops: one thread is faster
            return _lbg(x, n_codes, n_iter, tol, eps, _lloyd_numba)
    return _lbg(x, n_codes, n_iter, tol, eps, _lloyd)


def _lbg(x: torch.Tensor, n_codes: int, n_iter: int, tol: float, eps: float, lloyd):
    """:func:`lbg_vq` on checked input, with the Lloyd refinement ``lloyd``."""
    x64 = x.detach().to(torch.float64)
    mean = x64.mean(0)
    xc = x64 - mean
    scale = xc.std(0, unbiased=False)
    delta = eps * torch.where(scale > 0, scale, torch.ones_like(scale))
    c = xc.new_zeros(1, x.shape[1])
    codes = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
    dist = xc.square().sum(1)
    while c.shape[0] < n_codes:
        k = c.shape[0]
        distortion, splittable = _cell_stats(xc, codes, dist, k)
        order = torch.argsort(torch.where(splittable, distortion, -torch.inf), descending=True, stable=True)
        order = order[splittable[order]][: n_codes - k]
        if order.numel() == 0:
            break  # every cell holds identical frames
        c = torch.cat([c, c[order] + delta])
        c[order] -= delta
        c, codes, dist = lloyd(xc, c, n_iter, tol)
    return (c + mean).to(x.dtype), codes


def collapse_runs(codes: torch.Tensor, max_gap: int = 5) -> torch.Tensor:
    """Frames kept by the run collapse: ``(T,)`` codes → ``(T',)`` sorted long indices.

    Frame ``t`` of a run of equal codes starting at frame ``r`` is kept when
    ``(t - r) % (max_gap + 1) == 0`` (the first frame of every run — the transition frame — and
    one frame every ``max_gap + 1`` frames inside long runs); the last frame ``T - 1`` is always
    kept, so the reduced sequence ends where the stream ends. Hence at most ``max_gap``
    consecutive frames are dropped. ``max_gap=0`` keeps every frame.

    >>> collapse_runs(torch.tensor([0, 1, 1, 1, 2, 2, 2, 2, 2, 2, 2, 2]), max_gap=5).tolist()
    [0, 1, 4, 10, 11]
    """
    if not isinstance(codes, torch.Tensor) or codes.ndim != 1:
        raise ValueError(f"collapse_runs expects a (T,) tensor of codes, got {getattr(codes, 'shape', type(codes))}")
    if int(max_gap) != max_gap or max_gap < 0:
        raise ValueError(f"max_gap must be a non-negative integer, got {max_gap}")
    T = codes.shape[0]
    if T == 0:
        return torch.zeros(0, dtype=torch.long, device=codes.device)
    t = torch.arange(T, device=codes.device)
    is_start = torch.ones(T, dtype=torch.bool, device=codes.device)
    is_start[1:] = codes[1:] != codes[:-1]
    run_start = torch.cummax(torch.where(is_start, t, torch.zeros_like(t)), 0).values
    keep = ((t - run_start) % (max_gap + 1) == 0) | (t == T - 1)
    return keep.nonzero().flatten()


@dataclasses.dataclass
class Reduction:
    """A temporally reduced trajectory.

    Attributes:
        frames: ``(T', D)`` the kept frames, ``x[index]`` (differentiable with respect to ``x``).
        index: ``(T',)`` long, increasing; reduced frame ``i`` is original frame ``index[i]``.
        codes: ``(T,)`` long, the codeword of every original frame.
        codebook: ``(K, D)`` the LBG codebook.
        n_frames: ``T``, the original length.

    Reduced frame ``i`` stands for the original frames ``[index[i], index[i + 1])`` (the last one
    for ``[index[-1], T)``), so a reduced range ``[lo, hi)`` covers the original frames
    ``[index[lo], index[hi])`` with ``index[T'] := T``.
    """

    frames: torch.Tensor
    index: torch.Tensor
    codes: torch.Tensor
    codebook: torch.Tensor
    n_frames: int

    @property
    def kept_fraction(self) -> float:
        """``T' / T``."""
        return self.index.numel() / self.n_frames

    def __len__(self) -> int:
        return self.index.numel()


def temporal_reduction(x: torch.Tensor, n_codes: int = 32, max_gap: int = 5, n_iter: int = 100,
                       tol: float = 1e-3, eps: float = 1e-2, backend: Backend = "auto") -> Reduction:
    """LBG-VQ + run collapse of one ``(T, D)`` trajectory (see :func:`lbg_vq`, :func:`collapse_runs`).

    >>> t = torch.linspace(0, 6.28, 600)
    >>> r = temporal_reduction(torch.stack([t.sin(), t.cos()], 1))
    >>> r.frames.shape[1], r.index[0].item(), r.index[-1].item(), r.kept_fraction < 0.25
    (2, 0, 599, True)
    """
    codebook, codes = lbg_vq(x, n_codes, n_iter=n_iter, tol=tol, eps=eps, backend=backend)
    index = collapse_runs(codes, max_gap)
    return Reduction(x.index_select(0, index), index, codes, codebook, x.shape[0])


def _as_index(v, what):
    t = torch.as_tensor(v)
    if t.is_floating_point() or t.is_complex():
        raise ValueError(f"{what} must be integer frame indices, got {t.dtype}")
    return t.long()


def reduce_span(reduction: Reduction, start_frame, end_frame):
    """Original span ``[start_frame, end_frame)`` → reduced range ``[lo, hi)``.

    The reduced frames whose original frame lies in the span: ``lo`` = first ``i`` with
    ``index[i] >= start_frame``, ``hi`` = first ``i`` with ``index[i] >= end_frame``. Ints in →
    ints out; tensors (any matching shape) in → long tensors out. An empty result (``lo == hi``)
    means no kept frame falls in the span, which needs a span shorter than ``max_gap + 1``.

    >>> r = Reduction(torch.zeros(4, 1), torch.tensor([0, 3, 4, 9]), torch.zeros(12, dtype=torch.long),
    ...               torch.zeros(1, 1), 12)
    >>> reduce_span(r, 2, 9), reduce_span(r, 0, 12)
    ((1, 3), (0, 4))
    """
    scalar = not isinstance(start_frame, torch.Tensor) and not isinstance(end_frame, torch.Tensor)
    a, b = _as_index(start_frame, "start_frame"), _as_index(end_frame, "end_frame")
    a, b = a.to(reduction.index.device), b.to(reduction.index.device)
    if (a < 0).any() or (b > reduction.n_frames).any() or (a > b).any():
        raise ValueError(f"spans must satisfy 0 <= start <= end <= {reduction.n_frames}, "
                         f"got start={start_frame}, end={end_frame}")
    lo = torch.searchsorted(reduction.index, a.flatten()).reshape(a.shape)
    hi = torch.searchsorted(reduction.index, b.flatten()).reshape(b.shape)
    return (int(lo), int(hi)) if scalar else (lo, hi)


def original_span(reduction: Reduction, lo, hi):
    """Reduced range ``[lo, hi)`` → original span ``[index[lo], index[hi])`` (``index[T'] := T``).

    The inverse of :func:`reduce_span` on ranges of kept frames:
    ``reduce_span(r, *original_span(r, lo, hi)) == (lo, hi)``. Ints in → ints out.

    >>> r = Reduction(torch.zeros(4, 1), torch.tensor([0, 3, 4, 9]), torch.zeros(12, dtype=torch.long),
    ...               torch.zeros(1, 1), 12)
    >>> original_span(r, 1, 3), original_span(r, 2, 4)
    ((3, 9), (4, 12))
    """
    scalar = not isinstance(lo, torch.Tensor) and not isinstance(hi, torch.Tensor)
    a, b = _as_index(lo, "lo"), _as_index(hi, "hi")
    a, b = a.to(reduction.index.device), b.to(reduction.index.device)
    n = reduction.index.numel()
    if (a < 0).any() or (b > n).any() or (a > b).any():
        raise ValueError(f"reduced ranges must satisfy 0 <= lo <= hi <= {n}, got lo={lo}, hi={hi}")
    ext = torch.cat([reduction.index, reduction.index.new_tensor([reduction.n_frames])])
    start, end = ext[a], ext[b]
    return (int(start), int(end)) if scalar else (start, end)


class TemporalReducer(nn.Module):
    """Module twin of :func:`temporal_reduction`; ``forward`` takes one ``(T, D)`` tensor or a
    sequence of them (one per session) and returns a :class:`Reduction` or a list of them.

    >>> reducer = TemporalReducer(n_codes=8)
    >>> [len(r) <= 100 for r in reducer([torch.randn(100, 3), torch.randn(50, 3)])]
    [True, True]
    """

    def __init__(self, n_codes: int = 32, max_gap: int = 5, n_iter: int = 100, tol: float = 1e-3,
                 eps: float = 1e-2, backend: Backend = "auto"):
        super().__init__()
        self.n_codes, self.max_gap, self.n_iter, self.tol, self.eps = n_codes, max_gap, n_iter, tol, eps
        self.backend = backend

    def forward(self, x: torch.Tensor | Sequence[torch.Tensor]) -> Reduction | list[Reduction]:
        kw = dict(n_codes=self.n_codes, max_gap=self.max_gap, n_iter=self.n_iter, tol=self.tol, eps=self.eps,
                  backend=self.backend)
        if isinstance(x, torch.Tensor):
            return temporal_reduction(x, **kw)
        return [temporal_reduction(xi, **kw) for xi in x]

    def extra_repr(self) -> str:
        return f"n_codes={self.n_codes}, max_gap={self.max_gap}, backend={self.backend!r}"
