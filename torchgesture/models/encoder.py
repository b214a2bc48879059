"""A frame encoder learned from the few examples through soft DTAK (beyond the paper).

The paper scores candidate segments by DTAK on z-normalised joint angles. Here a small temporal
convolution maps each frame (with a few frames of context) to a unit vector of dimension ``dim``
and is trained so that, under :func:`~torchgesture.soft_dtak.soft_cdist_dtak`, the examples of
the gesture score high against each other and random segments of the searched streams score low
(InfoNCE). At inference the ordinary hard, fast DTAK runs on the encoded frames:
:class:`EncodedAligner` takes the place of :class:`~torchgesture.dtak.MultiScaleDTAK` in
:class:`~torchgesture.retrieval.GestureRetriever` (:func:`attach_encoder`).

- :class:`FrameEncoder` — ``(N, T, D)`` frames → ``(N, T, dim)`` unit vectors; borders and
  padding are replicated, so a sequence encodes the same alone or in a padded batch, and
  :meth:`FrameEncoder.encode_windows` gives windows of a stream exactly as slices of the encoded
  stream.
- :class:`ContrastiveBatches` — the seeded training batches (cropped examples, random stream
  windows, optional hard negatives).
- :class:`EncoderTraining` — the :class:`lightning.LightningModule`; :func:`train_encoder` runs it
  on CPU with a progress bar.
- :class:`EncodedAligner` and :func:`attach_encoder` — inference in the retriever.

The design and the measurements are in ``docs/learned-retrieval.md``.
"""
from __future__ import annotations

import contextlib
import copy
import logging
import math
import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ..dtak import _check_warp, adaptive_sigma, cdist_dtak, multiscale_dtak
from ..errors import FormatError
from ..io.checkpoint import load_checkpoint, save_checkpoint
from ..retrieval import SIGMA_RULES, _median, examples_threshold, loo_scores, pairwise_dtak
from ..soft_dtak import soft_cdist_dtak
from .._runtime import torch_threads

__all__ = [
    "AlignerEnsemble",
    "DEFAULT_SIGMA",
    "DEFAULT_STEPS",
    "ContrastiveBatches",
    "EncodedAligner",
    "EncoderTraining",
    "FrameEncoder",
    "HeldOutCheck",
    "LEARNED_FEATURES",
    "LearnedAligner",
    "attach_encoder",
    "learned_retriever",
    "negative_windows",
    "train_encoder",
]

#: Default kernel width on the unit-sphere embeddings (distances lie in [0, 2]).
DEFAULT_SIGMA = 0.5
#: Default training steps of :class:`LearnedAligner`: the encoder memorises the few examples
#: within tens of steps (``docs/learned-retrieval.md``).
DEFAULT_STEPS = 60


def _lengths_or_full(lengths, n: int, t: int, device) -> torch.Tensor:
    if lengths is None:
        return torch.full((n,), t, dtype=torch.long, device=device)
    lengths = torch.as_tensor(lengths, device=device).long()
    if lengths.shape != (n,) or (n and (int(lengths.min()) < 1 or int(lengths.max()) > t)):
        raise ValueError(f"lengths must be ({n},) integers in [1, {t}], got {lengths.tolist()}")
    return lengths


