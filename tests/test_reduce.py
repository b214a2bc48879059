"""Temporal reduction: LBG-VQ, run collapse, index maps, module."""
from __future__ import annotations

import pytest
import torch

from torchgesture.reduce import (
    Reduction, TemporalReducer, collapse_runs, lbg_vq, original_span, reduce_span, temporal_reduction,
)


def smooth(T=1200, D=3, fps=120.0):
    """A smooth multi-dimensional trajectory (degrees) at 120 fps."""
    t = torch.arange(T, dtype=torch.float64) / fps
    f = torch.tensor([0.3, 0.5, 0.7, 0.4, 0.6, 0.2, 0.35, 0.45, 0.55, 0.25, 0.65, 0.15])[:D]
    return (20 * torch.sin(2 * torch.pi * f * t.unsqueeze(1) + torch.arange(D))).float()


def distortion(x, codebook, codes):
    return float((x.double() - codebook.double()[codes]).square().sum(1).mean())


def naive_collapse(codes, max_gap):
    keep, run_start = [], 0
    for t, c in enumerate(codes):
        if t == 0 or c != codes[t - 1]:
            run_start = t
        if (t - run_start) % (max_gap + 1) == 0 or t == len(codes) - 1:
            keep.append(t)
    return keep


# ---- LBG-VQ ---------------------------------------------------------------------------------

def test_codebook_size_and_codes():
    x = smooth()
    codebook, codes = lbg_vq(x)
    assert codebook.shape == (32, 3) and codebook.dtype == x.dtype
    assert codes.shape == (1200,) and codes.dtype == torch.long
    assert torch.bincount(codes, minlength=32).min() > 0          # no empty cell


def test_codes_are_nearest_codewords():
    x = smooth().double()
    codebook, codes = lbg_vq(x, 16)
    d = torch.cdist(x, codebook).square()
    assert torch.all(d.gather(1, codes.unsqueeze(1)).squeeze(1) <= d.min(1).values + 1e-9)


def test_non_power_of_two_codebook():
    codebook, codes = lbg_vq(smooth(), 20)
    assert codebook.shape[0] == 20 and int(codes.max()) == 19


def test_distortion_decreases_with_splits():
    x = smooth(D=5)
    d = [distortion(x, *lbg_vq(x, k)) for k in (1, 2, 4, 8, 16, 32)]
    assert all(b <= a + 1e-9 for a, b in zip(d, d[1:]))
    assert d[-1] < 0.1 * d[0]
    # K = 1 is the global mean
    codebook, _ = lbg_vq(x, 1)
    torch.testing.assert_close(codebook[0].double(), x.double().mean(0), rtol=0, atol=1e-5)


def test_quality_close_to_kmeans():
    from sklearn.cluster import KMeans
    x = smooth(D=5)
    km = KMeans(32, n_init=1, random_state=0).fit(x.double().numpy())
    assert distortion(x, *lbg_vq(x)) <= 1.05 * km.inertia_ / len(x)


def test_deterministic():
    x = smooth(D=4) + 0.5 * torch.randn(1200, 4, generator=torch.Generator().manual_seed(0))
    a, b = lbg_vq(x), lbg_vq(x.clone())
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_fewer_distinct_frames_than_codes():
    rows = torch.tensor([[0.0, 1.0], [5.0, -2.0], [3.0, 3.0]])
    x = rows[torch.tensor([0, 0, 1, 2, 2, 2, 1, 0, 1])]
    codebook, codes = lbg_vq(x, 32)
    assert codebook.shape == (3, 2)
    torch.testing.assert_close(codebook[codes], x)                # every frame is its own codeword
    const = lbg_vq(torch.full((50, 3), 7.0), 32)
    assert const[0].shape == (1, 3) and torch.all(const[1] == 0)
    one = lbg_vq(torch.tensor([[1.0, 2.0]]), 4)
    assert one[0].tolist() == [[1.0, 2.0]] and one[1].tolist() == [0]


@pytest.mark.parametrize("bad, match", [
    (torch.zeros(0, 3), "at least one frame"),
    (torch.zeros(5), r"\(T, D\)"),
    (torch.zeros(2, 5, 3), r"\(T, D\)"),
    (torch.zeros(5, 3, dtype=torch.long), "floating-point"),
    (torch.tensor([[0.0], [float("nan")]]), "NaN"),
])
def test_lbg_errors(bad, match):
    with pytest.raises(ValueError, match=match):
        lbg_vq(bad)


@pytest.mark.parametrize("kw", [dict(n_codes=0), dict(n_codes=2.5), dict(n_iter=0), dict(eps=0.0), dict(tol=-1.0)])
def test_lbg_bad_parameters(kw):
    with pytest.raises(ValueError):
        lbg_vq(smooth(100), **kw)


