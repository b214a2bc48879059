"""Cohort normalisation: the random windows it draws and the scores it gives."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchgesture.errors import FormatError
from torchgesture.io import Span
from torchgesture.io.annotations import read_csv
from torchgesture.reduce import reduce_span
from torchgesture.retrieval import GestureRetriever, cohort_windows, loo_scores, pairwise_dtak


# ------------------------------------------------------------------------------- the windows


def test_cohort_windows_cardinality_and_lengths():
    out = cohort_windows([200, 80, 120], [20, 35, 50], 7, seed=3)
    assert len(out) == 7
    assert [w[2] for w in out] == [20, 35, 50, 20, 35, 50, 20]  # the lengths cycle
    sizes = [200, 80, 120]
    assert all(0 <= start and start + length <= sizes[k] for k, start, length in out)


def test_cohort_windows_are_seeded():
    a = cohort_windows([500, 500], [30], 10, seed=0)
    assert a == cohort_windows([500, 500], [30], 10, seed=0)
    assert a != cohort_windows([500, 500], [30], 10, seed=1)


def test_cohort_windows_avoid_the_excluded_ranges():
    exclude = [[(10, 40), (90, 120)], [(0, 5)], []]
    sizes = [150, 60, 45]
    out = cohort_windows(sizes, [12, 25], 400, seed=0, exclude=exclude)
    for k, start, length in out:
        assert all(start + length <= lo or start >= hi for lo, hi in exclude[k]), (k, start, length)
    # every allowed start of a length is drawable: with 400 draws each stream is reached
    assert {k for k, _, _ in out} == {0, 1, 2}


def test_cohort_windows_draw_uniformly_over_the_allowed_starts():
    # stream 0 has 91 starts for length 10, stream 1 has 11: pooled, about 89 % of the draws land in stream 0
    out = cohort_windows([100, 20], [10], 2000, seed=0)
    share = np.mean([k == 0 for k, _, _ in out])
    assert abs(share - 91 / 102) < 0.03, share
    starts = np.array([s for k, s, _ in out if k == 0])
    assert starts.min() == 0 and starts.max() == 90


def test_cohort_windows_errors():
    with pytest.raises(ValueError, match="n >= 1"):
        cohort_windows([100], [10], 0)
    with pytest.raises(ValueError, match="positive lengths"):
        cohort_windows([100], [0], 3)
    with pytest.raises(ValueError, match="one list per stream|each of the 2 streams"):
        cohort_windows([100, 50], [10], 3, exclude=[[]])
    with pytest.raises(ValueError, match="no stream has room for a window of 60 frames"):
        cohort_windows([100, 50], [60], 3, exclude=[[(30, 50)], []])


# ------------------------------------------------------------------------------- the retriever


@pytest.fixture(scope="module")
def pair(corpus):
    """The same retriever for shake without and with a cohort of 12 windows."""
    plain = GestureRetriever.default().fit(corpus, corpus / "examples.csv", "shake", "head")
    cohort = GestureRetriever.default(cohort=12, cohort_weight=0.5).fit(corpus, corpus / "examples.csv", "shake", "head")
    return plain, cohort


def test_cohort_state(pair, corpus):
    plain, r = pair
    assert plain.cohort_windows_ == [] and plain.cohort_frames_ is None
    assert len(r.cohort_windows_) == 12 and r.cohort_frames_.shape[0] == 12
    assert r.cohort_lengths_.tolist() == [r.example_lengths_[i % len(r.examples_)].item() for i in range(12)]
    examples = read_csv(corpus / "examples.csv")
    for name, start, length in r.cohort_windows_:  # reduced frames, away from every example used
        red, fps = r.reduction(name), r._region(name)[1]
        assert torch.equal(r.cohort_frames_[r.cohort_windows_.index((name, start, length)), :length],
                           red.frames[start:start + length])
        for e in examples:
            if e.session == name and (e.label == "shake" or e.label in r.contrast_labels_):
                lo, hi = reduce_span(red, round(e.start * fps), round(e.end * fps))
                assert start + length <= lo or start >= hi
    again = GestureRetriever.default(cohort=12).fit(corpus, corpus / "examples.csv", "shake", "head")
    assert again.cohort_windows_ == r.cohort_windows_  # seeded


def test_cohort_score_is_median_minus_weighted_cohort_mean(pair):
    plain, r = pair
    name = r.corpus_.names[-1]
    sc, base = r.score_session(name, contrast=True), plain.score_session(name, contrast=True)
    assert torch.equal(sc.passed, base.passed)
    rows = sc.passed.any(1).nonzero().flatten()
    stream = sc.reduction.frames.double()
    stream = torch.cat([stream, stream[-1:].expand(int(sc.segmentation.lengths[-1]), -1)])
    to_cohort = r.aligner_(stream, sc.segmentation.starts[rows], sc.segmentation.lengths, r.cohort_frames_,
                           r.cohort_lengths_).double()
    assert to_cohort.shape[-1] == 12
    expected = base.score[rows] - 0.5 * to_cohort.mean(-1)
    got = sc.score[rows]
    assert torch.equal(torch.isnan(got), torch.isnan(expected))
    torch.testing.assert_close(got.nan_to_num(0), expected.nan_to_num(0), rtol=0, atol=1e-12)
    assert torch.isnan(sc.score[~sc.passed]).all() and sc.cohort_offset.shape == sc.score.shape
    # the contrast scores carry the same offset, so the contrast rule decides as without the cohort
    torch.testing.assert_close((sc.contrast["nod"] + sc.cohort_offset).nan_to_num(0), base.contrast["nod"].nan_to_num(0),
                               rtol=0, atol=1e-12)
    agree = (sc.eligible(True) == base.eligible(True)).double().mean()
    assert agree > 0.999, agree
    assert (sc.cohort_offset[sc.passed] > 0).all()  # DTAK against any window is positive


def test_cohort_moves_the_examples_threshold_with_the_scores(pair):
    plain, r = pair
    to_cohort = pairwise_dtak(r.aligner_, r.example_frames_, r.cohort_frames_, r.example_lengths_, r.cohort_lengths_)
    expected = loo_scores(r.example_frames_, r.example_lengths_, r.aligner_) - 0.5 * to_cohort.double().mean(1)
    torch.testing.assert_close(r.loo_scores_, expected)
    torch.testing.assert_close(plain.loo_scores_, loo_scores(r.example_frames_, r.example_lengths_, r.aligner_))
    assert r.default_threshold_ < plain.default_threshold_


def test_cohort_weight_zero_is_the_plain_score(corpus, pair):
    plain, _ = pair
    zero = GestureRetriever.default(cohort=6, cohort_weight=0.0).fit(corpus, corpus / "examples.csv", "shake", "head")
    name = zero.corpus_.names[-1]
    a, b = zero.score_session(name).score, plain.score_session(name).score
    assert torch.equal(torch.isnan(a), torch.isnan(b)) and torch.equal(a.nan_to_num(0), b.nan_to_num(0))
    assert zero.candidates(name) == plain.candidates(name)


def test_cohort_errors(tmp_path):
    from torchgesture.io.npz import write_npz

    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="cohort must be"):
            GestureRetriever.default(cohort=bad)
    for bad in (-0.5, math.nan, math.inf):
        with pytest.raises(ValueError, match="cohort_weight"):
            GestureRetriever.default(cohort_weight=bad)
    # a corpus that is only its examples leaves no room for a cohort window
    write_npz(tmp_path / "s1.npz", {"head": torch.randn(300, 3)}, 30.0)
    examples = [Span(0, 5, "nod", "s1"), Span(5, 10, "nod", "s1")]
    with pytest.raises(FormatError, match="cannot draw 4 cohort windows: no stream has room"):
        GestureRetriever.default(cohort=4).fit(tmp_path, examples, "nod", "head")


# ------------------------------------------------------------------------------- per-session cohorts


@pytest.fixture(scope="module")
def by_session(corpus):
    return GestureRetriever.default(cohort=8, cohort_scope="session").fit(corpus, corpus / "examples.csv", "shake", "head")


def test_session_cohort_windows_come_from_the_session(by_session, corpus):
    r = by_session
    examples = [e for e in read_csv(corpus / "examples.csv") if e.label == "shake" or e.label in r.contrast_labels_]
    for name in r.corpus_.names:
        windows = r.cohort_of(name)
        assert len(windows) == 8 and {w[0] for w in windows} == {name}
        red, fps = r.reduction(name), r._region(name)[1]
        for _, start, length in windows:
            assert start + length <= len(red)
            for e in examples:
                if e.session == name:
                    lo, hi = reduce_span(red, round(e.start * fps), round(e.end * fps))
                    assert start + length <= lo or start >= hi
    # the corpus-wide set is still drawn (for a session without room of its own), from every stream
    assert len(r.cohort_windows_) == 8 and len({w[0] for w in r.cohort_windows_}) > 1
    again = GestureRetriever.default(cohort=8, cohort_scope="session").fit(corpus, corpus / "examples.csv", "shake", "head")
    assert [again.cohort_of(n) for n in again.corpus_.names] == [r.cohort_of(n) for n in r.corpus_.names]  # seeded


def test_session_cohort_score_uses_the_sessions_own_windows(by_session, pair):
    plain, _ = pair
    r = by_session
    for name in r.corpus_.names[-2:]:
        sc, base = r.score_session(name), plain.score_session(name)
        rows = sc.passed.any(1).nonzero().flatten()
        stream = sc.reduction.frames.double()
        stream = torch.cat([stream, stream[-1:].expand(int(sc.segmentation.lengths[-1]), -1)])
        frames = [r.reduction(n).frames[s:s + ln] for n, s, ln in r.cohort_of(name)]
        padded = torch.nn.utils.rnn.pad_sequence(frames, batch_first=True).double()
        to_cohort = r.aligner_(stream, sc.segmentation.starts[rows], sc.segmentation.lengths, padded,
                               torch.tensor([len(f) for f in frames])).double()
        expected = base.score[rows] - 0.5 * to_cohort.mean(-1)
        torch.testing.assert_close(sc.score[rows].nan_to_num(0), expected.nan_to_num(0), rtol=0, atol=1e-12)
    # the examples' leave-one-out scores lose the cohort term of their own session
    ex_sessions = [e.session for e in r.examples_]
    loo = loo_scores(r.example_frames_, r.example_lengths_, r.aligner_).double()
    for i, name in enumerate(ex_sessions):
        frames = [r.reduction(n).frames[s:s + ln] for n, s, ln in r.cohort_of(name)]
        padded = torch.nn.utils.rnn.pad_sequence(frames, batch_first=True).double()
        term = pairwise_dtak(r.aligner_, r.example_frames_[i:i + 1], padded, r.example_lengths_[i:i + 1],
                             torch.tensor([len(f) for f in frames])).double().mean()
        torch.testing.assert_close(r.loo_scores_[i], loo[i] - 0.5 * term)


def test_session_cohort_falls_back_to_the_corpus_where_a_session_has_no_room(tmp_path):
    from torchgesture.io.npz import write_npz

    g = torch.Generator().manual_seed(0)
    write_npz(tmp_path / "ex.npz", {"head": torch.randn(300, 3, generator=g)}, 30.0)
    write_npz(tmp_path / "s1.npz", {"head": torch.randn(900, 3, generator=g)}, 30.0)
    examples = [Span(0, 5, "nod", "ex"), Span(5, 10, "nod", "ex")]  # ex is nothing but its examples
    r = GestureRetriever.default(cohort=4, cohort_scope="session").fit(tmp_path, examples, "nod", "head")
    assert {w[0] for w in r.cohort_of("s1")} == {"s1"}
    assert len(r.cohort_of("ex")) == 4 and {w[0] for w in r.cohort_of("ex")} == {"s1"}  # drawn from every stream
    assert r.cohort_of("ex") == r.cohort_windows_
    assert torch.isfinite(r.loo_scores_).all() and math.isfinite(r.default_threshold_)
    with pytest.raises(ValueError, match="cohort_scope must be one of 'corpus', 'session'"):
        GestureRetriever.default(cohort_scope="stream")


def test_session_cohort_of_another_corpus_is_drawn_from_its_own_streams(by_session, corpus, tmp_path):
    import shutil

    r = by_session
    shutil.copy(corpus / "synth_002.bvh", tmp_path / "copy.bvh")  # synth_002 holds no example
    found = r.search(tmp_path, threshold=-math.inf)
    same = r.retrieve(["synth_002"], threshold=-math.inf)
    assert found and [(d.start, d.end, d.score) for d in found] == [(d.start, d.end, d.score) for d in same]
    assert "copy" not in r._session_cohorts  # the fitted retriever's caches stay as they were
    clone = r.without_caches()
    assert clone._session_cohorts == {} and clone.cohort_of("synth_002") == r.cohort_of("synth_002")


# ------------------------------------------------------------------------------- real data


def test_cohort_raises_guide_on_real_mocap(shared_data, tmp_path):
    """Bandai-Namco streams (real mocap, `build_bandai_corpus` seed 3): pointing (`guide`) among
    walks, bows and waves. The walks score high against the examples because they score high
    against any stretch of the streams; the cohort takes that back. Best-threshold F over the six
    streams, plain retriever on the angles, contrast off: on seeds 1–5 the cohort raised it on all
    five (0.27–0.80 → 0.71–0.82); here 0.62 → 0.80."""
    from torchgesture.datasets.bandai import build_bandai_corpus
    from torchgesture.retrieval import best_threshold

    root = shared_data / "bandai-namco"
    if not (root / "dataset-1").exists():
        pytest.skip(f"Bandai-Namco data not found under {root}")
    corpus = tmp_path / "bandai"
    build_bandai_corpus(corpus, root, seed=3)
    streams = sorted(p.stem for p in corpus.glob("bandai_*.npz") if p.stem != "bandai_examples")
    truth = [t for t in read_csv(corpus / "truth.csv") if t.label == "guide"]
    f = {}
    for cohort in (0, 24):
        r = GestureRetriever.default(contrast=False, cohort=cohort).fit(corpus, corpus / "examples.csv", "guide", "hands")
        f[cohort] = best_threshold([c for n in streams for c in r.candidates(n)], truth)[1].f
    assert f[24] >= f[0] + 0.1, f
