"""The GRU reference generator: data module, loss, training with Lightning, synthesis, persistence, CLI."""
from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from torchgesture.cli.__main__ import main
from torchgesture.errors import FormatError
from torchgesture.generators import MotionGenerator, load_generator
from torchgesture.models import GestureDataModule, GRUGenerator, GRUGestureModel, masked_losses

FPS = 30.0


def toy(n: int, seed: int, T: int = 150):
    """Smooth speech; the motion is a causal low-pass response to it, plus a step of +4 (channel 1)
    and an oscillation (channel 0) while the constraint is 1 (the middle third of odd sequences)."""
    g = torch.Generator().manual_seed(seed)
    speech, motion, constraint = [], [], []
    for i in range(n):
        s = torch.cumsum(torch.randn(T, 6, generator=g), 0) * 0.2
        s = s - s.mean(0)
        c = torch.zeros(T, dtype=torch.long)
        if i % 2:
            c[T // 3: 2 * T // 3] = 1
        y = torch.zeros(T, 3)
        for t in range(1, T):
            y[t] = 0.8 * y[t - 1] + 0.6 * s[t, :3]
        on = c == 1
        y[on, 1] += 4.0
        y[on, 0] += 2.0 * torch.sin(torch.arange(int(on.sum())) / FPS * 2 * torch.pi * 2.0)
        speech.append(s)
        motion.append(y * 3.0 + torch.tensor([1.0, -2.0, 0.5]) + 0.1 * torch.randn(T, 3, generator=g))
        constraint.append(c)
    return speech, motion, constraint


def small(**kw) -> GRUGenerator:
    options = dict(n_constraints=2, hidden_size=16, chunk_frames=60, batch_size=8, max_epochs=15, patience=8,
                   lr=1e-2, seed=0, constraint_labels=["none", "nod"], fps=FPS, region="head")
    return GRUGenerator(**(options | kw))


@pytest.fixture(scope="module")
def trained():
    return small().fit(*toy(16, seed=1))


# ------------------------------------------------------------------------------ building blocks
def test_masked_losses_ignore_padding_and_gradcheck():
    g = torch.Generator().manual_seed(0)
    pred = torch.randn(2, 6, 3, generator=g, dtype=torch.float64, requires_grad=True)
    target = torch.randn(2, 6, 3, generator=g, dtype=torch.float64)
    mask = torch.tensor([[True] * 6, [True] * 4 + [False] * 2])
    scale = torch.tensor([1.0, 2.0, 0.5], dtype=torch.float64)
    a, v = masked_losses(pred, target, mask, scale)
    changed = target.clone()
    changed[1, 4:] += 100.0  # padding
    torch.testing.assert_close(masked_losses(pred, changed, mask, scale), (a, v))
    ref_a = torch.cat([(pred[0] - target[0]) ** 2, (pred[1, :4] - target[1, :4]) ** 2]).mean()
    dv = lambda p, t: (torch.diff(p, dim=0) - torch.diff(t, dim=0)) / scale
    ref_v = torch.cat([dv(pred[0], target[0]) ** 2, dv(pred[1, :4], target[1, :4]) ** 2]).mean()
    torch.testing.assert_close(a, ref_a)
    torch.testing.assert_close(v, ref_v)
    assert torch.autograd.gradcheck(lambda p: sum(masked_losses(p, target, mask, scale)), (pred,))


def test_module_is_causal_and_batch_consistent():
    torch.manual_seed(0)
    m = GRUGestureModel(n_constraints=2, motion_dim=3, hidden_size=8).eval()
    x, c = torch.randn(2, 20, 6), torch.randint(0, 2, (2, 20))
    y = m(x, c)
    assert y.shape == (2, 20, 3)
    x2 = x.clone()
    x2[:, 10:] = torch.randn(2, 10, 6)
    torch.testing.assert_close(m(x2, c)[:, :10], y[:, :10])  # the future does not change the past
    torch.testing.assert_close(m(x[1:], c[1:]), y[1:])


def test_data_module_chunks_masks_and_split():
    seqs = [torch.arange(n, dtype=torch.float32)[:, None].expand(n, 6) for n in (10, 50, 130, 70, 25)]
    motion = [s[:, :3] for s in seqs]
    cons = [torch.zeros(s.shape[0], dtype=torch.long) for s in seqs]
    dm = GestureDataModule(seqs, motion, cons, chunk_frames=40, batch_size=4, val_fraction=0.2, seed=3)
    dm.setup("fit")
    assert len(dm.val_set.speech) == 1 and len(dm.train_set.speech) == 4
    lengths = sorted(s.shape[0] for s in dm.train_set.speech)
    assert len(dm.train_set) == sum(-(-n // 40) for n in lengths)  # ceil(T / chunk) chunks each
    starts = []
    for _ in range(2):  # two epochs: random offsets differ
        epoch = []
        for batch in dm.train_dataloader():
            B, T = batch["mask"].shape
            assert T <= 40 and batch["speech"].shape == (B, T, 6) and batch["constraint"].shape == (B, T)
            n = batch["mask"].sum(1)
            for b in range(B):
                valid = batch["speech"][b, : n[b], 0]
                assert bool(batch["mask"][b, : n[b]].all()) and not bool(batch["mask"][b, n[b]:].any())
                assert bool((torch.diff(valid) == 1).all())  # a contiguous slice of one sequence
                epoch.append((int(n[b]), float(valid[0])))
        starts.append(sorted(epoch))
    assert starts[0] != starts[1]
    val = [b for b in dm.val_dataloader()]
    assert sum(int(b["mask"].sum()) for b in val) == dm.val_set.speech[0].shape[0]  # tiles cover it once
    with pytest.raises(ValueError, match="chunk_frames"):
        GestureDataModule(seqs, motion, cons, chunk_frames=1)


# ------------------------------------------------------------------------------------ training
def test_protocol_conformance(trained):
    assert isinstance(trained, MotionGenerator) and isinstance(GRUGenerator(), MotionGenerator)
    assert trained.region == "head" and trained.fps == FPS and trained.n_constraints == 2


def test_beats_the_constant_mean_on_held_out_data(trained):
    speech, motion, constraint = toy(6, seed=99)
    pred = torch.cat(trained.synthesize(speech, constraint, smoothing=0))
    y = torch.cat(motion)
    train_mean = torch.cat(toy(16, seed=1)[1]).mean(0)
    mse, baseline = float(((pred - y) ** 2).mean()), float(((train_mean - y) ** 2).mean())
    assert mse < 0.2 * baseline, (mse, baseline)
    assert 1 <= len(trained.history_) <= 15 and all(np.isfinite(trained.history_))


def test_constraint_changes_the_output(trained):
    speech = toy(1, seed=5)[0][0]
    none, nod = trained.synthesize(speech, 0, smoothing=0), trained.synthesize(speech, "nod", smoothing=0)
    # the model learnt the +4 (x3 = +12 degrees) step of channel 1 under constraint 1
    assert float((nod - none)[:, 1].mean()) > 6.0


def test_speaking_runs_restart_and_silence_is_the_mean_posture(trained):
    speech, _, constraint = toy(2, seed=7)
    speaking = torch.zeros(150, dtype=torch.bool)
    speaking[20:70] = speaking[90:140] = True
    out = trained.synthesize(speech[0], constraint[0], speaking=speaking, smoothing=0)
    posture = trained.motion_norm_.mean_
    torch.testing.assert_close(out[:20], posture.expand(20, 3))
    torch.testing.assert_close(out[140:], posture.expand(10, 3))
    torch.testing.assert_close(out[90:140], trained.synthesize(speech[0][90:140], constraint[0][90:140], smoothing=0))
    both = trained.synthesize(speech, constraint, smoothing=0)
    torch.testing.assert_close(both[1], trained.synthesize(speech[1], constraint[1], smoothing=0))
    smooth = trained.synthesize(speech[0], constraint[0])  # 0.1 s slerp at the model's fps
    jitter = lambda x: float(torch.diff(x, dim=0).abs().mean())
    assert smooth.shape == (150, 3) and jitter(smooth) < jitter(both[0])


def test_save_load_round_trip(trained, tmp_path):
    path = tmp_path / "gru.pt"
    trained.save(path)
    for loaded in (GRUGenerator.load(path), load_generator(path)):
        assert isinstance(loaded, GRUGenerator)
        assert loaded.constraint_labels == ["none", "nod"] and loaded.region == "head" and loaded.fps == FPS
        assert loaded.history_ == trained.history_ and loaded.n_epochs_ == trained.n_epochs_
        speech, _, constraint = toy(2, seed=3)
        for a, b in zip(loaded.synthesize(speech, constraint), trained.synthesize(speech, constraint)):
            assert torch.equal(a, b)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gru.pt"]  # no temp file left


def test_seeds_are_reproducible_and_global_state_is_kept():
    data = toy(4, seed=2, T=60)
    torch.manual_seed(123)
    state, py, npy = torch.random.get_rng_state(), random.getstate(), np.random.get_state()
    threads, det = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    a = small(max_epochs=2, seed=4).fit(*data)
    assert torch.equal(torch.random.get_rng_state(), state) and random.getstate() == py
    assert np.array_equal(np.random.get_state()[1], npy[1])
    assert torch.get_num_threads() == threads and torch.are_deterministic_algorithms_enabled() == det
    b = small(max_epochs=2, seed=4).fit(*data)
    c = small(max_epochs=2, seed=5).fit(*data)
    sa, sb, sc = (m.module_.state_dict() for m in (a, b, c))
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


def test_explicit_validation_and_no_validation():
    s, m, c = toy(4, seed=2, T=60)
    with_val = small(max_epochs=2).fit(s[:3], m[:3], c[:3], validation=(s[3:], m[3:], c[3:]))
    assert len(with_val.history_) == 2
    without = small(max_epochs=2, val_fraction=0.0).fit(s, m, c)
    assert without.history_ == [] and without.fitted


def test_errors(trained, tmp_path):
    speech = torch.zeros(10, 6)
    with pytest.raises(RuntimeError, match="not fitted"):
        GRUGenerator().synthesize(speech, 0)
    with pytest.raises(ValueError, match="unknown constraint 'shake'"):
        trained.synthesize(speech, "shake")
    with pytest.raises(ValueError, match="out of range"):
        trained.synthesize(speech, torch.full((10,), 2))
    with pytest.raises(ValueError, match=r"must be \(T, 6\)"):
        trained.synthesize(torch.zeros(10, 5), 0)
    with pytest.raises(ValueError, match="speaking mask 0"):
        trained.synthesize(speech, 0, speaking=torch.ones(9, dtype=torch.bool))
    trained.save(tmp_path / "gru.pt")
    no_fps = GRUGenerator.load(tmp_path / "gru.pt")
    no_fps.fps = None
    with pytest.raises(ValueError, match="fps"):
        no_fps.synthesize(speech, 0, smoothing=0.1)
    with pytest.raises(ValueError, match="NaN"):
        small().fit([torch.full((10, 6), float("nan"))], [torch.zeros(10, 3)], 0)
    with pytest.raises(ValueError, match=r"motion sequence 0 must be \(10, D\)"):
        small().fit([speech], [torch.zeros(9, 3)], 0)
    with pytest.raises(ValueError, match="constraint labels"):
        GRUGenerator(n_constraints=3, constraint_labels=["none"])
    with pytest.raises(ValueError, match="max_epochs"):
        GRUGenerator(max_epochs=0)
    with pytest.raises(FormatError, match="no such file"):
        GRUGenerator.load(tmp_path / "missing.pt")
    torch.save({"format": "torchgesture.ConstrainedDBN"}, tmp_path / "dbn.pt")
    with pytest.raises(FormatError, match="not a torchgesture.GRUGenerator"):
        GRUGenerator.load(tmp_path / "dbn.pt")


# ------------------------------------------------------------------------------------------ CLI
def test_train_generator_and_synthesize_cli(tmp_path, capsys):
    from torchgesture.datasets.synthetic import make_corpus
    from torchgesture.io import read_motion

    root = tmp_path / "corpus"
    make_corpus(root, minutes=0.5, seed=0, examples_per_gesture=1)
    out = tmp_path / "gru.pt"
    assert main(["train-generator", str(root), "--detections", str(root / "truth.csv"), "--region", "hands",
                 "--labels", "so_what", "to_fro", "regress", "--model", "gru", "--out", str(out),
                 "--hidden", "8", "--epochs", "2", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "hands GRU generator" in text and "['none', 'regress', 'so_what', 'to_fro']" in text and "2 epochs" in text
    model = load_generator(out)
    assert isinstance(model, GRUGenerator) and model.region == "hands" and model.fps == 30.0
    wav = sorted(root.glob("*.wav"))[0]
    npz = tmp_path / "so_what.npz"
    assert main(["synthesize", "--model", str(out), "--audio", str(wav), "--constraint", "so_what",
                 "--out", str(npz), "--region", "hands"]) == 0
    motion = read_motion(npz).region("hands")
    assert motion.shape[1] == 12 and torch.isfinite(motion).all()
    assert main(["synthesize", "--model", str(out), "--audio", str(wav), "--method", "viterbi",
                 "--out", str(tmp_path / "v.npz")]) == 2
    assert "--method applies to DBN models only" in capsys.readouterr().err
