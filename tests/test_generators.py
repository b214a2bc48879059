"""The generator protocol, load_generator, the shared training data, and the synthesis metrics."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchgesture.dbn import ConstrainedDBN
from torchgesture.errors import FormatError, TorchGestureError
from torchgesture.evaluate_synthesis import canonical_correlation, canonical_correlations, velocity_statistics
from torchgesture.generators import (
    MotionGenerator,
    frame_constraints,
    load_generator,
    speaking_runs,
    training_sequences,
)
from torchgesture.io import Span
from torchgesture.io.annotations import read_csv, write_csv
from torchgesture.io.npz import write_npz


# ------------------------------------------------------------------------------ protocol, loading
def test_protocol_conformance():
    assert isinstance(ConstrainedDBN(n_states=2, n_constraints=2), MotionGenerator)

    class NoSynthesis:
        region = constraint_labels = fps = None
        n_constraints = 1

        def fit(self, speech, motion, constraint): ...

        def save(self, path): ...

        @classmethod
        def load(cls, path): ...

    assert not isinstance(NoSynthesis(), MotionGenerator)


def test_load_generator_dispatches_and_refuses(tmp_path):
    g = torch.Generator().manual_seed(0)
    speech = [torch.randn(30, 6, generator=g) for _ in range(3)]
    dbn = ConstrainedDBN(n_states=2, n_constraints=2, max_iter=2, region="head", fps=30.0)
    dbn.fit(speech, [s[:, :3] for s in speech], [torch.zeros(30, dtype=torch.long)] * 3)
    dbn.save(tmp_path / "dbn.pt")
    loaded = load_generator(tmp_path / "dbn.pt")
    assert isinstance(loaded, ConstrainedDBN) and loaded.region == "head"
    torch.testing.assert_close(loaded.synthesize(speech[0], 1, smoothing=0), dbn.synthesize(speech[0], 1, smoothing=0))
    with pytest.raises(FormatError, match="no such file"):
        load_generator(tmp_path / "missing.pt")
    (tmp_path / "text.pt").write_text("not a model")
    with pytest.raises(FormatError, match="not a torch file"):
        load_generator(tmp_path / "text.pt")
    torch.save({"format": "someone.Else"}, tmp_path / "other.pt")
    with pytest.raises(FormatError, match="known: torchgesture.ConstrainedDBN, torchgesture.GRUGenerator"):
        load_generator(tmp_path / "other.pt")


# ----------------------------------------------------------------------------- training data
def test_speaking_runs_and_frame_constraints():
    assert speaking_runs(torch.tensor([False, True, True, False, True])) == [(1, 3), (4, 5)]
    assert speaking_runs(torch.zeros(3, dtype=torch.bool)) == []
    assert speaking_runs(torch.ones(2, dtype=torch.bool)) == [(0, 2)]
    with pytest.raises(ValueError, match=r"must be \(T,\)"):
        speaking_runs(torch.ones(2, 2, dtype=torch.bool))
    spans = [Span(0.0, 1.0, "shake", "s", 0.5), Span(0.5, 1.5, "nod", "s", 0.9), Span(1.2, 2.0, "shake", "s", None)]
    g = frame_constraints(spans, ["none", "nod", "shake"], n_frames=25, fps=10.0)
    assert g.tolist() == [2] * 5 + [1] * 10 + [2] * 5 + [0] * 5


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    from torchgesture.datasets.synthetic import make_corpus

    root = tmp_path_factory.mktemp("corpus")
    make_corpus(root, minutes=0.75, seed=3, examples_per_gesture=1)
    write_npz(root / "silent.npz", {"head": torch.zeros(60, 3)}, 30.0)  # no audio: skipped
    return root


def test_training_sequences(corpus):
    truth = [s for s in read_csv(corpus / "truth.csv")]
    extra = Span(1.0, 2.0, "nod", "not_in_corpus", 1.0)
    data = training_sequences(corpus, [corpus / "truth.csv", extra], "head", labels=["nod", "shake"])
    assert data.labels == ["none", "nod", "shake"] and data.region == "head" and data.fps == 30.0
    assert data.skipped == ["silent"] and data.unknown == ["not_in_corpus"]
    assert len(data.sessions) == len(data.speech) == len(data.motion) == len(data.constraint) == len(data.speaking)
    for name, s, m, c, sp in zip(data.sessions, data.speech, data.motion, data.constraint, data.speaking):
        T = m.shape[0]
        assert s.shape == (T, 6) and m.shape == (T, 3) and c.shape == sp.shape == (T,)
        assert c.dtype == torch.long and sp.dtype == torch.bool and 0.2 < float(sp.float().mean()) < 1.0
        head_spans = [x for x in truth if x.session == name and x.label in ("nod", "shake")]
        torch.testing.assert_close(c, frame_constraints(head_spans, data.labels, T, 30.0))
    assert any(bool((c == 1).any()) for c in data.constraint) and any(bool((c == 2).any()) for c in data.constraint)

    speech, motion, constraint = data.runs()
    assert sum(x.shape[0] for x in speech) == sum(int(sp.sum()) for sp in data.speaking)
    first = data.sessions[0]
    s1, m1, c1 = data.runs([first])
    a, b = speaking_runs(data.speaking[0])[0]
    torch.testing.assert_close(m1[0], data.motion[0][a:b])
    torch.testing.assert_close(c1[0], data.constraint[0][a:b])
    assert len(s1) == len(speaking_runs(data.speaking[0]))



def test_training_sequences_every_label_and_resampled(corpus):
    data = training_sequences(corpus, [corpus / "truth.csv"], "hands", fps=15.0)  # every label of truth.csv
    assert data.labels == ["none", "nod", "regress", "shake", "so_what", "to_fro"] and data.fps == 15.0
    from torchgesture.io import Corpus

    sessions = Corpus(corpus)
    for name, m, s, c in zip(data.sessions, data.motion, data.speech, data.constraint):
        assert m.shape[1] == 12 and m.shape[0] == s.shape[0] == c.shape[0]
        assert abs(m.shape[0] - sessions[name].n_frames / 2) <= 1  # 30 fps resampled to 15


def test_train_dbn_uses_the_shared_data_and_labels(corpus, tmp_path, capsys):
    from torchgesture.cli.__main__ import main

    out = tmp_path / "head.pt"
    assert main(["train-dbn", str(corpus), "--detections", str(corpus / "truth.csv"), "--labels", "nod", "shake",
                 "--region", "head", "--out", str(out), "--states", "3", "--max-iter", "2", "--quiet"]) == 0
    model = load_generator(out)
    assert isinstance(model, ConstrainedDBN) and model.constraint_labels == ["none", "nod", "shake"]
    text = capsys.readouterr().out
    assert "constraints ['none', 'nod', 'shake']" in text and "speaking frames" in text


def test_training_sequences_without_speech(tmp_path):
    write_npz(tmp_path / "a.npz", {"head": torch.zeros(30, 3)}, 30.0)
    write_csv(tmp_path / "det.csv", [Span(0.0, 0.5, "nod", "a", 1.0)])
    with pytest.raises(TorchGestureError, match="no speaking frames"):
        training_sequences(tmp_path, [tmp_path / "det.csv"], "head")


# -------------------------------------------------------------------------------------- metrics
def reference_cca(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Textbook CCA: singular values of Cxx^-1/2 Cxy Cyy^-1/2."""
    x, y = x - x.mean(0), y - y.mean(0)
    n = len(x)
    cxx, cyy, cxy = x.T @ x / n, y.T @ y / n, x.T @ y / n

    def inv_sqrt(c):
        w, v = np.linalg.eigh(c)
        return v @ np.diag(w ** -0.5) @ v.T

    return np.linalg.svd(inv_sqrt(cxx) @ cxy @ inv_sqrt(cyy), compute_uv=False)


