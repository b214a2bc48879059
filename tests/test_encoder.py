"""The frame encoder trained through soft DTAK, its batches, save/load and the retriever hook."""
from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from torchgesture.dtak import adaptive_sigma, cdist_dtak, multiscale_dtak
from torchgesture.errors import FormatError
from torchgesture.io.spans import Span
from torchgesture.models.encoder import (
    ContrastiveBatches,
    EncodedAligner,
    EncoderTraining,
    AlignerEnsemble,
    FrameEncoder,
    HeldOutCheck,
    LearnedAligner,
    _loo_mean,
    attach_encoder,
    learned_retriever,
    negative_windows,
    train_encoder,
)
from torchgesture.soft_dtak import soft_cdist_dtak

STEPS = 40


def _gesture(n: int, reverse: bool = False) -> torch.Tensor:
    """Dimension 0 rises and falls, then dimension 1 (or the other way round with ``reverse``)."""
    t = torch.linspace(0, 1, n)
    a, b = torch.sin(math.pi * (2 * t).clamp(0, 1)), torch.sin(math.pi * (2 * t - 1).clamp(0, 1))
    if reverse:
        a, b = b, a
    return 1.5 * torch.stack([a, b, torch.zeros(n)], 1)


@pytest.fixture(scope="module")
def toy():
    """Five examples of the gesture; a stream of random walks and its time-reversed twin (the
    same frames in the other order, which a frame-wise kernel alone cannot tell apart)."""
    g = torch.Generator().manual_seed(0)
    ex = [_gesture(int(n)) + 0.1 * torch.randn(1, 3, generator=g) for n in torch.randint(20, 30, (5,), generator=g)]
    lengths = torch.tensor([len(e) for e in ex])
    examples = torch.nn.utils.rnn.pad_sequence(ex, batch_first=True)
    parts = []
    for _ in range(10):
        parts += [0.05 * torch.randn(40, 3, generator=g).cumsum(0), _gesture(25, reverse=True)]
    return examples, lengths, torch.cat(parts)


@pytest.fixture(scope="module")
def trained(toy):
    examples, lengths, stream = toy
    return train_encoder(examples, lengths, [stream], steps=STEPS, dim=8, hidden=16, seed=0, progress=False,
                         return_module=True)


def _separation(encoder, toy):
    """min positive leave-one-out score - max negative score, hard DTAK on the embeddings."""
    examples, lengths, stream = toy
    with torch.no_grad():
        z = encoder(examples, lengths)
        pos = _loo_mean(cdist_dtak(z, z, 0.5, lengths, lengths))
        starts = torch.randint(0, len(stream) - 25, (100,), generator=torch.Generator().manual_seed(1))
        zn = encoder.encode_windows(stream, starts, torch.full((100,), 25))
        neg = cdist_dtak(zn, z, 0.5, None, lengths).mean(1)
    return float(pos.min() - neg.max())


# ------------------------------------------------------------------------------ FrameEncoder


def test_encoder_shapes_norm_and_padding():
    enc = FrameEncoder(3, dim=6, hidden=8)
    x = torch.randn(3, 12, 3)
    lengths = torch.tensor([12, 5, 1])
    z = enc(x, lengths)
    assert z.shape == (3, 12, 6)
    assert torch.allclose(z[0].norm(dim=-1), torch.ones(12), atol=1e-6)
    assert (z[1, 5:] == 0).all() and (z[2, 1:] == 0).all()
    # a padded sequence encodes as if alone, whatever the padding holds
    x[1, 5:] = 1e6
    for i, n in enumerate(lengths.tolist()):
        assert torch.allclose(enc(x, lengths)[i, :n], enc(x[i, :n]), atol=1e-6)
    assert enc(x[0]).shape == (12, 6)
    assert enc(x.double()).dtype == torch.float32  # weights decide the dtype


def test_encode_windows_equal_slices_of_the_stream():
    enc = FrameEncoder(2, dim=4, hidden=8, kernel_size=3, layers=3)
    assert enc.context == 3
    stream = torch.randn(40, 2)
    full = enc(stream)
    starts, lengths = torch.tensor([0, 1, 17, 30]), torch.tensor([6, 9, 4, 10])
    w = enc.encode_windows(stream, starts, lengths)
    assert w.shape == (4, 10, 4)
    for k, (a, n) in enumerate(zip(starts.tolist(), lengths.tolist())):
        assert torch.allclose(w[k, :n], full[a:a + n], atol=1e-6)
        assert (w[k, n:] == 0).all()


