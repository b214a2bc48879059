"""Scale-out: EM for the constrained DBN over several processes, GPUs or nodes.

**Distributed EM.** Every rank holds a shard of the training sequences. Each iteration, every
rank runs the E-step on its shard (the :meth:`~torchgesture.dbn.ConstrainedDBN.summarize`
statistics: posterior counts, expected transitions and moments centred on the current means, all
float64 and additive), one ``all_reduce(SUM)`` adds them up, and every rank runs the same M-step
(:meth:`~torchgesture.dbn.ConstrainedDBN.from_summaries`) on the same sums, so the parameters stay
identical everywhere and equal those of a single-process fit up to float64 summation order. The
stopping rule uses the total log-likelihood and frame count, so every rank stops at the same
iteration.

:func:`fit_distributed` runs inside an initialised ``torch.distributed`` process group (one per
rank, however it was launched); :func:`fit_with_fabric` launches the ranks with
``lightning.Fabric`` (``devices``, ``num_nodes``, ``strategy``) and calls it. See
``docs/models.md`` for running on several GPUs and nodes, and the caveats.
"""
from __future__ import annotations

import datetime
import pickle
from collections.abc import Callable, Sequence

import torch

from .dbn import ConstrainedDBN

__all__ = ["all_reduce_summaries", "broadcast_parameters", "fit_distributed", "fit_with_fabric", "shard_bounds"]

_INITS = ("full", "rank0")


def shard_bounds(lengths: Sequence[int], world_size: int) -> list[tuple[int, int]]:
    """Split sequences into ``world_size`` contiguous, non-empty blocks of about equal frames.

    Contiguous blocks keep the order: the shards concatenated in rank order are the original
    list, which is what makes ``init="full"`` match a single-process fit.

    Args:
        lengths: frames of each sequence.
        world_size: number of ranks.

    Returns:
        ``[(start, end), ...]``, one per rank (``end`` exclusive).

    Raises:
        ValueError: fewer sequences than ranks.

    >>> shard_bounds([100, 10, 10, 80, 100], 2)
    [(0, 3), (3, 5)]
    """
    n = len(lengths)
    if world_size < 1 or n < world_size:
        raise ValueError(f"cannot split {n} sequences over {world_size} ranks: every rank needs one")
    cum = torch.cumsum(torch.as_tensor(lengths, dtype=torch.float64), 0)
    bounds = [0]
    for k in range(1, world_size):
        # the block boundary after the sequence whose cumulative length is closest to k/world of the total
        b = int((cum - cum[-1] * k / world_size).abs().argmin()) + 1
        bounds.append(min(max(b, bounds[-1] + 1), n - (world_size - k)))
    bounds.append(n)
    return list(zip(bounds[:-1], bounds[1:]))


def _src(group) -> int:
    """The global rank of the group's rank 0 (the source of broadcasts and gathers)."""
    return 0 if group is None else torch.distributed.get_global_rank(group, 0)


def _comm_device(group) -> torch.device:
    """NCCL reduces CUDA tensors, gloo (and MPI) CPU ones."""
    if torch.distributed.get_backend(group) == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def all_reduce_summaries(summaries: dict[str, torch.Tensor], group=None) -> float:
    """Sum EM statistics over the ranks, in place, in float64 with one ``all_reduce``.

    Args:
        summaries: a :attr:`ConstrainedDBN.summaries_` dict (the same keys and shapes on every rank).
        group: the process group (default: the world).

    Returns:
        the total log-likelihood (``summaries["log_likelihood"]`` after the sum).
    """
    names = sorted(summaries)  # the same order on every rank
    device = _comm_device(group)
    flat = torch.cat([summaries[k].detach().reshape(-1).to(device, torch.float64) for k in names])
    torch.distributed.all_reduce(flat, op=torch.distributed.ReduceOp.SUM, group=group)
    start = 0
    for k in names:
        x = summaries[k]
        summaries[k] = flat[start:start + x.numel()].view(x.shape).to(x.device)
        start += x.numel()
    return float(summaries["log_likelihood"])


