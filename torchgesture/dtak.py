"""Dynamic time alignment kernel (DTAK): similarity of two sequences regardless of duration.

Exactly Zhou's ACA/HACA ``dtakFord`` with unit frame weights and no local constraint (the
paper's Eq. 1-2): with ``K[i, j] = exp(-||x_i - y_j||^2 / (2 sigma^2))``,

- ``U[0, 0] = 2 K[0, 0]``; first row ``U[0, j] = U[0, j-1] + K[0, j]``; first column
  ``U[i, 0] = U[i-1, 0] + K[i, 0]``;
- ``U[i, j] = max(U[i-1, j] + K, U[i-1, j-1] + 2 K, U[i, j-1] + K)``;
- ``tau = U[lx-1, ly-1] / (lx + ly)``, in ``[0, 1]`` (1 for identical sequences).

``warp_weight`` (``w``, default 1 = Zhou's) generalises the step weights to ``(w, 2, w)``:
``U[i, j] = max(U[i-1, j] + w K, U[i-1, j-1] + 2 K, U[i, j-1] + w K)`` (first row and column
likewise with ``w K``). With ``w = 1`` every monotone path has the same total weight ``lx + ly``,
so warping is free; with ``w < 1`` a vertical or horizontal step earns less than half a diagonal
one, so alignments that stretch time score lower (a time-stretched copy no longer scores 1, and
sequences of different lengths score at most ``(2 min(lx, ly) + w |lx - ly|) / (lx + ly)``).
``tau`` stays in ``[0, 1]`` for ``w`` in ``[0, 1]``. docs/dtak.md says why the retriever uses
``w < 1``.

``weights`` (optional, ``(D,)``, >= 0) weigh the frame dimensions inside the kernel:
``K[i, j] = exp(-sum_d weights[d] (x_id - y_jd)^2 / (2 sigma^2))`` (a diagonal bandwidth);
:func:`consistency_weights` derives them from the examples.

Two backends compute the same numbers (to ~1e-6):

- ``"torch"``: device-agnostic and differentiable. One row at a time for the whole batch, using
  the row recurrence as a max-plus scan: with ``A[j] = max(U[i-1, j] + w K, U[i-1, j-1] + 2 K)``
  and ``C = cumsum_j w K[i]``, ``U[i] = C + cummax(A - C)``.
- ``"numba"``: a compiled CPU kernel (:mod:`torchgesture._dtak_numba`) that vectorises across
  examples and runs candidates / starts in parallel on ``torch.get_num_threads()`` threads.

``backend="auto"`` (the default) picks numba for CPU tensors when it imports and no input needs a
gradient, torch otherwise (CUDA, autograd). See docs/dtak.md for the design and the timings.
"""
from __future__ import annotations

import math
from typing import Literal

import numpy as np
import torch
from torch import nn

__all__ = ["gaussian_frame_kernel", "dtak", "cdist_dtak", "multiscale_dtak", "adaptive_sigma",
           "consistency_weights", "DTAK", "MultiScaleDTAK"]

Backend = Literal["auto", "torch", "numba"]
SigmaRule = Literal["zhou", "median", "mean", "nn"]

#: Elements per intermediate tensor of the torch backend (its chunk size).
_TORCH_BUDGET = 1 << 22
#: Elements of the shared frame-kernel block of the numba backend (64 MiB in float32).
_NUMBA_BUDGET = 1 << 24
_FLOATS = (torch.float32, torch.float64)
#: Smallest frame-kernel exponent: exp() of it is a normal number (~1.7e-38 / ~3e-308).
_LOWEST_EXPONENT = {torch.float32: -125.5 * math.log(2.0), torch.float64: -1021.5 * math.log(2.0)}

_nb_module = None


def _nb():
    """The compiled kernels, or None when numba does not import (imported lazily: compiling or
    loading the cache costs a second, which pure-torch users should not pay)."""
    global _nb_module
    if _nb_module is None:
        try:
            import numba

            from . import _dtak_numba
        except ImportError:
            _nb_module = False
        else:
            # Starting numba's pool with its OpenMP layer resets the OpenMP thread count that
            # torch shares: keep the user's torch setting.
            threads = torch.get_num_threads()
            numba.get_num_threads()
            torch.set_num_threads(threads)
            _nb_module = _dtak_numba
    return _nb_module or None


# --------------------------------------------------------------------------- validation


def _check_seq(name: str, t, ndim: int, what: str) -> torch.Tensor:
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor {what}, got {type(t).__name__}")
    if t.ndim != ndim:
        raise ValueError(f"{name} must have shape {what}, got {tuple(t.shape)}")
    if t.dtype not in _FLOATS:
        raise ValueError(f"{name} must be float32 or float64, got {t.dtype}")
    if t.shape[-1] < 1 or t.shape[-2] < 1:
        raise ValueError(f"{name} must have at least one frame and one dimension, got {tuple(t.shape)}")
    return t


