"""Sharded retrieval: 2 gloo CPU processes give the single-process detections.

Two launches, each starting 2 ranks (process start-up is most of the cost):

* ``test_two_ranks``: 2 processes started here with the environment ``torchrun`` gives its
  workers; in each, Lightning's ``ddp`` strategy joins them (as under torchrun or SLURM), each
  fits its own retriever, and the one process group serves every call: CV threshold, explicit
  threshold, the CLI, the balance of the shards, and an error on one rank.
* ``test_spawn``: :func:`retrieve_sharded` from this process with ``ddp_spawn`` (the retriever
  fitted here is pickled to 2 spawned ranks), with the CV threshold.

Collectives time out after 60 s and the torchrun-style ranks are killed after a deadline, so a
hung rank cannot hang CI.
"""
from __future__ import annotations

import contextlib
import copy
import io
import os
import pickle
import shutil
from pathlib import Path

import pytest
import torch.distributed as dist
from _ranks import run_ranks

from torchgesture.cli.__main__ import main
from torchgesture.distributed_retrieval import (
    BalancedSessionSampler,
    RetrievalModule,
    balanced_shards,
    gather_candidates,
    retrieve_sharded,
    session_frames,
)
from torchgesture.errors import FormatError
from torchgesture.io.annotations import read_csv
from torchgesture.retrieval import GestureRetriever

TUNE = ["synth_003", "synth_004"]  # 2 annotated sessions: CV by thirds of time
SEARCH = ["synth_004", "synth_001", "synth_003"]  # an explicit subset, not in name order
FIXED = 0.5
BROKEN = "synth_004"  # truncated in the broken copy of the corpus


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    """5 sessions of 19-28 s (566-846 frames), and a copy whose synth_004 is truncated."""
    from torchgesture.datasets.synthetic import make_corpus

    root = tmp_path_factory.mktemp("sharded")
    make_corpus(root / "corpus", minutes=2, seed=0, session_minutes=0.4, examples_per_gesture=3)
    shutil.copytree(root / "corpus", root / "broken")
    bvh = root / "broken" / f"{BROKEN}.bvh"
    lines = bvh.read_text().splitlines(keepends=True)
    bvh.write_text("".join(lines[:-100]))  # the header still says the full frame count
    return root


def fit(corpus: Path, **options) -> GestureRetriever:
    return GestureRetriever.default(**options).fit(corpus, corpus / "examples.csv", "nod", "head")


def cli(corpus: Path, out: Path, *extra: str) -> int:
    return main(["retrieve", str(corpus), "--examples", str(corpus / "examples.csv"), "--gesture", "nod",
                 "--region", "head", "--tune", str(corpus / "truth.csv"), "--out", str(out), "--quiet", *extra])


def assert_same(a, b) -> None:
    """Same spans, scores to 1e-6."""
    assert [(s.session, s.start, s.end, s.label) for s in a] == [(s.session, s.start, s.end, s.label) for s in b]
    assert all(abs(x.score - y.score) <= 1e-6 for x, y in zip(a, b))


@pytest.fixture(scope="module")
def single(corpus):
    """What one process finds: CV threshold on TUNE over every session, FIXED on SEARCH."""
    c = corpus / "corpus"
    r = fit(c)
    r.fit_threshold(c / "truth.csv", sessions=TUNE)
    return {"cv": r.retrieve(), "cv_threshold": r.threshold_fit_.threshold,
            "fixed": r.retrieve(SEARCH, threshold=FIXED), "retriever": r}


# ------------------------------------------------------------------ the ranks (torchrun's environment)


def _rank(rank: int, world: int, port: int, root: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world), RANK=str(rank),
                      LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE=str(world), GROUP_RANK="0", NODE_RANK="0",
                      TORCHELASTIC_RUN_ID="torchgesture-test")
    root = Path(root)
    c = root / "corpus"
    shard = {"devices": world, "timeout": 60}  # strategy "auto" resolves to "ddp" under torchelastic
    r = fit(c)
    out = {"cv": retrieve_sharded(r, tune=c / "truth.csv", tune_sessions=TUNE, **shard)}
    out["cv_threshold"] = r.threshold_fit_.threshold
    out["fixed"] = retrieve_sharded(r, SEARCH, threshold=FIXED, strategy="ddp", **shard)
    out["scored_by"] = {n: rec.rank for n, rec in gather_candidates(r, **shard).items()}
    with contextlib.redirect_stdout(io.StringIO()) as stdout:
        out["cli"] = cli(c, root / "cli_ddp.csv", "--devices", str(world), "--strategy", "ddp")
    out["cli_stdout"] = stdout.getvalue()
    # a session that fails on one rank fails on every rank, with the same message
    broken = fit(root / "broken", normalizer=copy.deepcopy(r.normalizer))  # fitted: the broken file is not read
    try:
        retrieve_sharded(broken, threshold=FIXED, **shard)
        out["error"] = None
    except FormatError as err:
        out["error"] = str(err)
    with open(root / f"rank{rank}.pkl", "wb") as f:
        pickle.dump(out, f)
    dist.destroy_process_group()


def run_two_ranks(root: Path) -> list[dict]:
    run_ranks(_rank, root, "sharded retrieval")
    out = []
    for r in range(2):
        with open(root / f"rank{r}.pkl", "rb") as f:
            out.append(pickle.load(f))
    return out