def _learned(model) -> dict[str, torch.Tensor]:
    # scikit-learn convention: learned attributes end in "_"
    return {k: v for k, v in vars(model).items() if k.endswith("_") and isinstance(v, torch.Tensor)}


def broadcast_parameters(model: ConstrainedDBN, group=None) -> None:
    """Give every rank the learned parameters of rank 0 (bit for bit)."""
    obj = [_learned(model) if torch.distributed.get_rank(group) == 0 else None]
    torch.distributed.broadcast_object_list(obj, src=_src(group), group=group)
    for k, v in obj[0].items():
        setattr(model, k, v.cpu())


def fit_distributed(model: ConstrainedDBN, speech, motion, constraint, *, init: str = "full",
                    warm_start: bool = False, group=None) -> ConstrainedDBN:
    """EM on this rank's shard, with the statistics all-reduced; call it on every rank.

    Every rank must pass a model built from the same arguments and at least one sequence. Input
    errors on any rank are raised on every rank (so none waits forever in a collective).

    Args:
        model: the :class:`~torchgesture.dbn.ConstrainedDBN` to train (in place); its ``device``
            is where this rank's E-step runs.
        speech, motion, constraint: this rank's sequences, as :meth:`ConstrainedDBN.fit`.
        init: ``"full"``: rank 0 gathers every shard and runs the k-means initialisation of
            :meth:`ConstrainedDBN.fit` on their concatenation in rank order, so the result equals
            a single-process fit on that list (up to summation order), at the cost of holding
            all the data on rank 0 once. ``"rank0"``: rank 0 initialises from its own shard (no
            gather; a different, still identical-on-every-rank, starting point).
        warm_start: continue from the current parameters (rank 0's, broadcast).
        group: the process group (default: the world).

    Returns:
        the model, fitted, with identical parameters on every rank.

    Raises:
        RuntimeError: no initialised process group.
        ValueError: bad input on some rank, ranks that disagree on the model or the feature
            dimensions, or an unknown ``init``.
    """
    dist = torch.distributed
    if not (dist.is_available() and dist.is_initialized()):
        raise RuntimeError("fit_distributed needs an initialised torch.distributed process group "
                           "(launch with fit_with_fabric, torchrun, or call torch.distributed.init_process_group)")
    if init not in _INITS:
        raise ValueError(f"init must be one of {', '.join(_INITS)}, got {init!r}")
    rank, world = dist.get_rank(group), dist.get_world_size(group)
    warm = warm_start and model.fitted
    try:
        _, s, m, c = model._sequences(speech, motion, constraint, need_motion=True, fixed_dims=warm)
        info = (None, s[0].shape[1], m[0].shape[1], sum(x.shape[0] for x in s), model._config())
    except ValueError as err:
        info = (str(err), None, None, 0, model._config())
    infos: list = [None] * world
    dist.all_gather_object(infos, info, group=group)
    errors = [f"rank {r}: {i[0]}" for r, i in enumerate(infos) if i[0] is not None]
    if errors:
        raise ValueError("distributed EM input: " + "; ".join(errors))
    if len({(i[1], i[2]) for i in infos}) > 1:
        raise ValueError("ranks disagree on the (speech, motion) dimensions: "
                         + ", ".join(f"rank {r}: {i[1:3]}" for r, i in enumerate(infos)))
    if any(i[4] != infos[0][4] for i in infos):
        raise ValueError("ranks hold models with different configurations; build them from the same arguments")
    n_frames = sum(i[3] for i in infos)

    if not warm:
        if init == "full":
            shards = [None] * world if rank == 0 else None
            dist.gather_object((s, m, c), shards, dst=_src(group), group=group)
            if rank == 0:
                model._initialize(*(sum((shard[j] for shard in shards), []) for j in range(3)))
        elif rank == 0:
            model._initialize(s, m, c)
    broadcast_parameters(model, group)

    verbose = model.verbose
    model.verbose = verbose and rank == 0  # one progress bar
    try:
        model._em(model._batches(s, m, c), n_frames, reduce=lambda st: all_reduce_summaries(st, group))
    finally:
        model.verbose = verbose
    # identical sums give identical M-steps on identical software; make it bitwise certain on
    # heterogeneous nodes too (different BLAS builds may round an eigendecomposition differently)
    broadcast_parameters(model, group)
    return model