def test_mlp_has_no_context():
    enc = FrameEncoder(3, dim=4, kernel_size=1)
    x = torch.randn(10, 3)
    assert enc.context == 0
    assert torch.allclose(enc(x)[3], enc(x[3:4])[0], atol=1e-6)


@pytest.mark.parametrize("kwargs, match", [
    ({"kernel_size": 4}, "odd"), ({"dim": 0}, "dim"), ({"layers": 0}, "layers"), ({"in_dim": 2.5}, "in_dim"),
])
def test_encoder_bad_config(kwargs, match):
    args = {"in_dim": 3, **kwargs}
    with pytest.raises(ValueError, match=match):
        FrameEncoder(**args)


def test_encoder_bad_input():
    enc = FrameEncoder(3)
    with pytest.raises(ValueError, match="3 features"):
        enc(torch.zeros(2, 5, 4))
    with pytest.raises(ValueError, match="lengths"):
        enc(torch.zeros(2, 5, 3), torch.tensor([5, 6]))
    with pytest.raises(ValueError, match="inside the stream"):
        enc.encode_windows(torch.zeros(10, 3), torch.tensor([8]), torch.tensor([3]))


def test_save_load_roundtrip(tmp_path: Path):
    enc = FrameEncoder(3, dim=5, hidden=7, kernel_size=3, layers=1)
    path = enc.save(tmp_path / "enc.pt")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["enc.pt"]  # no temp file left
    back = FrameEncoder.load(path)
    assert back.config == enc.config
    x = torch.randn(20, 3)
    assert torch.equal(back(x), enc(x))
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(FormatError, match="bad.pt"):
        FrameEncoder.load(tmp_path / "bad.pt")
    torch.save({"something": 1}, tmp_path / "other.pt")
    with pytest.raises(FormatError, match="not a torchgesture.FrameEncoder model"):
        FrameEncoder.load(tmp_path / "other.pt")


# ------------------------------------------------------------------------------ batches


def test_batches_are_seeded_and_respect_windows(toy):
    examples, lengths, stream = toy
    windows = [torch.tensor([[0, 20], [100, 30], [300, 25]])]
    data = ContrastiveBatches(examples, lengths, [stream], steps=5, n_negatives=64, windows=windows, crop=0.2,
                              scale=0.3, noise=0.01, seed=3)
    assert len(data) == 5
    a, b = data[2], ContrastiveBatches(examples, lengths, [stream], 5, 64, windows, crop=0.2, scale=0.3, noise=0.01,
                                       seed=3)[2]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["pos"], data[3]["pos"])
    pairs = set(zip(a["neg_start"].tolist(), a["neg_len"].tolist()))
    assert pairs <= {(0, 20), (100, 30), (300, 25)} and len(pairs) == 3
    assert a["pos"].shape[0] == 5 and (a["pos_len"] <= lengths).all() and (a["pos_len"] >= 0.6 * lengths - 1).all()
    with pytest.raises(IndexError):
        data[5]


def test_batches_any_window_and_hard_negatives(toy):
    examples, lengths, stream = toy
    data = ContrastiveBatches(examples, lengths, [stream, stream[:50]], steps=1, n_negatives=200,
                              hard_negatives=[torch.zeros(7, 3), torch.ones(9, 3)], n_hard=1)
    item = data[0]
    lo, hi = math.floor(0.9 * int(lengths.min())), math.ceil(1.3 * int(lengths.max()))
    assert ((item["neg_len"] >= lo) & (item["neg_len"] <= hi)).all()
    ends = item["neg_start"] + item["neg_len"]
    assert (ends <= torch.where(item["neg_stream"] == 1, 50, len(stream))).all()
    assert set(item["neg_stream"].tolist()) == {0, 1}
    assert item["hard"].shape[0] == 1 and item["hard_len"].tolist()[0] in (7, 9)


