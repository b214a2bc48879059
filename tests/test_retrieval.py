"""The composed two-step detector: suppression, threshold cross-validation, retrieval quality, errors."""
from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchgesture.errors import FormatError
from torchgesture.evaluate import precision_recall_f
from torchgesture.io import Span
from torchgesture.io.annotations import read_csv, write_csv
from torchgesture.io.npz import write_npz
from torchgesture.reduce import Reduction
from torchgesture.retrieval import (
    GestureRetriever,
    SessionScores,
    apply_threshold,
    best_threshold,
    candidate_spans,
    fit_threshold,
    greedy_nms,
    loo_scores,
)
from torchgesture.segment import multiscale_segments


@pytest.fixture(scope="session")
def fitted(corpus):
    """Retrievers for nod and shake with the default settings, thresholds cross-validated on the tune session."""
    truth = read_csv(corpus / "truth.csv")
    out = {}
    for label in ("nod", "shake"):
        r = GestureRetriever.default().fit(corpus, corpus / "examples.csv", label, "head")
        r.fit_threshold(truth, sessions=["synth_002"])
        out[label] = r
    return out


def held_out_f(retriever, corpus, contrast=False, threshold=None):
    """F over every session, leaving out the example spans themselves (and detections on them)."""
    truth, examples = read_csv(corpus / "truth.csv"), read_csv(corpus / "examples.csv")
    label = retriever.label_
    used = [e for e in examples if e.label == label]
    det = retriever.retrieve(threshold=threshold, contrast=contrast)
    det = [d for d in det if not any(d.overlaps(e) for e in used)]
    held = [t for t in truth if t.label == label and t not in used]
    return det, held, precision_recall_f(det, held)


def chance_f(det, held, durations, draws=20):
    """F of as many random spans of the same durations, placed uniformly over the sessions."""
    rng = np.random.default_rng(0)
    names = sorted(durations)
    fs = []
    for _ in range(draws):
        spans = []
        for d in det:
            n = names[rng.integers(len(names))]
            a = rng.uniform(0, durations[n] - d.duration)
            spans.append(Span(a, a + d.duration, d.label, n))
        fs.append(precision_recall_f(spans, held).f)
    return float(np.mean(fs))


# ------------------------------------------------------------------------------- suppression


def test_greedy_nms_keeps_the_best_of_overlaps():
    starts, ends = np.array([0, 3, 5, 9, 2]), np.array([3, 8, 9, 12, 4])
    kept = greedy_nms(starts, ends, np.array([0.5, 0.9, 0.7, 0.1, 0.95]))
    assert kept.tolist() == [2, 3, 4]  # [2, 4) beats [3, 8) and [0, 3); [5, 9) and [9, 12) are free
    assert greedy_nms(np.array([], dtype=int), np.array([], dtype=int), np.array([])).size == 0
    # groups compete separately
    assert greedy_nms(np.array([0, 0]), np.array([5, 5]), np.array([1.0, 2.0]), np.array([0, 1])).tolist() == [0, 1]
    with pytest.raises(ValueError, match="start < end"):
        greedy_nms(np.array([3]), np.array([3]), np.array([1.0]))
    with pytest.raises(ValueError, match="must be"):
        greedy_nms(np.array([0, 1]), np.array([3]), np.array([1.0]))


intervals = st.lists(st.tuples(st.integers(0, 60), st.integers(1, 12), st.integers(0, 20), st.integers(0, 2)),
                     min_size=1, max_size=40)


@settings(max_examples=50, deadline=None)
@given(intervals, st.integers(0, 20))
def test_greedy_nms_never_overlaps_and_commutes_with_threshold(items, t):
    s = np.array([a for a, _, _, _ in items])
    e = s + np.array([l for _, l, _, _ in items])
    sc = np.array([float(v) for _, _, v, _ in items])
    g = np.array([k for _, _, _, k in items])
    kept = greedy_nms(s, e, sc, g)
    for i in kept:
        for j in kept:
            if i < j and g[i] == g[j]:
                assert e[i] <= s[j] or e[j] <= s[i]
    # every suppressed interval overlaps a kept one of its group that scores at least as much
    for i in set(range(len(s))) - set(kept.tolist()):
        assert any(g[j] == g[i] and s[j] < e[i] and s[i] < e[j] and sc[j] >= sc[i] for j in kept)
    above = np.flatnonzero(sc >= t)
    sub = above[greedy_nms(s[above], e[above], sc[above], g[above])]
    assert sorted(sub.tolist()) == sorted(i for i in kept.tolist() if sc[i] >= t)


