"""Metrics for synthesized motion against recorded motion: canonical correlation and velocity
statistics (the objective measures of speech-driven animation, e.g. Sadoughi & Busso 2015, 2019).

Both take one ``(T, D)`` tensor or a list of them (sequences are concatenated for the
correlation; velocities never cross a sequence boundary). Everything is computed in float64.
"""
from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = ["VelocityStatistics", "canonical_correlation", "canonical_correlations", "velocity_statistics"]


def _stack(x, name: str) -> list[torch.Tensor]:
    seqs = [x] if isinstance(x, torch.Tensor) else list(x)
    if not seqs:
        raise ValueError(f"{name}: no sequences")
    out = []
    for i, s in enumerate(seqs):
        s = torch.as_tensor(s)
        if s.ndim != 2 or s.shape[1] < 1:
            raise ValueError(f"{name} sequence {i} must be (T, D), got shape {tuple(s.shape)}")
        if out and s.shape[1] != out[0].shape[1]:
            raise ValueError(f"{name} sequence {i} has {s.shape[1]} channels, expected {out[0].shape[1]}")
        out.append(s.double())
    return out


def _basis(a: torch.Tensor) -> torch.Tensor:
    """Orthonormal basis ``(N, r)`` of the column space of the centred ``a`` (numerical rank r)."""
    a = a - a.mean(0)
    u, s, _ = torch.linalg.svd(a, full_matrices=False)
    s = s.detach()  # the rank decision is not differentiated
    tol = max(float(s.max()) * max(a.shape) * torch.finfo(a.dtype).eps, 1e-300)
    return u[:, s > tol]


def canonical_correlations(x, y) -> torch.Tensor:
    """All canonical correlations between two multichannel signals, largest first.

    The singular values of ``Qxᵀ Qy``, where ``Q`` are orthonormal bases of the centred data
    (from the SVD, so rank-deficient or constant channels are dropped rather than inverted).

    Args:
        x: ``(N, Dx)`` tensor or a list of ``(T_i, Dx)`` (concatenated).
        y: ``(N, Dy)``, the same frames.

    Returns:
        ``(min(Dx, Dy),)`` float64 in ``[0, 1]``; directions beyond the numerical rank get 0.

    Raises:
        ValueError: frame counts differ, fewer than 2 frames, or not ``(T, D)``.

    >>> t = torch.linspace(0, 6, 200)[:, None]
    >>> x = torch.cat([torch.sin(t), torch.cos(3 * t)], 1)
    >>> canonical_correlations(x, x @ torch.tensor([[1.0, 2.0], [0.5, -1.0]])).round(decimals=6)
    tensor([1., 1.], dtype=torch.float64)
    """
    xs, ys = torch.cat(_stack(x, "x")), torch.cat(_stack(y, "y"))
    if xs.shape[0] != ys.shape[0]:
        raise ValueError(f"x has {xs.shape[0]} frames but y has {ys.shape[0]}")
    if xs.shape[0] < 2:
        raise ValueError("canonical correlation needs at least 2 frames")
    k = min(xs.shape[1], ys.shape[1])
    qx, qy = _basis(xs), _basis(ys)
    out = xs.new_zeros(k)
    if qx.shape[1] and qy.shape[1]:
        rho = torch.linalg.svdvals(qx.T @ qy).clamp(0.0, 1.0)
        out = torch.cat([rho[:k], out[rho.shape[0]:]])
    return out


def canonical_correlation(x, y) -> float:
    """The first canonical correlation between synthesized and recorded motion.

    The largest correlation between any linear combination of the channels of ``x`` and any of
    ``y``: 1 when one is a linear function of the other, invariant to affine changes of either.
    Signals without variance give 0.

    Args: as :func:`canonical_correlations`.

    >>> g = torch.Generator().manual_seed(0)
    >>> x = torch.randn(500, 3, generator=g)
    >>> round(canonical_correlation(x, 2 * x[:, :1] + 1), 6)
    1.0
    >>> canonical_correlation(x, torch.randn(500, 3, generator=g)) < 0.2
    True
    """
    return float(canonical_correlations(x, y)[0])


class VelocityStatistics(NamedTuple):
    """Angular speed per channel (degrees per second): ``mean`` and ``std`` ``(D,)`` float64 over
    ``n`` frame pairs."""

    mean: torch.Tensor
    std: torch.Tensor
    n: int


def velocity_statistics(motion, fps: float, wrap: bool = True) -> VelocityStatistics:
    """Mean and standard deviation of the angular speed ``|Δθ| · fps`` of every channel.

    Args:
        motion: ``(T, D)`` angles in degrees, or a list of them (differences never cross a
            sequence boundary).
        fps: frame rate.
        wrap: take each difference modulo 360 into ``[-180, 180)`` (Euler angles that cross
            ±180° are not a full turn in one frame).

    Returns:
        a :class:`VelocityStatistics`.

    Raises:
        ValueError: ``fps <= 0``, no frame pair, or not ``(T, D)``.

    >>> x = torch.tensor([[0.0, 179.0], [1.0, -179.0], [3.0, -178.0]])
    >>> v = velocity_statistics(x, fps=10)
    >>> v.mean.tolist(), v.n
    ([15.0, 15.0], 2)
    """
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    diffs = [torch.diff(s, dim=0) for s in _stack(motion, "motion") if s.shape[0] > 1]
    if not diffs:
        raise ValueError("velocity statistics need at least one sequence of 2 frames or more")
    d = torch.cat(diffs)
    if wrap:
        d = torch.remainder(d + 180.0, 360.0) - 180.0
    speed = d.abs() * fps
    return VelocityStatistics(speed.mean(0), speed.std(0, unbiased=False), int(speed.shape[0]))