@pytest.mark.parametrize("kwargs, match", [
    ({"windows": [torch.tensor([[500, 10]])]}, "inside its stream"),
    ({"windows": []}, "one tensor per stream"),
    ({"crop": 0.6}, "crop"),
    ({"hard_negatives": [torch.zeros(5, 2)]}, "hard_negatives"),
])
def test_batches_errors(toy, kwargs, match):
    examples, lengths, stream = toy
    with pytest.raises(ValueError, match=match):
        ContrastiveBatches(examples, lengths, [stream[:400]], steps=2, **kwargs)
    with pytest.raises(ValueError, match="two examples"):
        ContrastiveBatches(examples[:1], lengths[:1], [stream], steps=2)


# ------------------------------------------------------------------------------ training


def test_training_lowers_the_loss_and_separates(toy, trained):
    encoder, module = trained
    assert isinstance(module, EncoderTraining) and len(module.history) == STEPS
    loss = [h[0] for h in module.history]
    assert sum(loss[-5:]) / 5 < 0.5 * sum(loss[:5]) / 5
    assert not encoder.training
    # the untrained network with the same seed is the starting point
    torch.manual_seed(0)
    assert _separation(encoder, toy) > _separation(FrameEncoder(3, dim=8, hidden=16), toy) + 0.1


def test_training_is_reproducible(toy, trained):
    examples, lengths, stream = toy
    again = train_encoder(examples, lengths, [stream], steps=STEPS, dim=8, hidden=16, seed=0, progress=False)
    for (k, a), b in zip(trained[0].state_dict().items(), again.state_dict().values()):
        assert torch.equal(a, b), k


def test_training_warp_weight_is_the_soft_dtak_it_trains_through(toy, trained):
    examples, lengths, stream = toy
    encoder, module = trained
    data = ContrastiveBatches(examples, lengths, [stream], steps=1, seed=4)
    batch = data[0]
    flat = EncoderTraining(encoder, [stream], warp_weight=0.0)
    pos, neg = flat.scores(batch)
    with torch.no_grad():
        zp = encoder(batch["pos"], batch["pos_len"])
        want = _loo_mean(soft_cdist_dtak(zp, zp, module.sigma, module.gamma, batch["pos_len"], batch["pos_len"],
                                         warp_weight=0.0))
    assert torch.allclose(pos.detach(), want, atol=1e-6)
    # warping steps earn nothing at weight 0, so every score is below Zhou's weights'
    pos1, neg1 = module.scores(batch)
    assert (pos < pos1).all() and (neg < neg1).all()
    with pytest.raises(ValueError, match="warp_weight"):
        EncoderTraining(encoder, [stream], warp_weight=-1.0)
    # and train_encoder passes it on: another objective, other weights from the same seed
    flat_encoder = train_encoder(examples, lengths, [stream], steps=5, dim=8, hidden=16, seed=0, progress=False,
                                 warp_weight=0.0)
    same_seed = train_encoder(examples, lengths, [stream], steps=5, dim=8, hidden=16, seed=0, progress=False)
    assert not torch.equal(flat_encoder.skip.weight, same_seed.skip.weight)


def test_fixed_negatives_are_seeded_distinct_and_drawable(toy):
    examples, lengths, stream = toy
    windows = [torch.tensor([[0, 20], [5, 25], [50, 22], [100, 30], [200, 21]])]
    data = ContrastiveBatches(examples, lengths, [stream], steps=1, windows=windows)
    s, a, n = data.fixed_negatives(3, seed=7)
    assert s.shape == a.shape == n.shape == (3,)
    assert all(torch.equal(x, y) for x, y in zip((s, a, n), data.fixed_negatives(3, seed=7)))
    assert {(x, y) for x, y in zip(a.tolist(), n.tolist())} <= {tuple(w) for w in windows[0].tolist()}
    assert len({(x, y) for x, y in zip(a.tolist(), n.tolist())}) == 3  # without replacement
    everything = data.fixed_negatives(100, seed=7)  # more than there are: every window once
    assert sorted(zip(everything[1].tolist(), everything[2].tolist())) == sorted(map(tuple, windows[0].tolist()))
    free = ContrastiveBatches(examples, lengths, [stream], steps=1)  # any window of the segmenter's lengths
    _, a, n = free.fixed_negatives(50, seed=0)
    assert torch.all(a + n <= len(stream)) and int(n.min()) >= math.floor(0.9 * int(lengths.min()))
    assert not torch.equal(a, free.fixed_negatives(50, seed=1)[1])
    with pytest.raises(ValueError, match="positive number of windows"):
        data.fixed_negatives(0, seed=0)