def _toy_scores(contrast=None):
    """A hand-made SessionScores: 40 reduced frames, original frame = 2 × reduced, 10 fps."""
    idx = torch.arange(0, 80, 2)
    red = Reduction(torch.zeros(40, 1), idx, torch.zeros(80, dtype=torch.long), torch.zeros(1, 1), 80)
    seg = multiscale_segments(40, [5], start_step=5, n_scales=2)
    S, L = seg.mask.shape
    score = torch.full((S, L), 0.1, dtype=torch.float64)
    score[1, :] = 0.9  # the segments of the second start point
    score[4, 0] = 0.8  # a disjoint one, starting where the best ends
    return SessionScores("toy", "nod", 10.0, red, seg, seg.mask.clone(), score, contrast or {})


def test_candidate_spans_map_to_seconds_and_never_overlap():
    sc = _toy_scores()
    cands = candidate_spans(sc)
    assert all(a.end <= b.start for a, b in zip(cands, cands[1:]))
    best = max(cands, key=lambda c: c.score)
    lo, length = int(sc.segmentation.starts[1]), int(sc.segmentation.lengths[0])
    # reduced [lo, lo + l) → original [2 lo, 2 (lo + l)) → seconds at 10 fps; the shortest wins the tie
    assert (best.start, best.end, best.score) == (2 * lo / 10.0, 2 * (lo + length) / 10.0, 0.9)
    assert {c.label for c in cands} == {"nod"} and {c.session for c in cands} == {"toy"}
    assert len(candidate_spans(sc, per_window=False)) >= 1
    assert apply_threshold(cands, 0.5) == [c for c in cands if c.score >= 0.5] and len(apply_threshold(cands, 0.5)) == 2


def test_candidate_spans_contrast_and_peer_scores():
    sc = _toy_scores()
    other = torch.zeros_like(sc.score)
    other[1, :] = 0.95  # another gesture explains the best segments better
    with_contrast = _toy_scores({"shake": other})
    off, on = candidate_spans(with_contrast, contrast=False), candidate_spans(with_contrast, contrast=True)
    assert max(c.score for c in off) == 0.9 and max(c.score for c in on) < 0.9
    assert with_contrast.eligible(True).sum() < with_contrast.eligible(False).sum()
    # a peer scorer plugs its own (S, L) matrix into the same suppression
    peer = torch.where(sc.passed, -sc.score, torch.nan)
    assert max(c.score for c in candidate_spans(sc, score=peer)) == -0.1
    with pytest.raises(ValueError, match="score must be"):
        candidate_spans(sc, score=torch.zeros(2, 2))


# ------------------------------------------------------------------------------- threshold


def test_best_threshold_midpoint_ties_and_edges():
    c = [Span(0, 1, "nod", "a", 0.9), Span(2, 3, "nod", "a", 0.5), Span(4, 5, "nod", "a", 0.7)]
    t, prf = best_threshold(c, [Span(0, 1, "nod", "a")])
    assert t == pytest.approx(0.8) and prf.f == 1.0  # halfway between 0.9 and 0.7
    t, _ = best_threshold(c, [Span(0, 1, "nod", "a"), Span(2, 3, "nod", "a"), Span(4, 5, "nod", "a")])
    assert t == 0.5  # keep everything: at the lowest score
    assert best_threshold([], [Span(0, 1, "nod", "a")])[0] == math.inf
    t, prf = best_threshold(c, [])  # nothing to find: keep nothing
    assert t > 0.9 and prf.n_detections == 0


def test_fit_threshold_folds_by_session():
    names = [f"s{i}" for i in range(4)]
    cands, truth = [], []
    for k, n in enumerate(names):  # true spans score 0.6 + k/10, false ones 0.3 + k/10
        for j in range(6):
            true = j % 2 == 0
            cands.append(Span(j * 2, j * 2 + 1, "nod", n, (0.6 if true else 0.3) + k / 10))
            if true:
                truth.append(Span(j * 2, j * 2 + 1, "nod", n))
    fit = fit_threshold(cands, truth, {n: 20.0 for n in names})
    assert fit.method == "sessions" and len(fit.folds) == 3
    assert [f.test for f in fit.folds] == ["s0, s3", "s1", "s2"]
    assert fit.threshold == pytest.approx(np.mean([f.threshold for f in fit.folds]))
    for f in fit.folds:  # the reported test PRF is the fold threshold applied to the test fold
        test_sessions = f.test.split(", ")
        expect = precision_recall_f(apply_threshold(cands, f.threshold), truth, sessions=test_sessions)
        assert f.test_prf == expect
    assert fit.test.n_truth == len(truth)
    assert "3-fold CV by sessions" in fit.describe()


