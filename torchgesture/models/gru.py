"""A learned reference generator: a causal GRU from prosody and the constraint to z-scored angles.

``GRUGestureModel`` (a :class:`lightning.LightningModule`) maps each frame's 6-D prosody, joined
with a learned embedding of the frame's constraint, through a unidirectional (so causal) GRU
and a linear read-out to the region's angles in z-scores. ``GestureDataModule`` (a
:class:`lightning.LightningDataModule`) cuts the training sequences into chunks at random
offsets (validation: fixed tiles), pads them and carries a mask. :class:`GRUGenerator` wraps
both behind :class:`~torchgesture.generators.MotionGenerator`: ``fit`` trains with a
``lightning.Trainer`` (seeded, deterministic, early stopping on a validation split, the best
epoch's checkpoint restored), ``synthesize`` returns degrees. See ``docs/models.md``.

The loss, in z-units, with ``Δ`` the frame-to-frame difference::

    L = mean_masked((ŷ - y)²) + velocity_weight · mean_masked(((Δŷ - Δy) / σ_Δ)²)

``σ_Δ`` is the per-channel standard deviation of ``Δy`` on the training data, so both terms are
"fraction of variance unexplained" and weight 1 balances them. The velocity term (Kucherenko et
al., Gesticulator, 2020) rewards reproducing the motion's dynamics, which an angle-only MSE lets
regress to a slowly varying mean.
"""
from __future__ import annotations

import contextlib
import logging
import math
import os
import random
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch import nn

from ..errors import FormatError
from ..io.checkpoint import load_checkpoint, save_checkpoint
from ..features import ZNorm
from .._runtime import torch_threads

__all__ = ["GRUGestureModel", "GestureDataModule", "GRUGenerator", "masked_losses"]

_FORMAT = "torchgesture.GRUGenerator"
_VERSION = 1