def test_held_out_early_stopping(toy):
    """hold_out: the example stays out of training, the check runs every check_every steps, and
    the encoder returned is the one at the best check: the same weights as training the other
    examples for exactly that many steps (batch i depends only on the seed and i)."""
    examples, lengths, stream = toy
    encoder, module = train_encoder(examples, lengths, [stream], steps=30, hold_out=1, check_every=10, dim=8,
                                    hidden=16, seed=0, progress=False, return_module=True)
    steps = [s for s, _ in module.checks]
    values = [v for _, v in module.checks]
    assert steps == [10, 20, 30] and len(module.history) == 30
    assert module.best_step == steps[values.index(max(values))]
    keep = torch.tensor([0, 2, 3, 4])
    short = train_encoder(examples[keep], lengths[keep], [stream], steps=module.best_step, dim=8, hidden=16, seed=0,
                          progress=False)
    assert all(torch.equal(a, b) for a, b in zip(encoder.state_dict().values(), short.state_dict().values()))
    # the recorded score is HeldOutCheck's on the fixed negatives of seed + 1000
    data = ContrastiveBatches(examples[keep], lengths[keep], [stream], steps=1)
    s, a, n = data.fixed_negatives(128, seed=1000)
    check = HeldOutCheck(examples[1, : int(lengths[1])], examples[keep], lengths[keep], [(data.streams[0], a, n)])
    # float32 embeddings: the batched matmuls may sum in another order from one call to the next
    # (CI once measured 3e-9 apart under load), so equal to float32 precision, not bit for bit
    assert check.score(encoder) == pytest.approx(max(values), abs=1e-6)
    # the held-out example ranks above most negatives once trained, not before
    torch.manual_seed(0)
    assert check.score(encoder) > check.score(FrameEncoder(3, dim=8, hidden=16))


@pytest.mark.parametrize("kwargs, match", [
    ({"hold_out": 5}, "index of one of the 5 examples"), ({"hold_out": True}, "index of one"),
    ({"hold_out": 0, "check_every": 0}, r"check_every must be a number of steps in \[1, steps=4\]"),
    ({"hold_out": 0, "check_every": 5}, "check_every must be"),
])
def test_held_out_errors(toy, kwargs, match):
    examples, lengths, stream = toy
    with pytest.raises(ValueError, match=match):
        train_encoder(examples, lengths, [stream], steps=4, progress=False, **kwargs)
    with pytest.raises(ValueError, match="at least 3 examples"):
        train_encoder(examples[:2], lengths[:2], [stream], steps=4, hold_out=0, check_every=2, progress=False)
    with pytest.raises(ValueError, match="every must be a positive integer"):
        HeldOutCheck(examples[0], examples[1:], lengths[1:], [], every=0)
    with pytest.raises(ValueError, match=r"quantile must lie in \[0, 1\]"):
        HeldOutCheck(examples[0], examples[1:], lengths[1:], [], quantile=1.5)


# ------------------------------------------------------------------------------ inference


def test_encoded_aligner_is_dtak_on_encodings(trained, toy):
    encoder = trained[0]
    examples, lengths, stream = toy
    al = EncodedAligner(encoder, sigma=0.4)
    starts, seg_lengths = torch.arange(0, 100, 7), torch.tensor([18, 25, 31])
    out = al(stream.double(), starts, seg_lengths, examples.double(), lengths)
    with torch.no_grad():
        ref = multiscale_dtak(encoder(stream).double(), starts, seg_lengths, encoder(examples, lengths).double(),
                              lengths, 0.4)
    assert out.dtype == torch.float64 and torch.allclose(out, ref, atol=1e-12)
    pw = al.pairwise(examples, examples, lengths, lengths)
    assert pw.shape == (5, 5) and torch.allclose(pw.diagonal(), torch.ones(5), atol=1e-6)
    with pytest.raises(ValueError, match="sigma"):
        EncodedAligner(encoder, sigma=0.0)
    with pytest.raises(ValueError, match="FrameEncoder"):
        EncodedAligner(torch.nn.Linear(3, 3))