def test_fit_threshold_thirds_with_few_sessions():
    cands = [Span(t, t + 1, "nod", "a", 0.9 if t % 4 == 0 else 0.3) for t in range(0, 60, 2)]
    truth = [Span(t, t + 1, "nod", "a") for t in range(0, 60, 4)]
    fit = fit_threshold(cands, truth, {"a": 60.0})
    assert fit.method == "thirds" and fit.test.f == 1.0 and 0.3 < fit.threshold < 0.9
    assert fit.test.n_truth == len(truth)  # every truth in exactly one third
    with pytest.raises(ValueError, match="at least one"):
        fit_threshold(cands, truth, {})
    with pytest.raises(ValueError, match="n_folds"):
        fit_threshold(cands, truth, {"a": 60.0}, n_folds=1)


# ------------------------------------------------------------------------------- synthetic corpus


def test_fit_state(fitted, corpus):
    r = fitted["nod"]
    assert isinstance(r, torch.nn.Module)
    assert len(r.examples_) == 8 and r.example_frames_.shape[0] == 8 and r.example_frames_.shape[2] == 3
    assert r.example_frames_.shape[1] == int(r.example_lengths_.max())
    assert r.sigma_ > 0 and r.sigma_ != 1.0  # the median rule replaced the placeholder
    assert r.loo_scores_.shape == (8,) and ((r.loo_scores_ >= 0) & (r.loo_scores_ <= 1)).all()
    assert r.default_threshold_ == pytest.approx(r.default_factor * float(torch.quantile(r.loo_scores_, 0.1)))
    assert r.contrast_labels_ == ("shake",)  # hand gestures are another region
    assert 0.1 < r.kept_fraction() < 0.5
    assert r.score_session("synth_002") is r.score_session("synth_002")  # cached


def test_forget_drops_one_session_and_recomputes_it(fitted):
    r = copy.copy(fitted["nod"]).without_caches()
    before = r.score_session("synth_002")
    r.score_session("synth_001")
    r.forget("synth_002")
    assert "synth_002" not in r._scores and "synth_002" not in r._streams and "synth_001" in r._scores
    again = r.score_session("synth_002")
    assert again is not before
    torch.testing.assert_close(again.score, before.score, rtol=0, atol=0, equal_nan=True)
    r.forget("never_scored")  # nothing cached: nothing to drop


def test_threshold_cv_on_one_tune_session(fitted):
    fit = fitted["nod"].threshold_fit_
    assert fit.method == "thirds" and len(fit.folds) == 3
    assert fitted["nod"].decision_threshold == fit.threshold
    assert "CV by thirds" in fitted["nod"].threshold_source


@pytest.mark.parametrize("label, floor, margin", [("nod", 0.42, 0.05), ("shake", 0.45, 0.15)])
def test_retrieval_beats_chance(fitted, corpus, label, floor, margin):
    r = fitted[label]
    det, held, prf = held_out_f(r, corpus)
    durations = {n: r.score_session(n).duration for n in r.corpus_.names}
    chance = chance_f(det, held, durations)
    assert prf.f >= floor and prf.f >= chance + margin, (prf, chance)
    for d in det:  # spans in seconds of the original stream, non-overlapping, above the threshold
        assert 0 <= d.start < d.end <= durations[d.session] + 1e-9 and d.score >= r.decision_threshold
    by_session = {}
    for d in det:
        by_session.setdefault(d.session, []).append(d)
    assert all(a.end <= b.start for ds in by_session.values() for a, b in zip(ds, ds[1:]))


def test_velocity_features_find_the_synthetic_head_gestures(fitted, corpus):
    # the synthetic head drifts in posture; nods and shakes are velocity bursts on top of it
    truth = read_csv(corpus / "truth.csv")
    for label, floor in (("nod", 0.8), ("shake", 0.75)):
        r = GestureRetriever.default(velocity=True).fit(corpus, corpus / "examples.csv", label, "head")
        assert r.example_frames_.shape[2] == 6  # (yaw, pitch, roll) and their velocities
        r.fit_threshold(truth, sessions=["synth_002"])
        plain, with_velocity = held_out_f(fitted[label], corpus)[2], held_out_f(r, corpus)[2]
        assert with_velocity.f >= floor and with_velocity.f >= plain.f + 0.1, (plain, with_velocity)
    with pytest.raises(ValueError, match="velocity"):
        GestureRetriever.default(velocity="yes")


