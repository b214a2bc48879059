"""Sharded retrieval: one fitted :class:`~torchgesture.retrieval.GestureRetriever` over a corpus
split across processes, GPUs or nodes with Lightning, giving the same detections as one process.

The expensive part of retrieval, scoring a session (reduction, prefilter, multi-scale DTAK), is
independent per session; the decision (the threshold) needs every session's candidates. So:

1. the retriever is fitted once, in the calling process, and reaches every rank as plain pickle
   bytes (:class:`RetrievalModule`; rank 0's bytes are broadcast again once the process group is
   up, so ranks that were started as separate scripts and fitted their own still use rank 0's);
2. each rank scores its share of the sessions (:class:`BalancedSessionSampler`: longest first,
   each to the rank with the fewest frames so far) in ``Trainer.predict``;
   :meth:`RetrievalModule.predict_step` returns a session's suppressed candidates *before* the
   threshold (:meth:`GestureRetriever.candidates`) with its frame counts;
3. one ``all_gather_object`` at the end of the epoch gives every rank every session's
   candidates; the threshold is then fitted exactly as one process fits it (cross-validated on
   the tune sessions, else given, else the examples-only default) and applied.

:func:`retrieve_sharded` does all three and equals ``retriever.retrieve(...)`` (after
``retriever.fit_threshold(tune)`` when ``tune`` is given); :func:`gather_candidates` stops after
step 3's gather. ``docs/models.md`` ("Sharded retrieval") has the launch recipes (several GPUs,
several nodes, torchrun, SLURM), the measurements and the caveats.
"""
from __future__ import annotations

import copyreg
import datetime
import io
import logging
import math
import os
import pickle
import shutil
import tempfile
import time
import warnings
import zipfile
from collections.abc import Iterable, Iterator, Mapping, Sequence

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import BasePredictionWriter
from torch import nn

from .errors import FormatError
from .io.session import Corpus
from .io.spans import Span
from .retrieval import GestureRetriever, ThresholdFit, apply_threshold

__all__ = ["SessionCandidates", "SessionDataset", "BalancedSessionSampler", "balanced_shards", "session_frames",
           "RetrievalModule", "gather_candidates", "global_rank", "fit_threshold_gathered", "retrieve_sharded",
           "STRATEGIES"]

#: ``strategy`` values (see :func:`gather_candidates`). Not ``ddp_fork``: once the fit has run
#: torch's OpenMP threads, GNU OpenMP terminates a forked child.
STRATEGIES = ("auto", "ddp", "ddp_spawn")
_START_METHODS = {"ddp": "popen", "ddp_spawn": "spawn"}
_LOGGERS = ("lightning.pytorch", "lightning.fabric")
# Lightning 2.6 still calls a torch pytree API that torch 2.13 deprecates, once per batch; harmless
_PYTREE_WARNING = r".*isinstance\(treespec, LeafSpec\)"


class SessionCandidates:
    """One scored session, as a rank sends it to the others.

    Attributes:
        session: the session name.
        candidates: its suppressed, scored candidate spans before the threshold
            (:meth:`GestureRetriever.candidates`), sorted by start.
        n_frames: frames of the original stream; ``kept_frames``: after the temporal reduction.
        fps: the stream's frame rate.
        rank: the global rank that scored it; ``seconds``: how long that took there.
        error: ``None``, or ``(kind, message, path, line)`` of what went wrong (re-raised on every
            rank after the gather).

    A plain class, not a dataclass: Lightning moves predictions to the CPU by recursing into
    dataclasses, and refuses frozen ones such as :class:`~torchgesture.io.Span`.

    >>> SessionCandidates("a", (), n_frames=300, kept_frames=120, fps=30.0, rank=1, seconds=0.5).duration
    10.0
    """

    __slots__ = ("session", "candidates", "n_frames", "kept_frames", "fps", "rank", "seconds", "error")

    def __init__(self, session: str, candidates: tuple[Span, ...], n_frames: int, kept_frames: int, fps: float,
                 rank: int, seconds: float, error: tuple[str, str, str | None, int | None] | None = None):
        self.session, self.candidates = session, tuple(candidates)
        self.n_frames, self.kept_frames = n_frames, kept_frames
        self.fps, self.rank, self.seconds, self.error = fps, rank, seconds, error

    @property
    def duration(self) -> float:
        """Seconds of the original stream (as :attr:`SessionScores.duration`)."""
        return self.n_frames / self.fps

    def __repr__(self) -> str:
        return (f"SessionCandidates({self.session!r}, {len(self.candidates)} candidate(s), {self.n_frames} frames, "
                f"rank {self.rank}{'' if self.error is None else ', error'})")