def test_attach_encoder_to_retriever(tmp_path: Path):
    from torchgesture.io.bvh import write_bvh
    from torchgesture.retrieval import GestureRetriever, _median

    g = torch.Generator().manual_seed(0)
    t = torch.arange(900) / 30.0
    nod = ((t % 10 > 2) & (t % 10 < 3)).float() * (2 * math.pi * (t % 10 - 2)).sin().abs() * 15
    head = torch.stack([torch.zeros(900), nod + 0.2 * torch.randn(900, generator=g), torch.zeros(900)], 1)
    write_bvh(tmp_path / "s1.bvh", {"head": head}, 30.0)
    r = GestureRetriever.default().fit(tmp_path, [Span(2, 3, "nod", "s1"), Span(12, 13, "nod", "s1")], "nod", "head")
    with pytest.raises(RuntimeError, match="fitted"):
        attach_encoder(GestureRetriever.default(), FrameEncoder(3))
    red = r.reduction("s1")
    encoder = train_encoder(r.example_frames_, r.example_lengths_, [red.frames], steps=5, dim=4, hidden=8,
                            progress=False)
    attach_encoder(r, encoder, sigma=0.5)
    assert isinstance(r.aligner_, EncodedAligner) and r.sigma_ == 0.5
    assert r.loo_scores_.shape == (2,)
    # the scores the retriever computes are the median hard DTAK on encoded frames
    sc = r.score_session("s1")
    s, l = sc.passed.nonzero(as_tuple=True)
    s, l = s[:3], l[:3]
    stream = torch.cat([red.frames.double(), red.frames[-1:].double().expand(int(sc.segmentation.lengths[-1]), -1)])
    ref = _median(EncodedAligner(encoder, 0.5, warp_weight=r.aligner_.warp_weight)(stream, sc.segmentation.starts[s], sc.segmentation.lengths,
                                               r.example_frames_, r.example_lengths_).double(), -1)
    assert torch.allclose(sc.score[s, l], ref[torch.arange(len(s)), l], atol=1e-12)
    spans = r.retrieve(threshold=-1.0)
    assert spans and all(sp.label == "nod" and 0 <= sp.score <= 1 + 1e-9 for sp in spans)
    # the width may come from the encoded examples by the plain pipeline's rule
    r2 = GestureRetriever.default().fit(tmp_path, r.examples_, "nod", "head")
    attach_encoder(r2, encoder, sigma="median")
    with torch.no_grad():
        z = encoder(r2.example_frames_, r2.example_lengths_).double()
    assert r2.sigma_ == pytest.approx(adaptive_sigma(z, r2.example_lengths_, rule="median"))


@pytest.fixture(scope="module")
def nod_corpus(tmp_path_factory):
    """One session with a nod every 10 s (30 fps) and two example spans of it."""
    from torchgesture.io.bvh import write_bvh

    out = tmp_path_factory.mktemp("learned")
    g = torch.Generator().manual_seed(0)
    t = torch.arange(900) / 30.0
    nod = ((t % 10 > 2) & (t % 10 < 3)).float() * (2 * math.pi * (t % 10 - 2)).sin().abs() * 15
    head = torch.stack([torch.zeros(900), nod + 0.2 * torch.randn(900, generator=g), torch.zeros(900)], 1)
    write_bvh(out / "s1.bvh", {"head": head}, 30.0)
    return out, [Span(2, 3, "nod", "s1"), Span(12, 13, "nod", "s1")]


def test_negative_windows_avoid_the_examples(nod_corpus):
    from torchgesture.reduce import reduce_span
    from torchgesture.retrieval import GestureRetriever

    corpus, examples = nod_corpus
    r = GestureRetriever.default().fit(corpus, examples, "nod", "head")
    streams, windows = negative_windows(r)
    red, seg, passed = r.prefiltered("s1")
    assert len(streams) == 1 and torch.equal(streams[0], red.frames.float())
    w = windows[0]
    assert 0 < len(w) < int(passed.sum())  # the windows on the examples are gone, the rest are candidates
    assert torch.all(w[:, 0] + w[:, 1] <= len(red))
    for ex in examples:
        lo, hi = reduce_span(red, round(ex.start * 30), round(ex.end * 30))
        assert torch.all((w[:, 0] + w[:, 1] <= lo) | (w[:, 0] >= hi))


