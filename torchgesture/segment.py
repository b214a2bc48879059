"""Multi-scale window segmentation (paper Section 4.2), in reduced frames.

Windows of ``Lw = 2 × longest example`` slide with 75 % overlap; inside each window, segments start
every five frames and take ``n_scales + 1`` lengths from ``0.9 × shortest`` to ``1.3 × longest``
example. Segments from overlapping windows share start points, so the result is given once per
stream as unique start points × lengths with a validity mask (what the DTAK stage evaluates), plus
the window membership of each start for the per-window overlap suppression. The exact rules are
in ``docs/stages.md``.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import torch
from torch import nn

__all__ = ["Segmentation", "multiscale_segments", "MultiScaleSegmenter"]


def _round_half_up(v: float) -> int:
    # The 1e-9 absorbs binary representation error (0.9 * 15 = 13.500000000000002).
    return math.floor(v + 0.5 + 1e-9)


@dataclasses.dataclass
class Segmentation:
    """The candidate segments of one (reduced) stream.

    Attributes:
        lengths: ``(L,)`` long, increasing segment lengths.
        windows: ``(W, 2)`` long, ``[start, end)`` of each window.
        starts: ``(S,)`` long, increasing unique segment start points.
        mask: ``(S, L)`` bool, segment ``(starts[s], lengths[l])`` is a candidate: it lies in a
            window whose start grid contains ``starts[s]``.
        members: ``(M, 2)`` long ``[start index, window index]`` pairs (start ``s`` is on the grid
            of window ``w``), sorted by window then start.
        n_frames: length of the stream.
        window_length: ``Lw``.
        hop: window hop.
    """

    lengths: torch.Tensor
    windows: torch.Tensor
    starts: torch.Tensor
    mask: torch.Tensor
    members: torch.Tensor
    n_frames: int
    window_length: int
    hop: int

    @property
    def n_segments(self) -> int:
        """Number of distinct candidate segments, ``mask.sum()``."""
        return int(self.mask.sum())

    def segments(self) -> torch.Tensor:
        """``(N, 2)`` long ``[start, length]`` of every candidate, ordered by start then length."""
        s, l = self.mask.nonzero(as_tuple=True)
        return torch.stack([self.starts[s], self.lengths[l]], 1)

    def window_mask(self) -> torch.Tensor:
        """``(M, L)`` bool: the segment ``(starts[members[m, 0]], lengths[l])`` is inside window
        ``members[m, 1]`` — the candidates of each window, for suppression within a window."""
        s = self.starts[self.members[:, 0]]
        end = self.windows[self.members[:, 1], 1]
        return s.unsqueeze(1) + self.lengths.unsqueeze(0) <= end.unsqueeze(1)


def _segment_lengths(shortest: int, longest: int, n_scales: int, min_factor: float, max_factor: float):
    grid = torch.linspace(min_factor * shortest, max_factor * longest, n_scales + 1, dtype=torch.float64)
    return torch.unique(torch.tensor([max(1, _round_half_up(v)) for v in grid.tolist()]))


def multiscale_segments(n_frames: int, example_lengths: Sequence[int] | torch.Tensor, start_step: int = 5,
                        n_scales: int = 30, window_factor: float = 2.0, overlap: float = 0.75,
                        min_factor: float = 0.9, max_factor: float = 1.3) -> Segmentation:
    """Multi-scale windows and segments over a stream of ``n_frames`` (reduced) frames.

    With ``a`` / ``b`` the shortest / longest example length:

    - lengths: ``round(Lmin* + k (Lmax* - Lmin*) / n_scales)`` for ``k = 0..n_scales`` with
      ``Lmin* = min_factor·a``, ``Lmax* = max_factor·b``, halves rounded up, at least 1, sorted and
      deduplicated (so there are ``n_scales + 1`` lengths when ``Lmax* - Lmin* >= n_scales``);
    - window length ``Lw = max(round(window_factor·b), Lmax)``, hop ``max(1, round((1 - overlap)·Lw))``;
      windows start at ``0, hop, 2·hop, …`` while they end before the stream does, and one more
      window is placed flush with the end ``[n - Lw, n)``; a stream no longer than ``Lw`` is one
      window ``[0, n)``;
    - in a window ``[w0, w1)`` segments start at ``w0 + start_step·j`` for ``w0 + start_step·j + Lmin <= w1``
      and take every length with ``start + length <= w1``.

    A stream shorter than ``Lmin`` gets an empty segmentation (no windows, no starts).

    Args:
        n_frames: stream length (reduced frames).
        example_lengths: lengths of the examples (reduced frames), each ≥ 1.

    >>> seg = multiscale_segments(100, [20, 30])
    >>> seg.lengths[0].item(), seg.lengths[-1].item(), len(seg.lengths), seg.window_length, seg.hop
    (18, 39, 22, 60, 15)
    >>> seg.windows.tolist()
    [[0, 60], [15, 75], [30, 90], [40, 100]]
    >>> seg.starts[:4].tolist(), seg.mask.shape
    ([0, 5, 10, 15], torch.Size([17, 22]))
    """
    if isinstance(n_frames, bool) or int(n_frames) != n_frames or n_frames < 0:
        raise ValueError(f"n_frames must be a non-negative integer, got {n_frames}")
    ex = torch.as_tensor(example_lengths)
    if ex.ndim != 1 or ex.numel() == 0:
        raise ValueError(f"example_lengths must be a non-empty 1-D sequence, got shape {tuple(ex.shape)}")
    if ex.is_floating_point() or ex.is_complex() or ex.dtype == torch.bool:
        raise ValueError(f"example_lengths must be integers (reduced frames), got {ex.dtype}")
    if (ex < 1).any():
        raise ValueError(f"example lengths must be at least 1 frame, got {ex.tolist()}")
    if int(start_step) != start_step or start_step < 1 or int(n_scales) != n_scales or n_scales < 1:
        raise ValueError(f"start_step and n_scales must be positive integers, got {start_step}, {n_scales}")
    if not 0.0 <= overlap < 1.0:
        raise ValueError(f"overlap must be in [0, 1), got {overlap}")
    if not (0.0 < min_factor <= max_factor and window_factor > 0.0):
        raise ValueError(f"need 0 < min_factor <= max_factor and window_factor > 0, "
                         f"got {min_factor}, {max_factor}, {window_factor}")
    n_frames, start_step, n_scales = int(n_frames), int(start_step), int(n_scales)
    shortest, longest = int(ex.min()), int(ex.max())
    lengths = _segment_lengths(shortest, longest, n_scales, min_factor, max_factor)
    lmin, lmax = int(lengths[0]), int(lengths[-1])
    lw = max(_round_half_up(window_factor * longest), lmax)
    hop = max(1, _round_half_up((1.0 - overlap) * lw))
    if n_frames < lmin:
        return Segmentation(lengths, torch.zeros(0, 2, dtype=torch.long), torch.zeros(0, dtype=torch.long),
                            torch.zeros(0, len(lengths), dtype=torch.bool), torch.zeros(0, 2, dtype=torch.long),
                            n_frames, lw, hop)
    if n_frames <= lw:
        w0 = torch.zeros(1, dtype=torch.long)
    else:
        w0 = torch.cat([torch.arange(0, n_frames - lw, hop), torch.tensor([n_frames - lw])])
    w1 = (w0 + lw).clamp(max=n_frames)
    windows = torch.stack([w0, w1], 1)

    # (W, J) start grid; every window is at least Lmin long, so its first start is valid.
    n_grid = (w1 - w0 - lmin) // start_step + 1
    j = torch.arange(int(n_grid.max()))
    on_grid = j.unsqueeze(0) < n_grid.unsqueeze(1)
    grid = w0.unsqueeze(1) + start_step * j.unsqueeze(0)
    win_idx = torch.arange(len(w0)).unsqueeze(1).expand_as(grid)
    s_all, w_all = grid[on_grid], win_idx[on_grid]
    starts, inv = torch.unique(s_all, return_inverse=True)
    members = torch.stack([inv, w_all], 1)
    max_end = torch.zeros(len(starts), dtype=torch.long).scatter_reduce_(0, inv, w1[w_all], "amax")
    mask = starts.unsqueeze(1) + lengths.unsqueeze(0) <= max_end.unsqueeze(1)
    return Segmentation(lengths, windows, starts, mask, members, n_frames, lw, hop)


class MultiScaleSegmenter(nn.Module):
    """Module twin of :func:`multiscale_segments`: the constructor stores the parameters,
    ``forward(n_frames, example_lengths)`` returns the :class:`Segmentation`.

    >>> MultiScaleSegmenter(start_step=5)(100, [20, 30]).n_segments > 0
    True
    """

    def __init__(self, start_step: int = 5, n_scales: int = 30, window_factor: float = 2.0,
                 overlap: float = 0.75, min_factor: float = 0.9, max_factor: float = 1.3):
        super().__init__()
        self.start_step, self.n_scales, self.window_factor = start_step, n_scales, window_factor
        self.overlap, self.min_factor, self.max_factor = overlap, min_factor, max_factor

    def forward(self, n_frames: int, example_lengths: Sequence[int] | torch.Tensor) -> Segmentation:
        return multiscale_segments(n_frames, example_lengths, self.start_step, self.n_scales, self.window_factor,
                                   self.overlap, self.min_factor, self.max_factor)

    def extra_repr(self) -> str:
        return (f"start_step={self.start_step}, n_scales={self.n_scales}, window_factor={self.window_factor}, "
                f"overlap={self.overlap}, min_factor={self.min_factor}, max_factor={self.max_factor}")
