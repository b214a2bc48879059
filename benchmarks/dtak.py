"""Throughput of torchgesture's DTAK against a compiled reference, dtaidistance and tslearn.

Workload W: 5,000 candidates (30-90 frames) x 24 examples (30-80 frames), d = 12 and d = 3, and
its multi-scale form: 161 starts x 31 lengths (30..90 step 2) x 24 examples on a 250-frame
stream. Prints pairs/s and ratios; ``--quick`` runs a tenth of it.

Baselines:
- *reference*: the recurrence compiled with numba in this file, one pair at a time, a plain
  triple loop (frame distance + exp inside the DP loop), one thread; its multi-scale form runs
  one DP per (start, example) and reads every prefix length from it.
- *dtaidistance*: its C DTW (``dtw_ndim.distance_matrix_fast``, OpenMP over all cores) on the
  same pairs; for multi-scale the same S x L x E segment-example pairs (pairs-equivalent rate).
- *tslearn*: ``cdist_gak`` (global alignment kernel, numba) on a subset.

    python benchmarks/dtak.py --quick
"""
from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
from numba import njit

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from torchgesture.dtak import cdist_dtak, multiscale_dtak

SIGMA = 0.5


@njit(cache=True)
def ref_pair(x, y, gamma):
    """One pair, plain triple loop: frame distance and exp inside the DP loop (U in float64,
    so no subnormal arithmetic slows it down)."""
    lx, ly, d = x.shape[0], y.shape[0], x.shape[1]
    u = np.empty((lx, ly))
    for i in range(lx):
        for j in range(ly):
            s = 0.0
            for c in range(d):
                t = x[i, c] - y[j, c]
                s += t * t
            k = math.exp(-gamma * s)
            if i == 0 and j == 0:
                u[i, j] = 2 * k
            elif i == 0:
                u[i, j] = u[i, j - 1] + k
            elif j == 0:
                u[i, j] = u[i - 1, j] + k
            else:
                u[i, j] = max(u[i - 1, j] + k, u[i - 1, j - 1] + 2 * k, u[i, j - 1] + k)
    return u[lx - 1, ly - 1] / (lx + ly)


@njit(cache=True)
def ref_cdist(x, xl, y, yl, gamma, out):
    for n in range(x.shape[0]):
        for m in range(y.shape[0]):
            out[n, m] = ref_pair(x[n, :xl[n]], y[m, :yl[m]], gamma)


@njit(cache=True)
def ref_multiscale(stream, starts, lengths, y, yl, gamma, out):
    """One DP per (start, example) over max(lengths) rows; every prefix length read from it."""
    lmax, d = lengths[-1], stream.shape[1]
    for s in range(starts.size):
        x = stream[starts[s]:starts[s] + lmax]
        for e in range(y.shape[0]):
            ly = yl[e]
            u = np.empty((lmax, ly))
            for i in range(lmax):
                for j in range(ly):
                    acc = 0.0
                    for c in range(d):
                        t = x[i, c] - y[e, j, c]
                        acc += t * t
                    k = math.exp(-gamma * acc)
                    if i == 0 and j == 0:
                        u[i, j] = 2 * k
                    elif i == 0:
                        u[i, j] = u[i, j - 1] + k
                    elif j == 0:
                        u[i, j] = u[i - 1, j] + k
                    else:
                        u[i, j] = max(u[i - 1, j] + k, u[i - 1, j - 1] + 2 * k, u[i, j - 1] + k)
            for li in range(lengths.size):
                ln = lengths[li]
                out[s, li, e] = u[ln - 1, ly - 1] / (ln + ly)


def motion(rng, n, length, d):
    """Smooth z-scored random walks, like joint angles."""
    x = np.cumsum(rng.standard_normal((n, length, d)), axis=1)
    x = (x - x.mean(axis=(0, 1))) / x.std(axis=(0, 1))
    return x.astype(np.float32)