def test_learned_aligner_trains_at_fit(nod_corpus):
    from torchgesture.dtak import MultiScaleDTAK
    from torchgesture.retrieval import GestureRetriever

    corpus, examples = nod_corpus
    default = learned_retriever(steps=4)
    assert default.dim_weights == "consistency"  # the default (next test); here unweighted
    assert (default.cohort, default.cohort_weight) == (24, 1.0)  # the default (tests/test_cohort.py); here off
    r = learned_retriever(steps=4, dim_weights=None, cohort=0)
    assert isinstance(r.aligner, LearnedAligner) and r.contrast is False and r.sigma_rule == "median"
    assert r.aligner.warp_weight == GestureRetriever.default().aligner.warp_weight
    with pytest.raises(RuntimeError, match="replaces it"):
        r.aligner(torch.zeros(5, 3), torch.arange(2), torch.tensor([2]), torch.zeros(1, 2, 3))
    r.fit(corpus, examples, "nod", "head")
    plain = GestureRetriever.default().fit(corpus, examples, "nod", "head")
    a = r.aligner_
    assert isinstance(a, AlignerEnsemble) and a.weights == [0.5, 0.25, 0.25]
    raw, e0, e1 = a.parts
    assert isinstance(raw, MultiScaleDTAK) and raw.sigma == plain.sigma_ == r.sigma_  # the raw width by the rule
    # each encoder is train_encoder's on the same parts, seeds 0 and 1
    streams, windows = negative_windows(r)
    for part, seed in ((e0, 0), (e1, 1)):
        assert isinstance(part, EncodedAligner) and part.sigma == 0.5
        ref = train_encoder(r.example_frames_, r.example_lengths_, streams, windows=windows, steps=4, seed=seed,
                            progress=False)
        assert all(torch.equal(x, y) for x, y in zip(part.encoder.state_dict().values(), ref.state_dict().values()))
    # scores: the weighted mean of the parts' DTAK; leave-one-out scores likewise (pairwise)
    sc = r.score_session("s1")
    s, l = sc.passed.nonzero(as_tuple=True)
    red = r.reduction("s1")
    stream = torch.cat([red.frames.double(), red.frames[-1:].double().expand(int(sc.segmentation.lengths[-1]), -1)])
    parts = [p(stream, sc.segmentation.starts[s[:3]], sc.segmentation.lengths, r.example_frames_, r.example_lengths_)
             for p in a.parts]
    ref = (0.5 * parts[0] + 0.25 * parts[1] + 0.25 * parts[2]).double().mean(-1)  # the median of 2 examples
    assert torch.allclose(sc.score[s[:3], l[:3]], ref[torch.arange(3), l[:3]], atol=1e-9)
    pair = a.pairwise(r.example_frames_, r.example_frames_, r.example_lengths_, r.example_lengths_)
    assert torch.allclose(r.loo_scores_, torch.stack([pair[0, 1], pair[1, 0]]).double(), atol=1e-9)
    assert r.retrieve(threshold=-1.0)


def test_learned_aligner_train_warp_weight(nod_corpus):
    """train_warp_weight is the warp weight of the soft DTAK the encoders train through; the
    search still scores with the aligner's warp_weight."""
    corpus, examples = nod_corpus
    r = learned_retriever(steps=4, dim_weights=None, cohort=0, encoder_options={"train_warp_weight": 0.0})
    assert r.aligner.train_warp_weight == 0.0 and "train_warp_weight=0" in repr(r.aligner)
    assert "train_warp_weight" not in repr(learned_retriever(steps=4).aligner)  # default: Zhou's weights
    r.fit(corpus, examples, "nod", "head")
    streams, windows = negative_windows(r)
    for part, seed in zip(r.aligner_.parts[1:], (0, 1)):
        assert part.warp_weight == r.aligner.warp_weight == 0.0
        ref = train_encoder(r.example_frames_, r.example_lengths_, streams, windows=windows, steps=4, seed=seed,
                            progress=False, warp_weight=0.0)
        assert all(torch.equal(x, y) for x, y in zip(part.encoder.state_dict().values(), ref.state_dict().values()))