def _lbg_inputs():
    g = torch.Generator().manual_seed(0)
    rows = torch.randn(40, 2, generator=g)
    return {
        "smooth": smooth(3000, 3),
        "noisy 12-D": smooth(2000, 12) + torch.randn(2000, 12, generator=g),
        "repeated frames": rows[torch.randint(0, 40, (2000,), generator=g)],
        # a tight blob and a few far outliers: Lloyd empties cells, which are reseeded
        "outliers": torch.cat([0.01 * torch.randn(1000, 2, generator=g), 10 * torch.randn(5, 2, generator=g) + 50]),
        "few distinct": rows[:3][torch.randint(0, 3, (500,), generator=g)],
        "long (several blocks)": smooth(70_000, 2).double(),
    }


@pytest.mark.parametrize("name", list(_lbg_inputs()))
def test_numba_backend_matches_torch(name):
    pytest.importorskip("numba")
    from torchgesture import reduce as red

    x = _lbg_inputs()[name]
    reseeds = []
    original = red._reseed_empty

    def spy(*args):
        out = original(*args)
        reseeds.append(out[3])
        return out

    red._reseed_empty = spy
    try:
        ref = lbg_vq(x, 32, backend="torch")
        got = lbg_vq(x, 32, backend="numba")
    finally:
        red._reseed_empty = original
    assert torch.equal(got[1], ref[1])
    torch.testing.assert_close(got[0], ref[0], rtol=0, atol=1e-5)
    if name == "outliers":
        assert any(reseeds)  # the reseed path ran (in both backends)


def test_reseed_keeps_a_frame_in_every_cell():
    from torchgesture.reduce import _reseed_empty

    # two empty codewords and one cell of two frames: only one frame can move out
    x = torch.tensor([[0.0], [10.0]], dtype=torch.float64)
    c = torch.tensor([[5.0], [100.0], [200.0]], dtype=torch.float64)
    codes = torch.tensor([0, 0])
    c2, codes2, dist2, changed = _reseed_empty(x, c, codes, (x - c[0]).square().sum(1))
    assert changed and c2.shape == (2, 1)
    assert torch.bincount(codes2, minlength=2).tolist() == [1, 1]
    assert c2[codes2[0], 0] != c2[codes2[1], 0] and float(dist2.min()) == 0.0


def test_backend_choice_and_threads():
    x = smooth(300)
    with pytest.raises(ValueError, match="backend"):
        lbg_vq(x, backend="cuda")
    reducer = TemporalReducer(n_codes=8, backend="torch")
    assert "backend='torch'" in repr(reducer)
    assert torch.equal(reducer(x).index, temporal_reduction(x, 8, backend="torch").index)
    threads = torch.get_num_threads()
    lbg_vq(x, 8)   # auto: numba where it imports, its torch ops on one thread
    assert torch.get_num_threads() == threads   # the setting is restored


# ---- run collapse ---------------------------------------------------------------------------

def test_collapse_hand_made_runs():
    # runs of 1, 5, 6 and 13 frames starting at 0, 1, 6, 12
    codes = torch.tensor([0] * 1 + [1] * 5 + [2] * 6 + [3] * 13)
    assert collapse_runs(codes, 5).tolist() == [0, 1, 6, 12, 18, 24]
    assert collapse_runs(torch.tensor([4] * 5), 5).tolist() == [0, 4]      # last frame kept
    assert collapse_runs(torch.tensor([4] * 7), 5).tolist() == [0, 6]      # 5 dropped, then one kept
    assert collapse_runs(torch.tensor([4] * 8), 5).tolist() == [0, 6, 7]
    assert collapse_runs(torch.tensor([1, 2, 3]), 5).tolist() == [0, 1, 2]  # all transitions
    assert collapse_runs(torch.tensor([9]), 5).tolist() == [0]
    assert collapse_runs(torch.tensor([], dtype=torch.long), 5).tolist() == []


@pytest.mark.parametrize("max_gap", [0, 1, 3, 5, 8])
def test_collapse_matches_reference_and_bounds_gaps(max_gap):
    g = torch.Generator().manual_seed(max_gap)
    for _ in range(20):
        # runs of random lengths 1..15 with random codes (neighbours may repeat a code, merging runs)
        n_runs = int(torch.randint(1, 12, (1,), generator=g))
        runs = torch.randint(1, 16, (n_runs,), generator=g)
        codes = torch.repeat_interleave(torch.randint(0, 4, (n_runs,), generator=g), runs)
        keep = collapse_runs(codes, max_gap)
        assert keep.tolist() == naive_collapse(codes.tolist(), max_gap)
        assert keep[0] == 0 and keep[-1] == len(codes) - 1
        assert all(b - a - 1 <= max_gap for a, b in zip(keep.tolist(), keep[1:].tolist()))
        starts = torch.cat([torch.tensor([True]), codes[1:] != codes[:-1]]).nonzero().flatten()
        assert set(starts.tolist()) <= set(keep.tolist())        # every transition frame is kept
    assert collapse_runs(torch.zeros(10, dtype=torch.long), 0).tolist() == list(range(10))


