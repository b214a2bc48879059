"""The gesture-constrained DBN of Sadoughi & Busso (ICMI 2015, Section 6), trained by EM.

A discrete hidden state ``H_t`` (16 states by default) has the observed constraint ``G_t`` (the
target gesture at frame ``t``, or "none") as its parent, ``P(H_1 | G_1)`` and
``P(H_t | H_{t-1}, G_t)``, and two continuous children, the speech prosody (6-D) and the motion
(3-D head or 12-D hands), each a full-covariance Gaussian given ``H_t`` and independent of each
other given ``H_t``. The emissions are shared by every constraint; the transitions depend on it.
See ``docs/dbn.md`` for the diagram, the EM and the synthesis.
"""
from __future__ import annotations

import dataclasses
import itertools
import math
import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..errors import FormatError
from ..io.checkpoint import load_checkpoint, save_checkpoint
from ..features import ZNorm
from .inference import (
    DEFAULT_SMOOTHING,
    deltas as _deltas,
    expand_durations,
    forward_backward,
    mlpg,
    quadratic_features,
    quadratic_weights,
    sample_paths,
    slerp_smooth,
    viterbi,
)

__all__ = ["ConstrainedDBN"]

_FORMAT = "torchgesture.ConstrainedDBN"
_VERSION = 1
#: A state with less than this many frames of posterior mass is re-seeded.
_EMPTY = 1.0
#: The longest minimum stay ``synthesize(min_duration=)`` imposes (frames; bounds the expansion).
_MAX_MIN_FRAMES = 60
_PARAMS = ("prior_", "transition_", "speech_mean_", "speech_cov_", "motion_mean_", "motion_cov_", "mean_posture_")
#: Saved when present (checkpoints of models fitted before ``mean_prior`` existed lack it).
_OPTIONAL = ("motion_mean_prior_",)


@dataclasses.dataclass
class _Batch:
    """Sequences padded to ``(B, T)``. The frames are kept as their :func:`quadratic_features`
    about the batch mean ``ref`` (float64, zero rows in the padding), computed once: every emission
    log-density and every moment of an EM iteration is then one matmul with them."""

    speech: torch.Tensor            # (B*T, F_s) features of the speech frames
    speech_ref: torch.Tensor        # (Ds,)
    motion: torch.Tensor | None     # (B*T, F_m) features of the motion frames
    motion_ref: torch.Tensor | None  # (Dm,)
    constraint: torch.Tensor        # (B, T) long, 0 in the padding
    lengths: torch.Tensor           # (B,) long
    order: list[int]                # the sequence index of each row

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.constraint.shape)  # type: ignore[return-value]


def _make_batches(speech, motion, constraint, batch_frames: int, device) -> list[_Batch]:
    """Bucket sequences by length (longest first) into batches of at most ``batch_frames`` padded frames."""
    order = sorted(range(len(speech)), key=lambda i: -speech[i].shape[0])
    batches, current = [], []

    def flush():
        if not current:
            return
        B, T = len(current), speech[current[0]].shape[0]
        lengths = torch.tensor([speech[i].shape[0] for i in current])
        flat = torch.cat([b * T + torch.arange(int(n)) for b, n in enumerate(lengths)]).to(device)
        cons = torch.zeros(B, T, dtype=torch.long)
        for b, i in enumerate(current):
            cons[b, : speech[i].shape[0]] = constraint[i]
        feats = {}
        for name, seqs in (("speech", speech), ("motion", motion)):
            if seqs is None:
                feats[name], feats[f"{name}_ref"] = None, None
                continue
            x = torch.cat([seqs[i] for i in current]).to(device, torch.float64)
            ref = x.mean(0)
            f = quadratic_features(x, ref)
            feats[name] = f.new_zeros(B * T, f.shape[1]).index_copy_(0, flat, f)
            feats[f"{name}_ref"] = ref
        batches.append(_Batch(**feats, constraint=cons.to(device), lengths=lengths.to(device), order=list(current)))
        current.clear()

    for i in order:
        if current and (len(current) + 1) * speech[current[0]].shape[0] > batch_frames:
            flush()
        current.append(i)
    flush()
    return batches


def _normalise_rows(counts: torch.Tensor, allowed: torch.Tensor, *fallbacks: torch.Tensor) -> torch.Tensor:
    """Rows of ``counts`` (masked to ``allowed``) normalised; an empty row takes the first fallback
    (also masked) that is not empty."""
    out = counts * allowed
    total = out.sum(-1, keepdim=True)
    for fb in fallbacks:
        fb = (fb * allowed).expand_as(out)
        out = torch.where(total > 0, out, fb)
        total = out.sum(-1, keepdim=True)
    return out / total


def _cov_update(total: torch.Tensor, square: torch.Tensor, weight: torch.Tensor, reg: float, diag: bool):
    """Mean shift and covariance from statistics centred on the current means."""
    w = weight.clamp_min(1e-300)[:, None]
    shift = total / w
    cov = square / w[..., None] - shift[:, :, None] * shift[:, None, :]
    cov = 0.5 * (cov + cov.transpose(-1, -2))
    if diag:
        cov = torch.diag_embed(torch.diagonal(cov, dim1=-2, dim2=-1).clamp_min(0.0))
    eye = torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device)
    return shift, cov + reg * eye


def _centred(x: torch.Tensor) -> torch.Tensor:
    x = x.double()
    return x - x.mean(0)


def _cholesky(cov: torch.Tensor, what: str) -> torch.Tensor:
    L, info = torch.linalg.cholesky_ex(cov)
    if bool((info > 0).any()):
        bad = int(torch.nonzero(info > 0)[0, 0])
        raise ValueError(f"the {what} covariance of state {bad} is not positive definite; increase reg_covar")
    return L