def _check_pair(xname: str, x: torch.Tensor, yname: str, y: torch.Tensor) -> None:
    if x.shape[-1] != y.shape[-1]:
        raise ValueError(f"{xname} and {yname} have different frame dimensions D: "
                         f"{x.shape[-1]} vs {y.shape[-1]}")
    if x.dtype != y.dtype:
        raise ValueError(f"{xname} and {yname} must have the same dtype, got {x.dtype} and {y.dtype}")
    if x.device != y.device:
        raise ValueError(f"{xname} and {yname} must be on the same device, got {x.device} and {y.device}")


def _check_sigma(sigma) -> float | torch.Tensor:
    if isinstance(sigma, torch.Tensor):
        if sigma.numel() != 1:
            raise ValueError(f"sigma must be a number or a one-element tensor, got shape {tuple(sigma.shape)}")
        value = float(sigma.detach())
    elif isinstance(sigma, (int, float)) and not isinstance(sigma, bool):
        value = float(sigma)
    else:
        raise ValueError(f"sigma must be a positive number, got {sigma!r}")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"sigma must be a positive finite number, got {value}")
    return sigma.reshape(()) if isinstance(sigma, torch.Tensor) else value


def _weight_scale(weights, ref: torch.Tensor) -> torch.Tensor | None:
    """``sqrt(weights)`` in ``ref``'s dtype and device (frames times it give the weighted kernel),
    or None for no weights."""
    if weights is None:
        return None
    d = ref.shape[-1]
    if not isinstance(weights, torch.Tensor) or weights.shape != (d,) or not weights.dtype.is_floating_point:
        raise ValueError(f"weights must be a ({d},) float tensor (one per frame dimension), got "
                         f"{tuple(weights.shape) if isinstance(weights, torch.Tensor) else type(weights).__name__}")
    if not bool(torch.isfinite(weights).all()) or bool((weights < 0).any()):
        raise ValueError(f"weights must be finite and >= 0, got {weights.tolist()}")
    if not bool((weights > 0).any()):
        raise ValueError("weights are all 0: the kernel would ignore every dimension")
    return weights.to(dtype=ref.dtype, device=ref.device).sqrt()


def _check_index(name: str, t, what: str) -> torch.Tensor:
    """A 1-D integer tensor (lengths, starts)."""
    if not isinstance(t, torch.Tensor) or t.dtype.is_floating_point or t.dtype.is_complex \
            or t.dtype == torch.bool:
        raise ValueError(f"{name} must be an integer tensor {what}, got {getattr(t, 'dtype', type(t).__name__)}")
    if t.ndim != 1:
        raise ValueError(f"{name} must have shape {what}, got {tuple(t.shape)}")
    return t


def _check_lengths(name: str, lengths, n: int, lmax: int, device) -> torch.Tensor:
    """Lengths as a long tensor on ``device``; None means every sequence is ``lmax`` long."""
    if lengths is None:
        return torch.full((n,), lmax, dtype=torch.long, device=device)
    _check_index(name, lengths, f"({n},)")
    if lengths.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {tuple(lengths.shape)}")
    if n and (int(lengths.min()) < 1 or int(lengths.max()) > lmax):
        raise ValueError(f"{name} must lie in [1, {lmax}], got values in "
                         f"[{int(lengths.min())}, {int(lengths.max())}]")
    return lengths.to(device=device, dtype=torch.long)


def _check_warp(warp_weight) -> float:
    w = float(warp_weight)
    if not 0.0 <= w <= 1.0:
        raise ValueError(f"warp_weight must lie in [0, 1] (1 = Zhou's DTAK), got {warp_weight}")
    return w


def _check_backend(backend) -> str:
    if backend not in ("auto", "torch", "numba"):
        raise ValueError(f"backend must be 'auto', 'torch' or 'numba', got {backend!r}")
    return backend


def _use_numba(backend: str, tensors, sigma) -> bool:
    """Resolve ``backend`` for these inputs (see the module docstring)."""
    if backend == "torch":
        return False
    grad = torch.is_grad_enabled() and (any(t.requires_grad for t in tensors)
                                        or (isinstance(sigma, torch.Tensor) and sigma.requires_grad))
    cpu = all(t.device.type == "cpu" for t in tensors)
    if backend == "numba":
        if _nb() is None:
            raise ValueError("backend='numba' needs numba (pip install numba)")
        if not cpu:
            raise ValueError("backend='numba' runs on CPU tensors only; use backend='torch' on other devices")
        if grad:
            raise ValueError("backend='numba' is not differentiable; use backend='torch' for gradients")
        return True
    return cpu and not grad and _nb() is not None