def test_search_another_corpus_is_retrieve_there(fitted, corpus, tmp_path):
    import shutil

    r = fitted["nod"]
    cached = set(r._scores)
    for name in ("synth_001", "synth_002"):
        shutil.copy(corpus / f"{name}.bvh", tmp_path / f"{name}.bvh")
    found = r.search(tmp_path)
    assert found and {d.session for d in found} <= {"synth_001", "synth_002"}
    assert found == r.retrieve(["synth_001", "synth_002"])
    assert r.search(tmp_path, ["synth_002"], threshold=-math.inf) == r.candidates("synth_002")
    assert r.corpus_.root == Path(corpus) and set(r._scores) <= cached | {"synth_001", "synth_002"}
    write_npz(tmp_path / "hands_only.npz", {"hands": torch.zeros(90, 12)}, 30.0)
    with pytest.raises(FormatError, match="head"):
        r.search(tmp_path, ["hands_only"])


def test_contrast_on_and_off(fitted, corpus):
    r = fitted["shake"]
    _, _, off = held_out_f(r, corpus, contrast=False)
    _, _, on = held_out_f(r, corpus, contrast=True)
    sc = r.score_session("synth_002", contrast=True)
    assert set(sc.contrast) == {"nod"} and sc.contrast["nod"].shape == sc.score.shape
    assert (sc.eligible(True) <= sc.eligible(False)).all() and sc.eligible(True).sum() < sc.eligible(False).sum()
    assert on.f > 0.3 and off.f > 0.3


def _count_calls(module: torch.nn.Module) -> list[int]:
    """Patch ``module.forward`` to record the number of examples of each call."""
    calls, forward = [], module.forward

    def counted(stream, starts, lengths, examples, example_lengths=None):
        calls.append(examples.shape[0])
        return forward(stream, starts, lengths, examples, example_lengths)

    module.forward = counted
    return calls