def _fabric_worker(fabric, model: ConstrainedDBN, data, init: str) -> ConstrainedDBN:
    rank, world = fabric.global_rank, fabric.world_size
    if callable(data):
        speech, motion, constraint = data(rank, world)
    else:
        speech, motion, constraint = data
        a, b = shard_bounds([x.shape[0] for x in speech], world)[rank]
        speech, motion, constraint = speech[a:b], motion[a:b], constraint[a:b]
    device = model.device
    if fabric.device.type != "cpu":
        model.device = fabric.device
    try:
        fit_distributed(model, speech, motion, constraint, init=init)
    finally:
        model.device = device
    # plain pickle bytes: tensors sent through a multiprocessing queue (ddp_spawn) travel as
    # shared-memory handles, which die with this process before the launcher reads them
    return pickle.dumps(model)


def fit_with_fabric(model: ConstrainedDBN, data: tuple | Callable, *, accelerator: str = "cpu", devices=2,
                    num_nodes: int = 1, strategy: str = "ddp", init: str = "full",
                    timeout: float = 1800.0, process_group_backend: str | None = None) -> ConstrainedDBN:
    """Launch distributed EM with ``lightning.Fabric``: one rank per device, on every node.

    Args:
        model: the :class:`~torchgesture.dbn.ConstrainedDBN` to train (pickled to the ranks).
        data: ``(speech, motion, constraint)`` lists (each rank takes its block of
            :func:`shard_bounds`), or a picklable callable ``load_shard(rank, world_size)`` that
            returns that rank's ``(speech, motion, constraint)`` (so no rank reads all the data).
        accelerator, devices, num_nodes: as ``lightning.Fabric`` (``"cpu"``/``"cuda"``; devices
            per node; nodes).
        strategy: ``"ddp"`` (Lightning's default: this process is rank 0 and the script is
            re-run once per extra device; under ``torchrun``, SLURM or another launcher that
            created the processes, Fabric only joins them), ``"ddp_spawn"`` (the ranks are
            started with torch.multiprocessing from here: for notebooks and interactive use; not
            under an external launcher) or ``"ddp_fork"``.
        init: as :func:`fit_distributed`.
        timeout: seconds a collective may wait before the process group fails (a dead rank then
            ends the job instead of hanging it).
        process_group_backend: ``"gloo"`` / ``"nccl"`` (default: nccl for CUDA, else gloo).

    Returns:
        the fitted model, a copy (with ``ddp_spawn``: rank 0's; the object passed in is left as
        it was where the ranks ran in other processes).

    Example (two CPU processes, in a script guarded by ``if __name__ == "__main__":``)::

        model = fit_with_fabric(ConstrainedDBN(n_states=16, n_constraints=3), (speech, motion, constraint),
                                devices=2)
    """
    methods = {"ddp": "popen", "ddp_spawn": "spawn", "ddp_fork": "fork"}
    if strategy not in methods:
        raise ValueError(f"strategy must be one of {', '.join(methods)}, got {strategy!r}")
    if init not in _INITS:
        raise ValueError(f"init must be one of {', '.join(_INITS)}, got {init!r}")
    import lightning as L
    from lightning.fabric.strategies import DDPStrategy

    ddp = DDPStrategy(start_method=methods[strategy], timeout=datetime.timedelta(seconds=timeout),
                      process_group_backend=process_group_backend)
    fabric = L.Fabric(accelerator=accelerator, devices=devices, num_nodes=num_nodes, strategy=ddp)
    return pickle.loads(fabric.launch(_fabric_worker, model, data, init))