def test_canonical_correlation_against_references():
    from sklearn.cross_decomposition import CCA

    rng = np.random.default_rng(0)
    z = rng.standard_normal((400, 2))
    x = np.c_[z[:, 0], rng.standard_normal(400), z[:, 1] + rng.standard_normal(400)]
    y = np.c_[0.6 * z[:, 0] + 0.8 * rng.standard_normal(400), z[:, 1], rng.standard_normal(400), rng.standard_normal(400)]
    rho = canonical_correlations(torch.from_numpy(x), torch.from_numpy(y))
    assert rho.shape == (3,) and rho.dtype == torch.float64 and bool((torch.diff(rho) <= 1e-12).all())
    np.testing.assert_allclose(rho.numpy(), reference_cca(x, y), atol=1e-10)
    u, v = CCA(n_components=1, max_iter=2000, tol=1e-12).fit(x, y).transform(x, y)
    assert canonical_correlation(torch.from_numpy(x), torch.from_numpy(y)) == pytest.approx(
        abs(np.corrcoef(u[:, 0], v[:, 0])[0, 1]), abs=1e-6)


def test_canonical_correlation_properties():
    g = torch.Generator().manual_seed(1)
    x, noise = torch.randn(300, 3, generator=g, dtype=torch.float64), torch.randn(300, 2, generator=g, dtype=torch.float64)
    y = x[:, :2] @ torch.tensor([[1.0, 0.3], [-0.5, 2.0]], dtype=torch.float64) + 0.5 * noise
    r = canonical_correlation(x, y)
    assert 0.5 < r < 1.0
    A = torch.tensor([[2.0, 0.0, 1.0], [0.0, -1.0, 0.0], [0.5, 0.0, 3.0]], dtype=torch.float64)
    b = torch.tensor([10.0, -5.0, 2.0], dtype=torch.float64)
    assert canonical_correlation(x @ A + b, 7 * y - 3) == pytest.approx(r, abs=1e-9)  # affine invariance
    assert canonical_correlation(y, x) == pytest.approx(r, abs=1e-12)  # symmetry
    assert canonical_correlation([x[:100], x[100:]], [y[:100], y[100:]]) == pytest.approx(r, abs=1e-12)
    assert canonical_correlation(x, torch.zeros(300, 2)) == 0.0  # no variance
    rank_deficient = torch.cat([x[:, :1], 2 * x[:, :1]], 1)  # two copies of one channel
    assert canonical_correlation(rank_deficient, x[:, :1]) == pytest.approx(1.0, abs=1e-9)
    assert canonical_correlations(rank_deficient, x).tolist()[1] == 0.0
    for bad, msg in ((torch.zeros(299, 2), "frames"), (torch.zeros(300), r"\(T, D\)")):
        with pytest.raises(ValueError, match=msg):
            canonical_correlation(x, bad.double())
    with pytest.raises(ValueError, match="at least 2 frames"):
        canonical_correlation(x[:1], y[:1])
    with pytest.raises(ValueError, match="channels"):
        canonical_correlation([x[:10], x[10:20, :2]], y[:20])


