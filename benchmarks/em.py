"""Seconds per EM iteration of ConstrainedDBN against hmmlearn and pomegranate.

The workload of the issue: 16 states, 9-D frames (6 speech + 3 head), 60 minutes at 120 fps
(432,000 frames) in sequences of 8-12 s, full covariance, 3 constraint values. The data are drawn
from a random 16-state constrained model so EM has structure to find. hmmlearn and pomegranate
fit a plain Gaussian HMM on the same 9-D frames (they have no constraint node), which is the same
amount of work per iteration up to the per-constraint transition bookkeeping.

Every library starts from the same k-means initialisation and runs a fixed number of iterations
(no early stop); the time per iteration excludes initialisation. Also checks that ConstrainedDBN
stays finite over 50 iterations.

    python benchmarks/em.py            # full size (a few minutes on 2 cores)
    python benchmarks/em.py --quick    # 1/20 of the frames, 3 iterations, for a smoke run

hmmlearn's full-covariance M-step accumulates ``sum_t gamma_t x_t x_t^T`` with an unoptimised
three-operand ``np.einsum``, which dominates its time; pomegranate runs in float32.
"""
from __future__ import annotations

import argparse
import datetime
import math
import platform
import time

import numpy as np
import torch

from torchgesture.dbn import ConstrainedDBN


def make_data(minutes: float, fps: float, n_states: int, n_constraints: int, seed: int = 0):
    """Sequences of 8-12 s sampled from a random constrained model; returns lists of tensors."""
    rng = np.random.default_rng(seed)
    total = int(minutes * 60 * fps)
    lengths = []
    while sum(lengths) < total:
        lengths.append(int(rng.uniform(8, 12) * fps))
    lengths[-1] -= sum(lengths) - total
    if lengths[-1] < fps:
        lengths[-2] += lengths.pop()
    trans = rng.dirichlet(np.full(n_states, 0.3), size=(n_constraints, n_states))
    trans += 20 * np.eye(n_states)[None] / n_states  # sticky states, as in motion
    trans /= trans.sum(-1, keepdims=True)
    means = rng.standard_normal((n_states, 9)) * 2
    chol = np.tril(rng.standard_normal((n_states, 9, 9)) * 0.3) + np.eye(9)[None]
    B, T = len(lengths), max(lengths)
    # constraint runs of 1-3 s
    cons = np.zeros((B, T), dtype=np.int64)
    for b in range(B):
        t = 0
        while t < T:
            n = int(rng.uniform(1, 3) * fps)
            cons[b, t:t + n] = rng.integers(n_constraints)
            t += n
    states = np.zeros((B, T), dtype=np.int64)
    states[:, 0] = rng.integers(n_states, size=B)
    u = rng.random((B, T))
    for t in range(1, T):
        cdf = np.cumsum(trans[cons[:, t], states[:, t - 1]], axis=1)
        states[:, t] = (u[:, t, None] > cdf).sum(1).clip(max=n_states - 1)
    noise = rng.standard_normal((B, T, 9))
    frames = means[states] + np.einsum("btij,btj->bti", chol[states], noise)
    speech, motion, constraint = [], [], []
    for b, n in enumerate(lengths):
        x = torch.from_numpy(frames[b, :n]).float()
        speech.append(x[:, :6].contiguous())
        motion.append(x[:, 6:].contiguous())
        constraint.append(torch.from_numpy(cons[b, :n]))
    return speech, motion, constraint, lengths


def time_ours(speech, motion, constraint, n_states, n_constraints, iters, covariance="full", **kw):
    model = ConstrainedDBN(n_states, n_constraints, covariance=covariance, seed=0, max_iter=1, tol=-math.inf, **kw)
    model.fit(speech, motion, constraint)  # initialisation + one iteration (warm-up)
    model.max_iter = iters
    t0 = time.perf_counter()
    model.fit(speech, motion, constraint, warm_start=True)
    return (time.perf_counter() - t0) / iters, model


def hmmlearn_init(model: ConstrainedDBN, covariance: str):
    means = np.concatenate([model.speech_mean_.numpy(), model.motion_mean_.numpy()], 1)
    ds = model.speech_mean_.shape[1]
    S, D = means.shape
    cov = np.zeros((S, D, D))
    cov[:, :ds, :ds] = model.speech_cov_.numpy()
    cov[:, ds:, ds:] = model.motion_cov_.numpy()
    start = model.prior_.mean(0).numpy()
    trans = model.transition_.mean(0).numpy()
    return start / start.sum(), trans / trans.sum(1, keepdims=True), means, cov if covariance == "full" else np.diagonal(cov, axis1=1, axis2=2).copy()