def test_learned_aligner_search_sigma(nod_corpus):
    """search_sigma: the encoders train at encoder_sigma and search at another width, fixed or by
    the retriever's rule on each encoder's encoded examples."""
    corpus, examples = nod_corpus
    fits = {s: learned_retriever(steps=4, dim_weights=None, cohort=0, encoder_options={"search_sigma": s})
            .fit(corpus, examples, "nod", "head") for s in (None, 0.35, "median")}
    base = fits[None].aligner_.parts[1:]
    assert [p.sigma for p in base] == [0.5, 0.5] and "search_sigma" not in repr(fits[None].aligner)
    assert [p.sigma for p in fits[0.35].aligner_.parts[1:]] == [0.35, 0.35]
    r = fits["median"]
    assert "search_sigma='median'" in repr(r.aligner)
    for part, ref in zip(r.aligner_.parts[1:], base):
        # the same training (search_sigma changes the search only) ...
        assert all(torch.equal(x, y) for x, y in zip(part.encoder.state_dict().values(), ref.encoder.state_dict().values()))
        # ... and the width of the median rule on the encoded examples, as the raw kernel's
        encoded = part.encode(r.example_frames_.float(), r.example_lengths_)
        assert part.sigma == adaptive_sigma(encoded, r.example_lengths_, rule="median", factor=r.sigma_factor) != 0.5
    # a wider kernel scores every segment higher
    a, b = fits[0.35].score_session("s1"), fits[None].score_session("s1")
    assert (a.score[a.passed] < b.score[b.passed]).all()


def test_learned_aligner_early_stopping(nod_corpus):
    """early_stopping: encoder k trains without example (seed + k) mod E, as train_encoder's
    hold_out, and records its checks; two examples are too few to hold one out."""
    corpus, examples = nod_corpus
    three = examples + [Span(22, 23, "nod", "s1")]
    r = learned_retriever(steps=20, dim_weights=None, encoder_options={"early_stopping": True, "check_every": 10})
    r.fit(corpus, three, "nod", "head")
    streams, windows = negative_windows(r)
    for k, part in enumerate(r.aligner_.parts[1:]):
        assert [s for s, _ in part.checks] == [10, 20] and part.best_step in (10, 20)
        ref = train_encoder(r.example_frames_, r.example_lengths_, streams, windows=windows, steps=20, seed=k,
                            hold_out=k % 3, check_every=10, progress=False)
        assert all(torch.equal(x, y) for x, y in zip(part.encoder.state_dict().values(), ref.state_dict().values()))
    assert r.retrieve(threshold=-1.0)
    with pytest.raises(ValueError, match="at least 3 examples"):
        learned_retriever(steps=20, encoder_options={"early_stopping": True}).fit(corpus, examples, "nod", "head")


def test_learned_aligner_with_dimension_weights(nod_corpus):
    """dim_weights reach every part: the raw share is split between the unweighted and the weighted
    kernel (each with its own width), and each encoder learns from and encodes the frames scaled by
    sqrt(weight); keep_unweighted=False leaves the weighted raw kernel alone."""
    from torchgesture.retrieval import GestureRetriever

    corpus, examples = nod_corpus
    r = learned_retriever(steps=3, dim_weights="consistency").fit(corpus, examples, "nod", "head")
    weighted = GestureRetriever.default(dim_weights="consistency").fit(corpus, examples, "nod", "head")
    plain = GestureRetriever.default().fit(corpus, examples, "nod", "head")
    assert r.aligner_.weights == [0.25, 0.25, 0.25, 0.25]
    unweighted, raw, e0, e1 = r.aligner_.parts
    assert unweighted.weights is None and unweighted.sigma == plain.sigma_  # the width of the plain frames
    assert torch.equal(raw.weights, r.dim_weights_) and torch.equal(r.dim_weights_, weighted.dim_weights_)
    assert raw.sigma == weighted.sigma_ and r.aligner.weights is None  # the width of the weighted frames
    assert weighted.sigma_ != plain.sigma_
    scale = r.dim_weights_.sqrt().float()
    streams, windows = negative_windows(r)
    for part, seed in ((e0, 0), (e1, 1)):
        assert torch.equal(part.input_scale, scale)
        ref = train_encoder(r.example_frames_ * scale, r.example_lengths_, [x * scale for x in streams],
                            windows=windows, steps=3, seed=seed, progress=False)
        assert all(torch.equal(x, y) for x, y in zip(part.encoder.state_dict().values(), ref.state_dict().values()))
        x = torch.randn(20, 3, dtype=torch.float64)
        torch.testing.assert_close(part.encode(x), ref.eval()(x * scale.double()).double())
    with pytest.raises(ValueError, match=r"input_scale must have shape \(3,\)"):
        EncodedAligner(e0.encoder, input_scale=torch.ones(2))
    alone = learned_retriever(steps=3, dim_weights="consistency", encoder_options={"keep_unweighted": False})
    assert repr(alone.aligner).endswith("keep_unweighted=False)")
    alone.fit(corpus, examples, "nod", "head")
    assert alone.aligner_.weights == [0.5, 0.25, 0.25] and torch.equal(alone.aligner_.parts[0].weights, r.dim_weights_)
    torch.testing.assert_close(alone.aligner_.parts[1].encoder.state_dict(), e0.encoder.state_dict())


