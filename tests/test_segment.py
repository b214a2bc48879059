"""Multi-scale window segmentation."""
from __future__ import annotations

import math

import pytest
import torch

from torchgesture.segment import MultiScaleSegmenter, Segmentation, multiscale_segments


def brute_force(seg: Segmentation, start_step: int):
    """Candidates by enumerating windows × grid starts × lengths."""
    lmin = int(seg.lengths[0])
    per_window = []
    for w0, w1 in seg.windows.tolist():
        cands = {(s, l) for s in range(w0, w1 - lmin + 1, start_step) for l in seg.lengths.tolist() if s + l <= w1}
        per_window.append(cands)
    return per_window


def test_31_lengths_with_exact_ends():
    seg = multiscale_segments(1000, [40, 60, 52])
    assert seg.lengths.tolist()[0] == 36 and seg.lengths.tolist()[-1] == 78      # 0.9·40, 1.3·60
    assert len(seg.lengths) == 31 and torch.all(torch.diff(seg.lengths) > 0)
    delta = (78 - 36) / 30
    assert seg.lengths.tolist() == [math.floor(36 + k * delta + 0.5) for k in range(31)]


def test_lengths_rounding_and_dedupe():
    assert multiscale_segments(100, [5]).lengths.tolist() == [5, 6, 7]        # 4.5 → 5, 6.5 → 7 (halves up)
    assert multiscale_segments(100, [15]).lengths[0] == 14                    # 13.5 → 14
    assert multiscale_segments(100, [1]).lengths.tolist() == [1]              # Lmin >= 1
    assert multiscale_segments(100, [2], min_factor=0.1).lengths[0] == 1
    assert len(multiscale_segments(500, [20, 30]).lengths) == 22              # step 0.7 < 1: deduped


def test_windows_hop_and_coverage():
    n = 1003
    seg = multiscale_segments(n, [30, 40])
    lw, hop = seg.window_length, seg.hop
    assert lw == 80 and hop == 20                                             # 2·longest, 25 % of it
    w = seg.windows
    assert torch.all(w[:, 1] - w[:, 0] == lw)
    assert torch.all(torch.diff(w[:-1, 0]) == hop) and 0 < w[-1, 0] - w[-2, 0] <= hop
    assert w[0, 0] == 0 and w[-1, 1] == n                                     # flush with the end
    covered = torch.zeros(n, dtype=torch.bool)
    for a, b in w.tolist():
        covered[a:b] = True
    assert covered.all()
    overlap = (w[:-2, 0] + lw - w[1:-1, 0]) / lw
    assert torch.allclose(overlap, torch.tensor(0.75))


@pytest.mark.parametrize("n, ex, kw", [
    (1003, [30, 40], {}),
    (257, [7, 11, 9], {}),
    (400, [12], dict(start_step=3, overlap=0.5)),
    (90, [20, 25], dict(n_scales=10, window_factor=3.0)),
    (61, [8, 31], dict(start_step=1, overlap=0.9)),
])
def test_mask_and_membership_match_brute_force(n, ex, kw):
    seg = multiscale_segments(n, ex, **kw)
    step = kw.get("start_step", 5)
    per_window = brute_force(seg, step)
    # every start is on the grid of its window and leaves room for the shortest segment
    s = seg.starts[seg.members[:, 0]]
    w0, w1 = seg.windows[seg.members[:, 1]].unbind(1)
    assert torch.all((s - w0) % step == 0) and torch.all(s + seg.lengths[0] <= w1) and torch.all(s >= w0)
    # the union over windows is exactly the masked (start, length) grid
    union = set().union(*per_window)
    got = {tuple(p) for p in seg.segments().tolist()}
    assert got == union and seg.n_segments == len(union)
    ends = seg.starts[:, None] + seg.lengths[None]
    assert torch.all(ends[seg.mask] <= n) and seg.mask.any(1).all()
    # per-window candidates
    wm = seg.window_mask()
    for w, cands in enumerate(per_window):
        rows = (seg.members[:, 1] == w).nonzero().flatten()
        mine = {(int(seg.starts[seg.members[r, 0]]), int(seg.lengths[l])) for r in rows for l in wm[r].nonzero().flatten()}
        assert mine == cands
    # members sorted by window then start, starts unique and sorted
    key = seg.members[:, 1] * (n + 1) + seg.starts[seg.members[:, 0]]
    assert torch.all(torch.diff(key) > 0) and torch.all(torch.diff(seg.starts) > 0)


def test_short_streams():
    seg = multiscale_segments(10, [20, 30])                                   # shorter than Lmin = 18
    assert seg.windows.shape == (0, 2) and seg.starts.numel() == 0 and seg.mask.shape == (0, 22)
    assert seg.members.shape == (0, 2) and seg.n_segments == 0 and seg.segments().shape == (0, 2)
    assert multiscale_segments(0, [5]).n_segments == 0
    one = multiscale_segments(18, [20, 30])
    assert one.windows.tolist() == [[0, 18]] and one.segments().tolist() == [[0, 18]]
    mid = multiscale_segments(45, [20, 30])                                   # Lmin <= n <= Lw: one window
    assert mid.windows.tolist() == [[0, 45]] and mid.starts.tolist() == [0, 5, 10, 15, 20, 25]
    exact = multiscale_segments(60, [20, 30])
    assert exact.windows.tolist() == [[0, 60]]


@pytest.mark.parametrize("args, kw, match", [
    ((-1, [5]), {}, "n_frames"),
    ((2.5, [5]), {}, "n_frames"),
    ((100, []), {}, "non-empty"),
    ((100, [[5]]), {}, "1-D"),
    ((100, [5, 0]), {}, "at least 1"),
    ((100, [5.0]), {}, "integers"),
    ((100, [5]), dict(start_step=0), "start_step"),
    ((100, [5]), dict(n_scales=0), "n_scales"),
    ((100, [5]), dict(overlap=1.0), "overlap"),
    ((100, [5]), dict(min_factor=1.5, max_factor=1.3), "min_factor"),
    ((100, [5]), dict(window_factor=0.0), "window_factor"),
])
def test_errors(args, kw, match):
    with pytest.raises(ValueError, match=match):
        multiscale_segments(*args, **kw)


def test_window_never_shorter_than_lmax():
    seg = multiscale_segments(300, [10, 40], window_factor=1.0)
    assert seg.window_length == seg.lengths[-1] == 52
    assert seg.mask[:, -1].any()


def test_module_matches_function():
    m = MultiScaleSegmenter(start_step=4, overlap=0.5)
    assert "start_step=4" in repr(m)
    a, b = m(500, torch.tensor([20, 26])), multiscale_segments(500, [20, 26], start_step=4, overlap=0.5)
    for f in ("lengths", "windows", "starts", "mask", "members"):
        assert torch.equal(getattr(a, f), getattr(b, f))


def test_long_stream_is_cheap():
    seg = multiscale_segments(90_000, torch.tensor([25, 30, 41]))
    assert seg.mask.shape == (len(seg.starts), 31) and seg.windows.shape[0] > 4000
    assert seg.starts[-1] + seg.lengths[0] <= 90_000