def _gamma(sigma):
    """1 / (2 sigma^2), a tensor when sigma is one (so it stays differentiable)."""
    return 0.5 / sigma ** 2


#: DP cells per thread below which the numba backend uses fewer threads: waking a worker costs
#: microseconds on an idle machine but milliseconds on a busy one, more than a small call's work.
_CELLS_PER_THREAD = 1 << 20


def _numba_threads(cells: int) -> int:
    """As many numba threads as torch uses (one knob for the user), fewer for small work."""
    import numba
    n = max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS,
                   cells // _CELLS_PER_THREAD))
    numba.set_num_threads(n)
    return n


# --------------------------------------------------------------------------- frame kernel


def _gauss(x: torch.Tensor, y: torch.Tensor, gamma) -> torch.Tensor:
    """(..., P, D) x (..., R, D) -> (..., P, R) Gaussian kernel."""
    # Direct differences, not ||x||^2 + ||y||^2 - 2 x.y: the latter cancels badly in float32
    # when sigma is small (0.1 on z-scores would give kernel errors ~1e-4).
    d = torch.cdist(x, y, compute_mode="donot_use_mm_for_euclid_dist")
    # The exponent is clamped just above log(smallest normal), as in the numba backend: an
    # underflowing exp is ~30x slower, subnormal values slow every later add ~10x on x86, and
    # the clamp changes tau by < 1e-37.
    return torch.exp((-gamma * d.square()).clamp_min(_LOWEST_EXPONENT[d.dtype]))


def gaussian_frame_kernel(x: torch.Tensor, y: torch.Tensor,
                          sigma: float | torch.Tensor) -> torch.Tensor:
    """Gaussian frame similarity ``K[..., i, j] = exp(-||x_i - y_j||^2 / (2 sigma^2))`` (Eq. 2).

    Args:
        x: ``(..., Lx, D)`` frames.
        y: ``(..., Ly, D)`` frames; leading dimensions broadcast against ``x``'s.
        sigma: kernel width (> 0), a number or a one-element tensor.

    Returns:
        ``(..., Lx, Ly)`` in the input dtype, in ``(0, 1]``.

    >>> gaussian_frame_kernel(torch.tensor([[0.0], [1.0]]), torch.tensor([[0.0]]), sigma=1.0)
    tensor([[1.0000],
            [0.6065]])
    """
    for name, t in (("x", x), ("y", y)):
        if not isinstance(t, torch.Tensor) or t.ndim < 2 or t.dtype not in _FLOATS:
            raise ValueError(f"{name} must be a float32/float64 tensor of shape (..., L, D), "
                             f"got {getattr(t, 'shape', type(t).__name__)}")
    _check_pair("x", x, "y", y)
    sigma = _check_sigma(sigma)
    return _gauss(x, y, _gamma(sigma))


# --------------------------------------------------------------------------- torch backend


def _initial_row(shape, ly: int, like: torch.Tensor) -> torch.Tensor:
    """The virtual row above row 0 with a virtual column in front: U[-1, -1] = 0 (so that
    U[0, 0] = 2 K[0, 0]), everything else unreachable (-inf)."""
    prev = torch.full((*shape, ly + 1), -math.inf, dtype=like.dtype, device=like.device)
    prev[..., 0] = 0.0
    return prev


def _step(prev: torch.Tensor, k: torch.Tensor, warp: float) -> torch.Tensor:
    """One DP row for a batch: prev ``(..., Ly + 1)`` (previous row, virtual column first),
    k ``(..., Ly)`` this row's frame kernel -> this row ``(..., Ly)``.

    ``U[j] = max(A[j], U[j-1] + w K[j])`` unrolls to ``max_m<=j (A[m] + w K[m+1] + ... + w K[j])``,
    i.e. ``C + cummax(A - C)`` with ``C = cumsum w K``: a scan instead of a loop over columns.
    """
    kw = k if warp == 1.0 else warp * k
    a = torch.maximum(prev[..., 1:] + kw, prev[..., :-1] + 2 * k)
    c = kw.cumsum(-1)
    return c + torch.cummax(a - c, dim=-1).values


def _next_prev(u: torch.Tensor) -> torch.Tensor:
    return torch.cat([torch.full_like(u[..., :1], -math.inf), u], dim=-1)


def _read(u: torch.Tensor, yl: torch.Tensor, rows: int) -> torch.Tensor:
    """tau at column yl - 1 of every example: u (B, E, Ly) -> (B, E)."""
    idx = (yl - 1).expand(u.shape[0], -1).unsqueeze(-1)
    return u.gather(-1, idx).squeeze(-1) / (rows + yl).to(u.dtype)