def test_learned_aligner_encoder_architecture(nod_corpus):
    """encoder_options reach FrameEncoder: kernel_size=3 gives every encoder a context of 2 frames
    (docs/learned-retrieval.md, session 14), and the retriever searches with them."""
    corpus, examples = nod_corpus
    r = learned_retriever(steps=3, encoder_options={"kernel_size": 3, "hidden": 8}).fit(corpus, examples, "nod", "head")
    encoders = [p.encoder for p in r.aligner_.parts[2:]]
    assert len(encoders) == 2 and all(e.config["kernel_size"] == 3 and e.config["hidden"] == 8 for e in encoders)
    assert all(e.context == 2 for e in encoders)
    assert r.retrieve(threshold=-1.0)


def test_learned_aligner_one_encoder_alone(nod_corpus):
    corpus, examples = nod_corpus
    r = learned_retriever(steps=3, n_encoders=1, raw_weight=0.0, cohort=0).fit(corpus, examples, "nod", "head")
    assert isinstance(r.aligner_, EncodedAligner) and r.sigma_ == 0.5
    enc = r.aligner_.encode(r.example_frames_, r.example_lengths_)
    sim = cdist_dtak(enc, enc, 0.5, r.example_lengths_, r.example_lengths_, warp_weight=r.aligner_.warp_weight)
    assert torch.allclose(r.loo_scores_, torch.stack([sim[0, 1], sim[1, 0]]).double(), atol=1e-6)


def test_aligner_ensemble_checks():
    from torchgesture.dtak import MultiScaleDTAK

    with pytest.raises(ValueError, match="at least one"):
        AlignerEnsemble([])
    with pytest.raises(ValueError, match="non-negative"):
        AlignerEnsemble([MultiScaleDTAK(1.0)], [-1.0])
    with pytest.raises(ValueError, match="share one warp weight"):
        AlignerEnsemble([MultiScaleDTAK(1.0, warp_weight=0.0), MultiScaleDTAK(1.0, warp_weight=1.0)])


@pytest.mark.parametrize("kwargs, match", [({"steps": 0}, "steps must be a positive integer"),
                                           ({"steps": 2.5}, "steps must be a positive integer"),
                                           ({"n_encoders": 0}, "n_encoders must be a positive integer"),
                                           ({"raw_weight": 1.0}, r"raw_weight must be in \[0, 1\)"),
                                           ({"encoder_sigma": -1.0}, "encoder_sigma must be a positive number"),
                                           ({"warp_weight": 2.0}, "warp_weight"),
                                           ({"train_warp_weight": 1.5}, "warp_weight"),
                                           ({"search_sigma": "widest"}, "search_sigma must be None"),
                                           ({"search_sigma": 0.0}, "search_sigma must be None"),
                                           ({"early_stopping": 1}, "early_stopping must be True or False"),
                                           ({"hold_out": 0}, "pass early_stopping=True instead")])
def test_learned_aligner_bad_config(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LearnedAligner(**kwargs)