class ConstrainedDBN:
    """Gesture-constrained DBN: hidden state driven by the constraint, emitting speech and motion.

    Args:
        n_states: hidden states ``S``.
        n_constraints: constraint values ``G`` (e.g. 3 for head: none, nod, shake).
        covariance: ``"full"`` (the paper's) or ``"diag"``, for both emissions.
        seed: seeds the k-means initialisation.
        max_iter: EM iterations at most.
        tol: stop when the mean log-likelihood per frame improves by less than this (nats).
        reg_covar: ridge added to every covariance diagonal (keeps constant channels finite).
        exclusive_states: ``{constraint: n}`` reserves ``n`` states for a constraint (index or
            label): they get zero prior and zero incoming transition probability under every other
            constraint, and EM keeps those zeros (Sadoughi & Busso 2019). The shared states come
            first, then each constraint's block in constraint order.
        left_to_right: make each constraint's exclusive block a left-to-right chain of phases
            (structural zeros that EM keeps): under its constraint, the block is entered at its
            first state only (from any other state, or as the first frame), state ``k`` goes to
            ``k`` or ``k + 1``, and only the last state leaves the chain, back to the first or to
            the shared states. The initialisation cuts every run of the constraint's frames into
            as many equal phases as the block has states (a flat start, as speech recognisers
            initialise their phone models): phase ``k`` gives state ``k`` its mean, covariance
            and counts (k-means only for the shared states). Measured in ``docs/dbn.md``: over 8
            corpus seeds not clearly better than the exclusive states alone.
        segmentation: the phases of that initialisation. ``"phase"`` (default): equal arcs of
            the oscillation phase, the angle of (position, -velocity) of the run's motion along
            the constraint's principal axis of motion, each standardised within the run, so
            that a chain state starts as one part of a cycle however many cycles a run holds
            and whichever way it starts; ``"time"``: equal intervals of each run's time.
        mean_prior: ``kappa >= 0`` (``math.inf`` allowed), with exclusive states: a conjugate
            Normal prior ``N(m0_s, motion_cov_[s] / kappa)`` on the motion mean of every exclusive
            state ``s``, centred on its initial mean ``m0_s`` (``motion_mean_prior_``: the flat
            start of a chain, else the k-means centre), as in MAP adaptation. The M-step becomes
            ``mean = (kappa m0 + sum gamma x) / (kappa + sum gamma)`` and ``cov = (sum gamma
            (x - mean)(x - mean)^T + kappa (mean - m0)(mean - m0)^T) / sum gamma`` (hmmlearn's
            ``means_prior``/``means_weight`` update), so ``kappa`` acts as that many pseudo-frames
            at ``m0``; ``0`` (default) is plain EM, ``inf`` freezes those means while EM updates
            everything else. It keeps the states where they started, which EM on noisy training
            spans may pull together; measured in ``docs/dbn.md``: over 8 corpus seeds a little
            better for exclusive states (``inf``), worse for chains. ``history_`` then holds the
            log-likelihood plus the log prior (up to a constant), which EM does not decrease.
        deltas: model the motion with its :func:`~torchgesture.dbn.deltas` (velocities): the motion
            emission becomes ``2 Dm``-dimensional (``fit`` and ``log_likelihood`` still take the
            ``(T, Dm)`` motion and append the deltas themselves), and :meth:`synthesize`
            generates the trajectory by :func:`~torchgesture.dbn.mlpg` from the decoded states'
            static and delta means, as HMM speech synthesis does, instead of holding each
            state's mean. Measured in ``docs/dbn.md``: it keeps the unconstrained motion from
            jumping between state means (which the detectors took for gestures).
        batch_frames: padded frames per forward–backward batch (memory ~ ``6 * 8 * S`` bytes each).
        device: where the EM runs (``None``: CPU); parameters are kept on the CPU in float64.
        verbose: show a tqdm progress bar.
        region: metadata, e.g. ``"head"`` or ``"hands"`` (the CLI refuses a model of the other region).
        constraint_labels: names of the constraint values (``len == n_constraints``).
        fps: the motion frame rate the model was trained at (used to smooth synthesized motion).
        motion_norm: a fitted :class:`~torchgesture.ZNorm` if the motion was z-normalised for
            training; :meth:`synthesize` returns degrees through its inverse.

    Learned attributes: ``prior_`` ``(G, S)``, ``transition_`` ``(G, S, S)`` (``[g, i, j]`` =
    ``P(H_t = j | H_{t-1} = i, G_t = g)``), ``speech_mean_`` ``(S, Ds)``, ``speech_cov_``
    ``(S, Ds, Ds)``, ``motion_mean_`` ``(S, Dm)``, ``motion_cov_`` ``(S, Dm, Dm)``,
    ``mean_posture_`` ``(Dm,)`` (the training motion mean; with ``deltas`` the motion emission and
    these three are ``2 Dm``-dimensional, statics then deltas), ``motion_mean_prior_`` ``(S, Dm)`` (the
    initial motion means, the centres of ``mean_prior``), ``history_`` (log-likelihood of every
    iteration, before its M-step), ``n_iter_``, ``converged_``.

    >>> g = torch.Generator().manual_seed(0)
    >>> speech = [torch.randn(50, 6, generator=g) for _ in range(4)]
    >>> motion = [s[:, :3] * 5 + torch.randn(50, 3, generator=g) for s in speech]
    >>> constraint = [torch.zeros(50, dtype=torch.long) for _ in range(4)]
    >>> model = ConstrainedDBN(n_states=3, n_constraints=2, max_iter=5).fit(speech, motion, constraint)
    >>> model.transition_.shape, model.synthesize(speech[0], 0).shape
    (torch.Size([2, 3, 3]), torch.Size([50, 3]))
    """

    def __init__(self, n_states: int = 16, n_constraints: int = 3, covariance: str = "full", seed: int = 0, *,
                 max_iter: int = 100, tol: float = 1e-4, reg_covar: float = 1e-6,
                 exclusive_states: dict | None = None, left_to_right: bool = False, segmentation: str = "phase",
                 mean_prior: float = 0.0, deltas: bool = False,
                 batch_frames: int = 1 << 19, device=None,
                 verbose: bool = False, region: str | None = None, constraint_labels: Sequence[str] | None = None,
                 fps: float | None = None, motion_norm: ZNorm | None = None):
        if n_states < 1 or n_constraints < 1:
            raise ValueError(f"need n_states >= 1 and n_constraints >= 1, got {n_states} and {n_constraints}")
        if covariance not in ("full", "diag"):
            raise ValueError(f"covariance must be 'full' or 'diag', got {covariance!r}")
        if constraint_labels is not None and len(constraint_labels) != n_constraints:
            raise ValueError(f"{len(constraint_labels)} constraint labels for {n_constraints} constraint values")
        if reg_covar < 0 or max_iter < 0 or batch_frames < 1:
            raise ValueError("reg_covar and max_iter must be >= 0 and batch_frames >= 1")
        self.n_states, self.n_constraints, self.covariance, self.seed = n_states, n_constraints, covariance, seed
        self.max_iter, self.tol, self.reg_covar = max_iter, tol, reg_covar
        self.exclusive_states = dict(exclusive_states or {})
        self.left_to_right = bool(left_to_right)
        if segmentation not in ("phase", "time"):
            raise ValueError(f"segmentation must be 'phase' or 'time', got {segmentation!r}")
        self.segmentation = segmentation
        self.batch_frames, self.device, self.verbose = batch_frames, device, verbose
        self.region = region
        self.constraint_labels = list(constraint_labels) if constraint_labels is not None else None
        self.fps, self.motion_norm = fps, motion_norm
        self.history_: list[float] = []
        self.summaries_: dict[str, torch.Tensor] | None = None
        self._n_reseeded = 0
        self._allowed()  # validate exclusive_states now
        if self.left_to_right and not any(self._chains()):
            raise ValueError("left_to_right needs exclusive_states: it orders each constraint's exclusive block")
        mean_prior = float(mean_prior)
        if not mean_prior >= 0:  # also NaN
            raise ValueError(f"mean_prior must be >= 0 (math.inf freezes the means), got {mean_prior}")
        if mean_prior > 0 and not any(self._chains()):
            raise ValueError("mean_prior needs exclusive_states: it holds the exclusive states' motion means")
        self.mean_prior = mean_prior
        self.deltas = bool(deltas)

    def _static_dim(self, width: int) -> int:
        """The static motion dimension of a motion emission ``width`` wide (statics, then deltas)."""
        return width // 2 if self.deltas else width

    # ----------------------------------------------------------------- structure and input checks
    def _constraint_index(self, value) -> int:
        if isinstance(value, str):
            labels = self.constraint_labels or []
            if value not in labels:
                raise ValueError(f"unknown constraint {value!r}; known: {', '.join(labels) or '(no labels)'}")
            return labels.index(value)
        value = int(value)
        if not 0 <= value < self.n_constraints:
            raise ValueError(f"constraint value {value} out of range [0, {self.n_constraints})"
                             + (f" (labels: {', '.join(self.constraint_labels)})" if self.constraint_labels else ""))
        return value

    def _allowed(self) -> torch.Tensor:
        """``(G, S)`` bool: which states each constraint may visit."""
        G, S = self.n_constraints, self.n_states
        counts = [0] * G
        for key, n in self.exclusive_states.items():
            counts[self._constraint_index(key)] += int(n)
        if any(n < 0 for n in counts) or sum(counts) > S:
            raise ValueError(f"exclusive_states {self.exclusive_states} need {sum(counts)} of {S} states")
        shared = S - sum(counts)
        if shared == 0 and min(counts) == 0:
            raise ValueError("every constraint needs a state: leave some shared states or give each exclusive ones")
        allowed = torch.zeros(G, S, dtype=torch.bool)
        allowed[:, :shared] = True
        start = shared
        for g, n in enumerate(counts):
            allowed[g, start:start + n] = True
            start += n
        return allowed

    def _chains(self) -> list[list[int]]:
        """Per constraint, its exclusive states in order (the chain when ``left_to_right``)."""
        allowed = self._allowed()
        shared = allowed.all(0)
        return [torch.nonzero(allowed[g] & ~shared).flatten().tolist() for g in range(self.n_constraints)]

    def _structure(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(prior mask (G, S), transition mask (G, S, S))``, bool: the entries that may be
        non-zero (the exclusive blocks, and the chain order when ``left_to_right``)."""
        allowed = self._allowed()
        G, S = allowed.shape
        prior = allowed.clone()
        trans = allowed[:, None, :].expand(G, S, S).clone()
        if self.left_to_right:
            for g, chain in enumerate(self._chains()):
                if not chain:
                    continue
                inside = torch.zeros(S, dtype=torch.bool)
                inside[chain] = True
                prior[g, chain[1:]] = False
                rows = trans[g]
                rows[~inside] &= ~inside  # from outside: into the chain at its first state only
                rows[~inside, chain[0]] = True
                for k, state in enumerate(chain[:-1]):  # inside: stay or advance
                    rows[state] = False
                    rows[state, state] = rows[state, chain[k + 1]] = True
                rows[chain[-1], chain[1:-1]] = False  # the last: stay, restart, or exit
        return prior, trans

    @property
    def fitted(self) -> bool:
        return all(hasattr(self, name) for name in _PARAMS)

    def _check_fitted(self) -> None:
        if not self.fitted:
            raise RuntimeError("ConstrainedDBN is not fitted; call fit() (or load()) first")

    def _sequences(self, speech, motion, constraint, need_motion: bool, fixed_dims: bool = True):
        """Validate and listify; returns float tensors and long constraint tensors. With
        ``fixed_dims`` (and a fitted model) the feature dimensions must be the model's."""
        single = isinstance(speech, torch.Tensor)
        speech = [speech] if single else list(speech)
        if need_motion:
            motion = [motion] if isinstance(motion, torch.Tensor) else list(motion)
            if len(motion) != len(speech):
                raise ValueError(f"{len(speech)} speech sequences but {len(motion)} motion sequences")
        if single:
            constraint = [constraint]
        elif isinstance(constraint, (int, str, np.integer)) or (isinstance(constraint, torch.Tensor) and constraint.ndim == 0):
            constraint = [constraint] * len(speech)
        else:
            constraint = list(constraint)
        if len(constraint) != len(speech):
            raise ValueError(f"{len(speech)} speech sequences but {len(constraint)} constraint sequences")
        if not speech:
            raise ValueError("no sequences")
        known = fixed_dims and self.fitted
        ds = self.speech_mean_.shape[1] if known else None
        dm = self._static_dim(self.motion_mean_.shape[1]) if known else None
        out_s, out_m, out_c = [], [], []
        for i, s in enumerate(speech):
            s = torch.as_tensor(s)
            if s.ndim != 2 or s.shape[0] < 1:
                raise ValueError(f"speech sequence {i} must be (T, D) with T >= 1, got shape {tuple(s.shape)}")
            ds = s.shape[1] if ds is None else ds
            if s.shape[1] != ds:
                raise ValueError(f"speech sequence {i} has {s.shape[1]} features, expected {ds}")
            if not torch.isfinite(s).all():
                raise ValueError(f"speech sequence {i} contains NaN or infinite values")
            T = s.shape[0]
            if need_motion:
                m = torch.as_tensor(motion[i])
                if m.ndim != 2 or m.shape[0] != T:
                    raise ValueError(f"motion sequence {i} must be ({T}, D) to match its speech, got shape {tuple(m.shape)}")
                dm = m.shape[1] if dm is None else dm
                if m.shape[1] != dm:
                    raise ValueError(f"motion sequence {i} has {m.shape[1]} features, expected {dm}")
                if not torch.isfinite(m).all():
                    raise ValueError(f"motion sequence {i} contains NaN or infinite values")
                out_m.append(m)
            c = constraint[i]
            if isinstance(c, (int, str, np.integer)) or (isinstance(c, torch.Tensor) and c.ndim == 0):
                c = torch.full((T,), self._constraint_index(c.item() if isinstance(c, torch.Tensor) else c), dtype=torch.long)
            else:
                c = torch.as_tensor(c)
                if c.dtype.is_floating_point or c.dtype == torch.bool or c.dtype.is_complex:
                    raise ValueError(f"constraint sequence {i} must hold integers, got dtype {c.dtype}")
                if c.shape != (T,):
                    raise ValueError(f"constraint sequence {i} must be ({T},) to match its speech, got shape {tuple(c.shape)}")
                c = c.long()
                bad = (c < 0) | (c >= self.n_constraints)
                if bad.any():
                    self._constraint_index(int(c[bad][0]))  # raises with the range and labels
            out_s.append(s)
            out_c.append(c)
        if need_motion and self.deltas:
            out_m = [torch.cat([m, _deltas(m.double()).to(m.dtype)], 1) for m in out_m]
        return single, out_s, (out_m if need_motion else None), out_c

    def _batches(self, speech, motion, constraint) -> list[_Batch]:
        return _make_batches(speech, motion, constraint, self.batch_frames, self._device)

    @property
    def _device(self) -> torch.device:
        return torch.device(self.device) if self.device is not None else torch.device("cpu")

    # ------------------------------------------------------------------------- initialisation
    def _kmeans(self, Z: torch.Tensor, k: int, rng: np.random.Generator) -> torch.Tensor:
        """``k`` centres of ``Z`` (z-scored frames): k-means++/Lloyd on at most 100k frames."""
        from sklearn.cluster import KMeans
        from sklearn.exceptions import ConvergenceWarning

        n = Z.shape[0]
        if n <= k:
            idx = rng.integers(n, size=k)
            return Z[idx] + 1e-3 * torch.from_numpy(rng.standard_normal((k, Z.shape[1])))
        sample = Z[rng.choice(n, size=100_000, replace=False)] if n > 100_000 else Z
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            km = KMeans(n_clusters=k, n_init=1, random_state=int(rng.integers(2**31 - 1))).fit(sample.numpy())
        return torch.from_numpy(km.cluster_centers_).double()

    def _initialize(self, speech, motion, constraint) -> None:
        """k-means on the z-scored ``[speech, motion]`` frames (with ``left_to_right``, the chain
        states take the phases of a uniform segmentation instead); per-cluster centred covariances;
        transitions and priors from the cluster label sequences with add-one smoothing (so no
        allowed probability starts at zero, which EM could never undo)."""
        G, S = self.n_constraints, self.n_states
        allowed = self._allowed()
        ds = speech[0].shape[1]
        X = torch.cat([torch.cat([s.double(), m.double()], 1) for s, m in zip(speech, motion)])
        g_all = torch.cat(constraint)
        D = X.shape[1]
        mu, sd = X.mean(0), X.std(0, unbiased=False)
        sd = torch.where(sd > 1e-12, sd, torch.ones_like(sd))
        Z = (X - mu) / sd
        rng = np.random.default_rng(self.seed)
        centres = torch.zeros(S, D, dtype=torch.float64)
        shared = allowed.all(0)
        if shared.any():
            centres[shared] = self._kmeans(Z, int(shared.sum()), rng)
        for g in range(G):
            own = allowed[g] & ~shared
            if own.any() and not self.left_to_right:
                frames = Z[g_all == g]
                centres[own] = self._kmeans(frames if frames.shape[0] else Z, int(own.sum()), rng)
        dist = torch.cdist(Z, centres)
        dist[~allowed[g_all]] = math.inf
        labels = dist.argmin(1)
        if self.left_to_right:
            dm = self._static_dim(motion[0].shape[1])
            phase = self._flat_start(constraint, [m[:, :dm] for m in motion])
            labels = torch.where(phase >= 0, phase, labels)

        global_cov = torch.cov(X.T, correction=0).reshape(D, D)
        means = centres * sd + mu
        covs = global_cov.expand(S, D, D).clone()
        for s in range(S):
            pts = X[labels == s]
            if pts.shape[0] >= 1:
                means[s] = pts.mean(0)
            if pts.shape[0] >= 2 * D:
                covs[s] = torch.cov(pts.T, correction=0).reshape(D, D)
        if self.covariance == "diag":
            covs = torch.diag_embed(torch.diagonal(covs, dim1=-2, dim2=-1))
        eye = torch.eye(D, dtype=torch.float64)
        covs = covs + self.reg_covar * eye

        trans = torch.zeros(G, S, S, dtype=torch.float64)
        start = 0
        for c in constraint:
            lab = labels[start:start + c.shape[0]]
            if c.shape[0] > 1:
                trans.index_put_((c[1:], lab[:-1], lab[1:]), torch.ones(c.shape[0] - 1, dtype=torch.float64), accumulate=True)
            start += c.shape[0]
        occ = torch.zeros(G, S, dtype=torch.float64).index_put_((g_all, labels), torch.ones(len(labels), dtype=torch.float64), accumulate=True)
        prior_mask, trans_mask = self._structure()
        P, A = prior_mask.double(), trans_mask.double()
        self.transition_ = _normalise_rows(trans + A, A)
        self.prior_ = _normalise_rows(occ + P, P)
        self.speech_mean_, self.motion_mean_ = means[:, :ds].contiguous(), means[:, ds:].contiguous()
        self.speech_cov_, self.motion_cov_ = covs[:, :ds, :ds].contiguous(), covs[:, ds:, ds:].contiguous()
        self.mean_posture_ = X[:, ds:].mean(0)
        self.motion_mean_prior_ = self.motion_mean_.clone()

    def _flat_start(self, constraint, motion) -> torch.Tensor:
        """``(N,)`` the chain state of every frame by uniform segmentation (-1 off the chains):
        each run of a constraint with a chain is cut into ``len(chain)`` equal phases, of time or
        of the oscillation phase (``segmentation``)."""
        chains = self._chains()
        runs = []  # (sequence, start, end, constraint) of every run on a chain
        for i, c in enumerate(constraint):
            bounds = [0, *(torch.nonzero(torch.diff(c)).flatten() + 1).tolist(), c.shape[0]]
            runs += [(i, a, b, int(c[a])) for a, b in itertools.pairwise(bounds) if chains[int(c[a])]]
        axis = {}
        if self.segmentation == "phase":  # the principal axis of each constraint's motion about its runs' means
            for g in {r[3] for r in runs}:
                X = torch.cat([_centred(motion[i][a:b]) for i, a, b, h in runs if h == g])
                axis[g] = torch.linalg.eigh(X.T @ X)[1][:, -1]
        out = [torch.full_like(c, -1) for c in constraint]
        for i, a, b, g in runs:
            K, n = len(chains[g]), b - a
            if g in axis and n >= 3:
                y = _centred(motion[i][a:b]) @ axis[g]
                v = torch.gradient(y)[0]
                angle = torch.atan2(-v / v.std().clamp_min(1e-12), y / y.std().clamp_min(1e-12))
                k = (torch.remainder(angle, 2 * math.pi) * (K / (2 * math.pi))).long().clamp(max=K - 1)
            else:
                k = K * torch.arange(n) // n
            out[i][a:b] = torch.tensor(chains[g])[k]
        return torch.cat(out)

    # ----------------------------------------------------------------------------------- EM
    def _emission(self, batch: _Batch, params: dict, with_motion: bool) -> torch.Tensor:
        log_b = batch.speech @ quadratic_weights(params["speech_mean_"], params["speech_chol"], batch.speech_ref)
        if with_motion:
            log_b += batch.motion @ quadratic_weights(params["motion_mean_"], params["motion_chol"], batch.motion_ref)
        return log_b.view(*batch.shape, -1)

    def _device_params(self) -> dict:
        dev = self._device
        p = {name: getattr(self, name).to(dev) for name in _PARAMS}
        p["speech_chol"] = _cholesky(p["speech_cov_"], "speech")
        p["motion_chol"] = _cholesky(p["motion_cov_"], "motion")
        return p

    def _empty_summaries(self, ds: int, dm: int) -> dict[str, torch.Tensor]:
        G, S = self.n_constraints, self.n_states
        z = lambda *shape: torch.zeros(*shape, dtype=torch.float64, device=self._device)
        return {"log_likelihood": z(()), "n_frames": z(()), "start": z(G, S), "occupancy": z(G, S),
                "xi": z(G, S, S), "speech_sum": z(S, ds), "speech_sq": z(S, ds, ds),
                "motion_sum": z(S, dm), "motion_sq": z(S, dm, dm)}

    @staticmethod
    def _moments(feat: torch.Tensor, ref: torch.Tensor, gamma: torch.Tensor, centre: torch.Tensor):
        """``sum_n gamma_ns (x_n - c_s)`` and ``sum_n gamma_ns (x_n - c_s)(x_n - c_s)^T`` from the
        quadratic features of ``x`` about ``ref``: one ``(S, N) @ (N, F)`` matmul, then an exact
        shift from ``ref`` to the centres (the current means, the same on every shard)."""
        S, D = centre.shape
        m = gamma.T @ feat  # (S, F): sum g y_i y_j (i <= j), sum g y, sum g
        i, j = torch.triu_indices(D, D, device=feat.device)
        yy = feat.new_zeros(S, D, D)
        yy[:, i, j] = m[:, : len(i)]
        yy[:, j, i] = m[:, : len(i)]
        y1, w = m[:, len(i):len(i) + D], m[:, -1]
        d = centre - ref  # the centre in y coordinates
        first = y1 - w[:, None] * d
        outer = y1[:, :, None] * d[:, None, :]
        second = yy - outer - outer.transpose(1, 2) + w[:, None, None] * d[:, :, None] * d[:, None, :]
        return first, second

    def _summarize_batches(self, batches: list[_Batch]) -> float:
        params = self._device_params()
        if self.summaries_ is None:
            self.summaries_ = self._empty_summaries(params["speech_mean_"].shape[1], params["motion_mean_"].shape[1])
        st = self.summaries_
        total = 0.0
        for batch in batches:
            fb = forward_backward(self._emission(batch, params, True), batch.constraint, batch.lengths,
                                  params["prior_"], params["transition_"])
            # gamma is zero in the padding, so padded rows add nothing to any statistic
            B, T = batch.shape
            gamma = fb.gamma.reshape(B * T, -1)
            ll = fb.log_likelihood.sum()
            total += float(ll)
            st["log_likelihood"] += ll
            st["n_frames"] += batch.lengths.sum()
            G = self.n_constraints
            st["start"] += torch.nn.functional.one_hot(batch.constraint[:, 0], G).to(gamma).T @ fb.gamma[:, 0]
            st["occupancy"] += torch.nn.functional.one_hot(batch.constraint.reshape(-1), G).to(gamma).T @ gamma
            st["xi"] += fb.xi
            for name in ("speech", "motion"):
                first, second = self._moments(getattr(batch, name), getattr(batch, f"{name}_ref"), gamma,
                                              params[f"{name}_mean_"])
                st[f"{name}_sum"] += first
                st[f"{name}_sq"] += second
        if not math.isfinite(total):
            raise FloatingPointError("non-finite log-likelihood in the E-step")
        return total

    def summarize(self, speech, motion, constraint) -> float:
        """E-step on some sequences: add their sufficient statistics to ``summaries_``.

        The statistics (posterior counts, expected transitions per constraint, and moments centred
        on the current means, all float64) are additive: summarising shards one after another, or
        summing the ``summaries_`` of several copies of the model, gives the same
        :meth:`from_summaries` update as summarising everything at once.

        Returns:
            the log-likelihood of these sequences under the current parameters.
        """
        self._check_fitted()
        _, s, m, c = self._sequences(speech, motion, constraint, need_motion=True)
        return self._summarize_batches(self._batches(s, m, c))

    def from_summaries(self) -> None:
        """M-step from ``summaries_`` (then cleared).

        Priors and transitions are the normalised expected counts (zeros of the structure stay
        zero); a constraint that never starts a sequence takes its occupancy as prior, and a
        transition row without counts takes the row pooled over constraints. Means and covariances
        are the posterior-weighted moments plus ``reg_covar`` on the diagonal. A state with less
        than one frame of posterior mass is re-seeded by splitting the heaviest state with the same
        constraint pattern along its principal axes.
        """
        self._check_fitted()
        if self.summaries_ is None:
            raise RuntimeError("from_summaries() needs summarize() first")
        st = {k: v.detach().to("cpu", torch.float64) for k, v in self.summaries_.items()}
        self.summaries_ = None
        prior_mask, trans_mask = (m.double() for m in self._structure())
        occ = st["occupancy"]
        weight = occ.sum(0)
        prior = _normalise_rows(st["start"], prior_mask, occ, occ.sum(0, keepdim=True), self.prior_)
        transition = _normalise_rows(st["xi"], trans_mask, st["xi"].sum(0, keepdim=True), self.transition_)
        diag = self.covariance == "diag"
        ds, cs = _cov_update(st["speech_sum"], st["speech_sq"], weight, self.reg_covar, diag)
        dm, cm = _cov_update(st["motion_sum"], st["motion_sq"], weight, self.reg_covar, diag)
        sm, mm = self.speech_mean_ + ds, self.motion_mean_ + dm
        if self.mean_prior > 0:
            mm, cm = self._apply_mean_prior(mm, cm, weight)
        full = weight >= _EMPTY
        if full.any():
            self.mean_posture_ = (weight[full, None] * mm[full]).sum(0) / weight[full].sum()
        # states without data keep their previous emissions until re-seeded
        keep = ~full
        sm[keep], mm[keep] = self.speech_mean_[keep], self.motion_mean_[keep]
        cs[keep], cm[keep] = self.speech_cov_[keep], self.motion_cov_[keep]
        self.prior_, self.transition_ = prior, transition
        self.speech_mean_, self.speech_cov_, self.motion_mean_, self.motion_cov_ = sm, cs, mm, cm
        self._n_reseeded = self._reseed(weight)

    def _exclusive(self) -> torch.Tensor:
        """``(S,)`` bool: the states reserved for one constraint."""
        return ~self._allowed().all(0)

    def _prior_states(self) -> torch.Tensor:
        """``(S,)`` bool: the states whose motion mean ``mean_prior`` holds (the exclusive ones)."""
        return self._exclusive() if self.mean_prior > 0 else torch.zeros(self.n_states, dtype=torch.bool)

    def _apply_mean_prior(self, mean: torch.Tensor, cov: torch.Tensor, weight: torch.Tensor):
        """The MAP update of the prior states from their ML mean and covariance (about that mean):
        ``mean - f d`` and ``cov + f d d^T`` with ``d = mean - m0``, ``f = kappa / (kappa + w)``
        (``f = 1`` for ``kappa = inf``), which is the update in the class docstring rewritten."""
        held = self._prior_states()
        d = mean[held] - self.motion_mean_prior_[held]
        w = weight[held].clamp_min(1e-300)
        f = torch.ones_like(w) if math.isinf(self.mean_prior) else self.mean_prior / (self.mean_prior + w)
        outer = d[:, :, None] * d[:, None, :]
        if self.covariance == "diag":
            outer = torch.diag_embed(torch.diagonal(outer, dim1=-2, dim2=-1))
        mean, cov = mean.clone(), cov.clone()
        mean[held] = self.motion_mean_prior_[held] if math.isinf(self.mean_prior) else mean[held] - f[:, None] * d
        cov[held] = cov[held] + f[:, None, None] * outer
        return mean, cov

    def _log_mean_prior(self) -> float:
        """``-kappa/2 sum_s (mu_s - m0_s)^T cov_s^-1 (mu_s - m0_s)`` over the prior states: the log
        prior of the current means up to a constant (0 without a prior, and for ``kappa = inf``,
        whose means never leave ``m0``)."""
        if not 0 < self.mean_prior < math.inf:
            return 0.0
        held = self._prior_states()
        d = (self.motion_mean_[held] - self.motion_mean_prior_[held])[..., None]
        z = torch.linalg.solve_triangular(torch.linalg.cholesky(self.motion_cov_[held]), d, upper=False)
        return -0.5 * self.mean_prior * float((z ** 2).sum())

    def _reseed(self, weight: torch.Tensor) -> int:
        """Split heavy states into the empty ones; returns how many were re-seeded. Chain states
        (``left_to_right``) have a place in their chain, and the states under ``mean_prior`` are
        held at theirs: they are neither split nor re-seeded."""
        allowed = self._allowed()
        weight = weight.clone()
        fixed = self._exclusive() & (self.left_to_right or self.mean_prior > 0)
        count = 0
        for s in torch.nonzero(weight < _EMPTY).flatten().tolist():
            same = (allowed == allowed[:, s:s + 1]).all(0) & (weight >= 2 * _EMPTY) & ~fixed
            if fixed[s] or not same.any():
                continue
            count += 1
            k = int(torch.where(same, weight, torch.full_like(weight, -1.0)).argmax())
            for mean, cov in ((self.speech_mean_, self.speech_cov_), (self.motion_mean_, self.motion_cov_)):
                lam, vec = torch.linalg.eigh(cov[k])
                mean[s] = mean[k] + lam[-1].clamp_min(0).sqrt() * vec[:, -1]
                cov[s] = cov[k]
            self.prior_[:, k] /= 2
            self.prior_[:, s] = self.prior_[:, k]
            self.transition_[:, :, k] /= 2
            self.transition_[:, :, s] = self.transition_[:, :, k]
            self.transition_[:, s, :] = self.transition_[:, k, :]
            weight[k] /= 2
            weight[s] = weight[k]
            # the empty state's own old mass is overwritten: renormalise
            self.prior_ /= self.prior_.sum(-1, keepdim=True)
            self.transition_ /= self.transition_.sum(-1, keepdim=True)
        return count

    def fit(self, speech, motion, constraint, warm_start: bool = False) -> ConstrainedDBN:
        """Train by EM on full observations (speech, motion and constraint observed).

        Args:
            speech: list of ``(T_i, Ds)`` tensors (or one tensor).
            motion: list of ``(T_i, Dm)`` tensors.
            constraint: list of ``(T_i,)`` long tensors (or one int/label per sequence).
            warm_start: continue from the current parameters instead of re-initialising.

        Returns:
            self, with ``history_``, ``n_iter_`` and ``converged_`` set.
        """
        warm = warm_start and self.fitted
        _, s, m, c = self._sequences(speech, motion, constraint, need_motion=True, fixed_dims=warm)
        if not warm:
            self._initialize(s, m, c)
        return self._em(self._batches(s, m, c), sum(x.shape[0] for x in s))

    def _em(self, batches: list[_Batch], n_frames: int, reduce=None) -> ConstrainedDBN:
        """The EM loop of :meth:`fit` on prepared batches. ``reduce(summaries_)``, when given, runs
        between every E-step and M-step and returns the log-likelihood the stopping rule uses:
        :func:`torchgesture.distributed.fit_distributed` sums the statistics of all ranks there
        (``n_frames`` is then the total over the ranks)."""
        from tqdm.auto import tqdm

        self.history_, self.converged_, self.n_iter_ = [], False, 0
        self.summaries_ = None
        bar = tqdm(range(self.max_iter), desc="EM", unit="it", disable=not self.verbose)
        reseeded = False
        for _ in bar:
            ll = self._summarize_batches(batches)
            if reduce is not None:
                ll = reduce(self.summaries_)
            ll += self._log_mean_prior()  # of the parameters the E-step used, before the M-step
            self.from_summaries()
            self.history_.append(ll)
            self.n_iter_ += 1
            bar.set_postfix(ll_per_frame=f"{ll / n_frames:.4f}")
            # a re-seed may lower the likelihood once; that is no sign of convergence
            if len(self.history_) > 1 and not reseeded and (ll - self.history_[-2]) / n_frames < self.tol:
                self.converged_ = True
                break
            reseeded = self._n_reseeded > 0
        bar.close()
        return self

    def log_likelihood(self, speech, motion, constraint) -> float:
        """Total log-likelihood (natural log) of sequences under the model."""
        self._check_fitted()
        _, s, m, c = self._sequences(speech, motion, constraint, need_motion=True)
        params = self._device_params()
        total = 0.0
        for batch in self._batches(s, m, c):
            fb = forward_backward(self._emission(batch, params, True), batch.constraint, batch.lengths,
                                  params["prior_"], params["transition_"], backward=False)
            total += float(fb.log_likelihood.sum())
        return total

    # ------------------------------------------------------------------------------ synthesis
    def synthesize(self, speech, constraint, speaking=None, method: str = "viterbi",
                   smoothing: float | None = None, fps: float | None = None, seed: int | None = None,
                   speech_weight: float = 1.0, min_duration: float = 0.0):
        """Motion from speech and the constraint (motion hidden).

        Each run of speaking frames is an independent sequence; the posterior over states given
        the speech alone (the motion is marginalised out, which the block-diagonal emission makes
        exact) gives the motion:

        * ``method="viterbi"`` (default): the motion mean of the most likely state path —
          piecewise constant until smoothed, but it keeps the amplitude of the states a gesture
          passes through;
        * ``method="mmse"``: the posterior-mean motion ``sum_s gamma_t(s) mu_s``, the minimum
          mean-squared-error estimate; averaging the states flattens the gestures (measured in
          ``docs/results.md``: fewer of the constrained gesture are found in it);
        * ``method="sample"``: the motion means of a state path drawn from the posterior
          (:func:`~torchgesture.dbn.sample_paths`, seeded by ``seed``): it keeps the switching
          rate of the learned transitions, which the single most likely path does not.

        ``speech_weight`` is an HTS-style stream weight: the speech log-densities are multiplied by
        it before decoding (``P(speech | H)^w``), so ``w < 1`` lets the constraint's transitions
        steer the state path more and ``w = 0`` follows the transitions alone. It changes only
        the synthesis, not the trained model; ``docs/dbn.md`` records what it does to the
        constraint fidelity (it does not reach the issue's goals).

        ``min_duration = f > 0`` makes the decoded path stay in every exclusive state ``s`` of a
        constraint ``g`` for at least ``d = floor(f / (1 - A[g, s, s]))`` frames, a fraction of the
        learned mean stay (at most 60): each such state is expanded into ``d`` sub-states sharing
        its emission (:func:`~torchgesture.dbn.expand_durations`, which keeps the mean stay), so
        a path that enters a gesture's chain (``left_to_right``) must traverse it (it did not
        raise the constraint fidelity, ``docs/dbn.md``).

        With ``deltas`` the decoded states give every frame a static and a delta mean and
        variance (``mmse``: the posterior's precision-weighted means, so that the trajectory
        maximises the expected log-likelihood) and :func:`~torchgesture.dbn.mlpg` turns them into
        one smooth trajectory per sequence.

        Silent frames (``speaking`` False) take the average training posture (with ``deltas``,
        loosely: the states' mean variance, so the trajectory eases in and out of it). The result
        is converted back through ``motion_norm`` (if any) and smoothed by :func:`slerp_smooth`.

        Args:
            speech: ``(T, Ds)`` tensor or a list of them.
            constraint: per sequence a ``(T,)`` long tensor, an int, or a label.
            speaking: per sequence a ``(T,)`` bool tensor (``None``: all frames speak).
            method: ``"viterbi"``, ``"mmse"`` or ``"sample"``.
            smoothing: slerp filter time constant in seconds; ``None`` means
                :data:`~torchgesture.dbn.DEFAULT_SMOOTHING` (0.03 s) when a frame rate is known
                (``fps`` or the model's), else no smoothing; ``0`` disables.
            fps: frame rate of the speech features (default: the model's).
            seed: seeds ``method="sample"`` (default: the model's ``seed``).
            speech_weight: stream weight ``w >= 0`` of the speech log-densities (default 1, the
                model's own posterior).
            min_duration: minimum stay in the exclusive states as a fraction ``>= 0`` of their
                learned mean stay (default 0: the model's own geometric durations).

        Returns:
            ``(T, Dm)`` float32 (a list of them for a list input).
        """
        self._check_fitted()
        if method not in ("mmse", "viterbi", "sample"):
            raise ValueError(f"method must be 'viterbi', 'mmse' or 'sample', got {method!r}")
        if not (math.isfinite(speech_weight) and speech_weight >= 0):
            raise ValueError(f"speech_weight must be finite and >= 0, got {speech_weight}")
        if not (math.isfinite(min_duration) and min_duration >= 0):
            raise ValueError(f"min_duration must be finite and >= 0, got {min_duration}")
        single, s_list, _, c_list = self._sequences(speech, None, constraint, need_motion=False)
        if speaking is None:
            sp_list = [torch.ones(x.shape[0], dtype=torch.bool) for x in s_list]
        else:
            sp_list = [speaking] if isinstance(speaking, torch.Tensor) and single else list(speaking)
            if len(sp_list) != len(s_list):
                raise ValueError(f"{len(s_list)} speech sequences but {len(sp_list)} speaking masks")
            sp_list = [torch.as_tensor(m, dtype=torch.bool) for m in sp_list]
            for i, (m, x) in enumerate(zip(sp_list, s_list)):
                if m.shape != (x.shape[0],):
                    raise ValueError(f"speaking mask {i} must be ({x.shape[0]},), got shape {tuple(m.shape)}")
        fps = fps or self.fps
        if smoothing is None:
            smoothing = DEFAULT_SMOOTHING if fps else 0.0
        dm = self._static_dim(self.motion_mean_.shape[1])
        if smoothing > 0 and (not fps or dm % 3):
            raise ValueError("slerp smoothing needs a frame rate (fps=) and Euler triplets (motion dimension % 3 == 0); "
                             "pass smoothing=0 to disable it")

        segs, seg_s, seg_c = [], [], []
        for i, (x, c, m) in enumerate(zip(s_list, c_list, sp_list)):
            edges = torch.diff(torch.cat([torch.zeros(1, dtype=torch.int8), m.to(torch.int8), torch.zeros(1, dtype=torch.int8)]))
            for a, b in zip(torch.nonzero(edges == 1).flatten().tolist(), torch.nonzero(edges == -1).flatten().tolist()):
                segs.append((i, a, b))
                seg_s.append(x[a:b])
                seg_c.append(c[a:b])
        # per frame the motion emission's mean and (with deltas) its variance; silent frames hold
        # the average posture, loosely (the states' mean variance) so that MLPG eases into it
        var_all = torch.diagonal(self.motion_cov_, dim1=-2, dim2=-1) if self.deltas else None
        outputs = [self.mean_posture_.expand(x.shape[0], -1).clone() for x in s_list]
        variances = [var_all.mean(0).expand(x.shape[0], -1).clone() for x in s_list] if self.deltas else None
        generator = torch.Generator().manual_seed(self.seed if seed is None else seed)
        if segs:
            params = self._device_params()
            prior, transition, states = params["prior_"], params["transition_"], None
            min_frames = self._min_frames(min_duration)
            if bool((min_frames > 1).any()):
                prior, transition, states = (x.to(self._device) for x in expand_durations(prior, transition, min_frames))
            means = params["motion_mean_"] if states is None else params["motion_mean_"][states]
            if self.deltas:
                var = var_all.to(means) if states is None else var_all.to(means)[states]
            for batch in self._batches(seg_s, None, seg_c):
                log_b = self._emission(batch, params, with_motion=False) * speech_weight
                if states is not None:
                    log_b = log_b[..., states]
                if method == "mmse":
                    gamma = forward_backward(log_b, batch.constraint, batch.lengths, prior, transition).gamma
                    if self.deltas:  # MLPG of the expected log-likelihood under the state posterior
                        precision = gamma @ (1.0 / var)
                        motion, motion_var = (gamma @ (means / var)) / precision, 1.0 / precision
                    else:
                        motion = gamma @ means
                else:
                    path = (viterbi(log_b, batch.constraint, batch.lengths, prior, transition)[0] if method == "viterbi"
                            else sample_paths(log_b, batch.constraint, batch.lengths, prior, transition, generator))
                    motion = means[path]
                    motion_var = var[path] if self.deltas else None
                for b, j in enumerate(batch.order):
                    i, a, e = segs[j]
                    outputs[i][a:e] = motion[b, : e - a].cpu()
                    if self.deltas:
                        variances[i][a:e] = motion_var[b, : e - a].cpu()
        if self.deltas:
            outputs = [mlpg(m[:, :dm], v[:, :dm], m[:, dm:], v[:, dm:]) for m, v in zip(outputs, variances)]
        result = []
        for out in outputs:
            if self.motion_norm is not None:
                out = self.motion_norm.inverse_transform(out.float()).double()
            if smoothing > 0:
                out = slerp_smooth(out, fps, smoothing)
            result.append(out.float())
        return result[0] if single else result

    def _min_frames(self, fraction: float) -> torch.Tensor:
        """``(S,)`` minimum stay of every state for ``synthesize(min_duration=fraction)``: the
        fraction of the learned mean stay ``1 / (1 - A[g, s, s])`` of each exclusive state under
        its own constraint, at least 1 and at most :data:`_MAX_MIN_FRAMES`; 1 for shared states."""
        out = torch.ones(self.n_states, dtype=torch.long)
        if fraction > 0:
            for g, block in enumerate(self._chains()):
                for s in block:
                    stay = 1.0 / max(1.0 - float(self.transition_[g, s, s]), 1e-12)
                    out[s] = min(max(1, math.floor(fraction * stay)), _MAX_MIN_FRAMES)
        return out

    # ---------------------------------------------------------------------------- persistence
    def _config(self) -> dict:
        return {"n_states": self.n_states, "n_constraints": self.n_constraints, "covariance": self.covariance,
                "seed": self.seed, "max_iter": self.max_iter, "tol": self.tol, "reg_covar": self.reg_covar,
                "exclusive_states": dict(self.exclusive_states), "left_to_right": self.left_to_right,
                "segmentation": self.segmentation, "mean_prior": self.mean_prior, "deltas": self.deltas, "batch_frames": self.batch_frames, "region": self.region, "constraint_labels": self.constraint_labels, "fps": self.fps}

    def save(self, path: str | os.PathLike) -> None:
        """Write parameters and metadata to a torch file (atomically: temp file, then ``os.replace``)."""
        self._check_fitted()
        path = Path(path)
        payload = {
            "format": _FORMAT, "version": _VERSION, "config": self._config(),
            "params": {name: getattr(self, name).clone() for name in _PARAMS + _OPTIONAL if hasattr(self, name)},
            "motion_norm": None if self.motion_norm is None else self.motion_norm.to_dict(),
            "fit": {"history": list(self.history_), "n_iter": getattr(self, "n_iter_", 0),
                    "converged": getattr(self, "converged_", False)},
        }
        save_checkpoint(path, payload)

    @classmethod
    def load(cls, path: str | os.PathLike) -> ConstrainedDBN:
        """Read a model written by :meth:`save`.

        Raises:
            FormatError: not such a file, or an incompatible version.
        """
        path = Path(path)
        payload = load_checkpoint(path, _FORMAT, _VERSION)
        config = payload["config"]
        try:
            norm = None if payload["motion_norm"] is None else ZNorm.from_dict(payload["motion_norm"])
        except ValueError as err:
            raise FormatError(path, f"motion_norm: {err}") from None
        model = cls(**config, motion_norm=norm)
        missing = [n for n in _PARAMS if n not in payload["params"]]
        if missing:
            raise FormatError(path, f"missing parameters: {', '.join(missing)}")
        for name in _PARAMS + _OPTIONAL:
            if name in payload["params"]:
                setattr(model, name, payload["params"][name].double())
        fit = payload["fit"]
        model.history_, model.n_iter_, model.converged_ = list(fit["history"]), int(fit["n_iter"]), bool(fit["converged"])
        return model