def masked_losses(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                  velocity_scale: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The two terms of the loss: masked angle MSE and scaled velocity MSE.

    Args:
        pred, target: ``(B, T, D)`` z-scored angles.
        mask: ``(B, T)`` bool, True on valid frames.
        velocity_scale: ``(D,)`` standard deviation of the training velocities.

    Returns:
        ``(angle_mse, velocity_mse)``, scalars; a velocity term over no frame pairs is 0.

    >>> y = torch.zeros(1, 3, 2); m = torch.ones(1, 3, dtype=torch.bool)
    >>> [float(v) for v in masked_losses(y + 1, y, m, torch.ones(2))]
    [1.0, 0.0]
    """
    w = mask.to(pred.dtype)[..., None]
    angle = ((pred - target) ** 2 * w).sum() / (w.sum() * pred.shape[-1]).clamp_min(1)
    pair = (mask[:, 1:] & mask[:, :-1]).to(pred.dtype)[..., None]
    dv = (torch.diff(pred, dim=1) - torch.diff(target, dim=1)) / velocity_scale
    velocity = (dv ** 2 * pair).sum() / (pair.sum() * pred.shape[-1]).clamp_min(1)
    return angle, velocity


class GRUGestureModel(L.LightningModule):
    """Causal GRU: ``[prosody, embed(constraint)]`` per frame → z-scored angles.

    Args:
        n_constraints: constraint values ``G``.
        motion_dim: output channels ``D`` (3 head, 12 hands).
        speech_dim: prosody channels (6).
        hidden_size, num_layers, dropout: of the GRU.
        constraint_dim: size of the constraint embedding.
        lr, weight_decay: AdamW.
        velocity_weight: weight of the velocity term of the loss.

    ``forward(speech (B, T, Ds) z-scored, constraint (B, T) long) -> (B, T, D)``. The buffer
    ``velocity_scale`` ``(D,)`` is set from the training data before training.

    >>> m = GRUGestureModel(n_constraints=3, motion_dim=3, hidden_size=8)
    >>> m(torch.zeros(2, 5, 6), torch.zeros(2, 5, dtype=torch.long)).shape
    torch.Size([2, 5, 3])
    """

    def __init__(self, n_constraints: int, motion_dim: int, speech_dim: int = 6, hidden_size: int = 64,
                 num_layers: int = 1, constraint_dim: int = 8, dropout: float = 0.0, lr: float = 3e-3,
                 weight_decay: float = 0.0, velocity_weight: float = 1.0):
        super().__init__()
        self.save_hyperparameters()
        self.embed = nn.Embedding(n_constraints, constraint_dim)
        self.gru = nn.GRU(speech_dim + constraint_dim, hidden_size, num_layers, batch_first=True,
                          dropout=dropout if num_layers > 1 else 0.0)
        self.readout = nn.Linear(hidden_size, motion_dim)
        self.register_buffer("velocity_scale", torch.ones(motion_dim))
        self.val_history: list[float] = []
        self._val_sums = torch.zeros(4, dtype=torch.float64)

    def forward(self, speech: torch.Tensor, constraint: torch.Tensor) -> torch.Tensor:
        h, _ = self.gru(torch.cat([speech, self.embed(constraint)], -1))
        return self.readout(h)

    def _losses(self, batch):
        pred = self(batch["speech"], batch["constraint"])
        return masked_losses(pred, batch["motion"], batch["mask"], self.velocity_scale)

    def training_step(self, batch, batch_idx):
        angle, velocity = self._losses(batch)
        loss = angle + self.hparams.velocity_weight * velocity
        n = int(batch["mask"].sum())
        self.log("train_loss", loss, on_step=False, on_epoch=True, batch_size=n)
        return loss

    def on_validation_epoch_start(self) -> None:
        self._val_sums.zero_()

    def validation_step(self, batch, batch_idx):
        angle, velocity = self._losses(batch)
        mask = batch["mask"]
        frames, pairs = float(mask.sum()), float((mask[:, 1:] & mask[:, :-1]).sum())
        # sums over frames, so the epoch loss weights every frame alike whatever the batching
        self._val_sums += torch.tensor([float(angle) * frames, frames, float(velocity) * pairs, pairs],
                                       dtype=torch.float64)

    def on_validation_epoch_end(self) -> None:
        a, n, v, p = self._val_sums.tolist()
        angle, velocity = a / max(n, 1.0), v / max(p, 1.0)
        loss = angle + self.hparams.velocity_weight * velocity
        self.log_dict({"val_loss": loss, "val_angle_mse": angle, "val_velocity_mse": velocity})
        if not self.trainer.sanity_checking:
            self.val_history.append(loss)

    def configure_optimizers(self):
        return torch.optim.AdamW(self.parameters(), lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)


class _Chunks(torch.utils.data.Dataset):
    """Chunks of at most ``chunk`` frames. ``random_offsets``: sequence ``i`` yields
    ``ceil(T_i / chunk)`` items per epoch, each starting at a uniformly drawn frame (so every frame
    is seen about once an epoch, at a different phase each time); else fixed tiles from frame 0."""

    def __init__(self, speech, motion, constraint, chunk: int, random_offsets: bool):
        self.speech, self.motion, self.constraint = speech, motion, constraint
        self.chunk, self.random_offsets = chunk, random_offsets
        self.items = [(i, k * chunk) for i, s in enumerate(speech) for k in range(math.ceil(s.shape[0] / chunk))]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, idx: int):
        i, start = self.items[idx]
        T = self.speech[i].shape[0]
        if self.random_offsets:
            start = int(torch.randint(max(T - self.chunk, 0) + 1, ()))
        sl = slice(start, start + self.chunk)
        return self.speech[i][sl], self.motion[i][sl], self.constraint[i][sl]


def _collate(items):
    """Right-pad chunks to the longest; ``mask`` marks the valid frames."""
    speech, motion, constraint = zip(*items)
    pad = nn.utils.rnn.pad_sequence
    lengths = torch.tensor([s.shape[0] for s in speech])
    mask = torch.arange(int(lengths.max()))[None, :] < lengths[:, None]
    return {"speech": pad(list(speech), batch_first=True), "motion": pad(list(motion), batch_first=True),
            "constraint": pad(list(constraint), batch_first=True), "mask": mask}


class GestureDataModule(L.LightningDataModule):
    """Training and validation chunks of z-scored sequences.

    Args:
        speech, motion, constraint: lists of ``(T_i, Ds)``, ``(T_i, D)`` float and ``(T_i,)``
            long tensors (already z-scored).
        chunk_frames: chunk length.
        batch_size: chunks per batch.
        val_fraction: share of the sequences held out for validation (a seeded permutation; at
            least one sequence stays for training). Ignored when ``validation`` is given.
        validation: explicit ``(speech, motion, constraint)`` lists for validation.
        seed: seeds the split and the shuffling.

    >>> seqs = [torch.zeros(30, 6) for _ in range(5)]
    >>> dm = GestureDataModule(seqs, [torch.zeros(30, 3)] * 5, [torch.zeros(30, dtype=torch.long)] * 5,
    ...                        chunk_frames=20, batch_size=4, val_fraction=0.2)
    >>> dm.setup("fit"); len(dm.train_set), len(dm.val_set)
    (8, 2)
    >>> next(iter(dm.train_dataloader()))["mask"].shape[0]
    4
    """

    def __init__(self, speech, motion, constraint, chunk_frames: int = 120, batch_size: int = 16,
                 val_fraction: float = 0.2, validation=None, seed: int = 0):
        super().__init__()
        if chunk_frames < 2 or batch_size < 1 or not 0 <= val_fraction < 1:
            raise ValueError(f"need chunk_frames >= 2, batch_size >= 1 and 0 <= val_fraction < 1, got "
                             f"{chunk_frames}, {batch_size}, {val_fraction}")
        self.data = (list(speech), list(motion), list(constraint))
        self.validation = validation
        self.chunk_frames, self.batch_size, self.val_fraction, self.seed = chunk_frames, batch_size, val_fraction, seed
        self.train_set = self.val_set = None

    def setup(self, stage: str | None = None) -> None:
        speech, motion, constraint = self.data
        if self.validation is not None:
            train = list(range(len(speech)))
            vs, vm, vc = self.validation
        else:
            order = torch.randperm(len(speech), generator=torch.Generator().manual_seed(self.seed)).tolist()
            n_val = min(round(self.val_fraction * len(speech)), len(speech) - 1)
            train, val = sorted(order[n_val:]), sorted(order[:n_val])
            vs, vm, vc = ([x[i] for i in val] for x in self.data)
        ts, tm, tc = ([x[i] for i in train] for x in self.data)
        self.train_set = _Chunks(ts, tm, tc, self.chunk_frames, random_offsets=True)
        self.val_set = _Chunks(vs, vm, vc, self.chunk_frames, random_offsets=False) if vs else None

    def train_dataloader(self):
        return torch.utils.data.DataLoader(self.train_set, batch_size=self.batch_size, shuffle=True,
                                           collate_fn=_collate, generator=torch.Generator().manual_seed(self.seed))

    def val_dataloader(self):
        if self.val_set is None:
            return []
        return torch.utils.data.DataLoader(self.val_set, batch_size=self.batch_size, collate_fn=_collate)


@contextlib.contextmanager
def _quiet_and_isolated(verbose: bool):
    """Keep the caller's global state: RNGs (torch, numpy, random), the deterministic-algorithms
    flag and the seed variables Lightning sets; silence Lightning's banners unless ``verbose``."""
    from lightning.fabric.utilities.warnings import PossibleUserWarning

    py_state, np_state = random.getstate(), np.random.get_state()
    det, det_warn = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    env = {k: os.environ.get(k) for k in ("PL_GLOBAL_SEED", "PL_SEED_WORKERS", "CUBLAS_WORKSPACE_CONFIG")}
    loggers = [logging.getLogger(n) for n in ("lightning.pytorch", "lightning.fabric")]
    levels = [lg.level for lg in loggers]
    try:
        with torch.random.fork_rng(devices=[]), warnings.catch_warnings():
            # lightning 2.6 on torch >= 2.10: not actionable by a user
            warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\)", category=FutureWarning)
            if not verbose:
                warnings.simplefilter("ignore", PossibleUserWarning)
                for lg in loggers:
                    lg.setLevel(logging.WARNING)
            yield
    finally:
        random.setstate(py_state)
        np.random.set_state(np_state)
        torch.use_deterministic_algorithms(det, warn_only=det_warn)
        for k, v in env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