# ------------------------------------------------------------------------------ the shards


def balanced_shards(frames: Sequence[int], world_size: int) -> list[list[int]]:
    """Deal sessions to ranks so that every rank gets about the same number of frames.

    Longest first, each session goes to the rank with the fewest frames so far (the lowest rank
    on ties) — the greedy "longest processing time" rule, within 4/3 of the best possible
    maximum load. Within a rank the sessions stay longest first.

    Args:
        frames: frames of each session (the cost of scoring grows with them).
        world_size: number of ranks.

    Returns:
        ``world_size`` lists of indices into ``frames``.

    Raises:
        ValueError: ``world_size < 1``, or fewer sessions than ranks (a rank without a session
            would skip the epoch and its collective).

    >>> balanced_shards([100, 10, 10, 80, 100], 2)  # 180 and 120 frames
    [[0, 3], [4, 1, 2]]
    """
    if world_size < 1:
        raise ValueError(f"world_size must be at least 1, got {world_size}")
    if len(frames) < world_size:
        raise ValueError(f"cannot shard {len(frames)} session(s) over {world_size} ranks: every rank needs one "
                         "(use fewer devices)")
    order = sorted(range(len(frames)), key=lambda i: (-frames[i], i))
    load = [0] * world_size
    shards: list[list[int]] = [[] for _ in range(world_size)]
    for i in order:
        r = min(range(world_size), key=lambda k: (load[k], k))
        shards[r].append(i)
        load[r] += max(int(frames[i]), 1)  # an empty session still costs a step
    return shards


class BalancedSessionSampler(torch.utils.data.Sampler[int]):
    """The indices of one rank's sessions (:func:`balanced_shards`), longest first.

    Unlike ``DistributedSampler`` it balances frames, not counts, and never pads with duplicates:
    every session is scored exactly once, so ranks may step a different number of times (fine in
    ``predict``: there is no collective per step).

    >>> list(BalancedSessionSampler([100, 10, 10, 80, 100], num_replicas=2, rank=1))
    [4, 1, 2]
    """

    def __init__(self, frames: Sequence[int], num_replicas: int, rank: int):
        if not 0 <= rank < num_replicas:
            raise ValueError(f"rank must be in [0, {num_replicas}), got {rank}")
        self.indices = balanced_shards(frames, num_replicas)[rank]

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


class SessionDataset(torch.utils.data.Dataset):
    """Session names as a map-style dataset (item ``i`` is the name ``names[i]``).

    >>> SessionDataset(["a", "b"])[1]
    'b'
    """

    def __init__(self, names: Sequence[str]):
        self.names = list(names)

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, i: int) -> str:
        return self.names[i]


def _npz_frames(path) -> int | None:
    """The frame count in an NPZ's array header, without reading the arrays."""
    with zipfile.ZipFile(path) as z:
        for key in ("head", "hands", "poses"):
            if f"{key}.npy" in z.namelist():
                with z.open(f"{key}.npy") as f:
                    major, _ = np.lib.format.read_magic(f)
                    read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
                    shape = read(f)[0]
                    return int(shape[0]) if shape else None
    return None


def _bvh_frames(path) -> int | None:
    """The ``Frames: N`` line after ``MOTION`` (a BVH's hierarchy is a few kilobytes)."""
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            if line.strip().lower().startswith("frames:"):
                return int(line.split(":", 1)[1])
    return None


