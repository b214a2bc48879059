"""Distributed EM: statistics all-reduced over 2 gloo CPU processes give the single-process fit.

The multi-process checks start 2 ranks with torch.multiprocessing, each with the environment
``torchrun`` gives its workers (a free port picked here): each rank calls
:func:`fit_with_fabric` (``lightning.Fabric`` joins the existing processes and sets up the gloo
group, as under torchrun or SLURM) with its own, uneven shard, then :func:`fit_distributed` in
that group for the other checks. Collectives time out after 60 s and the ranks are killed after
a deadline, so a hung rank cannot hang CI.
"""
from __future__ import annotations

import datetime
import math
import os
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
from _ranks import run_ranks

from torchgesture.dbn import ConstrainedDBN
from torchgesture.distributed import (
    all_reduce_summaries,
    fit_distributed,
    fit_with_fabric,
    shard_bounds,
)

PARAMS = ("prior_", "transition_", "speech_mean_", "speech_cov_", "motion_mean_", "motion_cov_", "mean_posture_")


def toy_data(n: int = 8):
    """Sequences of different lengths; motion follows speech, shifted by the constraint."""
    g = torch.Generator().manual_seed(0)
    speech, motion, constraint = [], [], []
    for i in range(n):
        T = 40 + 7 * i
        s = torch.randn(T, 6, generator=g, dtype=torch.float64)
        c = (torch.arange(T) // 15 % 3 == 1).long() * (1 + i % 2)
        m = 2 * s[:, :3] + c[:, None].double() + 0.3 * torch.randn(T, 3, generator=g, dtype=torch.float64)
        speech.append(s)
        motion.append(m)
        constraint.append(c)
    return speech, motion, constraint


def make_model() -> ConstrainedDBN:
    # tol = 0: every run does the same number of iterations unless the likelihood decreases
    return ConstrainedDBN(n_states=4, n_constraints=3, max_iter=6, tol=0.0)


def params(model) -> dict:
    return {k: getattr(model, k).clone() for k in PARAMS} | {"history": torch.tensor(model.history_)}


# ------------------------------------------------------------------ the script (run as __main__)
CUT = 3  # rank 0 gets 3 sequences, rank 1 the other 5: uneven shards


def uneven_shard(rank: int, world_size: int):
    s, m, c = toy_data()
    sl = slice(0, CUT) if rank == 0 else slice(CUT, None)
    return s[sl], m[sl], c[sl]


def _rank(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world), RANK=str(rank),
                      LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE=str(world), GROUP_RANK="0", NODE_RANK="0",
                      TORCHELASTIC_RUN_ID="torchgesture-test")
    result = {"fabric": params(fit_with_fabric(make_model(), uneven_shard, devices=world, timeout=60))}
    s, m, c = uneven_shard(rank, world)
    result["rank0"] = params(fit_distributed(make_model(), s, m, c, init="rank0"))
    bad = [x.clone() for x in s]
    if rank == 1:
        bad[0][0, 0] = math.nan
    try:
        fit_distributed(make_model(), bad, m, c)
        result["error"] = None
    except ValueError as err:
        result["error"] = str(err)
    torch.save(result, Path(out) / f"rank{rank}.pt")
    dist.destroy_process_group()


def run_two_ranks(out: Path) -> list[dict]:
    """Start the 2 ranks and return what each saved."""
    run_ranks(_rank, out, "distributed EM")
    return [torch.load(out / f"rank{r}.pt", weights_only=True) for r in range(2)]


def assert_close(a: dict, b: dict, tol: float) -> None:
    for k in PARAMS + ("history",):
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=tol * max(1.0, float(b[k].abs().max())), msg=k)


def test_two_ranks(tmp_path):
    # one test, so that pytest-xdist cannot split it and start the ranks twice
    r0, r1 = run_two_ranks(tmp_path)
    s, m, c = toy_data()
    single = params(make_model().fit(s, m, c))
    assert len(single["history"]) == 6

    # fit_with_fabric on uneven shards (3 and 5 sequences) = the single-process fit
    for r in (r0, r1):
        assert_close(r["fabric"], single, 1e-10)
    # every rank ends with bit-identical parameters
    for init in ("fabric", "rank0"):
        for k in PARAMS:
            assert torch.equal(r0[init][k], r1[init][k]), (init, k)
    # init="rank0" starts elsewhere but trains
    assert not torch.allclose(r0["rank0"]["motion_mean_"], r0["fabric"]["motion_mean_"])
    h = r0["rank0"]["history"]
    assert torch.isfinite(h).all() and (torch.diff(h) > -1e-6).all()
    # bad input on rank 1 raises the same error on both ranks
    assert r0["error"] is not None and r0["error"] == r1["error"]
    assert "rank 1" in r0["error"] and "NaN" in r0["error"] and "rank 0" not in r0["error"]


# ------------------------------------------------------------------------- in-process checks
def test_shard_bounds():
    lengths = [100, 10, 10, 80, 100, 5, 5]
    for world in (1, 2, 3, 7):
        bounds = shard_bounds(lengths, world)
        assert len(bounds) == world and bounds[0][0] == 0 and bounds[-1][1] == len(lengths)
        assert all(a < b for a, b in bounds) and all(b == a2 for (_, b), (a2, _) in zip(bounds, bounds[1:]))
    frames = [sum(lengths[a:b]) for a, b in shard_bounds(lengths, 2)]
    assert abs(frames[0] - frames[1]) <= 80
    with pytest.raises(ValueError, match="every rank needs one"):
        shard_bounds([10, 20], 3)


def test_needs_a_process_group():
    assert not dist.is_initialized()
    s, m, c = toy_data(2)
    with pytest.raises(RuntimeError, match="process group"):
        fit_distributed(make_model(), s, m, c)


def test_bad_arguments():
    s, m, c = toy_data(2)
    with pytest.raises(ValueError, match="strategy"):
        fit_with_fabric(make_model(), (s, m, c), strategy="fsdp")
    with pytest.raises(ValueError, match="init"):
        fit_with_fabric(make_model(), (s, m, c), init="random")


@pytest.fixture
def one_rank_group(tmp_path):
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'store'}", rank=0, world_size=1,
                            timeout=datetime.timedelta(seconds=30))
    try:
        yield
    finally:
        dist.destroy_process_group()


def test_one_rank_is_the_plain_fit(one_rank_group):
    s, m, c = toy_data(4)
    assert_close(params(fit_distributed(make_model(), s, m, c)), params(make_model().fit(s, m, c)), 1e-12)
    warm = fit_distributed(make_model().fit(s, m, c), s, m, c, warm_start=True)
    assert warm.n_iter_ >= 1 and torch.isfinite(torch.tensor(warm.history_)).all()
    with pytest.raises(ValueError, match="init"):
        fit_distributed(make_model(), s, m, c, init="random")
    with pytest.raises(ValueError, match="rank 0: no sequences"):
        fit_distributed(make_model(), [], [], [])


def test_all_reduce_summaries_is_float64_and_in_place(one_rank_group):
    st = {"b": torch.ones(2, 2, dtype=torch.float32), "log_likelihood": torch.tensor(-3.5, dtype=torch.float64)}
    assert all_reduce_summaries(st) == -3.5
    assert st["b"].dtype == torch.float64 and st["b"].shape == (2, 2) and bool((st["b"] == 1).all())