class FrameEncoder(nn.Module):
    """Frames → unit-norm embeddings by a small 1-D temporal convolution.

    ``layers`` valid convolutions of width ``kernel_size`` (GELU between them) and a 1×1 output
    convolution, plus a linear skip from the centre frame; the result is L2-normalised, so a
    Gaussian kernel width (``sigma`` ≈ 0.5) keeps its meaning whatever the training does.
    ``kernel_size=1`` is a per-frame MLP. Each frame sees ``context = layers * (kernel_size - 1) // 2``
    frames on each side; borders and padding repeat the first / last valid frame.

    Args:
        in_dim: frame dimension ``D`` (3 for the head, 12 for the hands).
        dim: embedding dimension.
        hidden: channels of the hidden convolutions.
        kernel_size: odd temporal width.
        layers: number of hidden convolutions (>= 1).

    >>> enc = FrameEncoder(3, dim=8)
    >>> z = enc(torch.randn(2, 10, 3), torch.tensor([10, 4]))
    >>> z.shape, bool(torch.allclose(z[0].norm(dim=-1), torch.ones(10)))
    (torch.Size([2, 10, 8]), True)
    """

    def __init__(self, in_dim: int, dim: int = 12, hidden: int = 64, kernel_size: int = 5, layers: int = 2):
        super().__init__()
        for name, v in (("in_dim", in_dim), ("dim", dim), ("hidden", hidden), ("layers", layers)):
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if not isinstance(kernel_size, int) or kernel_size < 1 or kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be a positive odd integer, got {kernel_size!r}")
        self.config = {"in_dim": in_dim, "dim": dim, "hidden": hidden, "kernel_size": kernel_size, "layers": layers}
        self.context = layers * (kernel_size - 1) // 2
        convs = []
        for i in range(layers):
            convs += [nn.Conv1d(in_dim if i == 0 else hidden, hidden, kernel_size), nn.GELU()]
        self.body = nn.Sequential(*convs, nn.Conv1d(hidden, dim, 1))
        self.skip = nn.Linear(in_dim, dim)

    @property
    def in_dim(self) -> int:
        return self.config["in_dim"]

    @property
    def dim(self) -> int:
        return self.config["dim"]

    def _encode(self, x: torch.Tensor) -> torch.Tensor:
        """x ``(N, T + 2 context, D)`` (context included) → ``(N, T, dim)``."""
        c = self.context
        x = x.to(self.skip.weight.dtype)
        h = self.body(x.transpose(1, 2)).transpose(1, 2)
        return F.normalize(h + self.skip(x[:, c:x.shape[1] - c]), dim=-1)

    def _check(self, x: torch.Tensor, what: str) -> None:
        if not isinstance(x, torch.Tensor) or not x.is_floating_point():
            raise ValueError(f"{what} must be a floating-point tensor, got {type(x).__name__}")
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"{what} must have {self.in_dim} features in its last dimension, got {tuple(x.shape)}")

    def forward(self, x: torch.Tensor, lengths: torch.Tensor | None = None) -> torch.Tensor:
        """Encode ``(N, T, D)`` padded sequences (or one ``(T, D)``) → ``(N, T, dim)`` (or ``(T, dim)``).

        Frames past ``lengths`` come out as zeros; every sequence is encoded as if alone.
        """
        self._check(x, "x")
        if x.ndim == 2:
            return self.forward(x[None])[0]
        if x.ndim != 3 or x.shape[1] < 1:
            raise ValueError(f"x must have shape (N, T, D) or (T, D), got {tuple(x.shape)}")
        n, t, _ = x.shape
        lengths = _lengths_or_full(lengths, n, t, x.device)
        idx = torch.arange(-self.context, t + self.context, device=x.device)
        idx = torch.minimum(idx.clamp_min(0)[None, :], lengths[:, None] - 1)  # replicate borders and padding
        z = self._encode(x.gather(1, idx[..., None].expand(-1, -1, x.shape[2])))
        keep = torch.arange(t, device=x.device)[None, :, None] < lengths[:, None, None]
        return torch.where(keep, z, 0.0)

    def encode_windows(self, stream: torch.Tensor, starts: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """Windows ``stream[starts[k] : starts[k] + lengths[k]]`` encoded with the stream's own
        context: equal to slices of ``self(stream)`` → padded ``(K, max(lengths), dim)``.

        >>> enc = FrameEncoder(2, dim=4); s = torch.randn(30, 2)
        >>> w = enc.encode_windows(s, torch.tensor([0, 12]), torch.tensor([5, 9]))
        >>> bool(torch.allclose(w[1, :9], enc(s)[12:21], atol=1e-6))
        True
        """
        self._check(stream, "stream")
        if stream.ndim != 2:
            raise ValueError(f"stream must have shape (T, D), got {tuple(stream.shape)}")
        starts, lengths = torch.as_tensor(starts).long(), torch.as_tensor(lengths).long()
        if starts.shape != lengths.shape or starts.ndim != 1 or len(starts) == 0:
            raise ValueError("starts and lengths must be non-empty (K,) tensors of the same shape")
        if int(lengths.min()) < 1 or int(starts.min()) < 0 or int((starts + lengths).max()) > stream.shape[0]:
            raise ValueError(f"windows must lie inside the stream of {stream.shape[0]} frames")
        c, lmax = self.context, int(lengths.max())
        idx = starts[:, None] + torch.arange(-c, lmax + c)[None, :]
        idx = idx.clamp(0, stream.shape[0] - 1).to(stream.device)
        z = self._encode(stream[idx])
        keep = torch.arange(lmax, device=stream.device)[None, :, None] < lengths.to(stream.device)[:, None, None]
        return torch.where(keep, z, 0.0)

    def save(self, path: str | os.PathLike) -> Path:
        """Write the configuration and weights (temp file + ``os.replace``)."""
        return save_checkpoint(path, {"format": "torchgesture.FrameEncoder", "config": self.config,
                                      "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()}})

    @classmethod
    def load(cls, path: str | os.PathLike, map_location="cpu") -> FrameEncoder:
        """Read a :meth:`save` file.

        Raises:
            FormatError: not a FrameEncoder file, or weights that do not fit the configuration.
        """
        blob = load_checkpoint(path, "torchgesture.FrameEncoder")
        enc = cls(**blob["config"]).to(map_location)
        try:
            enc.load_state_dict(blob["state_dict"])
        except RuntimeError as err:
            raise FormatError(path, f"weights do not match the configuration: {err}") from None
        return enc

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in self.config.items())


# --------------------------------------------------------------------------------------------
# training data


class ContrastiveBatches(torch.utils.data.Dataset):
    """``steps`` seeded training batches; batch ``i`` depends only on ``(seed, i)``.

    A batch holds every example, each cropped by up to ``crop`` of its length at each end (the
    candidates of a search are imperfectly segmented too), its excursions about its mean scaled
    by a factor in ``[1 / (1 + scale), 1 + scale]`` (log-uniform; acting styles differ in
    amplitude) and ``noise`` (standard deviation) added, and ``n_negatives`` windows drawn
    uniformly from ``windows`` of ``streams`` (default: any window with a length between 0.9 ×
    the shortest and 1.3 × the longest example, the segmenter's range), plus up to ``n_hard`` of
    the ``hard_negatives`` (e.g. the examples of a contrasted gesture).

    Args:
        examples: ``(E, L, D)`` padded example frames; example_lengths: ``(E,)``.
        streams: the sequences negatives are cut from, each ``(T_k, D)``.
        windows: per stream, an ``(K_k, 2)`` long tensor of allowed ``[start, length]``; None = any.
        hard_negatives: extra negative sequences ``(L_h, D)``.

    Items are dicts: ``pos (E, Lp, D)``, ``pos_len (E,)``, ``neg_stream (N,)``, ``neg_start (N,)``,
    ``neg_len (N,)``, ``hard (H, Lh, D)``, ``hard_len (H,)``.
    """

    def __init__(self, examples: torch.Tensor, example_lengths: torch.Tensor, streams: Sequence[torch.Tensor],
                 steps: int, n_negatives: int = 32, windows: Sequence[torch.Tensor] | None = None,
                 hard_negatives: Sequence[torch.Tensor] = (), n_hard: int = 16, crop: float = 0.1,
                 scale: float = 0.0, noise: float = 0.0, seed: int = 0):
        if examples.ndim != 3 or examples.shape[0] < 2:
            raise ValueError(f"examples must be (E, L, D) with at least two examples, got {tuple(examples.shape)}")
        self.examples = examples.detach().float()
        self.lengths = _lengths_or_full(example_lengths, examples.shape[0], examples.shape[1], "cpu")
        self.streams = [s.detach().float() for s in streams]
        d = examples.shape[2]
        if not self.streams or any(s.ndim != 2 or s.shape[1] != d for s in self.streams):
            raise ValueError(f"streams must be a non-empty list of (T, {d}) tensors")
        if steps < 1 or n_negatives < 1 or not 0 <= crop < 0.5 or scale < 0 or noise < 0:
            raise ValueError(f"need steps >= 1, n_negatives >= 1, 0 <= crop < 0.5, scale >= 0 and noise >= 0, got "
                             f"{steps}, {n_negatives}, {crop}, {scale}, {noise}")
        self.steps, self.n_negatives, self.n_hard, self.crop, self.seed = steps, n_negatives, n_hard, crop, seed
        self.scale, self.noise = scale, noise
        # drawable windows as (stream, start, length, number of start offsets): one offset for a
        # given window, every start that fits for "any window of this length"
        items = []
        if windows is None:
            lo = max(1, math.floor(0.9 * int(self.lengths.min())))
            hi = math.ceil(1.3 * int(self.lengths.max()))
            for k, s in enumerate(self.streams):
                items += [(k, 0, n, s.shape[0] - n + 1) for n in range(lo, min(hi, s.shape[0]) + 1)]
        else:
            if len(windows) != len(self.streams):
                raise ValueError(f"windows must list one tensor per stream ({len(self.streams)}), got {len(windows)}")
            for k, (w, s) in enumerate(zip(windows, self.streams)):
                w = torch.as_tensor(w).long()
                if w.ndim != 2 or w.shape[1] != 2 or (len(w) and (int(w[:, 1].min()) < 1 or int(w[:, 0].min()) < 0
                                                                  or int(w.sum(1).max()) > s.shape[0])):
                    raise ValueError(f"windows[{k}] must be (K, 2) [start, length] inside its stream")
                items += [(k, a, n, 1) for a, n in w.tolist()]
        if not items:
            raise ValueError("no negative window fits in the streams")
        self._items = np.array(items, dtype=np.int64)
        self._cum = np.cumsum(self._items[:, 3])
        self.hard = [h.detach().float() for h in hard_negatives]
        if any(h.ndim != 2 or h.shape[1] != d or h.shape[0] < 1 for h in self.hard):
            raise ValueError(f"hard_negatives must be (L, {d}) tensors")

    def __len__(self) -> int:
        return self.steps

    def fixed_negatives(self, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``n`` drawable windows without replacement (fewer if fewer exist), the same for the same
        ``seed``: ``(stream, start, length)``, each ``(n,)`` long (the held-out check's negatives)."""
        if n < 1:
            raise ValueError(f"n must be a positive number of windows, got {n}")
        pick = torch.randperm(int(self._cum[-1]), generator=torch.Generator().manual_seed(seed))[:n].numpy()
        return tuple(torch.from_numpy(a) for a in self._windows_at(pick))

    def _windows_at(self, draw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Indices into the drawable windows (``[0, _cum[-1])``) → their ``(stream, start, length)``."""
        j = np.searchsorted(self._cum, draw, side="right")
        stream, start, length, count = self._items[j].T
        return stream, start + draw - (self._cum[j] - count), length

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < self.steps:
            raise IndexError(i)
        rng = np.random.default_rng([self.seed, i])
        # cropped positives
        n = self.lengths.numpy()
        cut = np.floor(self.crop * n * rng.random((2, len(n)))).astype(np.int64)
        cut = np.minimum(cut, np.maximum(n - 2, 0) // 2)  # keep at least two frames
        a, b = cut[0], n - cut[1]
        pl = torch.from_numpy(b - a)
        idx = torch.from_numpy(a)[:, None] + torch.arange(int(pl.max()))[None, :]
        idx = torch.minimum(idx, torch.from_numpy(b - 1)[:, None])
        pos = self.examples.gather(1, idx[..., None].expand(-1, -1, self.examples.shape[2]))
        if self.scale:
            # style intensity: each example's excursions about its own mean scaled by up to 1 + scale
            f = torch.from_numpy(np.exp(np.log1p(self.scale) * rng.uniform(-1, 1, (len(n), 1, 1)))).float()
            keep = torch.arange(pos.shape[1])[None, :, None] < pl[:, None, None]
            mean = (pos * keep).sum(1, keepdim=True) / pl[:, None, None]
            pos = mean + f * (pos - mean)
        if self.noise:
            pos = pos + self.noise * torch.from_numpy(rng.standard_normal(pos.shape)).float()
        # negatives: uniform over every drawable window
        stream, start, length = self._windows_at(rng.integers(0, self._cum[-1], self.n_negatives))
        item = {"pos": pos, "pos_len": pl, "neg_stream": torch.from_numpy(stream),
                "neg_start": torch.from_numpy(start), "neg_len": torch.from_numpy(length)}
        if self.hard:
            pick = rng.permutation(len(self.hard))[: self.n_hard]
            hard = [self.hard[p] for p in pick]
            hl = torch.tensor([len(h) for h in hard])
            item["hard"] = nn.utils.rnn.pad_sequence(hard, batch_first=True)
            item["hard_len"] = hl
        return item


# --------------------------------------------------------------------------------------------
# the Lightning module


def _loo_mean(sim: torch.Tensor) -> torch.Tensor:
    """(E, E) similarities → (E,) mean over the others (leave-one-out)."""
    e = sim.shape[0]
    return (sim.sum(1) - sim.diagonal()) / (e - 1)


try:
    import lightning as L

    _Base = L.LightningModule
except ImportError:  # pragma: no cover - lightning is a dependency; keep the encoder importable
    L, _Base = None, nn.Module


class EncoderTraining(_Base):
    """InfoNCE through soft DTAK: for every example, its leave-one-out score (mean soft DTAK
    against the other examples) must beat the scores (mean soft DTAK against the examples) of the
    batch's negatives, at temperature ``temperature``.

    Args:
        encoder: the :class:`FrameEncoder` being trained.
        streams: the streams the batches' negative windows index (see :class:`ContrastiveBatches`).
        sigma, gamma: the soft-DTAK kernel width (on the embeddings) and soft-max temperature.
        warp_weight: the soft DTAK's weight on warping steps (1: Zhou's; 0: as the retriever scores).
        temperature: InfoNCE temperature on the scores (which lie in about [0, 1]).
        lr, weight_decay: AdamW settings.

    ``history`` records ``(loss, mean positive score, mean negative score)`` per step.
    """

    def __init__(self, encoder: FrameEncoder, streams: Sequence[torch.Tensor], sigma: float = DEFAULT_SIGMA,
                 gamma: float = 0.05, temperature: float = 0.05, lr: float = 3e-3, weight_decay: float = 1e-4,
                 warp_weight: float = 1.0):
        super().__init__()
        self.encoder = encoder
        self.streams = [s.detach().float() for s in streams]
        self.sigma, self.gamma, self.temperature = sigma, gamma, temperature
        self.warp_weight = _check_warp(warp_weight)
        self.lr, self.weight_decay = lr, weight_decay
        self.history: list[tuple[float, float, float]] = []

    def scores(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """``(E,)`` positive (leave-one-out) and ``(N,)`` negative scores of a batch."""
        zp = self.encoder(batch["pos"], batch["pos_len"])
        w = self.warp_weight
        pos = _loo_mean(soft_cdist_dtak(zp, zp, self.sigma, self.gamma, batch["pos_len"], batch["pos_len"], w))
        negs, lens = [], []
        for k in batch["neg_stream"].unique().tolist():
            sel = batch["neg_stream"] == k
            stream = self.streams[k].to(self.device)
            z = self.encoder.encode_windows(stream, batch["neg_start"][sel], batch["neg_len"][sel])
            negs += list(z)
            lens.append(batch["neg_len"][sel])
        lens = torch.cat(lens)
        zn = nn.utils.rnn.pad_sequence([z for z in negs], batch_first=True)[:, : int(lens.max())]
        neg = soft_cdist_dtak(zn, zp, self.sigma, self.gamma, lens, batch["pos_len"], w).mean(1)
        if "hard" in batch:
            zh = self.encoder(batch["hard"], batch["hard_len"])
            hard = soft_cdist_dtak(zh, zp, self.sigma, self.gamma, batch["hard_len"], batch["pos_len"], w).mean(1)
            neg = torch.cat([neg, hard])
        return pos, neg

    def loss(self, pos: torch.Tensor, neg: torch.Tensor) -> torch.Tensor:
        logits = torch.cat([pos[:, None], neg[None, :].expand(len(pos), -1)], 1) / self.temperature
        return F.cross_entropy(logits, torch.zeros(len(pos), dtype=torch.long, device=logits.device))

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        pos, neg = self.scores(batch)
        loss = self.loss(pos, neg)
        self.history.append((float(loss.detach()), float(pos.detach().mean()), float(neg.detach().mean())))
        self.log_dict({"loss": loss, "pos": pos.mean(), "neg": neg.mean()}, prog_bar=True, batch_size=len(pos))
        return loss

    def configure_optimizers(self):
        return torch.optim.AdamW(self.encoder.parameters(), lr=self.lr, weight_decay=self.weight_decay)


class HeldOutCheck(L.Callback if L is not None else object):
    """Early stopping on a held-out example: every ``every`` training steps, score how well the
    encoder ranks an example it does not train on, and keep the weights of the best check.

    The score is the held-out example's median hard DTAK (on the embeddings) against the training
    examples, minus the ``quantile`` of the same median over fixed negative windows: high when
    the held-out example scores like a training example and above nearly every negative. The
    training loss reaches ~0 within tens of steps, so it cannot tell when to stop; the held-out
    example is asked instead. Measured in ``docs/learned-retrieval.md`` (session 12): a gain on
    the development corpora, within the training draws' noise on the held-out ones.

    Args:
        held_out: ``(L, D)`` frames of the held-out example.
        examples: ``(E, L, D)`` padded training examples; example_lengths: ``(E,)``.
        negatives: ``(stream, starts, lengths)`` per stream: the fixed negative windows.
        sigma: the kernel width on the embeddings; warp_weight: DTAK's warping-step weight.

    After training: ``checks`` lists ``(step, score)``; ``best_step`` and ``best_state`` are the
    first check with the highest score and its weights.
    """

    def __init__(self, held_out: torch.Tensor, examples: torch.Tensor, example_lengths: torch.Tensor,
                 negatives: Sequence[tuple[torch.Tensor, torch.Tensor, torch.Tensor]], sigma: float = DEFAULT_SIGMA,
                 warp_weight: float = 0.0, every: int = 10, quantile: float = 0.9):
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise ValueError(f"every must be a positive integer number of steps, got {every!r}")
        if not 0 <= quantile <= 1:
            raise ValueError(f"quantile must lie in [0, 1], got {quantile}")
        self.held_out, self.examples, self.example_lengths = held_out, examples, example_lengths
        self.negatives, self.sigma, self.warp_weight = list(negatives), sigma, warp_weight
        self.every, self.quantile = every, quantile
        self.checks: list[tuple[int, float]] = []
        self.best_step: int | None = None
        self.best_state: dict | None = None

    def score(self, encoder: FrameEncoder) -> float:
        """The held-out score of ``encoder`` now (see the class)."""
        with torch.no_grad():
            held = encoder(self.held_out[None]).double()
            train = encoder(self.examples, self.example_lengths).double()
            windows = [(w, n) for stream, starts, lengths in self.negatives
                       for w, n in zip(encoder.encode_windows(stream, starts, lengths), lengths.tolist())]
            neg = nn.utils.rnn.pad_sequence([w[:n] for w, n in windows], batch_first=True).double()
            neg_lengths = torch.tensor([n for _, n in windows])
            pos = _median(cdist_dtak(held, train, self.sigma, torch.tensor([len(self.held_out)]),
                                     self.example_lengths, warp_weight=self.warp_weight), -1)[0]
            negs = _median(cdist_dtak(neg, train, self.sigma, neg_lengths, self.example_lengths,
                                      warp_weight=self.warp_weight), -1)
            return float(pos - torch.quantile(negs, self.quantile))

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
        step = trainer.global_step
        if step % self.every:
            return
        encoder = module.encoder
        training = encoder.training
        encoder.eval()
        value = self.score(encoder)
        encoder.train(training)
        self.checks.append((step, value))
        if self.best_step is None or value > max(v for _, v in self.checks[:-1]):
            self.best_step, self.best_state = step, copy.deepcopy(encoder.state_dict())


@contextlib.contextmanager
def _quiet_lightning():
    """Silence Lightning's banner lines and its advice about data-loader workers (a batch is
    generated in microseconds; the soft DTAK dominates)."""
    loggers = [logging.getLogger(n) for n in ("lightning.pytorch", "lightning.fabric", "lightning")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.WARNING)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*does not have many workers.*")
        # Lightning 2.6 against torch 2.13 (its own internals, nothing to act on here)
        warnings.filterwarnings("ignore", message=".*isinstance.treespec, LeafSpec.*")
        try:
            yield
        finally:
            for lg, lv in zip(loggers, levels):
                lg.setLevel(lv)


def train_encoder(examples: torch.Tensor, example_lengths: torch.Tensor | None, streams: Sequence[torch.Tensor], *,
                  windows: Sequence[torch.Tensor] | None = None, hard_negatives: Sequence[torch.Tensor] = (),
                  dim: int = 12, hidden: int = 64, kernel_size: int = 5, layers: int = 2, steps: int = 300,
                  n_negatives: int = 32, n_hard: int = 16, crop: float = 0.1, scale: float = 0.0,
                  noise: float = 0.0, sigma: float = DEFAULT_SIGMA, warp_weight: float = 1.0,
                  gamma: float = 0.05, temperature: float = 0.05, lr: float = 3e-3, weight_decay: float = 1e-4,
                  seed: int = 0, hold_out: int | None = None, check_every: int = 10, n_check_windows: int = 128,
                  progress: bool = True, accelerator: str = "cpu", num_threads: int | None = 1,
                  return_module: bool = False) -> FrameEncoder | tuple[FrameEncoder, EncoderTraining]:
    """Train a :class:`FrameEncoder` from the examples and random windows of ``streams``.

    Runs a Lightning ``Trainer`` for ``steps`` steps (one :class:`ContrastiveBatches` batch each),
    with ``lightning.seed_everything(seed)``: the same arguments give the same weights.

    With ``hold_out``, that example is left out of training, and the encoder returned has the
    weights of the best of the :class:`HeldOutCheck` scores taken every ``check_every`` steps
    (``steps`` is then the most it trains), against ``n_check_windows`` negative windows fixed
    by ``seed`` (:meth:`ContrastiveBatches.fixed_negatives`). The module's ``checks`` and
    ``best_step`` record them.

    Args:
        examples: ``(E, L, D)`` padded example frames (e.g. ``GestureRetriever.example_frames_``);
            example_lengths: ``(E,)`` or None.
        streams: the sequences negatives are cut from (e.g. the reduced streams of the searched
            sessions).
        windows, hard_negatives, n_negatives, n_hard, crop, scale, noise: see :class:`ContrastiveBatches`.
        dim, hidden, kernel_size, layers: see :class:`FrameEncoder`.
        sigma, warp_weight, gamma, temperature, lr, weight_decay: see :class:`EncoderTraining`.
        hold_out: index of the example kept out of training for early stopping; None: every
            example trains and the last step's weights are returned.
        check_every, n_check_windows: how often the held-out check runs, and on how many
            negative windows.
        progress: Lightning's progress bar (loss, mean positive and negative score).
        accelerator: Lightning's accelerator (``"cpu"``; ``"gpu"`` works too).
        num_threads: torch's intra-op threads during training (restored afterwards); None keeps
            the current setting. The default 1 is deliberate: every op here is small (a wavefront
            step, a convolution over a few thousand frames), and waking more threads for it cost
            10x more than the work on a shared 2-core machine.
        return_module: also return the :class:`EncoderTraining` (its ``history``).

    Returns:
        the trained encoder in eval mode (and the training module).
    """
    if L is None:  # pragma: no cover
        raise ImportError("train_encoder needs lightning (pip install lightning)")
    lengths = _lengths_or_full(example_lengths, examples.shape[0], examples.shape[1], examples.device)
    check = None
    if hold_out is not None:
        if isinstance(hold_out, bool) or not isinstance(hold_out, int) or not 0 <= hold_out < len(lengths):
            raise ValueError(f"hold_out must be the index of one of the {len(lengths)} examples, got {hold_out!r}")
        if len(lengths) < 3:
            raise ValueError(f"hold_out needs at least 3 examples (2 to train on), got {len(lengths)}")
        if isinstance(check_every, bool) or not isinstance(check_every, int) or not 1 <= check_every <= steps:
            raise ValueError(f"check_every must be a number of steps in [1, steps={steps}], got {check_every!r}")
        keep = torch.tensor([i for i in range(len(lengths)) if i != hold_out])
        held = examples[hold_out, : int(lengths[hold_out])]
        examples, lengths = examples[keep], lengths[keep]
    with _quiet_lightning(), torch_threads(num_threads):
        L.seed_everything(seed, verbose=False)
        encoder = FrameEncoder(examples.shape[2], dim=dim, hidden=hidden, kernel_size=kernel_size, layers=layers)
        data = ContrastiveBatches(examples, lengths, streams, steps, n_negatives=n_negatives, windows=windows,
                                  hard_negatives=hard_negatives, n_hard=n_hard, crop=crop, scale=scale, noise=noise,
                                  seed=seed)
        if hold_out is not None:
            stream, start, length = data.fixed_negatives(n_check_windows, seed + 1000)
            negatives = [(data.streams[k], start[stream == k], length[stream == k]) for k in stream.unique().tolist()]
            check = HeldOutCheck(held, examples, lengths, negatives, sigma=sigma, every=check_every)
        module = EncoderTraining(encoder, data.streams, sigma=sigma, gamma=gamma, temperature=temperature, lr=lr,
                                 weight_decay=weight_decay, warp_weight=warp_weight)
        trainer = L.Trainer(max_steps=steps, max_epochs=1, accelerator=accelerator, devices=1, logger=False,
                            enable_checkpointing=False, enable_model_summary=False, enable_progress_bar=progress,
                            num_sanity_val_steps=0, callbacks=[check] if check else None)
        loader = torch.utils.data.DataLoader(data, batch_size=None, shuffle=False)
        trainer.fit(module, loader)
    encoder = module.encoder.cpu().eval()
    if check is not None:
        encoder.load_state_dict(check.best_state)
        module.checks, module.best_step = check.checks, check.best_step
    return (encoder, module) if return_module else encoder


# --------------------------------------------------------------------------------------------
# inference


class EncodedAligner(nn.Module):
    """Hard DTAK on encoded frames: a drop-in for :class:`~torchgesture.dtak.MultiScaleDTAK`.

    ``forward(stream, starts, lengths, examples, example_lengths=None)`` encodes the stream (once,
    whole) and the examples (each alone), then runs :func:`~torchgesture.dtak.multiscale_dtak`
    with ``sigma`` (the encoder's training width by default). Outputs have the stream's dtype.

    >>> enc = FrameEncoder(3, dim=4)
    >>> EncodedAligner(enc)(torch.zeros(10, 3), torch.arange(4), torch.tensor([3, 5]), torch.zeros(2, 4, 3)).shape
    torch.Size([4, 2, 2])
    """

    def __init__(self, encoder: FrameEncoder, sigma: float = DEFAULT_SIGMA, backend: str = "auto",
                 warp_weight: float = 1.0, input_scale: torch.Tensor | None = None):
        super().__init__()
        if not isinstance(encoder, FrameEncoder):
            raise ValueError(f"encoder must be a FrameEncoder, got {type(encoder).__name__}")
        if not (isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma > 0):
            raise ValueError(f"sigma must be a positive number, got {sigma!r}")
        if input_scale is not None and tuple(input_scale.shape) != (encoder.in_dim,):
            raise ValueError(f"input_scale must have shape ({encoder.in_dim},), got {tuple(input_scale.shape)}")
        self.encoder, self.sigma, self.backend = encoder.eval(), float(sigma), backend
        self.warp_weight = _check_warp(warp_weight)
        #: ``(D,)`` factors the frames are multiplied by before encoding (the encoder was trained on
        #: frames so scaled), or None
        self.register_buffer("input_scale", input_scale)
        #: the training history (:attr:`EncoderTraining.history`) when :class:`LearnedAligner` trained it
        self.history: list | None = None

    @torch.no_grad()
    def encode(self, x: torch.Tensor, lengths: torch.Tensor | None = None) -> torch.Tensor:
        """Encoded frames in ``x``'s dtype (``(T, D)`` or padded ``(N, T, D)``)."""
        if self.input_scale is not None:
            x = x * self.input_scale.to(x.dtype)
        return self.encoder(x, lengths).to(x.dtype)

    def forward(self, stream: torch.Tensor, starts: torch.Tensor, lengths: torch.Tensor, examples: torch.Tensor,
                example_lengths: torch.Tensor | None = None) -> torch.Tensor:
        return multiscale_dtak(self.encode(stream), starts, lengths, self.encode(examples, example_lengths),
                               example_lengths, self.sigma, backend=self.backend, warp_weight=self.warp_weight)

    def pairwise(self, x: torch.Tensor, y: torch.Tensor, x_lengths: torch.Tensor | None = None,
                 y_lengths: torch.Tensor | None = None) -> torch.Tensor:
        """:func:`~torchgesture.dtak.cdist_dtak` of encoded padded batches → ``(N, M)``."""
        return cdist_dtak(self.encode(x, x_lengths), self.encode(y, y_lengths), self.sigma, x_lengths, y_lengths,
                          backend=self.backend, warp_weight=self.warp_weight)

    def extra_repr(self) -> str:
        return f"sigma={self.sigma:g}, backend={self.backend!r}, warp_weight={self.warp_weight:g}"


def attach_encoder(retriever, encoder: FrameEncoder, sigma: float | str = DEFAULT_SIGMA, backend: str = "auto"):
    """Make a fitted :class:`~torchgesture.retrieval.GestureRetriever` score with
    :class:`EncodedAligner` (call it right after ``fit``, before any session is scored: scores
    are cached per session).

    Args:
        retriever: the fitted retriever.
        encoder: the trained :class:`FrameEncoder`.
        sigma: the kernel width on the embeddings, or the name of an
            :func:`~torchgesture.dtak.adaptive_sigma` rule (``"median"``, ...) applied to the
            encoded examples (times the retriever's ``sigma_factor``), as the plain retriever
            does on raw angles.
        backend: the DTAK backend.

    Sets ``aligner_``, ``sigma_``, and recomputes ``loo_scores_`` and ``default_threshold_`` in the
    encoded space (``retrieval.loo_scores`` calls ``cdist_dtak`` on raw frames). The reducer,
    segmenter and prefilter are unchanged. Returns the retriever.
    """
    if not hasattr(retriever, "example_frames_"):
        raise RuntimeError("attach_encoder needs a fitted GestureRetriever; call fit(...) first")
    warp = getattr(retriever.aligner_, "warp_weight", 1.0)  # the step weights stay the retriever's
    if isinstance(sigma, str):
        encoded = EncodedAligner(encoder, DEFAULT_SIGMA).encode(retriever.example_frames_, retriever.example_lengths_)
        sigma = adaptive_sigma(encoded, retriever.example_lengths_, rule=sigma, factor=retriever.sigma_factor)
    aligner = EncodedAligner(encoder, sigma, backend, warp)
    retriever.aligner_ = aligner
    retriever.sigma_ = aligner.sigma
    if len(retriever.examples_) > 1:  # loo_scores encodes the examples through aligner.pairwise
        retriever.loo_scores_ = loo_scores(retriever.example_frames_, retriever.example_lengths_, aligner)
        retriever.default_threshold_ = examples_threshold(retriever.loo_scores_, retriever.default_quantile,
                                                          retriever.default_factor)
    return retriever


def negative_windows(retriever) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Negatives for :func:`train_encoder` from a fitted retriever's corpus, unlabelled.

    Returns the reduced streams of every session with the retriever's region, and for each the
    ``(W, 2)`` windows ``[start, length]`` of its candidate segments that the prefilter passes,
    minus those overlapping one of the target's examples (:meth:`GestureRetriever.prefiltered`);
    sessions left with no window are dropped.
    """
    from ..reduce import reduce_span

    streams, windows = [], []
    for name in retriever.corpus_.names:
        if not retriever.has_region(name):
            continue
        red, seg, passed = retriever.prefiltered(name)
        s, l = passed.nonzero(as_tuple=True)
        start, length = seg.starts[s], seg.lengths[l]
        ok = start + length <= len(red)
        fps = retriever._region(name)[1]
        for ex in retriever.examples_:
            if ex.session == name:
                lo, hi = reduce_span(red, round(ex.start * fps), round(ex.end * fps))
                ok &= (start + length <= lo) | (start >= hi)
        if ok.any():
            streams.append(red.frames.float())
            windows.append(torch.stack([start[ok], length[ok]], 1))
    return streams, windows


class AlignerEnsemble(nn.Module):
    """The weighted mean of several aligners' DTAK over the same segments and examples: a drop-in
    for :class:`~torchgesture.dtak.MultiScaleDTAK` (``forward`` → ``(S, L, E)``) whose parts are
    passed in, e.g. DTAK on the raw angles and on the embeddings of one or more encoders.

    ``sigma`` and ``warp_weight`` are the first part's (the parts must share the warp weight);
    ``pairwise`` (the leave-one-out scores of the examples) is the same weighted mean of the
    parts' example-vs-example DTAK.

    >>> from torchgesture.dtak import MultiScaleDTAK
    >>> a = AlignerEnsemble([MultiScaleDTAK(1.0, warp_weight=0.0), EncodedAligner(FrameEncoder(3), warp_weight=0.0)])
    >>> a(torch.zeros(10, 3), torch.arange(4), torch.tensor([3, 5]), torch.zeros(2, 4, 3)).shape
    torch.Size([4, 2, 2])
    """

    def __init__(self, aligners: Sequence[nn.Module], weights: Sequence[float] | None = None):
        super().__init__()
        if not aligners:
            raise ValueError("AlignerEnsemble needs at least one aligner")
        weights = [1.0] * len(aligners) if weights is None else [float(w) for w in weights]
        if len(weights) != len(aligners) or any(not (math.isfinite(w) and w >= 0) for w in weights) or not sum(weights):
            raise ValueError(f"weights must be {len(aligners)} non-negative numbers, not all zero; got {weights}")
        warps = {float(getattr(a, "warp_weight", 1.0)) for a in aligners}
        if len(warps) > 1:
            raise ValueError(f"the aligners must share one warp weight, got {sorted(warps)}")
        self.parts = nn.ModuleList(aligners)
        total = sum(weights)
        self.weights = [w / total for w in weights]
        self.sigma, self.warp_weight = float(aligners[0].sigma), warps.pop()

    def forward(self, stream: torch.Tensor, starts: torch.Tensor, lengths: torch.Tensor, examples: torch.Tensor,
                example_lengths: torch.Tensor | None = None) -> torch.Tensor:
        return sum(w * a(stream, starts, lengths, examples, example_lengths) for w, a in zip(self.weights, self.parts))

    def pairwise(self, x: torch.Tensor, y: torch.Tensor, x_lengths: torch.Tensor | None = None,
                 y_lengths: torch.Tensor | None = None) -> torch.Tensor:
        """The weighted mean of the parts' :func:`~torchgesture.retrieval.pairwise_dtak` → ``(N, M)``."""
        return sum(w * pairwise_dtak(a, x, y, x_lengths, y_lengths) for w, a in zip(self.weights, self.parts))

    def extra_repr(self) -> str:
        return "weights=[" + ", ".join(f"{w:g}" for w in self.weights) + "]"


class LearnedAligner(nn.Module):
    """A retriever part that learns its frame space: at :meth:`GestureRetriever.fit
    <torchgesture.retrieval.GestureRetriever.fit>` it trains ``n_encoders`` :class:`FrameEncoder`
    (seeds ``seed``, ``seed + 1``, ...) on the fitted retriever (:meth:`fit_retriever`) and is
    replaced, as ``aligner_``, by an :class:`AlignerEnsemble`: ``raw_weight`` × DTAK on the raw
    (z-normalised) angles + the rest shared equally by DTAK on each encoder's embeddings.

    Training data (no label beyond the examples file): the target's reduced examples as
    positives; prefilter-passing candidate windows of every session of the corpus, away from the
    target's examples, as negatives (:func:`negative_windows`); the contrast gestures' examples as
    hard negatives. The search then runs the usual hard, fast DTAK on the embeddings. One encoder
    trained on a handful of examples varies from seed to seed (it memorises them within tens of
    steps); averaging two with the raw DTAK measured steadier (``docs/learned-retrieval.md``).

    Args:
        steps: training steps per encoder (:func:`train_encoder`).
        n_encoders: how many encoders to train and average.
        raw_weight: the raw-angle DTAK's share of the score (0: embeddings only).
        sigma: the raw-angle kernel width (the retriever's ``sigma_rule`` replaces it at fit).
        weights: ``(D,)`` dimension weights (None: unweighted; the retriever's ``dim_weights``
            sets them at fit): the raw-angle kernel's, and the encoders learn from and encode
            frames scaled by their square root (:attr:`EncodedAligner.input_scale`).
        keep_unweighted: with ``weights``, split the raw share equally between the raw DTAK
            with the weights and without them (its σ from the retriever's ``sigma_rule`` on the
            unweighted examples); the unweighted kernel keeps the dimensions the weights shrink,
            and the pair measured better than the weighted kernel alone
            (``docs/learned-retrieval.md``). ``False``: the weighted raw DTAK alone.
        encoder_sigma: the kernel width on the unit-sphere embeddings (training and, by default,
            search).
        search_sigma: the kernel width on the embeddings at search, if not ``encoder_sigma``: a
            number, or the name of an :func:`~torchgesture.dtak.adaptive_sigma` rule applied to
            each encoder's encoded examples (times the retriever's ``sigma_factor``), as the raw
            kernel's σ is taken from the raw examples.
        warp_weight: DTAK's warping-step weight (the retriever's default, 0).
        train_warp_weight: the warping-step weight of the soft DTAK the encoders train through
            (:class:`EncoderTraining`; 1: Zhou's weights).
        seed: the first training seed (same seeds, same encoders).
        backend: the DTAK backend.
        early_stopping: encoder k (seed ``s = seed + k``) trains without example ``s mod E`` and
            keeps the weights at which that example ranked best (:class:`HeldOutCheck`, every
            ``check_every`` steps); ``steps`` is then the most it trains. The retriever still
            scores against every example.
        train_options: more keyword arguments of :func:`train_encoder` (``dim``, ``scale``,
            ``check_every``, ...).

    >>> LearnedAligner(steps=30)
    LearnedAligner(steps=30, n_encoders=2, raw_weight=0.5, encoder_sigma=0.5, warp_weight=0, seed=0)
    >>> LearnedAligner(steps=120, early_stopping=True)
    LearnedAligner(steps=120, n_encoders=2, raw_weight=0.5, encoder_sigma=0.5, warp_weight=0, seed=0, early_stopping=True)
    """

    def __init__(self, steps: int = DEFAULT_STEPS, n_encoders: int = 2, raw_weight: float = 0.5, sigma: float = 1.0,
                 encoder_sigma: float = DEFAULT_SIGMA, warp_weight: float = 0.0, seed: int = 0,
                 backend: str = "auto", weights: torch.Tensor | None = None, keep_unweighted: bool = True,
                 early_stopping: bool = False, train_warp_weight: float = 1.0,
                 search_sigma: float | str | None = None, **train_options):
        super().__init__()
        for name, value in (("steps", steps), ("n_encoders", n_encoders)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        for name, value in (("sigma", sigma), ("encoder_sigma", encoder_sigma)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        if not (isinstance(raw_weight, (int, float)) and 0 <= raw_weight < 1):
            raise ValueError(f"raw_weight must be in [0, 1), got {raw_weight!r}")
        self.steps, self.n_encoders, self.raw_weight = steps, n_encoders, float(raw_weight)
        self.sigma, self.encoder_sigma = float(sigma), float(encoder_sigma)
        self.seed, self.backend, self.weights = seed, backend, weights
        self.keep_unweighted = bool(keep_unweighted)
        if not isinstance(early_stopping, bool):
            raise ValueError(f"early_stopping must be True or False, got {early_stopping!r}")
        if "hold_out" in train_options:
            raise ValueError("hold_out is chosen per encoder; pass early_stopping=True instead")
        self.early_stopping = early_stopping
        self.warp_weight = _check_warp(warp_weight)
        self.train_warp_weight = _check_warp(train_warp_weight)
        number = isinstance(search_sigma, (int, float)) and not isinstance(search_sigma, bool)
        if not (search_sigma is None or search_sigma in SIGMA_RULES
                or (number and math.isfinite(search_sigma) and search_sigma > 0)):
            raise ValueError(f"search_sigma must be None, a positive number or one of {', '.join(SIGMA_RULES)}, "
                             f"got {search_sigma!r}")
        self.search_sigma = search_sigma
        self.train_options = train_options

    def fit_retriever(self, retriever, progress: bool = False) -> nn.Module:
        """Train the encoders on ``retriever`` (fitted up to its aligner) → the fitted aligner: an
        :class:`AlignerEnsemble`, or the :class:`EncodedAligner` alone for one encoder and
        ``raw_weight=0``."""
        from ..dtak import MultiScaleDTAK

        streams, windows = negative_windows(retriever)
        if not streams:
            raise ValueError(f"no candidate window outside the {retriever.label_!r} examples to learn negatives from")
        hard = [f[i, :n] for f, lengths in retriever.contrast_frames_.values() for i, n in enumerate(lengths.tolist())]
        examples = retriever.example_frames_
        # with dimension weights the encoders learn from, and later encode, the frames the weighted
        # kernel compares: each dimension times sqrt(weight)
        scale = None if self.weights is None else self.weights.sqrt().float()
        if scale is not None:
            streams, hard, examples = [x * scale for x in streams], [h * scale for h in hard], examples * scale
        encoded = []
        n_examples = len(retriever.example_lengths_)
        for k in range(self.n_encoders):
            seed = self.seed + k
            hold_out = seed % n_examples if self.early_stopping else None
            encoder, module = train_encoder(examples, retriever.example_lengths_, streams,
                                            windows=windows, hard_negatives=hard, steps=self.steps,
                                            sigma=self.encoder_sigma, warp_weight=self.train_warp_weight, seed=seed,
                                            hold_out=hold_out, progress=progress, return_module=True,
                                            **self.train_options)
            sigma = self._search_sigma(encoder, scale, retriever)
            encoded.append(EncodedAligner(encoder, sigma, self.backend, self.warp_weight, scale))
            encoded[-1].history = module.history
            if self.early_stopping:
                encoded[-1].checks, encoded[-1].best_step = module.checks, module.best_step
        if self.raw_weight == 0 and len(encoded) == 1:
            return encoded[0]
        raw = [MultiScaleDTAK(self.sigma, self.backend, self.warp_weight, self.weights)] if self.raw_weight else []
        if raw and self.weights is not None and self.keep_unweighted:
            raw.insert(0, MultiScaleDTAK(self._unweighted_sigma(retriever), self.backend, self.warp_weight))
        weights = [self.raw_weight / len(raw)] * len(raw) + [(1 - self.raw_weight) / len(encoded)] * len(encoded)
        return AlignerEnsemble(raw + encoded, weights)

    def _search_sigma(self, encoder: FrameEncoder, scale: torch.Tensor | None, retriever) -> float:
        """The kernel width an encoder searches with (``search_sigma``; its rule on the encoded examples)."""
        if self.search_sigma is None:
            return self.encoder_sigma
        if not isinstance(self.search_sigma, str):
            return float(self.search_sigma)
        lengths = retriever.example_lengths_
        encoded = EncodedAligner(encoder, self.encoder_sigma, input_scale=scale).encode(
            retriever.example_frames_.float(), lengths)
        return adaptive_sigma(encoded, lengths, rule=self.search_sigma, factor=retriever.sigma_factor)

    def _unweighted_sigma(self, retriever) -> float:
        """The unweighted raw kernel's σ: the retriever's rule on the unweighted examples (the
        weighted one was measured on the weighted frames), or the σ given."""
        return self.sigma if retriever.sigma_rule is None else retriever._rule_sigma(retriever.example_frames_)

    def forward(self, *args, **kwargs):
        raise RuntimeError("LearnedAligner scores nothing itself: GestureRetriever.fit replaces it by the trained "
                           "aligner (retriever.aligner_)")

    def extra_repr(self) -> str:
        return (f"steps={self.steps}, n_encoders={self.n_encoders}, raw_weight={self.raw_weight:g}, "
                f"encoder_sigma={self.encoder_sigma:g}, warp_weight={self.warp_weight:g}, seed={self.seed}"
                + ("" if self.keep_unweighted else ", keep_unweighted=False")
                + ("" if self.train_warp_weight == 1.0 else f", train_warp_weight={self.train_warp_weight:g}")
                + ("" if self.search_sigma is None else f", search_sigma={self.search_sigma!r}")
                + (", early_stopping=True" if self.early_stopping else ""))


#: What :func:`learned_retriever` reads of each region by default: the arms' kinematic features
#: (``docs/learned-retrieval.md``, session 16), the head's angles.
LEARNED_FEATURES = {"hands": "kinematic", "head": "angles"}


def learned_retriever(steps: int = DEFAULT_STEPS, seed: int = 0, n_encoders: int = 2, raw_weight: float = 0.5,
                      contrast: bool = False, encoder_options: dict | None = None,
                      dim_weights: str | None = "consistency", features: str | dict[str, str] | None = None,
                      cohort: int = 24, cohort_weight: float = 1.0, **options):
    """:meth:`GestureRetriever.default(**options) <torchgesture.retrieval.GestureRetriever.default>`
    with a :class:`LearnedAligner` (its warp weight; the raw-angle σ still from the ``sigma`` rule)
    in the aligner slot; ``encoder_options`` go to the :class:`LearnedAligner` (``encoder_sigma``,
    ``keep_unweighted``, and :func:`train_encoder`'s ``dim``, ``gamma``, ...).

    Four defaults differ from the plain retriever's, each chosen on the development corpora and
    confirmed on held-out ones (``docs/learned-retrieval.md``):

    - contrast is off: the contrast gestures' examples already serve as hard negatives in
      training, and rejecting by them lowered the search F;
    - ``dim_weights="consistency"``: the encoders learn from frames weighted by the dimensions'
      consistency in the examples, and the raw share is split between the weighted and the
      unweighted kernel (``None``: every part unweighted, the retriever of sessions 4–7);
    - ``features=None`` means :data:`LEARNED_FEATURES`: the hands are read as their kinematic
      features (elbow and wrist positions, hand backs), the head as its angles (``"angles"``:
      the angles everywhere, the retriever of sessions 4–15);
    - cohort normalisation: a segment scores its median DTAK against the examples minus
      ``cohort_weight`` (1) × its mean DTAK against ``cohort`` (24) random windows of the corpus's
      streams (``cohort=0``: off, the retriever of sessions 4–17).

    >>> r = learned_retriever(steps=30)
    >>> r.aligner, r.dim_weights, r.features, r.cohort, r.cohort_weight
    (LearnedAligner(steps=30, n_encoders=2, raw_weight=0.5, encoder_sigma=0.5, warp_weight=0, seed=0), 'consistency', {'hands': 'kinematic', 'head': 'angles'}, 24, 1.0)
    """
    from ..retrieval import GestureRetriever

    retriever = GestureRetriever.default(contrast=contrast, dim_weights=dim_weights,
                                         features=LEARNED_FEATURES if features is None else features,
                                         cohort=cohort, cohort_weight=cohort_weight, **options)
    retriever.aligner = LearnedAligner(steps, n_encoders, raw_weight, sigma=retriever.aligner.sigma,
                                       warp_weight=retriever.aligner.warp_weight, seed=seed,
                                       backend=retriever.aligner.backend, **(encoder_options or {}))
    return retriever