def session_frames(corpus: Corpus, names: Sequence[str]) -> list[int]:
    """Frames of each session, from the motion files' headers (BVH ``Frames:``, NPZ array shape),
    reading a whole file only when its header does not tell.

    >>> import tempfile
    >>> from pathlib import Path
    >>> from torchgesture.io.npz import write_npz
    >>> d = Path(tempfile.mkdtemp()); _ = write_npz(d / "a.npz", {"head": torch.zeros(7, 3)}, 30.0)
    >>> session_frames(Corpus(d), ["a"])
    [7]
    """
    from .io import read_motion

    out = []
    for name in names:
        path = corpus.path(name)
        try:
            n = _bvh_frames(path) if path.suffix.lower() == ".bvh" else _npz_frames(path)
        except (OSError, ValueError, zipfile.BadZipFile):
            n = None
        if n is None:  # a malformed file raises its FormatError here, naming it
            n = read_motion(path, profile=corpus.profile).n_frames
        out.append(n)
    return out


# ------------------------------------------------------------------------------ the retriever on every rank


def _reduce_corpus(c: Corpus):
    # a Corpus holds an lru_cache bound to itself, which does not pickle; every rank re-opens the
    # directory instead (it must be at the same path there) and checks it sees the same sessions
    return _open_corpus, (os.fspath(c.root), c.profile, c.names, c._load.cache_parameters()["maxsize"])


def _open_corpus(root: str, profile, names: list[str], cache_size: int) -> Corpus:
    c = Corpus(root, profile=profile, cache_size=cache_size)
    if c.names != names:
        raise FormatError(root, f"this rank sees {len(c)} session(s), the launching process saw {len(names)}; the "
                          "corpus must be the same directory (shared filesystem) on every node")
    return c


def _dumps(retriever: GestureRetriever) -> bytes:
    """The fitted retriever as pickle bytes, its per-session caches left out (ranks recompute
    exactly what they need; the reduction has no randomness)."""
    light = retriever.without_caches()
    buf = io.BytesIO()
    pickler = pickle.Pickler(buf, protocol=pickle.HIGHEST_PROTOCOL)
    pickler.dispatch_table = copyreg.dispatch_table.copy()
    pickler.dispatch_table[Corpus] = _reduce_corpus
    pickler.dump(light)
    return buf.getvalue()


class _OnDevice(nn.Module):
    """An aligner that runs on ``device`` (the torch DTAK backend on a GPU) and answers on CPU."""

    def __init__(self, aligner: nn.Module, device: torch.device):
        super().__init__()
        self.inner, self.device = aligner, device
        self.sigma, self.backend = aligner.sigma, getattr(aligner, "backend", "auto")
        self.warp_weight = getattr(aligner, "warp_weight", 1.0)

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor:
        return self.inner(*(t.to(self.device) for t in tensors)).cpu()