def time_hmmlearn(X, lengths, init, iters, covariance):
    from hmmlearn.hmm import GaussianHMM

    start, trans, means, cov = init
    h = GaussianHMM(len(start), covariance_type=covariance, init_params="", params="stmc", n_iter=iters,
                    tol=-np.inf, implementation="scaling", covars_prior=0.0, covars_weight=0.0, min_covar=0.0)
    h.startprob_, h.transmat_, h.means_, h.covars_ = start, trans, means, cov
    t0 = time.perf_counter()
    h.fit(X, lengths)
    return (time.perf_counter() - t0) / iters


def time_pomegranate(seqs, init, iters):
    """pomegranate >= 1.0 DenseHMM with full-covariance Normal emissions (float32, its default).
    It takes 3-D tensors of equal-length sequences, so the sequences are grouped by length."""
    from pomegranate.distributions import Normal
    from pomegranate.hmm import DenseHMM

    start, trans, means, cov = init
    f32 = lambda a: torch.tensor(a, dtype=torch.float32)
    dists = [Normal(means=f32(means[s]), covs=f32(cov[s]), covariance_type="full") for s in range(len(start))]
    hmm = DenseHMM(dists, edges=f32(trans), starts=f32(start), max_iter=iters, tol=1e-300, verbose=False)
    groups: dict[int, list] = {}
    for x in seqs:
        groups.setdefault(x.shape[0], []).append(x.float())
    X = [torch.stack(v) for v in groups.values()]
    t0 = time.perf_counter()
    hmm.fit(X)
    return (time.perf_counter() - t0) / iters


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="3 minutes of data, 3 iterations")
    parser.add_argument("--iters", type=int, default=None, help="timed iterations of ours (default 5, quick 3)")
    parser.add_argument("--baseline-iters", type=int, default=2, help="timed iterations of hmmlearn/pomegranate (slow)")
    parser.add_argument("--no-pomegranate", action="store_true")
    parser.add_argument("--stability-iters", type=int, default=None, help="EM iterations of the NaN check (default 50, quick 5)")
    args = parser.parse_args(argv)
    minutes = 3.0 if args.quick else 60.0
    iters = args.iters or (3 if args.quick else 5)
    stab = args.stability_iters or (5 if args.quick else 50)
    S, G, fps = 16, 3, 120.0
    speech, motion, constraint, lengths = make_data(minutes, fps, S, G)
    n = sum(lengths)
    print(f"# {datetime.date.today()}  {platform.processor() or platform.machine()}  torch {torch.__version__}  "
          f"threads {torch.get_num_threads()}")
    print(f"# {n} frames ({n / fps / 60:.1f} min at {fps:g} fps) in {len(lengths)} sequences, {S} states, 9-D, {G} constraints")
    rows = []
    t_ours, model = time_ours(speech, motion, constraint, S, G, iters)
    rows.append(("torchgesture ConstrainedDBN (full)", t_ours))
    t_ours_d, _ = time_ours(speech, motion, constraint, S, G, iters, covariance="diag")
    rows.append(("torchgesture ConstrainedDBN (diag)", t_ours_d))
    X = torch.cat([torch.cat([s, m], 1) for s, m in zip(speech, motion)]).double().numpy()
    base = args.baseline_iters
    t_h = time_hmmlearn(X, lengths, hmmlearn_init(model, "full"), base, "full")
    rows.append(("hmmlearn GaussianHMM scaling (full)", t_h))
    t_hd = time_hmmlearn(X, lengths, hmmlearn_init(model, "diag"), base, "diag")
    rows.append(("hmmlearn GaussianHMM scaling (diag)", t_hd))
    if not args.no_pomegranate:
        try:
            seqs = [torch.cat([s, m], 1) for s, m in zip(speech, motion)]
            rows.append(("pomegranate DenseHMM (full)", time_pomegranate(seqs, hmmlearn_init(model, "full"), base)))
        except Exception as err:  # noqa: BLE001 - report, do not hide, why it could not run
            print(f"# pomegranate failed: {type(err).__name__}: {err}")
    print(f"{'implementation':<40} {'s/iter':>8} {'vs hmmlearn full':>17}")
    for name, t in rows:
        print(f"{name:<40} {t:>8.3f} {t / t_h:>16.2f}x")

    stable = ConstrainedDBN(S, G, seed=1, max_iter=stab, tol=-math.inf).fit(speech, motion, constraint)
    finite = all(math.isfinite(v) for v in stable.history_) and all(
        torch.isfinite(getattr(stable, p)).all() for p in ("prior_", "transition_", "speech_cov_", "motion_cov_"))
    drops = sum(b < a - 1e-6 * abs(a) for a, b in zip(stable.history_, stable.history_[1:]))
    print(f"# {stab} EM iterations: finite={finite}, log-likelihood decreases={drops}, "
          f"final per frame {stable.history_[-1] / n:.4f}")


if __name__ == "__main__":
    main()