def _cdist_torch(x, xl, y, yl, gamma, warp) -> torch.Tensor:
    n, _, d = x.shape
    m, ly, _ = y.shape
    # Sorting by length puts similar candidates in one chunk, so few rows are wasted.
    order = torch.argsort(xl, descending=True)
    chunk = max(1, _TORCH_BUDGET // (m * ly))
    yflat = y.reshape(m * ly, d)
    outs = []
    for c0 in range(0, n, chunk):
        idx = order[c0:c0 + chunk]
        xc, lc = x[idx], xl[idx]
        stops = sorted(set(lc.tolist()))
        res = x.new_zeros(len(idx), m)
        prev = _initial_row((len(idx), m), ly, x)
        for i in range(stops[-1]):
            u = _step(prev, _gauss(xc[:, i], yflat, gamma).view(-1, m, ly), warp)
            if i + 1 in stops:
                res = torch.where((lc == i + 1)[:, None], _read(u, yl, i + 1), res)
            prev = _next_prev(u)
        outs.append(res)
    return torch.cat(outs)[torch.argsort(order)]


def _multiscale_torch(stream, frames, pos, lengths, ex, el, gamma, warp) -> torch.Tensor:
    """One chunk of starts: rows ``frames`` (R,) of the stream are the only kernel rows needed;
    start k uses rows pos[k] + i. Returns (S_c, L, E)."""
    e_all, ly, d = ex.shape
    # (R, E, Ly): each stream frame's kernel, shared by every start that covers it
    kern = _gauss(stream[frames], ex.reshape(e_all * ly, d), gamma).view(-1, e_all, ly)
    want = {}
    for li, length in enumerate(lengths.tolist()):
        want.setdefault(length, []).append(li)
    out = [None] * lengths.numel()
    prev = _initial_row((pos.numel(), e_all), ly, stream)
    for i in range(max(want)):
        u = _step(prev, kern[pos + i], warp)
        for li in want.get(i + 1, ()):
            out[li] = _read(u, el, i + 1)
        prev = _next_prev(u)
    return torch.stack(out, dim=1)


# --------------------------------------------------------------------------- numba backend


def _cdist_numba(x, xl, y, yl, gamma, warp) -> torch.Tensor:
    nb = _nb()
    xn = x.detach().contiguous().numpy()
    dtype = xn.dtype
    lay = nb.Layout(yl.numpy())
    yflat = lay.compact(y.detach().contiguous().numpy())
    threads = _numba_threads(int(xl.sum()) * yflat.shape[1])
    out_l = np.empty((x.shape[0], y.shape[0]), dtype=dtype)
    nb.cdist_kernel(xn, xl.numpy().astype(np.int64), yflat, lay.ly, lay.lyg, lay.koff, lay.soff,
                    lay.ns, lay.ridx, dtype.type(gamma), dtype.type(warp), *nb.exp_constants(dtype), threads * 8,
                    out_l)
    out = np.empty_like(out_l)
    out[:, lay.perm] = out_l
    return torch.from_numpy(out)


# --------------------------------------------------------------------------- public API


def cdist_dtak(x: torch.Tensor, y: torch.Tensor, sigma: float | torch.Tensor,
               x_lengths: torch.Tensor | None = None, y_lengths: torch.Tensor | None = None,
               backend: Backend = "auto", warp_weight: float = 1.0,
               weights: torch.Tensor | None = None) -> torch.Tensor:
    """DTAK between every sequence of ``x`` and every sequence of ``y`` (padded batches).

    Args:
        x: ``(N, Lx, D)`` padded sequences (values past ``x_lengths`` are ignored).
        y: ``(M, Ly, D)`` padded sequences.
        sigma: Gaussian frame-kernel width (> 0).
        x_lengths: ``(N,)`` integer lengths in ``[1, Lx]``; None = all ``Lx``.
        y_lengths: ``(M,)`` integer lengths in ``[1, Ly]``; None = all ``Ly``.
        backend: ``"auto"``, ``"torch"`` or ``"numba"`` (see the module docstring).
        warp_weight: weight ``w`` in ``[0, 1]`` of the kernel on vertical and horizontal steps
            (1: Zhou's DTAK; see the module docstring).
        weights: ``(D,)`` per-dimension kernel weights (>= 0, not all 0); None = all 1.

    Returns:
        ``(N, M)`` tau in ``[0, 1]``, in the input dtype, on the input device.

    >>> x = torch.tensor([[[0.0], [1.0], [1.0]], [[1.0], [0.0], [0.0]]])
    >>> cdist_dtak(x, torch.tensor([[[0.0], [2.0]]]), sigma=1.0, x_lengths=torch.tensor([3, 2]))
    tensor([[0.7639],
            [0.5871]])
    """
    _check_backend(backend)
    _check_seq("x", x, 3, "(N, Lx, D)")
    _check_seq("y", y, 3, "(M, Ly, D)")
    _check_pair("x", x, "y", y)
    sigma = _check_sigma(sigma)
    warp = _check_warp(warp_weight)
    xl = _check_lengths("x_lengths", x_lengths, x.shape[0], x.shape[1], x.device)
    yl = _check_lengths("y_lengths", y_lengths, y.shape[0], y.shape[1], x.device)
    scale = _weight_scale(weights, x)
    if x.shape[0] == 0 or y.shape[0] == 0:
        return x.new_zeros(x.shape[0], y.shape[0])
    if scale is not None:
        x, y = x * scale, y * scale
    if _use_numba(backend, (x, y), sigma):
        return _cdist_numba(x, xl, y, yl, _gamma(float(sigma)), warp)
    # Zero the padding so that non-finite padding cannot leak NaN into gradients.
    x = torch.where(torch.arange(x.shape[1], device=x.device)[None, :, None] < xl[:, None, None], x, 0)
    y = torch.where(torch.arange(y.shape[1], device=y.device)[None, :, None] < yl[:, None, None], y, 0)
    return _cdist_torch(x, xl, y, yl, _gamma(sigma), warp)


def dtak(x: torch.Tensor, y: torch.Tensor, sigma: float | torch.Tensor,
         backend: Backend = "auto", warp_weight: float = 1.0, weights: torch.Tensor | None = None) -> torch.Tensor:
    """DTAK of two sequences: ``x`` ``(Lx, D)``, ``y`` ``(Ly, D)`` -> 0-dim tau in ``[0, 1]``.

    With the default ``warp_weight=1`` warping is free: a time-stretched copy scores 1; with
    ``warp_weight < 1`` it scores less (see the module docstring). ``weights``: ``(D,)``
    per-dimension kernel weights, as in :func:`cdist_dtak`.

    >>> x = torch.tensor([[0.0], [1.0], [1.0]])
    >>> dtak(x, torch.tensor([[0.0], [1.0]]), sigma=1.0)
    tensor(1.)
    >>> dtak(x, torch.tensor([[0.0], [2.0]]), sigma=1.0)
    tensor(0.7639)
    >>> dtak(x, torch.tensor([[0.0], [1.0]]), sigma=1.0, warp_weight=0.5)  # (2 + 2 + 0.5) / 5
    tensor(0.9000)
    """
    _check_seq("x", x, 2, "(Lx, D)")
    _check_seq("y", y, 2, "(Ly, D)")
    return cdist_dtak(x[None], y[None], sigma, backend=backend, warp_weight=warp_weight, weights=weights)[0, 0]


def _plan(starts_sorted: np.ndarray, lmax: int, max_rows: int, max_starts: int):
    """Chunks of sorted starts sharing one frame-kernel block.

    Yields ``(k0, k1, frames, pos)``: starts ``k0:k1`` need the stream rows ``frames`` (the union
    of their segments, sorted) and start ``k`` reads rows ``pos[k - k0] + i`` of that block.
    """
    step = np.minimum(np.diff(starts_sorted), lmax)
    cum = np.concatenate([[0], np.cumsum(step)])  # union rows before each start
    k0, n = 0, starts_sorted.size
    while k0 < n:
        k1 = int(np.searchsorted(cum, cum[k0] + max(max_rows - lmax, 0), side="right"))
        k1 = min(max(k1, k0 + 1), k0 + max_starts, n)
        pos = cum[k0:k1] - cum[k0]
        nrows = int(pos[-1]) + lmax
        owner = np.searchsorted(pos, np.arange(nrows), side="right") - 1
        frames = starts_sorted[k0:k1][owner] + (np.arange(nrows) - pos[owner])
        yield k0, k1, frames, pos
        k0 = k1


def multiscale_dtak(stream: torch.Tensor, starts: torch.Tensor, lengths: torch.Tensor,
                    examples: torch.Tensor, example_lengths: torch.Tensor | None,
                    sigma: float | torch.Tensor, backend: Backend = "auto",
                    warp_weight: float = 1.0, weights: torch.Tensor | None = None) -> torch.Tensor:
    """DTAK of every multi-scale segment of a stream against every example.

    ``out[s, l, e] = dtak(stream[starts[s] : starts[s] + lengths[l]], examples[e, :example_lengths[e]])``.
    One DP per start, run for ``max(lengths)`` rows, gives every prefix length at once (row
    ``l - 1`` holds the segment of length ``l``), and the stream-vs-example frame kernel is
    computed once per stream frame and shared by every start that covers it.

    Args:
        stream: ``(T, D)`` frames.
        starts: ``(S,)`` integer start frames; every segment must fit:
            ``starts + max(lengths) <= T`` (else ValueError; drop or shorten those starts).
        lengths: ``(L,)`` integer segment lengths >= 1 (any order, usually ascending).
        examples: ``(E, Ly, D)`` padded examples.
        example_lengths: ``(E,)`` integer lengths in ``[1, Ly]``; None = all ``Ly``.
        sigma: Gaussian frame-kernel width (> 0).
        backend: ``"auto"``, ``"torch"`` or ``"numba"``.
        warp_weight: weight in ``[0, 1]`` of the kernel on vertical and horizontal steps (1:
            Zhou's DTAK; see the module docstring).
        weights: ``(D,)`` per-dimension kernel weights (>= 0, not all 0); None = all 1.

    Returns:
        ``(S, L, E)`` tau in the stream's dtype and device.

    >>> stream = torch.tensor([[0.0], [1.0], [2.0], [1.0]])
    >>> out = multiscale_dtak(stream, torch.tensor([0, 1]), torch.tensor([2, 3]),
    ...                       stream[None, :2], None, sigma=1.0)
    >>> out.shape
    torch.Size([2, 2, 1])
    >>> out[0, :, 0]  # stream[0:2] is the example itself
    tensor([1.0000, 0.9213])
    """
    _check_backend(backend)
    _check_seq("stream", stream, 2, "(T, D)")
    _check_seq("examples", examples, 3, "(E, Ly, D)")
    _check_pair("stream", stream, "examples", examples)
    sigma = _check_sigma(sigma)
    warp = _check_warp(warp_weight)
    _check_index("starts", starts, "(S,)")
    _check_index("lengths", lengths, "(L,)")
    el = _check_lengths("example_lengths", example_lengths, examples.shape[0], examples.shape[1],
                        stream.device)
    scale = _weight_scale(weights, stream)
    if scale is not None:
        stream, examples = stream * scale, examples * scale
    t_all = stream.shape[0]
    s_all, l_all, e_all = starts.numel(), lengths.numel(), examples.shape[0]
    if s_all == 0 or l_all == 0 or e_all == 0:
        return stream.new_zeros(s_all, l_all, e_all)
    starts_np = starts.detach().cpu().numpy().astype(np.int64)
    lengths_np = lengths.detach().cpu().numpy().astype(np.int64)
    if lengths_np.min() < 1:
        raise ValueError(f"lengths must be >= 1, got {int(lengths_np.min())}")
    if starts_np.min() < 0:
        raise ValueError(f"starts must be >= 0, got {int(starts_np.min())}")
    lmax = int(lengths_np.max())
    if starts_np.max() + lmax > t_all:
        bad = int(starts_np.max())
        raise ValueError(f"segment starting at frame {bad} with length {lmax} runs past the end of "
                         f"the stream (T={t_all}); drop starts > {t_all - lmax} or call with shorter "
                         f"lengths")
    lorder = np.argsort(lengths_np, kind="stable")
    lsorted = lengths_np[lorder]
    sorder = np.argsort(starts_np, kind="stable")
    ssorted = starts_np[sorder]
    use_nb = _use_numba(backend, (stream, examples), sigma)
    if use_nb:
        nb = _nb()
        stream_np = stream.detach().contiguous().numpy()
        dtype = stream_np.dtype
        lay = nb.Layout(el.numpy())
        yflat = lay.compact(examples.detach().contiguous().numpy())
        _numba_threads(s_all * lmax * yflat.shape[1])
        consts = nb.exp_constants(dtype)
        gamma = dtype.type(_gamma(float(sigma)))
        max_rows = max(lmax, _NUMBA_BUDGET // yflat.shape[1])
        plan = _plan(ssorted, lmax, max_rows, s_all)
    else:
        ex = torch.where(torch.arange(examples.shape[1], device=examples.device)[None, :, None]
                         < el[:, None, None], examples, 0)
        gamma = _gamma(sigma)
        per_row = e_all * examples.shape[1]  # elements of one kernel row / one start's DP row
        plan = _plan(ssorted, lmax, max(lmax, _TORCH_BUDGET // per_row), max(1, _TORCH_BUDGET // per_row))
    if use_nb:
        out = np.empty((s_all, l_all, e_all), dtype=dtype)
    chunks = []  # torch backend: in sorted-start, sorted-length order
    for k0, k1, frames, pos in plan:
        if use_nb:
            krows = np.empty((frames.size, yflat.shape[1]), dtype=dtype)
            nb.frame_kernel_rows(stream_np[frames], yflat, gamma, *consts, krows)
            res_l = np.empty((k1 - k0, l_all, e_all), dtype=dtype)
            nb.multiscale_kernel(krows, pos.astype(np.int64), lsorted, lay.ly, lay.lyg, lay.koff,
                                 lay.soff, lay.ns, lay.ridx, dtype.type(warp), res_l)
            # back to the caller's order of starts, lengths and examples (numpy: one thread, no
            # torch ops to wake the pool for)
            out[np.ix_(sorder[k0:k1], lorder, lay.perm)] = res_l
        else:
            dev = stream.device
            chunks.append(_multiscale_torch(stream, torch.from_numpy(frames).to(dev),
                                            torch.from_numpy(pos).to(dev), torch.from_numpy(lsorted),
                                            ex, el, gamma, warp))
    if use_nb:
        return torch.from_numpy(out)
    inv_s = torch.from_numpy(np.argsort(sorder)).to(stream.device)
    inv_l = torch.from_numpy(np.argsort(lorder)).to(stream.device)
    return torch.cat(chunks)[inv_s][:, inv_l]


def adaptive_sigma(examples: torch.Tensor, example_lengths: torch.Tensor | None = None,
                   rule: SigmaRule = "zhou", nei: float = 0.1, factor: float = 1.0,
                   max_frames: int = 2048) -> float:
    """A Gaussian kernel width derived from the example frames themselves.

    All valid example frames are pooled (``n`` frames; evenly subsampled to ``max_frames``) and
    their pairwise Euclidean distances ``d`` computed. Rules:

    - ``"zhou"``: Zhou's ACA/HACA ``bandG(D, nei)`` on ``D = conDist(X, X)``: sort each column of
      the squared-distance matrix, keep its ``m = min(max(1, floor(n * nei)), n)`` smallest
      entries (the zero self-distance included), and average their square roots.
      ``conKnl`` then uses ``exp(-D / (2 sigma^2))``, i.e. this sigma in Eq. 2.
    - ``"median"`` / ``"mean"``: median / mean of ``d`` over distinct pairs.
    - ``"nn"``: mean nearest-neighbour distance (self excluded).

    The result is multiplied by ``factor``.

    Args:
        examples: ``(E, Ly, D)`` padded examples (e.g. z-normalised angles).
        example_lengths: ``(E,)`` lengths; None = all ``Ly``.

    Returns:
        sigma as a Python float (> 0).

    >>> ex = torch.tensor([[[0.0], [1.0], [3.0]]])
    >>> adaptive_sigma(ex, rule="median"), adaptive_sigma(ex, rule="nn")
    (2.0, 1.3333333333333333)
    """
    _check_seq("examples", examples, 3, "(E, Ly, D)")
    el = _check_lengths("example_lengths", example_lengths, examples.shape[0], examples.shape[1],
                        examples.device)
    if rule not in ("zhou", "median", "mean", "nn"):
        raise ValueError(f"rule must be 'zhou', 'median', 'mean' or 'nn', got {rule!r}")
    if not 0 < nei <= 1:
        raise ValueError(f"nei must lie in (0, 1], got {nei}")
    if not (factor > 0 and math.isfinite(factor)):
        raise ValueError(f"factor must be a positive number, got {factor}")
    if max_frames < 2:
        raise ValueError(f"max_frames must be >= 2, got {max_frames}")
    mask = torch.arange(examples.shape[1], device=examples.device)[None, :] < el[:, None]
    frames = examples[mask].detach().to(torch.float64)
    n = frames.shape[0]
    if n < 2:
        raise ValueError("adaptive_sigma needs at least two example frames")
    if n > max_frames:
        frames = frames[torch.linspace(0, n - 1, max_frames, device=frames.device).round().long()]
        n = max_frames
    sq = frames.square().sum(1)
    d2 = (sq[:, None] + sq[None, :] - 2 * frames @ frames.T).clamp_min(0)  # float64: no cancellation issue
    d2.fill_diagonal_(0)
    if rule == "zhou":
        m = min(max(1, math.floor(n * nei)), n)
        sigma = torch.topk(d2, m, dim=0, largest=False).values.sqrt().mean()
    elif rule == "nn":
        sigma = d2.fill_diagonal_(math.inf).min(0).values.sqrt().mean()
    else:
        i, j = torch.triu_indices(n, n, 1, device=d2.device)
        d = d2[i, j].sqrt()
        sigma = d.median() if rule == "median" else d.mean()
    sigma = float(sigma) * factor
    if not sigma > 0:
        raise ValueError("the example frames do not vary (all distances are 0); sigma would be 0")
    return sigma


def consistency_weights(examples: torch.Tensor, example_lengths: torch.Tensor | None = None) -> torch.Tensor:
    """Per-dimension kernel weights from the examples: how much of each dimension's variance is
    motion inside the examples rather than posture differences between them.

    For dimension ``d``, ``within_d`` is the mean over the examples of the variance of ``d``
    inside each example, and ``between_d`` the variance over the examples of each example's mean
    of ``d``; the weight is ``c_d = within_d / (within_d + between_d)`` (0 where ``d`` never
    varies), scaled so the weights average 1. A dimension the examples move along scores near
    1; one where they only rest at different postures (another actor's idle arm, a head turned
    aside) scores near 0, so the kernel stops comparing it. The ratio is taken however small the
    variances: a channel the examples barely move in but hold at one common value is consistent
    (weight near the top) — real channels do that (a wrist roll fixed in most takes).
    ``docs/retrieval.md`` has the measurements behind it.

    Args:
        examples: ``(E, Ly, D)`` padded examples.
        example_lengths: ``(E,)`` lengths; None = all ``Ly``.

    Returns:
        ``(D,)`` float64 weights, >= 0, mean 1.

    >>> t = torch.linspace(0, 6.28, 20)
    >>> ex = torch.stack([torch.stack([t.sin(), torch.full_like(t, float(k))], 1) for k in range(3)])
    >>> consistency_weights(ex)   # dim 0 moves alike in every example; dim 1 is a posture per example
    tensor([2., 0.], dtype=torch.float64)
    """
    _check_seq("examples", examples, 3, "(E, Ly, D)")
    el = _check_lengths("example_lengths", example_lengths, examples.shape[0], examples.shape[1], examples.device)
    if examples.shape[0] == 0:
        raise ValueError("consistency_weights needs at least one example")
    seqs = [examples[i, :n].detach().to(torch.float64) for i, n in enumerate(el.tolist())]
    within = torch.stack([x.var(0, unbiased=False) for x in seqs]).mean(0)
    between = torch.stack([x.mean(0) for x in seqs]).var(0, unbiased=False)
    total = within + between
    c = torch.where(total > 0, within / torch.where(total > 0, total, 1.0), 0.0)
    if not bool((c > 0).any()):
        raise ValueError("the examples do not move in any dimension: no weight can be derived")
    return c / c.mean()


class DTAK(nn.Module):
    """:func:`cdist_dtak` as a module: ``forward(x, y, x_lengths=None, y_lengths=None)`` -> (N, M).
    ``weights`` (a buffer, ``(D,)`` or None) are the per-dimension kernel weights.

    >>> DTAK(sigma=1.0)(torch.zeros(2, 3, 1), torch.zeros(1, 2, 1)).shape
    torch.Size([2, 1])
    """

    def __init__(self, sigma: float, backend: Backend = "auto", warp_weight: float = 1.0,
                 weights: torch.Tensor | None = None):
        super().__init__()
        self.sigma = _check_sigma(sigma)
        self.backend = _check_backend(backend)
        self.warp_weight = _check_warp(warp_weight)
        self.register_buffer("weights", weights)

    def forward(self, x: torch.Tensor, y: torch.Tensor, x_lengths: torch.Tensor | None = None,
                y_lengths: torch.Tensor | None = None) -> torch.Tensor:
        return cdist_dtak(x, y, self.sigma, x_lengths, y_lengths, backend=self.backend,
                          warp_weight=self.warp_weight, weights=self.weights)

    def extra_repr(self) -> str:
        return _module_repr(self)


class MultiScaleDTAK(nn.Module):
    """:func:`multiscale_dtak` as a module:
    ``forward(stream, starts, lengths, examples, example_lengths=None)`` -> (S, L, E).
    ``weights`` (a buffer, ``(D,)`` or None) are the per-dimension kernel weights.

    >>> m = MultiScaleDTAK(sigma=1.0)
    >>> m(torch.zeros(10, 3), torch.arange(4), torch.tensor([3, 5]), torch.zeros(2, 4, 3)).shape
    torch.Size([4, 2, 2])
    """

    def __init__(self, sigma: float, backend: Backend = "auto", warp_weight: float = 1.0,
                 weights: torch.Tensor | None = None):
        super().__init__()
        self.sigma = _check_sigma(sigma)
        self.backend = _check_backend(backend)
        self.warp_weight = _check_warp(warp_weight)
        self.register_buffer("weights", weights)

    def forward(self, stream: torch.Tensor, starts: torch.Tensor, lengths: torch.Tensor,
                examples: torch.Tensor, example_lengths: torch.Tensor | None = None) -> torch.Tensor:
        return multiscale_dtak(stream, starts, lengths, examples, example_lengths, self.sigma,
                               backend=self.backend, warp_weight=self.warp_weight, weights=self.weights)

    def extra_repr(self) -> str:
        return _module_repr(self)


def _module_repr(m: nn.Module) -> str:
    text = f"sigma={m.sigma}, backend={m.backend!r}, warp_weight={m.warp_weight}"
    if m.weights is not None:
        text += ", weights=[" + ", ".join(f"{w:.2f}" for w in m.weights.tolist()) + "]"
    return text