def best(fn, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def machine() -> str:
    import numba
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = "load average {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())
    except OSError:
        load = ""
    return (f"{cpu}, {os.cpu_count()} logical cores, {load}; python {platform.python_version()}, "
            f"torch {torch.__version__} ({torch.get_num_threads()} threads), numba {numba.__version__} "
            f"({numba.config.NUMBA_NUM_THREADS} threads, layer {numba.config.THREADING_LAYER})")


def run(d: int, quick: bool, threads: int, rows: list) -> None:
    import dtaidistance
    from dtaidistance import dtw_ndim

    rng = np.random.default_rng(d)
    n_cand = 500 if quick else 5000
    n_starts = 41 if quick else 161
    e_all = 24
    xl = rng.integers(30, 91, n_cand)
    yl = rng.integers(30, 81, e_all)
    x = motion(rng, n_cand, 90, d)
    y = motion(rng, e_all, 80, d)
    lengths = np.arange(30, 91, 2)
    starts = np.arange(n_starts)
    stream = motion(rng, 1, n_starts + 89, d)[0]
    gamma = 0.5 / SIGMA ** 2
    pairs = n_cand * e_all
    ms_pairs = n_starts * lengths.size * e_all
    xt, yt, xlt, ylt = map(torch.from_numpy, (x, y, xl, yl))
    st, lt, streamt = torch.from_numpy(starts), torch.from_numpy(lengths), torch.from_numpy(stream)
    rep = 3

    def ours_cdist(backend="auto", n=None):
        return cdist_dtak(xt[:n], yt, SIGMA, xlt[:n], ylt, backend=backend)

    def ours_ms(backend="auto", s=None):
        return multiscale_dtak(streamt, st[:s], lt, yt, ylt, SIGMA, backend=backend)

    # warm-up (compiles or loads the numba cache)
    ours_cdist(n=8), ours_ms(s=2)
    out_ref = np.empty((n_cand, e_all), np.float32)
    ref_cdist(x[:2], xl[:2], y, yl, gamma, out_ref[:2])
    ms_ref = np.empty((n_starts, lengths.size, e_all), np.float32)
    ref_multiscale(stream, starts[:1], lengths, y, yl, gamma, ms_ref[:1])

    res = {}
    torch.set_num_threads(1)
    res["ours 1 thread"] = (best(ours_cdist, rep), best(ours_ms, rep))
    torch.set_num_threads(threads)
    res[f"ours {threads} threads"] = (best(ours_cdist, rep), best(ours_ms, rep))
    # torch backend (the GPU / autograd path) on a subset, one thread: torch's OpenMP pool
    # degrades badly when the cores are shared
    torch.set_num_threads(1)
    nt, stt = max(n_cand // 10, 1), max(n_starts // 4, 1)
    tc = best(lambda: ours_cdist("torch", nt), 1) * n_cand / nt
    tm = best(lambda: ours_ms("torch", stt), 1) * n_starts / stt
    res["ours torch backend, 1 thread (subset)"] = (tc, tm)
    torch.set_num_threads(threads)
    res["reference (numba, 1 thread)"] = (best(lambda: ref_cdist(x, xl, y, yl, gamma, out_ref), 1),
                                          best(lambda: ref_multiscale(stream, starts, lengths, y, yl, gamma, ms_ref), 1))

    # agreement with the reference
    err_c = float(np.abs(ours_cdist().numpy() - out_ref).max())
    err_m = float(np.abs(ours_ms().numpy() - ms_ref).max())

    series = [x[n, :xl[n]].astype(np.float64) for n in range(n_cand)] + \
             [y[e, :yl[e]].astype(np.float64) for e in range(e_all)]
    t_dtai = best(lambda: dtw_ndim.distance_matrix_fast(series, block=((0, n_cand), (n_cand, n_cand + e_all)),
                                                         compact=True, parallel=True), 1)
    segs = [stream[s:s + ln].astype(np.float64) for s in starts for ln in lengths]
    segs += series[n_cand:]
    t_dtai_ms = best(lambda: dtw_ndim.distance_matrix_fast(segs, block=((0, len(segs) - e_all), (len(segs) - e_all, len(segs))),
                                                           compact=True, parallel=True), 1)
    res[f"dtaidistance {dtaidistance.__version__} C DTW (OpenMP)"] = (t_dtai, t_dtai_ms)

    try:
        from tslearn.metrics import cdist_gak
        sub = 100 if not quick else 20
        ds_x = [x[n, :xl[n]] for n in range(sub)]
        ds_y = [y[e, :yl[e]] for e in range(e_all)]
        from tslearn.utils import to_time_series_dataset
        ax, ay = to_time_series_dataset(ds_x), to_time_series_dataset(ds_y)
        cdist_gak(ax[:2], ay[:2], sigma=SIGMA)
        t_gak = best(lambda: cdist_gak(ax, ay, sigma=SIGMA, n_jobs=1), 1) * n_cand / sub
        res["tslearn cdist_gak (1 job, subset)"] = (t_gak, float("nan"))
    except ImportError:
        pass

    ref_c, ref_m = res["reference (numba, 1 thread)"]
    dta_c, dta_m = res[f"dtaidistance {dtaidistance.__version__} C DTW (OpenMP)"]
    for name, (tc, tm) in res.items():
        rows.append((d, name, tc, pairs / tc, ref_c / tc, dta_c / tc, tm, ms_pairs / tm,
                     ref_m / tm, dta_m / tm))
    rows.append((d, f"max |ours - reference|: cdist {err_c:.1e}, multi-scale {err_m:.1e}",))


def overhead(threads: int) -> list[str]:
    """Per-call cost: one call per window (start) vs one call per session, and a tiny call."""
    rng = np.random.default_rng(0)
    lengths = torch.arange(30, 91, 2)
    y = torch.from_numpy(motion(rng, 24, 80, 12))
    yl = torch.from_numpy(rng.integers(30, 81, 24))
    streams = {n: torch.from_numpy(motion(rng, 1, n + 89, 12)[0]) for n in (161, 2000)}
    tiny = (torch.zeros(4, 2), torch.tensor([0]), torch.tensor([2]), torch.zeros(1, 2, 2), None, SIGMA)
    lines = []
    for nth in sorted({1, threads}):
        torch.set_num_threads(nth)
        for n_starts, stream in streams.items():
            starts = torch.arange(n_starts)
            multiscale_dtak(stream, starts[:2], lengths, y, yl, SIGMA)
            t_session = best(lambda st=stream, ss=starts: multiscale_dtak(st, ss, lengths, y, yl, SIGMA), 3)
            lines.append(f"{nth} thread(s), S={n_starts} starts x 31 lengths x 24 examples, d=12: one call "
                         f"per session {t_session * 1e3:.1f} ms = {t_session / n_starts * 1e6:.0f} us/start")
        stream, starts = streams[161], torch.arange(161)
        t_window = best(lambda: [multiscale_dtak(stream, starts[s:s + 1], lengths, y, yl, SIGMA)
                                 for s in range(161)], 2) / 161
        lines.append(f"{nth} thread(s), one call per window (1 start x 31 lengths x 24 examples): "
                     f"{t_window * 1e6:.0f} us/start")
        t_tiny = best(lambda: [multiscale_dtak(*tiny) for _ in range(200)], 3) / 200
        t_tiny_c = best(lambda: [cdist_dtak(tiny[0][None], tiny[3], SIGMA) for _ in range(200)], 3) / 200
        lines.append(f"{nth} thread(s), fixed cost of a tiny call: multiscale_dtak {t_tiny * 1e6:.0f} us, "
                     f"cdist_dtak {t_tiny_c * 1e6:.0f} us")
    torch.set_num_threads(threads)
    return lines


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="a tenth of the workload")
    p.add_argument("--threads", type=int, default=torch.get_num_threads(), help="threads for the parallel runs")
    p.add_argument("--dims", type=int, nargs="+", default=[12, 3])
    args = p.parse_args(argv)
    print(machine())
    print(f"mode: {'quick' if args.quick else 'full'}; sigma={SIGMA}; float32; best of 3 for ours, 1 run for baselines")
    rows: list = []
    for d in args.dims:
        run(d, args.quick, args.threads, rows)
    head = (f"{'d':>2}  {'implementation':<44} {'W time s':>9} {'pairs/s':>10} {'x ref':>6} {'x dtai':>7}"
            f" | {'MS time s':>9} {'pairs-eq/s':>11} {'x ref':>6} {'x dtai':>7}")
    print(head)
    print("-" * len(head))
    for r in rows:
        if len(r) == 2:
            print(f"{r[0]:>2}  {r[1]}")
            continue
        d, name, tc, rc, xr, xd, tm, rm, xrm, xdm = r
        ms = f"{tm:9.3f} {rm:11.3g} {xrm:6.2f} {xdm:7.2f}" if not math.isnan(tm) else f"{'-':>9} {'-':>11} {'-':>6} {'-':>7}"
        print(f"{d:>2}  {name:<44} {tc:9.3f} {rc:10.3g} {xr:6.2f} {xd:7.2f} | {ms}")
    print("x ref / x dtai: speed relative to the compiled reference / to dtaidistance (higher is faster).")
    for line in overhead(args.threads):
        print(line)


if __name__ == "__main__":
    main()