class RetrievalModule(L.LightningModule):
    """A fitted :class:`GestureRetriever` as a ``LightningModule`` whose ``predict_step`` scores
    one session.

    The retriever travels as pickle bytes (not as a submodule: Lightning would move its
    normaliser's buffers to the device, and its per-session caches are left behind); :meth:`setup`
    broadcasts rank 0's bytes to every rank, and each rank unpickles them once. On a GPU the
    DTAK runs there (torch backend), everything else on CPU.

    Args:
        retriever: a fitted retriever.
        contrast: override the retriever's ``contrast`` setting.
        quiet: silence Lightning's informational logging in processes it spawns.

    ``predict_step(name)`` returns a :class:`SessionCandidates`; an exception is returned in it
    (``error``) rather than raised, so that :func:`gather_candidates` can raise it on every rank
    instead of leaving the others waiting in the gather.
    """

    def __init__(self, retriever: GestureRetriever, contrast: bool | None = None, quiet: bool = False):
        super().__init__()
        retriever._check_fitted()
        self.payload = _dumps(retriever)
        self.contrast, self.quiet = contrast, quiet
        self._retriever: GestureRetriever | None = None

    def __getstate__(self) -> dict:
        state = super().__getstate__()
        state["_retriever"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        super().__setstate__(state)
        warnings.filterwarnings("ignore", message=_PYTREE_WARNING)  # a spawned rank's own filters
        if self.quiet:  # a spawned rank imports Lightning afresh, with its INFO messages on
            for name in _LOGGERS:
                logging.getLogger(name).setLevel(logging.WARNING)

    def setup(self, stage: str) -> None:
        self.payload = self.trainer.strategy.broadcast(self.payload, src=0)
        r = self._load()
        device = self.trainer.strategy.root_device  # the module itself is moved there only after setup
        if device.type != "cpu":
            r.aligner_ = _OnDevice(r.aligner_, device)

    def _load(self) -> GestureRetriever:
        r = pickle.loads(self.payload)
        # a plain attribute, not a registered submodule (which .to(device) and pickling would reach)
        object.__setattr__(self, "_retriever", r)
        return r

    @property
    def retriever(self) -> GestureRetriever:
        """The retriever this rank scores with (unpickled on first use)."""
        return self._load() if self._retriever is None else self._retriever

    def predict_step(self, name: str, batch_idx: int = 0) -> SessionCandidates:
        r, t0 = self.retriever, time.perf_counter()
        try:
            candidates = tuple(r.candidates(name, self.contrast))
            s = r.score_session(name, self.contrast)  # cached by candidates()
            return SessionCandidates(name, candidates, s.n_frames, len(s.reduction), s.fps, self.global_rank,
                                     time.perf_counter() - t0)
        except Exception as err:  # noqa: BLE001 - re-raised on every rank after the gather
            if isinstance(err, FormatError):
                error = ("format", err.message, err.path, err.line)
            else:
                error = (type(err).__name__, str(err), None, None)
            return SessionCandidates(name, (), 0, 0, math.nan, self.global_rank, time.perf_counter() - t0, error)
        finally:
            r.forget(name)  # memory stays one session's worth


class _SessionData(L.LightningDataModule):
    """The session names, each rank's share chosen by :class:`BalancedSessionSampler`."""

    def __init__(self, names: Sequence[str], frames: Sequence[int]):
        super().__init__()
        self.names, self.frames = list(names), list(frames)

    def predict_dataloader(self):
        sampler = BalancedSessionSampler(self.frames, self.trainer.world_size, self.trainer.global_rank)
        # one name per step; batches of one (not batch_size=None) so the prediction writer sees indices
        return torch.utils.data.DataLoader(SessionDataset(self.names), batch_size=1, sampler=sampler,
                                           collate_fn=_only)


def _only(batch: list[str]) -> str:
    return batch[0]


class _Gather(BasePredictionWriter):
    """At the end of the epoch, every rank gets every rank's :class:`SessionCandidates`; the
    local rank 0 also writes them to ``path`` (how a spawned rank answers its launcher)."""

    def __init__(self, path: str | None):
        super().__init__(write_interval="epoch")
        self.path, self.gathered = path, None

    def write_on_epoch_end(self, trainer, pl_module, predictions, batch_indices) -> None:
        local = list(predictions)
        if trainer.world_size > 1:
            parts: list = [None] * trainer.world_size
            torch.distributed.all_gather_object(parts, local)
        else:
            parts = [local]
        self.gathered = [rec for part in parts for rec in part]
        if self.path is not None and trainer.local_rank == 0:
            from .io._atomic import atomic_path

            with atomic_path(self.path) as tmp, open(tmp, "wb") as f:
                pickle.dump(self.gathered, f)


# ------------------------------------------------------------------------------ launching


def _external_launch(world_size: int) -> bool:
    """Whether a launcher (torchrun, SLURM, LSF) already started this job's processes."""
    from lightning.fabric.plugins.environments import LSFEnvironment, SLURMEnvironment, TorchElasticEnvironment

    if TorchElasticEnvironment.detect() or LSFEnvironment.detect():
        return True
    # as Lightning decides it: SLURM manages the ranks when it started one task per device
    return (SLURMEnvironment.detect() and SLURMEnvironment.job_name() not in ("bash", "interactive")
            and int(os.environ.get("SLURM_NTASKS", "0")) == world_size)


def _check_count(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _session_names(retriever: GestureRetriever, sessions: Iterable[str] | None) -> list[str]:
    corpus = retriever.corpus_
    names = corpus.names if sessions is None else list(sessions)
    missing = [n for n in dict.fromkeys(names) if n not in corpus]
    if missing:
        listed = ", ".join(corpus.names[:10]) + (", ..." if len(corpus) > 10 else "")
        raise FormatError(corpus.root, f"unknown session(s) {', '.join(missing)} (sessions: {listed})")
    return names


def gather_candidates(retriever: GestureRetriever, sessions: Iterable[str] | None = None, *,
                      contrast: bool | None = None, accelerator: str = "cpu", devices: int = 2, num_nodes: int = 1,
                      strategy: str = "auto", progress: bool = False, timeout: float = 1800.0,
                      process_group_backend: str | None = None) -> dict[str, SessionCandidates]:
    """Score sessions over ``devices × num_nodes`` ranks with ``Trainer.predict``; every rank
    returns every session's candidates.

    Args:
        retriever: a fitted :class:`GestureRetriever` (pickled to the ranks; left unchanged).
        sessions: the sessions to score (default: every session of its corpus); a name given
            twice is scored once.
        contrast: override the retriever's ``contrast`` setting.
        accelerator, devices, num_nodes: as ``lightning.Trainer`` (``"cpu"``, ``"gpu"``,
            ``"auto"``; ranks per node; nodes).
        strategy: ``"ddp_spawn"``: the ranks are started from here with torch.multiprocessing (the
            retriever is pickled to them; scripts and notebooks). ``"ddp"``: Lightning's script
            launcher — this process is rank 0 and the script is re-run once per other rank (each
            run fits its own retriever; rank 0's is the one used), or, under torchrun/SLURM, the
            processes the launcher created join. ``"auto"`` (default): ``"ddp"`` when torchrun,
            SLURM or LSF launched the job, else ``"ddp_spawn"``. (Not ``ddp_fork``: see
            :data:`STRATEGIES`.)
        progress: Lightning's progress bar (rank 0, over rank 0's sessions).
        timeout: seconds a collective may wait before the process group fails.
        process_group_backend: ``"gloo"`` / ``"nccl"`` (default: nccl on CUDA, else gloo).

    Returns:
        ``{session: SessionCandidates}`` in the order of ``sessions``.

    Raises:
        ValueError: ``devices``/``num_nodes`` not positive integers, an unknown ``strategy``, no
            sessions or fewer than ranks; :class:`~torchgesture.FormatError` for a session not in
            the corpus; the error of a session that failed on some rank, on every rank.
        RuntimeError: the retriever is not fitted.
    """
    devices, num_nodes = _check_count("devices", devices), _check_count("num_nodes", num_nodes)
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {', '.join(STRATEGIES)}, got {strategy!r}")
    retriever._check_fitted()
    names = list(dict.fromkeys(_session_names(retriever, sessions)))
    if not names:
        raise ValueError("no sessions to score")
    world = devices * num_nodes
    if len(names) < world:
        raise ValueError(f"cannot shard {len(names)} session(s) over {world} ranks ({devices} device(s) x "
                         f"{num_nodes} node(s)): every rank needs one; use fewer devices")
    frames = session_frames(retriever.corpus_, names)

    from lightning.pytorch.strategies import DDPStrategy

    if world == 1:
        strategy_obj = "auto"
    else:
        if strategy == "auto":
            strategy = "ddp" if _external_launch(world) else "ddp_spawn"
        strategy_obj = DDPStrategy(start_method=_START_METHODS[strategy], timeout=datetime.timedelta(seconds=timeout),
                                   process_group_backend=process_group_backend)
    workdir = tempfile.mkdtemp(prefix="torchgesture-retrieve-")
    writer = _Gather(os.path.join(workdir, "candidates.pkl"))
    levels = {n: logging.getLogger(n).level for n in _LOGGERS}
    # Lightning's script launcher sets this process's torch threads (and OMP_NUM_THREADS) to
    # cores / ranks; the caller gets its own back afterwards
    threads, omp = torch.get_num_threads(), os.environ.get("OMP_NUM_THREADS")
    try:
        if not progress:
            for n in _LOGGERS:
                logging.getLogger(n).setLevel(logging.WARNING)
        trainer = L.Trainer(accelerator=accelerator, devices=devices, num_nodes=num_nodes, strategy=strategy_obj,
                            logger=False, enable_checkpointing=False, enable_model_summary=False,
                            enable_progress_bar=progress, use_distributed_sampler=False, callbacks=[writer],
                            default_root_dir=workdir)
        module = RetrievalModule(retriever, contrast, quiet=not progress)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=_PYTREE_WARNING)
            trainer.predict(module, datamodule=_SessionData(names, frames), return_predictions=False)
        records = writer.gathered
        if records is None:  # the ranks ran in spawned processes: the local rank 0 left them here
            with open(writer.path, "rb") as f:
                records = pickle.load(f)
    finally:
        for n, level in levels.items():
            logging.getLogger(n).setLevel(level)
        torch.set_num_threads(threads)
        if omp is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = omp
        shutil.rmtree(workdir, ignore_errors=True)
    _raise_errors(records)
    by_name = {rec.session: rec for rec in records}
    if sorted(by_name) != sorted(names):  # cannot happen with the sampler; guards a silent loss
        raise RuntimeError(f"sharded scoring returned {len(by_name)} of {len(names)} sessions")
    return {n: by_name[n] for n in names}


def global_rank() -> int:
    """This process's rank in the initialised process group, 0 without one (the launching
    process of ``ddp_spawn``): the process that should write the results.

    >>> global_rank()
    0
    """
    dist = torch.distributed
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def _raise_errors(records: Sequence[SessionCandidates]) -> None:
    failed = [r for r in records if r.error is not None]
    if not failed:
        return
    first = failed[0]
    kind, message, path, line = first.error
    more = f" (and {len(failed) - 1} more session(s))" if len(failed) > 1 else ""
    where = f" [session {first.session}, rank {first.rank}]{more}"
    if kind == "format":
        raise FormatError(path, message + where, line=line)
    raise RuntimeError(f"{kind}: {message}{where}")


# ------------------------------------------------------------------------------ the decision


def fit_threshold_gathered(retriever: GestureRetriever, truth, gathered: Mapping[str, SessionCandidates],
                           sessions: Iterable[str] | None = None, n_folds: int = 3,
                           rule: str = "overlap") -> ThresholdFit:
    """:meth:`GestureRetriever.fit_threshold` on gathered candidates: the same folds, the same
    fit; sets ``retriever.threshold_fit_``.

    Args:
        retriever: the fitted retriever (its label, corpus; its ``threshold_fit_`` is set).
        truth: the annotations (spans or a CSV); only the target label counts.
        gathered: :func:`gather_candidates` output holding every annotated session.
        sessions: the fully annotated sessions; default: the sessions named in ``truth``.
        n_folds, rule: see :func:`~torchgesture.retrieval.fit_threshold`.
    """
    spans, names = retriever._tune_spans(truth, sessions)
    absent = [n for n in names if n not in gathered]
    if absent:
        raise ValueError(f"annotated session(s) {', '.join(absent)} were not scored (pass them to gather_candidates)")
    return retriever._fit_threshold_on(spans, {n: gathered[n].candidates for n in names},
                                       {n: gathered[n].duration for n in names}, n_folds, rule)


def retrieve_sharded(retriever: GestureRetriever, sessions: Iterable[str] | None = None, tune=None,
                     threshold: float | None = None, *, tune_sessions: Iterable[str] | None = None, n_folds: int = 3,
                     rule: str = "overlap", contrast: bool | None = None, accelerator: str = "cpu", devices: int = 2,
                     num_nodes: int = 1, strategy: str = "auto", progress: bool = False, timeout: float = 1800.0,
                     process_group_backend: str | None = None) -> list[Span]:
    """Detections of the retriever's gesture, scored over several ranks (:func:`gather_candidates`).

    The same detections as one process::

        if tune is not None and threshold is None:
            retriever.fit_threshold(tune, sessions=tune_sessions, n_folds=n_folds, rule=rule, contrast=contrast)
        retriever.retrieve(sessions, threshold, contrast)

    Args:
        retriever: a fitted :class:`GestureRetriever`; with ``tune`` its ``threshold_fit_`` is
            set, as :meth:`GestureRetriever.fit_threshold` sets it.
        sessions: sessions to search (default: every session), in output order.
        tune: annotations (spans or a CSV) of fully annotated sessions: the threshold is
            cross-validated on their candidates, gathered with the searched ones in one launch.
            Ignored when ``threshold`` is given.
        threshold: a fixed threshold (else the cross-validated one, else
            :attr:`GestureRetriever.decision_threshold`).
        tune_sessions, n_folds, rule: as :meth:`GestureRetriever.fit_threshold`.
        contrast, accelerator, devices, num_nodes, strategy, progress, timeout, process_group_backend: as
            :func:`gather_candidates`.

    Returns:
        spans (seconds, original stream) in session order, then by start; ``score`` = median
        DTAK. Every rank returns them.

    Example (a script; with ``strategy="ddp_spawn"`` guard it by ``if __name__ == "__main__":``)::

        r = GestureRetriever.default().fit("corpus/", "corpus/examples.csv", "nod", "head")
        detections = retrieve_sharded(r, tune="corpus/truth.csv", devices=8)      # 8 CPU processes
        detections = retrieve_sharded(r, accelerator="gpu", devices=4, num_nodes=2)  # 8 GPUs

    >>> import tempfile
    >>> from pathlib import Path
    >>> from torchgesture.io.npz import write_npz
    >>> d = Path(tempfile.mkdtemp()); g = torch.Generator().manual_seed(0)
    >>> t = torch.arange(900) / 30.0
    >>> nod = ((t % 10 > 2) & (t % 10 < 3)).float() * (2 * math.pi * (t % 10 - 2)).sin().abs() * 15
    >>> head = torch.stack([torch.zeros(900), nod + 0.2 * torch.randn(900, generator=g), torch.zeros(900)], 1)
    >>> _ = write_npz(d / "s1.npz", {"head": head}, 30.0)
    >>> r = GestureRetriever.default().fit(d, [Span(2, 3, "nod", "s1"), Span(12, 13, "nod", "s1")], "nod", "head")
    >>> retrieve_sharded(r, devices=1) == r.retrieve()
    True
    """
    retriever._check_fitted()
    names = _session_names(retriever, sessions)
    todo = list(names)
    if tune is not None and threshold is None:
        tune_spans, tuned = retriever._tune_spans(tune, tune_sessions)
        tune_sessions = tuned  # the checked list, so the CSV is read once here
        todo += [n for n in tuned if n not in set(names)]
    gathered = gather_candidates(retriever, todo, contrast=contrast, accelerator=accelerator, devices=devices,
                                 num_nodes=num_nodes, strategy=strategy, progress=progress, timeout=timeout,
                                 process_group_backend=process_group_backend)
    if tune is not None and threshold is None:
        fit_threshold_gathered(retriever, tune_spans, gathered, tune_sessions, n_folds, rule)
    t = retriever.decision_threshold if threshold is None else threshold
    return [d for n in names for d in apply_threshold(gathered[n].candidates, t)]