def test_canonical_correlation_gradcheck():
    g = torch.Generator().manual_seed(2)
    x = torch.randn(12, 2, generator=g, dtype=torch.float64, requires_grad=True)
    y = torch.randn(12, 2, generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda a: canonical_correlations(a, y)[0], (x,))


def test_velocity_statistics():
    x = torch.tensor([[0.0, 10.0], [1.0, 10.0], [3.0, 13.0], [6.0, 13.0]])
    v = velocity_statistics(x, fps=10.0)
    np.testing.assert_allclose(v.mean.numpy(), [20.0, 10.0])
    np.testing.assert_allclose(v.std.numpy(), [np.std([10, 20, 30]), np.std([0, 30, 0])])
    assert v.n == 3 and v.mean.dtype == torch.float64
    both = velocity_statistics([x, x + 500.0], fps=10.0)  # no difference across the boundary
    assert both.n == 6 and torch.allclose(both.mean, v.mean)
    wrapped = torch.tensor([[179.0], [-179.0]])
    assert velocity_statistics(wrapped, fps=1.0).mean.item() == pytest.approx(2.0)
    assert velocity_statistics(wrapped, fps=1.0, wrap=False).mean.item() == pytest.approx(358.0)
    with pytest.raises(ValueError, match="fps"):
        velocity_statistics(x, fps=0)
    with pytest.raises(ValueError, match="2 frames"):
        velocity_statistics([x[:1]], fps=10.0)