@pytest.mark.parametrize("bad", [torch.zeros(3, 2, dtype=torch.long), [0, 1, 1]])
def test_collapse_errors(bad):
    with pytest.raises(ValueError, match="codes"):
        collapse_runs(bad)
    with pytest.raises(ValueError, match="max_gap"):
        collapse_runs(torch.zeros(4, dtype=torch.long), -1)


# ---- temporal reduction + index maps --------------------------------------------------------

def test_reduction_of_smooth_trajectory():
    x = smooth()
    r = temporal_reduction(x)
    assert isinstance(r, Reduction) and r.n_frames == 1200 and len(r) == r.index.numel()
    assert torch.equal(r.frames, x[r.index]) and r.codes.shape == (1200,)
    assert torch.all(torch.diff(r.index) >= 1) and torch.diff(r.index).max() <= 6
    assert 1 / 6 <= r.kept_fraction < 0.3           # the paper reports ~20 %
    assert r.index[0] == 0 and r.index[-1] == 1199


def test_reduction_gradient_flows_to_kept_frames():
    x = smooth(300).double().requires_grad_()
    r = temporal_reduction(x, n_codes=8)
    r.frames.sum().backward()
    expected = torch.zeros(300, dtype=torch.float64)
    expected[r.index] = 1.0
    assert torch.equal(x.grad, expected.unsqueeze(1).expand(300, 3))


def test_span_maps_round_trip():
    r = temporal_reduction(smooth(), n_codes=16)
    n, T = len(r), r.n_frames
    g = torch.Generator().manual_seed(1)
    lo = torch.randint(0, n, (200,), generator=g)
    hi = torch.minimum(lo + torch.randint(0, 40, (200,), generator=g), torch.tensor(n))
    a, b = original_span(r, lo, hi)
    lo2, hi2 = reduce_span(r, a, b)
    assert torch.equal(lo2, lo) and torch.equal(hi2, hi)
    # reduce_span = the kept frames inside the original span
    a = torch.randint(0, T, (200,), generator=g)
    b = torch.minimum(a + torch.randint(0, 100, (200,), generator=g), torch.tensor(T))
    lo, hi = reduce_span(r, a, b)
    for ai, bi, l, h in zip(a.tolist(), b.tolist(), lo.tolist(), hi.tolist()):
        inside = ((r.index >= ai) & (r.index < bi)).nonzero().flatten().tolist()
        assert inside == list(range(l, h))
        assert reduce_span(r, ai, bi) == (l, h)                 # ints in, ints out
    assert original_span(r, 0, n) == (0, T) and reduce_span(r, 0, T) == (0, n)
    assert original_span(r, n, n) == (T, T)


def test_span_map_errors():
    r = temporal_reduction(smooth(200), n_codes=4)
    for args in [(5, 2), (-1, 3), (0, 201)]:
        with pytest.raises(ValueError, match="spans"):
            reduce_span(r, *args)
    with pytest.raises(ValueError, match="integer"):
        reduce_span(r, 1.5, 3)
    with pytest.raises(ValueError, match="reduced ranges"):
        original_span(r, 0, len(r) + 1)


def test_module_matches_function_and_batches():
    x1, x2 = smooth(600, 3), smooth(400, 3).flip(0).contiguous()
    reducer = TemporalReducer(n_codes=16, max_gap=4)
    assert "n_codes=16" in repr(reducer)
    single = reducer(x1)
    ref = temporal_reduction(x1, n_codes=16, max_gap=4)
    assert torch.equal(single.index, ref.index) and torch.equal(single.codebook, ref.codebook)
    both = reducer([x1, x2])
    assert [torch.equal(b.index, temporal_reduction(x, 16, 4).index) for b, x in zip(both, (x1, x2))] == [True, True]
    assert int(torch.diff(both[1].index).max()) <= 5


def test_long_stream_spans_several_distance_blocks():
    x = smooth(70_000, 2).double()                # > 65536 rows: the blocked assignment path
    codebook, codes = lbg_vq(x, 8)
    d = torch.cdist(x, codebook).square()
    assert torch.all(d.gather(1, codes.unsqueeze(1)).squeeze(1) <= d.min(1).values + 1e-9)
    assert torch.bincount(codes, minlength=8).min() > 0