def test_two_ranks(corpus, single, tmp_path, capsys):
    # one test, so that pytest-xdist cannot split it and start the ranks twice
    r0, r1 = run_two_ranks(corpus)
    assert single["cv"] and single["fixed"]
    for r in (r0, r1):  # every rank returns the detections
        assert_same(r["cv"], single["cv"])
        assert r["cv_threshold"] == pytest.approx(single["cv_threshold"], abs=1e-9)
        assert_same(r["fixed"], single["fixed"])
    # the shards: each session scored once, by the rank balanced_shards gives it
    names = sorted(r0["scored_by"])
    frames = session_frames(fit(corpus / "corpus").corpus_, names)
    expected = {names[i]: k for k, shard in enumerate(balanced_shards(frames, 2)) for i in shard}
    assert r0["scored_by"] == r1["scored_by"] == expected and set(expected.values()) == {0, 1}
    # the CLI under ddp: rank 0 wrote the CSV a single process writes, and printed the summary
    assert r0["cli"] == r1["cli"] == 0
    assert cli(corpus / "corpus", tmp_path / "single.csv") == 0
    assert (corpus / "cli_ddp.csv").read_text() == (tmp_path / "single.csv").read_text()
    assert read_csv(tmp_path / "single.csv") and r1["cli_stdout"] == ""
    one = capsys.readouterr().out.strip().splitlines()[-1]
    two = r0["cli_stdout"].strip().splitlines()[-1]
    assert "s on 2 ranks; wrote" in two and one.split("; ")[:-2] == two.split("; ")[:-2]  # up to the wall time
    # the broken session: one FormatError naming the file and the rank that met it, on both ranks
    assert r0["error"] is not None and r0["error"] == r1["error"]
    assert f"{BROKEN}.bvh" in r0["error"] and f"[session {BROKEN}, rank {expected[BROKEN]}]" in r0["error"]


def test_spawn(corpus, single):
    r = single["retriever"]
    before = r.threshold_fit_
    detections = retrieve_sharded(r, tune=corpus / "corpus" / "truth.csv", tune_sessions=TUNE, devices=2,
                                  strategy="ddp_spawn", timeout=60)
    assert_same(detections, single["cv"])
    assert r.threshold_fit_ is not before and r.threshold_fit_.threshold == pytest.approx(single["cv_threshold"])


# ------------------------------------------------------------------ in-process checks


def test_balanced_shards_balance_frames():
    frames = [900, 100, 100, 100, 100, 100, 100, 100, 100, 100]
    shards = balanced_shards(frames, 2)
    assert sorted(i for s in shards for i in s) == list(range(10))  # each once, no padding
    loads = [sum(frames[i] for i in s) for s in shards]
    assert loads == [900, 900]  # by count (5 + 5) the loads would be 1300 and 500
    assert [len(s) for s in shards] == [1, 9]
    for world in (1, 3, 10):
        shards = balanced_shards(frames, world)
        assert len(shards) == world and all(shards) and sorted(i for s in shards for i in s) == list(range(10))
    samplers = [BalancedSessionSampler(frames, 3, k) for k in range(3)]
    assert [list(s) for s in samplers] == balanced_shards(frames, 3) and sum(map(len, samplers)) == 10
    with pytest.raises(ValueError, match="every rank needs one"):
        balanced_shards([10, 20], 3)
    with pytest.raises(ValueError, match="rank must be in"):
        BalancedSessionSampler(frames, 2, 2)


def test_module_carries_the_fitted_retriever(corpus, single):
    r = single["retriever"]
    module = pickle.loads(pickle.dumps(RetrievalModule(r)))  # what ddp_spawn sends each rank
    assert len(module.payload) < 100_000  # the fitted state only, no per-session cache
    rec = module.predict_step("synth_003")
    assert rec.error is None and rec.rank == 0 and rec.candidates == tuple(r.candidates("synth_003"))
    assert (rec.n_frames, rec.kept_frames) == (r.score_session("synth_003").n_frames, len(r.reduction("synth_003")))
    assert "_retriever" not in dict(module.named_modules())  # not moved by .to(device), not pickled twice
    assert module.retriever._scores == {}  # the scored session's caches are dropped
    bad = module.predict_step("synth_009")
    assert bad.error[0] == "KeyError" and "synth_009" in bad.error[1]


def test_session_frames_read_the_headers(corpus):
    r = fit(corpus / "corpus")
    names = r.corpus_.names
    assert session_frames(r.corpus_, names) == [r.score_session(n).n_frames for n in names]


def test_bad_input(corpus, tmp_path, capsys):
    c = corpus / "corpus"
    r = fit(c)
    for devices in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="devices must be a positive integer"):
            retrieve_sharded(r, devices=devices)
    with pytest.raises(ValueError, match="num_nodes must be a positive integer"):
        retrieve_sharded(r, num_nodes=0)
    with pytest.raises(ValueError, match="strategy must be one of"):
        retrieve_sharded(r, strategy="fsdp")
    with pytest.raises(FormatError, match="unknown session.s. synth_009"):
        retrieve_sharded(r, ["synth_000", "synth_009"])
    with pytest.raises(ValueError, match="cannot shard 1 session.s. over 2 ranks"):
        retrieve_sharded(r, ["synth_000"])
    with pytest.raises(FormatError, match="annotated session.s. elsewhere not in corpus"):
        retrieve_sharded(r, tune=c / "truth.csv", tune_sessions=["synth_003", "elsewhere"])
    with pytest.raises(RuntimeError, match="not fitted"):
        retrieve_sharded(GestureRetriever.default(), devices=2)
    args = ["retrieve", str(c), "--examples", str(c / "examples.csv"), "--gesture", "nod", "--region", "head",
            "--sessions", "synth_000", "--devices", "2", "--out", str(tmp_path / "x.csv"), "--quiet"]
    assert main(args) == 2
    assert "1 session(s) to score cannot be shared by 2 ranks" in capsys.readouterr().err
    assert not (tmp_path / "x.csv").exists()