def _as_list(x) -> tuple[bool, list]:
    single = isinstance(x, torch.Tensor)
    return single, [x] if single else list(x)


def _is_scalar(c) -> bool:
    """One constraint for a whole sequence: an int, a label, or a 0-d tensor."""
    return isinstance(c, (int, str, np.integer)) or (isinstance(c, torch.Tensor) and c.ndim == 0)


class GRUGenerator:
    """The GRU reference generator behind the :class:`~torchgesture.generators.MotionGenerator`
    protocol: ``fit`` on degrees, ``synthesize`` to degrees.

    Speech and motion are z-scored with :class:`~torchgesture.ZNorm` fitted on the training data
    (stored in the model). Each sequence given to ``fit`` is one stream (the CLI passes speaking
    runs); ``synthesize`` runs every speaking run from a zero hidden state, as in training, and
    gives silent frames the mean training posture.

    Args:
        n_constraints: constraint values ``G``.
        hidden_size, num_layers, constraint_dim, dropout: the network (:class:`GRUGestureModel`).
        chunk_frames, batch_size: training chunks (:class:`GestureDataModule`).
        max_epochs: epochs at most; ``patience``: early stopping after this many epochs without a
            better validation loss.
        lr, weight_decay, velocity_weight: optimisation and loss.
        val_fraction: share of the sequences held out for early stopping (0: none; then the
            training loss is monitored).
        seed: seeds everything (``lightning.seed_everything``); with ``deterministic`` the
            trainer uses deterministic algorithms, so the same seed gives the same weights.
        checkpoint_dir: where ModelCheckpoint (and a CSV log) go; ``None``: a temporary directory.
        accelerator, devices: of the ``lightning.Trainer``.
        num_threads: torch intra-op threads while training on the CPU and synthesizing (restored
            after; ``None``: leave torch's setting). One by default: a GRU step on a small batch
            is too little work to split, and on the shared 2-core machine two threads made a
            training step 4-70x slower than one.
        verbose: Lightning's progress bar and model summary.
        region, constraint_labels, fps: metadata, as :class:`~torchgesture.dbn.ConstrainedDBN`.

    Learned attributes: ``module_`` (:class:`GRUGestureModel`, on the CPU, eval mode),
    ``speech_norm_``, ``motion_norm_``, ``history_`` (validation loss per epoch), ``n_epochs_``.

    >>> g = torch.Generator().manual_seed(0)
    >>> speech = [torch.randn(60, 6, generator=g) for _ in range(6)]
    >>> motion = [torch.cumsum(s[:, :3], 0) for s in speech]
    >>> model = GRUGenerator(n_constraints=2, hidden_size=8, max_epochs=2, chunk_frames=30)
    >>> model.fit(speech, motion, [torch.zeros(60, dtype=torch.long)] * 6).synthesize(speech[0], 1).shape
    torch.Size([60, 3])
    """

    def __init__(self, n_constraints: int = 3, *, hidden_size: int = 64, num_layers: int = 1, constraint_dim: int = 8,
                 dropout: float = 0.0, chunk_frames: int = 120, batch_size: int = 16, max_epochs: int = 100,
                 patience: int = 10, lr: float = 3e-3, weight_decay: float = 0.0, velocity_weight: float = 1.0,
                 val_fraction: float = 0.2, seed: int = 0, deterministic: bool = True,
                 checkpoint_dir: str | os.PathLike | None = None, accelerator: str = "cpu", devices=1,
                 num_threads: int | None = 1, verbose: bool = False, region: str | None = None,
                 constraint_labels: Sequence[str] | None = None, fps: float | None = None):
        if n_constraints < 1 or hidden_size < 1 or num_layers < 1 or constraint_dim < 1:
            raise ValueError("n_constraints, hidden_size, num_layers and constraint_dim must be >= 1")
        if max_epochs < 1 or patience < 1 or lr <= 0 or velocity_weight < 0:
            raise ValueError("need max_epochs >= 1, patience >= 1, lr > 0 and velocity_weight >= 0")
        if constraint_labels is not None and len(constraint_labels) != n_constraints:
            raise ValueError(f"{len(constraint_labels)} constraint labels for {n_constraints} constraint values")
        self.n_constraints, self.hidden_size, self.num_layers = n_constraints, hidden_size, num_layers
        self.constraint_dim, self.dropout = constraint_dim, dropout
        self.chunk_frames, self.batch_size, self.max_epochs, self.patience = chunk_frames, batch_size, max_epochs, patience
        self.lr, self.weight_decay, self.velocity_weight = lr, weight_decay, velocity_weight
        self.val_fraction, self.seed, self.deterministic = val_fraction, seed, deterministic
        self.checkpoint_dir = None if checkpoint_dir is None else os.fspath(checkpoint_dir)
        self.accelerator, self.devices, self.num_threads, self.verbose = accelerator, devices, num_threads, verbose
        self.region = region
        self.constraint_labels = list(constraint_labels) if constraint_labels is not None else None
        self.fps = fps
        self.history_: list[float] = []

    @property
    def fitted(self) -> bool:
        return hasattr(self, "module_")

    @property
    def _cpu_threads(self) -> int | None:
        return self.num_threads if self.accelerator == "cpu" else None

    def _check_fitted(self) -> None:
        if not self.fitted:
            raise RuntimeError("GRUGenerator is not fitted; call fit() (or load()) first")

    def _constraint_index(self, value) -> int:
        if isinstance(value, str):
            labels = self.constraint_labels or []
            if value not in labels:
                raise ValueError(f"unknown constraint {value!r}; known: {', '.join(labels) or '(no labels)'}")
            return labels.index(value)
        value = int(value)
        if not 0 <= value < self.n_constraints:
            raise ValueError(f"constraint value {value} out of range [0, {self.n_constraints})")
        return value

    def _constraints(self, constraint, lengths: list[int], single: bool) -> list[torch.Tensor]:
        if single or _is_scalar(constraint):
            constraint = [constraint] * len(lengths)
        constraint = list(constraint)
        if len(constraint) != len(lengths):
            raise ValueError(f"{len(lengths)} speech sequences but {len(constraint)} constraint sequences")
        out = []
        for i, (c, T) in enumerate(zip(constraint, lengths)):
            if _is_scalar(c):
                c = torch.full((T,), self._constraint_index(c.item() if isinstance(c, torch.Tensor) else c))
            else:
                c = torch.as_tensor(c)
                if c.dtype.is_floating_point or c.dtype == torch.bool or c.shape != (T,):
                    raise ValueError(f"constraint sequence {i} must be ({T},) integers, got {tuple(c.shape)} {c.dtype}")
                bad = (c < 0) | (c >= self.n_constraints)
                if bad.any():
                    self._constraint_index(int(c[bad][0]))  # raises with the range
            out.append(c.long())
        return out

    def _check_sequences(self, name: str, seqs: list, lengths: list[int] | None, dim: int | None) -> list[torch.Tensor]:
        out = []
        for i, x in enumerate(seqs):
            x = torch.as_tensor(x, dtype=torch.float32)
            T = lengths[i] if lengths is not None else None
            bad_t = T is not None and x.ndim >= 1 and x.shape[0] != T
            if x.ndim != 2 or x.shape[0] < 1 or bad_t or (dim is not None and x.shape[1] != dim):
                want = f"({T if T is not None else 'T'}, {dim if dim is not None else 'D'})"
                raise ValueError(f"{name} sequence {i} must be {want}, got shape {tuple(x.shape)}")
            if not torch.isfinite(x).all():
                raise ValueError(f"{name} sequence {i} contains NaN or infinite values")
            dim = x.shape[1]
            out.append(x)
        if not out:
            raise ValueError("no sequences")
        return out

    # ------------------------------------------------------------------------------- training
    def fit(self, speech, motion, constraint, validation=None) -> GRUGenerator:
        """Train from scratch.

        Args:
            speech: list of ``(T_i, 6)`` tensors (or one).
            motion: list of ``(T_i, D)`` tensors, degrees.
            constraint: list of ``(T_i,)`` long tensors (or one int/label per sequence).
            validation: optional ``(speech, motion, constraint)`` for early stopping instead of a
                random ``val_fraction`` of the sequences.

        Returns:
            self, with ``module_`` holding the best epoch's weights.
        """
        from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint
        from lightning.pytorch.loggers import CSVLogger

        single, speech = _as_list(speech)
        speech = self._check_sequences("speech", speech, None, None)
        lengths = [s.shape[0] for s in speech]
        motion = self._check_sequences("motion", [motion] if single else list(motion), lengths, None)
        constraint = self._constraints(constraint, lengths, single)
        self.speech_norm_, self.motion_norm_ = ZNorm().fit(speech), ZNorm().fit(motion)
        zs = [self.speech_norm_.transform(s) for s in speech]
        zm = [self.motion_norm_.transform(m) for m in motion]
        val = None
        if validation is not None:
            vs, vm, vc = validation
            _, vs = _as_list(vs)
            vs = self._check_sequences("validation speech", vs, None, speech[0].shape[1])
            vl = [s.shape[0] for s in vs]
            vm = self._check_sequences("validation motion", list(vm), vl, motion[0].shape[1])
            val = ([self.speech_norm_.transform(s) for s in vs], [self.motion_norm_.transform(m) for m in vm],
                   self._constraints(vc, vl, False))
        data = GestureDataModule(zs, zm, constraint, self.chunk_frames, self.batch_size, self.val_fraction, val,
                                 self.seed)

        with _quiet_and_isolated(self.verbose), torch_threads(self._cpu_threads), \
                tempfile.TemporaryDirectory(prefix="torchgesture-gru-") as tmp:
            L.seed_everything(self.seed, workers=True, verbose=False)
            module = GRUGestureModel(self.n_constraints, zm[0].shape[1], zs[0].shape[1], self.hidden_size,
                                     self.num_layers, self.constraint_dim, self.dropout, self.lr, self.weight_decay,
                                     self.velocity_weight)
            diffs = [torch.diff(m, dim=0) for m in zm if m.shape[0] > 1]
            if diffs:  # a channel that never moves keeps a finite scale
                module.velocity_scale.copy_(torch.cat(diffs).std(0, unbiased=False).clamp_min(1e-3))
            data.setup("fit")
            monitor = "val_loss" if data.val_set is not None else "train_loss"
            root = self.checkpoint_dir or tmp
            checkpoint = ModelCheckpoint(dirpath=root, filename="best", monitor=monitor, mode="min", save_top_k=1)
            stopping = EarlyStopping(monitor=monitor, mode="min", patience=self.patience)
            trainer = L.Trainer(accelerator=self.accelerator, devices=self.devices, max_epochs=self.max_epochs,
                                deterministic=self.deterministic, callbacks=[checkpoint, stopping],
                                logger=CSVLogger(root, name="logs") if self.checkpoint_dir else False,
                                enable_progress_bar=self.verbose, enable_model_summary=self.verbose,
                                num_sanity_val_steps=0, log_every_n_steps=1, default_root_dir=root,
                                limit_val_batches=1.0 if data.val_set is not None else 0)
            trainer.fit(module, datamodule=data)
            # our own checkpoint of this run: a full (not weights-only) load is safe
            best = torch.load(checkpoint.best_model_path, map_location="cpu", weights_only=False)
            module.load_state_dict(best["state_dict"])
        self.module_ = module.cpu().eval()
        self.history_ = list(module.val_history)
        self.n_epochs_ = trainer.current_epoch
        return self

    # ------------------------------------------------------------------------------ synthesis
    @torch.no_grad()
    def predict_z(self, speech: torch.Tensor, constraint: torch.Tensor) -> torch.Tensor:
        """The network on one ``(T, 6)`` stream from a zero state: ``(T, D)`` z-scores."""
        self._check_fitted()
        z = self.speech_norm_.transform(speech.float())
        return self.module_(z[None], constraint.long()[None])[0]

    def synthesize(self, speech, constraint, speaking=None, smoothing: float | None = None, fps: float | None = None):
        """Motion from speech and the constraint.

        Args:
            speech: ``(T, 6)`` tensor or a list of them.
            constraint: per sequence a ``(T,)`` long tensor, an int, or a label.
            speaking: per sequence a ``(T,)`` bool tensor (``None``: all frames speak); each run
                of speaking frames is run from a zero hidden state, silent frames take the mean
                training posture.
            smoothing: slerp time constant in seconds (as :meth:`ConstrainedDBN.synthesize
                <torchgesture.dbn.ConstrainedDBN.synthesize>`): ``None`` =
                :data:`~torchgesture.dbn.DEFAULT_SMOOTHING` when a frame rate is known, ``0`` = off.
            fps: frame rate of the speech features (default: the model's).

        Returns:
            ``(T, D)`` float32 degrees (a list for a list input).
        """
        from ..dbn import DEFAULT_SMOOTHING, slerp_smooth
        from ..generators import speaking_runs

        self._check_fitted()
        single, s_list = _as_list(speech)
        s_list = self._check_sequences("speech", s_list, None, self.speech_norm_.mean_.shape[0])
        lengths = [s.shape[0] for s in s_list]
        c_list = self._constraints(constraint, lengths, single)
        if speaking is None:
            sp_list = [torch.ones(T, dtype=torch.bool) for T in lengths]
        else:
            sp_list = [speaking] if single else list(speaking)
            if len(sp_list) != len(s_list):
                raise ValueError(f"{len(s_list)} speech sequences but {len(sp_list)} speaking masks")
            sp_list = [torch.as_tensor(m, dtype=torch.bool) for m in sp_list]
            for i, (m, T) in enumerate(zip(sp_list, lengths)):
                if m.shape != (T,):
                    raise ValueError(f"speaking mask {i} must be ({T},), got shape {tuple(m.shape)}")
        fps = fps or self.fps
        smoothing = (DEFAULT_SMOOTHING if fps else 0.0) if smoothing is None else smoothing
        dm = self.motion_norm_.mean_.shape[0]
        if smoothing > 0 and (not fps or dm % 3):
            raise ValueError("slerp smoothing needs a frame rate (fps=) and Euler triplets (motion dimension % 3 == 0); "
                             "pass smoothing=0 to disable it")
        zs = [torch.zeros(s.shape[0], dm) for s in s_list]  # z = 0 is the mean training posture
        runs = [(i, a, b) for i, m in enumerate(sp_list) for a, b in speaking_runs(m)]
        # every run from a zero state, as one right-padded batch: the GRU is causal, so the
        # padding after a run cannot change its outputs
        with torch_threads(self.num_threads), torch.no_grad():
            for k in range(0, len(runs), 256):
                part = runs[k:k + 256]
                pad = nn.utils.rnn.pad_sequence
                speech_b = pad([self.speech_norm_.transform(s_list[i][a:b].float()) for i, a, b in part], batch_first=True)
                cons_b = pad([c_list[i][a:b] for i, a, b in part], batch_first=True)
                pred = self.module_(speech_b, cons_b)
                for row, (i, a, b) in enumerate(part):
                    zs[i][a:b] = pred[row, : b - a]
        result = []
        for z in zs:
            out = self.motion_norm_.inverse_transform(z)
            if smoothing > 0:
                out = slerp_smooth(out.double(), fps, smoothing)
            result.append(out.float())
        return result[0] if single else result

    # ---------------------------------------------------------------------------- persistence
    def _config(self) -> dict:
        return {"n_constraints": self.n_constraints, "hidden_size": self.hidden_size, "num_layers": self.num_layers,
                "constraint_dim": self.constraint_dim, "dropout": self.dropout, "chunk_frames": self.chunk_frames,
                "batch_size": self.batch_size, "max_epochs": self.max_epochs, "patience": self.patience, "lr": self.lr,
                "weight_decay": self.weight_decay, "velocity_weight": self.velocity_weight,
                "val_fraction": self.val_fraction, "seed": self.seed, "deterministic": self.deterministic,
                "region": self.region, "constraint_labels": self.constraint_labels, "fps": self.fps}

    def save(self, path: str | os.PathLike) -> None:
        """Write weights, normalisations and metadata to a torch file (temp file, then ``os.replace``)."""
        self._check_fitted()
        path = Path(path)
        payload = {
            "format": _FORMAT, "version": _VERSION, "config": self._config(),
            "dims": {"speech": int(self.speech_norm_.mean_.shape[0]), "motion": int(self.motion_norm_.mean_.shape[0])},
            "state_dict": {k: v.clone() for k, v in self.module_.state_dict().items()},
            "speech_norm": self.speech_norm_.to_dict(),
            "motion_norm": self.motion_norm_.to_dict(),
            "fit": {"history": list(self.history_), "n_epochs": int(getattr(self, "n_epochs_", 0))},
        }
        save_checkpoint(path, payload)

    @classmethod
    def load(cls, path: str | os.PathLike) -> GRUGenerator:
        """Read a model written by :meth:`save`.

        Raises:
            FormatError: not such a file, or an incompatible version.
        """
        path = Path(path)
        payload = load_checkpoint(path, _FORMAT, _VERSION)
        model = cls(**payload["config"])
        c, dims = payload["config"], payload["dims"]
        module = GRUGestureModel(c["n_constraints"], dims["motion"], dims["speech"], c["hidden_size"], c["num_layers"],
                                 c["constraint_dim"], c["dropout"], c["lr"], c["weight_decay"], c["velocity_weight"])
        try:
            module.load_state_dict(payload["state_dict"])
        except RuntimeError as err:
            raise FormatError(path, f"weights do not match the stored configuration: {err}") from err
        model.module_ = module.eval()
        for name in ("speech_norm", "motion_norm"):
            try:
                setattr(model, f"{name}_", ZNorm.from_dict(payload[name]))
            except ValueError as err:
                raise FormatError(path, f"{name}: {err}") from None
        model.history_, model.n_epochs_ = list(payload["fit"]["history"]), int(payload["fit"]["n_epochs"])
        return model