@pytest.mark.parametrize("encoded", [False, True], ids=["raw", "encoded"])
def test_one_dtak_call_scores_the_examples_cohort_and_contrast(corpus, encoded):
    """score_session runs one aligner call for every reference set (the stream is encoded once),
    and each set's scores equal those of a call of its own; contrast asked for later adds one call."""
    from torchgesture.models.encoder import FrameEncoder, attach_encoder

    r = GestureRetriever.default(cohort=8, cohort_weight=0.5).fit(corpus, corpus / "examples.csv", "shake", "head")
    if encoded:
        torch.manual_seed(0)
        attach_encoder(r, FrameEncoder(3, dim=4))
    later = copy.deepcopy(r)
    calls = _count_calls(r.aligner_)
    sc = r.score_session("synth_002", contrast=True)
    n_contrast = r.contrast_frames_["nod"][0].shape[0]
    assert calls == [len(r.examples_) + 8 + n_contrast]

    rows = sc.passed.any(1).nonzero().flatten()
    stream = sc.reduction.frames.double()
    stream = torch.cat([stream, stream[-1:].expand(int(sc.segmentation.lengths[-1]), -1)])

    def alone(frames, lengths):
        return r.aligner_(stream, sc.segmentation.starts[rows], sc.segmentation.lengths, frames, lengths).double()

    def median(tau):  # the mean of the two middle values for an even count
        n = tau.shape[-1]
        return tau.sort(-1).values[..., (n - 1) // 2:n // 2 + 1].mean(-1)

    offset = 0.5 * alone(r.cohort_frames_, r.cohort_lengths_).mean(-1)
    expected = {"score": median(alone(r.example_frames_, r.example_lengths_)) - offset,
                "nod": median(alone(*r.contrast_frames_["nod"])) - offset}
    atol = 1e-6 if encoded else 1e-9  # the encoder runs in float32: padded otherwise, its last bits move
    for got, want in ((sc.score[rows], expected["score"]), (sc.contrast["nod"][rows], expected["nod"])):
        ok = sc.passed[rows]
        torch.testing.assert_close(got[ok], want[ok], rtol=0, atol=atol)
        assert torch.isnan(got[~ok]).all()

    calls = _count_calls(later.aligner_)
    first = later.score_session("synth_002", contrast=False)
    assert calls == [len(r.examples_) + 8] and not first.contrast
    again = later.score_session("synth_002", contrast=True)
    assert calls == [len(r.examples_) + 8, n_contrast] and again is first
    torch.testing.assert_close(again.contrast["nod"].nan_to_num(0), sc.contrast["nod"].nan_to_num(0), rtol=0, atol=atol)
    torch.testing.assert_close(again.score.nan_to_num(0), sc.score.nan_to_num(0), rtol=0, atol=atol)


def test_contrast_margin_rejects_segments_the_target_wins_by_less(fitted, corpus):
    r = copy.deepcopy(fitted["shake"])
    sc = r.score_session("synth_002", contrast=True)
    assert sc.contrast_margin == 0.0
    plain, no_contrast = sc.eligible(True), sc.eligible(False)
    lead = sc.score - sc.contrast["nod"]  # how far the target is ahead where both are scored
    r.contrast_margin = 0.05
    sc = r.score_session("synth_002", contrast=True)  # the cached scores take the retriever's margin
    strict = sc.eligible(True)
    assert sc.contrast_margin == 0.05 and torch.equal(strict, plain & ~(lead < 0.05))
    assert 0 < strict.sum() < plain.sum()
    assert torch.equal(sc.eligible(False), no_contrast)  # no contrast: the margin plays no part
    assert len(r.candidates("synth_002", contrast=True)) <= len(r.candidates("synth_002", contrast=False))
    r.contrast_margin = -10.0  # below -1 (tau is in [0, 1], no cohort here): every segment the prefilter passes
    assert torch.equal(r.score_session("synth_002").eligible(True), r.score_session("synth_002").eligible(False))
    with pytest.raises(ValueError, match="contrast_margin must be a finite number"):
        GestureRetriever.default(contrast_margin=math.nan)


def test_paper_sigma_and_detrending(corpus):
    r = GestureRetriever.default(sigma=0.1).fit(corpus, corpus / "examples.csv", "shake", "head")
    assert r.sigma_ == 0.1 and r.loo_scores_.max() < 0.5  # 0.1 is a narrow kernel on z-scores
    # on the synthetic corpus the head drifts slowly; removing a 1 s moving average makes nods easy
    d = GestureRetriever.default(detrend_s=1.0).fit(corpus, corpus / "examples.csv", "nod", "head")
    d.fit_threshold(corpus / "truth.csv", sessions=["synth_002"])
    assert held_out_f(d, corpus)[2].f >= 0.7


def _turning_head(rng, n_nods, seconds, fps=30):
    """Head angles (yaw, pitch, roll): nods (two pitch cycles, 0.8-1.2 s) at random times while
    the head turns to a new yaw every 2-5 s and holds it, a slow roll sway, and noise."""
    n = int(seconds * fps)
    head = np.zeros((n, 3))
    t = 0
    while t < n:
        hold = int(rng.uniform(2, 5) * fps)
        head[t:t + hold, 0] = rng.uniform(-40, 40)
        t += hold
    head[:, 2] = 3 * np.sin(np.arange(n) / fps * 0.7)
    head += rng.normal(0, 0.5, head.shape)
    spans = []
    for a in np.sort(rng.choice(np.arange(2, int(seconds) - 3, 4), n_nods, replace=False)):
        i0, m = int(a * fps), int(rng.uniform(0.8, 1.2) * fps)
        head[i0:i0 + m, 1] += 12 * np.sin(np.linspace(0, 4 * np.pi, m))
        spans.append((i0 / fps, (i0 + m) / fps))
    return torch.from_numpy(head).float(), spans


def test_consistency_weights_ignore_the_posture_the_examples_differ_in(tmp_path):
    """Ground truth: nods made with the head turned anywhere. The unweighted kernel compares the
    yaw too, so a nod turned away from the examples scores low; the consistency weights give yaw
    ~0 (the examples hold different yaws and do not move in it) and rank every nod first."""
    rng = np.random.default_rng(0)
    ex, ex_spans = _turning_head(rng, 5, 40)
    search, search_spans = _turning_head(rng, 15, 120)
    write_npz(tmp_path / "ex.npz", {"head": ex}, 30.0)
    write_npz(tmp_path / "search.npz", {"head": search}, 30.0)
    examples = [Span(a, b, "nod", "ex") for a, b in ex_spans]
    truth = [Span(a, b, "nod", "search") for a, b in search_spans]
    plain = GestureRetriever.default().fit(tmp_path, examples, "nod", "head")
    weighted = GestureRetriever.default(dim_weights="consistency").fit(tmp_path, examples, "nod", "head")
    w = weighted.dim_weights_
    assert plain.dim_weights_ is None and w.shape == (3,) and float(w.mean()) == pytest.approx(1.0)
    assert w[0] < 0.2 and w[1] > 2.0  # yaw dropped, pitch (the nod) up-weighted
    assert torch.equal(weighted.aligner_.weights, w) and weighted.aligner.weights is None  # the part given is untouched
    from torchgesture.dtak import adaptive_sigma

    assert weighted.sigma_ == pytest.approx(adaptive_sigma(weighted.example_frames_.double() * w.sqrt(),
                                                           weighted.example_lengths_, rule="median"))
    best_plain = best_threshold(plain.candidates("search"), truth)[1]
    best_weighted = best_threshold(weighted.candidates("search"), truth)[1]
    assert best_weighted.f >= 0.95 and best_weighted.f >= best_plain.f + 0.3, (best_plain, best_weighted)
    # the examples-only threshold and the leave-one-out scores live in the weighted kernel too
    from torchgesture.dtak import cdist_dtak

    ex, el = weighted.example_frames_, weighted.example_lengths_
    sim = cdist_dtak(ex, ex, weighted.sigma_, el, el, warp_weight=weighted.aligner_.warp_weight, weights=w)
    off = sim[~torch.eye(len(el), dtype=torch.bool)].reshape(len(el), -1).double().sort(-1).values
    assert off.shape == (5, 4)  # an even count: the median is the mean of the two middle scores
    assert torch.allclose(weighted.loo_scores_, (off[:, 1] + off[:, 2]) / 2)
    with pytest.raises(ValueError, match="dim_weights must be one of"):
        GestureRetriever.default(dim_weights="fisher")
    from torchgesture.models.encoder import EncodedAligner, FrameEncoder

    r = GestureRetriever.default(dim_weights="consistency")
    r.aligner = EncodedAligner(FrameEncoder(3))
    with pytest.raises(ValueError, match="needs an aligner with per-dimension kernel weights"):
        r.fit(tmp_path, examples, "nod", "head")
    still = GestureRetriever.default(dim_weights="consistency")
    write_npz(tmp_path / "still.npz", {"head": torch.zeros(300, 3)}, 30.0)
    with pytest.raises(FormatError, match="cannot derive dimension weights"):
        still.fit(tmp_path, [Span(1, 3, "nod", "still"), Span(5, 7, "nod", "still")], "nod", "head")


def test_loo_scores_need_two_examples():
    from torchgesture.dtak import MultiScaleDTAK

    with pytest.raises(ValueError, match="two examples"):
        loo_scores(torch.zeros(1, 3, 2), torch.tensor([3]), MultiScaleDTAK(sigma=1.0))
    x = torch.randn(3, 5, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    s = loo_scores(torch.cat([x, x[:1]]), torch.tensor([5, 5, 5, 5]), MultiScaleDTAK(sigma=1.0))
    assert s.shape == (4,) and s[0] == s[3]


# ------------------------------------------------------------------------------- bad input


@pytest.fixture()
def tiny(tmp_path):
    """One head-only session of 20 s (nods at 0, 5, 10, 15 s) and an examples file."""
    g = torch.Generator().manual_seed(1)
    t = torch.arange(600) / 30.0
    pitch = 10 * torch.sin(2 * math.pi * t).abs() * ((t % 5) < 1) + 0.2 * torch.randn(600, generator=g)
    write_npz(tmp_path / "s1.npz", {"head": torch.stack([torch.zeros(600), pitch, torch.zeros(600)], 1)}, 30.0)
    write_csv(tmp_path / "ex.csv", [Span(0, 1, "nod", "s1"), Span(5, 6, "nod", "s1"), Span(10, 11, "shake", "s1")])
    return tmp_path


def test_errors(tiny):
    r = GestureRetriever.default()
    with pytest.raises(FormatError, match=r"ex.csv: no examples labelled 'wave' \(labels present: nod, shake\)"):
        r.fit(tiny, tiny / "ex.csv", "wave", "head")
    with pytest.raises(ValueError, match="unknown region"):
        r.fit(tiny, tiny / "ex.csv", "nod", "legs")
    with pytest.raises(FormatError, match="no session has a 'hands' region"):
        r.fit(tiny, tiny / "ex.csv", "nod", "hands")
    write_npz(tiny / "s2.npz", {"head": torch.zeros(90, 3), "hands": torch.randn(90, 12)}, 30.0)
    with pytest.raises(FormatError, match="session 's1' has no 'hands' region"):
        r.fit(tiny, tiny / "ex.csv", "nod", "hands")
    (tiny / "s2.npz").unlink()
    one = GestureRetriever.default().fit(tiny, tiny / "ex.csv", "shake", "head")
    assert one.loo_scores_.numel() == 0 and math.isnan(one.default_threshold_)
    with pytest.raises(FormatError, match="no examples-only threshold"):
        one.retrieve()
    with pytest.raises(FormatError, match=r"session\(s\) s9 not in corpus"):
        r.fit(tiny, [Span(0, 1, "nod", "s1"), Span(0, 1, "nod", "s9")], "nod", "head")
    with pytest.raises(FormatError, match="ends after the session"):
        r.fit(tiny, [Span(0, 1, "nod", "s1"), Span(15, 25, "nod", "s1")], "nod", "head")
    with pytest.raises(RuntimeError, match="not fitted"):
        GestureRetriever.default().retrieve()
    r.fit(tiny, tiny / "ex.csv", "nod", "head")
    with pytest.raises(KeyError, match="no session 'nope'"):
        r.score_session("nope")
    with pytest.raises(FormatError, match=r"annotated session\(s\) s7 not in corpus"):
        r.fit_threshold([Span(0, 1, "nod", "s7")])
    with pytest.raises(ValueError, match="detrend_s"):
        GestureRetriever.default(detrend_s=0)
    with pytest.raises(ValueError, match="default_quantile"):
        GestureRetriever.default(default_quantile=2)
    with pytest.raises(ValueError, match="sigma_rule must be"):
        GestureRetriever.default(sigma="widest")


def test_forward_is_retrieve(tiny):
    r = GestureRetriever.default().fit(tiny, tiny / "ex.csv", "nod", "head")
    det = r("s1")
    assert det == r.retrieve(["s1"]) and len(det) >= 3  # the nods at 0, 5, 10, 15 s
    assert all(d.label == "nod" and d.session == "s1" for d in det)


# ------------------------------------------------------------------------------- real data


@pytest.mark.parametrize("features", ["angles", "kinematic"])
def test_bandai_waves(bandai2, tmp_path, features):
    """Right-hand waves among left-hand and two-hand waves of real mocap (joined clips), on the
    angles and on their kinematic features."""
    from torchgesture.datasets.bandai import bandai_clips, join_clips
    from torchgesture.io.bvh import read_bvh

    clips = bandai_clips(bandai2.parents[1])
    kinds = {k: [c for c in clips if c.content == k] for k in ("wave-right-hand", "wave-left-hand", "wave-both-hands")}
    assert all(len(v) >= 6 for v in kinds.values())

    def stream(name, group):
        parts = [{k: read_bvh(c.path).region(k) for k in ("head", "hands")} for c in group]
        regions, spans = join_clips(parts, 30.0)
        write_npz(tmp_path / f"{name}.npz", regions, 30.0)
        return [Span(a, b, "wave_right" if c.content == "wave-right-hand" else "other", name)
                for c, (a, b) in zip(group, spans)]

    examples = stream("ex", kinds["wave-right-hand"][:4] + kinds["wave-left-hand"][:1])
    mixed = [kinds["wave-right-hand"][4], kinds["wave-left-hand"][1], kinds["wave-both-hands"][0],
             kinds["wave-right-hand"][5], kinds["wave-left-hand"][2], kinds["wave-both-hands"][1]]
    truth = stream("search", mixed)
    examples = [e for e in examples if e.label == "wave_right"]
    r = GestureRetriever.default(features=features).fit(tmp_path, examples, "wave_right", "hands")
    prf = precision_recall_f(r.retrieve(["search"]), truth, "wave_right")
    assert prf.recall == 1.0 and prf.precision >= 0.5, prf


def test_has_region_reads_a_session_once(tmp_path, monkeypatch):
    from torchgesture.io.npz import write_npz

    g = torch.Generator().manual_seed(0)
    write_npz(tmp_path / "a.npz", {"head": 5 * torch.randn(300, 3, generator=g)}, 30.0)
    write_npz(tmp_path / "b.npz", {"hands": torch.randn(300, 12, generator=g)}, 30.0)
    r = GestureRetriever.default().fit(tmp_path, [Span(1, 2, "nod", "a"), Span(4, 5, "nod", "a")], "nod", "head")
    r.forget("a")
    reads = []
    read = r._read
    monkeypatch.setattr(r, "_read", lambda name: reads.append(name) or read(name))
    assert r.has_region("a") and not r.has_region("b")
    r.prefiltered("a")  # the stream has_region cached: no second read
    assert reads == ["a", "b"]
    with pytest.raises(RuntimeError, match="not fitted"):
        GestureRetriever.default().has_region("a")


def test_feature_names_follow_the_features(tmp_path):
    """feature_names() names every dimension the retriever compares, velocities included, in the
    order of its prefilter's classifiers."""
    from torchgesture.datasets.synthetic import make_corpus

    make_corpus(tmp_path / "c", minutes=2, seed=0)
    c = tmp_path / "c"
    plain = GestureRetriever.default().fit(c, c / "examples.csv", "so_what", "hands")
    assert len(plain.feature_names()) == 12 == plain.prefilter_.n_features_in_
    assert plain.feature_names()[:3] == ["l_upperarm_yaw", "l_upperarm_pitch", "l_upperarm_roll"]
    with_velocity = GestureRetriever.default(velocity=True).fit(c, c / "examples.csv", "shake", "head")
    assert with_velocity.feature_names() == ["yaw", "pitch", "roll", "d_yaw", "d_pitch", "d_roll"]
    assert with_velocity.prefilter_.n_features_in_ == 6
    kinematic = GestureRetriever.default(features="kinematic").fit(c, c / "examples.csv", "so_what", "hands")
    assert kinematic.feature_names()[:4] == ["l_elbow_x", "l_elbow_y", "l_elbow_z", "l_wrist_x"]
    assert len(kinematic.feature_names()) == 18 == kinematic.prefilter_.n_features_in_
    head = GestureRetriever.default(features="kinematic", velocity=True).fit(c, c / "examples.csv", "shake", "head")
    assert head.feature_names() == ["forward_x", "forward_y", "forward_z", "up_x", "up_y", "up_z",
                                    "d_forward_x", "d_forward_y", "d_forward_z", "d_up_x", "d_up_y", "d_up_z"]
    with pytest.raises(RuntimeError, match="fit"):
        GestureRetriever.default().feature_names()
    with pytest.raises(ValueError, match="features must be one of 'angles', 'kinematic' or a mapping"):
        GestureRetriever.default(features="positions")
    # one kind per region: a region not named reads its angles
    per_region = GestureRetriever.default(features={"hands": "kinematic"})
    assert per_region.fit(c, c / "examples.csv", "so_what", "hands").features_ == "kinematic"
    assert len(per_region.feature_names()) == 18
    assert per_region.fit(c, c / "examples.csv", "shake", "head").features_ == "angles"
    assert per_region.feature_names() == ["yaw", "pitch", "roll"]
    for bad in ({"legs": "kinematic"}, {"hands": "positions"}):
        with pytest.raises(ValueError, match="a mapping of regions"):
            GestureRetriever.default(features=bad)


def test_kinematic_streams_and_a_given_normalizer(tmp_path):
    """With features="kinematic" the searched stream is the z-normalised kinematic_features of the
    angles; a normaliser given already fitted must match the features' dimensions (velocities
    included)."""
    from torchgesture.datasets.synthetic import make_corpus
    from torchgesture.features import ZNorm, kinematic_features
    from torchgesture.io import read_motion

    c = tmp_path / "c"
    make_corpus(c, minutes=2, seed=0)
    r = GestureRetriever.default(features="kinematic").fit(c, c / "examples.csv", "so_what", "hands")
    name = r.corpus_.names[0]
    expected = kinematic_features(read_motion(r.corpus_.path(name)).region("hands").double(), "hands").float()
    torch.testing.assert_close(r._region(name)[0], r.normalizer.transform(expected))
    assert r.normalizer.mean_.shape == (18,)
    given = GestureRetriever.default(features="kinematic", velocity=True, normalizer=ZNorm().fit([torch.randn(50, 12)]))
    given.fit(c, c / "examples.csv", "shake", "head")  # head: 6 directions + 6 velocities
    assert given.prefilter_.n_features_in_ == 12
    wrong = GestureRetriever.default(normalizer=ZNorm().fit([torch.randn(50, 12)]))
    with pytest.raises(ValueError, match="normalizer has 12 dimensions; the 'head' region's features have 3"):
        wrong.fit(c, c / "examples.csv", "shake", "head")
