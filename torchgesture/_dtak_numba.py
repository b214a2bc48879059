"""Compiled CPU kernels behind :mod:`torchgesture.dtak` (``backend="numba"``), and the LBG-VQ
assignment pass behind :func:`torchgesture.reduce.lbg_vq` (:func:`vq_assign`).

The recurrence is serial along a row (``U[i, j]`` needs ``U[i, j-1]``), so the SIMD lanes run
across *examples*: one query row is swept against every example at once. Examples are sorted
longest first and cut into groups of :data:`GROUP` lanes (the last one padded with empty lanes);
group ``g`` runs ``lyg[g]`` columns (its longest example). Within a group, state and kernel are
stored column-major, lane-minor (``offset + column * GROUP + lane``), so one row of a group is a
single flat loop whose only loop-carried dependency (``U[i, j-1]``) is exactly ``GROUP``
elements back: LLVM vectorises it with one vector per column, no per-column loop overhead.
(Indices are unsigned so that numba emits no negative-index wraparound, which would hide the
constant dependency distance from LLVM; this alone made the DP ~5x faster.)

``exp`` is a vectorisable polynomial (Cody-Waite range reduction, Taylor polynomial, ``2**k``
built in the exponent bits), because numba calls scalar libm ``exp``, which would cost more than
the DP itself. Relative error about one ulp; arguments below log(smallest normal) are clamped
there (so the kernel never returns less than ~1e-38 in float32, ~1e-308 in float64).
"""
from __future__ import annotations

import functools
import math

import numpy as np
from numba import njit, prange

__all__ = ["GROUP", "Layout", "exp_constants", "cdist_kernel", "frame_kernel_rows",
           "multiscale_kernel", "VQ_BLOCK", "vq_assign"]

#: Lanes per group: one AVX-256 float32 vector.
GROUP = 8
_NEG = -np.inf


class Layout:
    """Lane order and group layout for example lengths ``lengths`` (E,).

    Attributes:
        perm: (E,) lane -> example, longest first.
        ly: (E,) length of each lane's example.
        lyg: (G,) columns of each group (its first lane's length).
        koff: (G,) offset of each group in a compact kernel row; ``nf`` the row's length.
        soff: (G,) offset of each group in a DP state row (one virtual column first);
            ``ns`` the state row's length.
        ridx: (E,) state index of each lane's last column, where tau is read.
    """

    def __init__(self, lengths: np.ndarray):
        lengths = np.asarray(lengths, dtype=np.int64)
        self.perm = np.argsort(-lengths, kind="stable").astype(np.int64)
        self.ly = lengths[self.perm]
        self.lyg = self.ly[::GROUP].copy()
        self.koff = np.concatenate([[0], np.cumsum(self.lyg * GROUP)]).astype(np.int64)
        self.soff = np.concatenate([[0], np.cumsum((self.lyg + 1) * GROUP)]).astype(np.int64)
        self.nf, self.ns = int(self.koff[-1]), int(self.soff[-1])
        self.koff, self.soff = self.koff[:-1], self.soff[:-1]
        lane = np.arange(self.ly.size)
        self.ridx = self.soff[lane // GROUP] + self.ly * GROUP + lane % GROUP

    def compact(self, examples: np.ndarray) -> np.ndarray:
        """``(D, nf)`` example frames in kernel-row order; frames past a lane's length are 0."""
        e_all = examples.shape[0]
        group = np.repeat(np.arange(self.lyg.size), self.lyg * GROUP)
        t = np.arange(self.nf) - self.koff[group]
        col, lane = t // GROUP, group * GROUP + t % GROUP
        live = lane < e_all
        lane = np.where(live, lane, 0)
        live &= col < self.ly[lane]
        frames = examples[self.perm[lane], np.where(live, col, 0)]
        frames[~live] = 0
        return np.ascontiguousarray(frames.T)


@functools.cache
def exp_constants(dtype) -> tuple:
    """Arguments of :func:`_kernel_row` for ``dtype``: ``(consts, coefs, iproto, shift, bias)``.

    consts = (log2 e, ln2_hi, ln2_lo, lowest argument, 0.5): Cody-Waite split of ln 2 (cephes),
    exact for every reachable ``k``; coefs = 1/k! for k = 0..7 (float32: 0.347**8/8! ~ 5e-9) or
    0..12 (float64: 0.347**13/13! ~ 2e-16); iproto an empty array of the same-width integer type;
    ``2**k`` is ``(k + bias) << shift`` read as a float.
    """
    if np.dtype(dtype) == np.float32:
        hi, lo, kmax, itype, shift, degree = 0.693359375, -2.12194440e-4, 126, np.int32, 23, 7
    else:
        hi, lo, kmax, itype, shift, degree = (6.93145751953125e-1, 1.42860682030941723212e-6, 1022,
                                              np.int64, 52, 12)
    lowest = -(kmax - 0.5) * math.log(2.0)
    consts = np.array([1.0 / math.log(2.0), hi, lo, lowest, 0.5], dtype=dtype)
    coefs = np.array([1.0 / math.factorial(k) for k in range(degree + 1)], dtype=dtype)
    return consts, coefs, np.zeros(0, itype), itype(shift), itype(kmax + 1)


@njit(cache=True, fastmath={"contract"})
def _kernel_row(xrow, yflat, gamma, consts, coefs, iproto, shift, bias, acc, bits, out):
    """out[f] = exp(-gamma * ||xrow - yflat[:, f]||^2) for every compact column f.

    ``fastmath={"contract"}`` only fuses multiply-adds (FMA); inf and NaN keep their meaning.
    """
    d, nf = yflat.shape
    for f in range(nf):
        acc[f] = 0.0
    for c in range(d):
        xv = xrow[c]
        for f in range(nf):
            t = xv - yflat[c, f]
            acc[f] += t * t
    log2e, hi, lo, lowest, half = consts[0], consts[1], consts[2], consts[3], consts[4]
    ng = -gamma
    itype = iproto.dtype.type
    # Horner unrolled, one loop per degree: a runtime-length inner loop would stop LLVM
    # vectorising over f.
    c0, c1, c2, c3, c4, c5, c6, c7 = (coefs[0], coefs[1], coefs[2], coefs[3], coefs[4], coefs[5],
                                      coefs[6], coefs[7])
    if coefs.size == 8:
        for f in range(nf):
            v = acc[f] * ng
            v = v if v > lowest else lowest
            k = np.floor(v * log2e + half)
            r = (v - k * hi) - k * lo
            out[f] = c0 + r * (c1 + r * (c2 + r * (c3 + r * (c4 + r * (c5 + r * (c6 + r * c7))))))
            bits[f] = (itype(k) + bias) << shift
    else:
        c8, c9, c10, c11, c12 = coefs[8], coefs[9], coefs[10], coefs[11], coefs[12]
        for f in range(nf):
            v = acc[f] * ng
            v = v if v > lowest else lowest
            k = np.floor(v * log2e + half)
            r = (v - k * hi) - k * lo
            p = c8 + r * (c9 + r * (c10 + r * (c11 + r * c12)))
            out[f] = c0 + r * (c1 + r * (c2 + r * (c3 + r * (c4 + r * (c5 + r * (c6 + r * (c7 + r * p)))))))
            bits[f] = (itype(k) + bias) << shift
    scale = bits.view(out.dtype)
    for f in range(nf):
        out[f] *= scale[f]


@njit(cache=True)
def _reset(prev, soff):
    """The virtual row above row 0: U[-1, -1] = 0 (so U[0, 0] = 2 K[0, 0]), the rest unreachable."""
    prev[:] = _NEG
    for g in range(soff.size):
        prev[soff[g]:soff[g] + GROUP] = 0.0


@njit(cache=True)
def _sweep(krow, prev, cur, lyg, koff, soff, warp):
    """One DP row for every lane: prev -> cur (state rows), krow the row's compact kernel;
    ``warp`` weighs the kernel on the vertical and horizontal steps (1: Zhou's DTAK)."""
    w = np.uint64(GROUP)
    for g in range(lyg.size):
        so, ko = np.uint64(soff[g]), np.uint64(koff[g])
        cur[so:so + w] = _NEG  # virtual column: unreachable below row -1
        for t in range(np.uint64(lyg[g]) * w):
            f = so + t  # state index of the left neighbour (column j-1, same lane)
            k = krow[ko + t]
            kw = k * warp  # warp has the kernel's dtype: float32 stays float32
            up = prev[f + w] + kw
            dg = prev[f] + (k + k)  # not 2 * k: an int literal would promote float32 to float64
            a = up if up > dg else dg
            lf = cur[f] + kw
            cur[f + w] = a if a > lf else lf


@njit(parallel=True, cache=True)
def cdist_kernel(x, xl, yflat, ly, lyg, koff, soff, ns, ridx, gamma, warp, consts, coefs, iproto,
                 shift, bias, nchunk, out_lanes):
    """tau for every (candidate, lane): x (N, Lx, D), xl (N,), out_lanes (N, E); the candidates
    are split into ``nchunk`` parallel chunks (each allocates its buffers once)."""
    n = x.shape[0]
    nf = yflat.shape[1]
    nchunk = min(n, nchunk)
    for ch in prange(nchunk):
        acc = np.empty(nf, dtype=x.dtype)
        bits = np.empty(nf, dtype=iproto.dtype)
        krow = np.empty(nf, dtype=x.dtype)
        a = np.empty(ns, dtype=x.dtype)
        b = np.empty(ns, dtype=x.dtype)
        for q in range(ch * n // nchunk, (ch + 1) * n // nchunk):
            prev, cur = a, b
            _reset(prev, soff)
            for i in range(xl[q]):
                _kernel_row(x[q, i], yflat, gamma, consts, coefs, iproto, shift, bias, acc, bits,
                            krow)
                _sweep(krow, prev, cur, lyg, koff, soff, warp)
                prev, cur = cur, prev
            for e in range(ly.size):
                out_lanes[q, e] = prev[ridx[e]] / (xl[q] + ly[e])


@njit(parallel=True, cache=True)
def frame_kernel_rows(frames, yflat, gamma, consts, coefs, iproto, shift, bias, out):
    """out[r] = compact kernel row of frames[r] (R, D) against every example frame."""
    nf = yflat.shape[1]
    for r in prange(frames.shape[0]):
        acc = np.empty(nf, dtype=frames.dtype)
        bits = np.empty(nf, dtype=iproto.dtype)
        _kernel_row(frames[r], yflat, gamma, consts, coefs, iproto, shift, bias, acc, bits,
                    out[r])


@njit(parallel=True, cache=True)
def multiscale_kernel(krows, pos, lengths, ly, lyg, koff, soff, ns, ridx, warp, out_lanes):
    """One prefix DP per start over shared kernel rows: start s reads rows pos[s] + i of
    krows (R, nf); out_lanes (S, L, E) gets tau at every row i with i + 1 == lengths[l]."""
    nl = lengths.size
    nrows = lengths[nl - 1]
    for s in prange(pos.size):
        prev = np.empty(ns, dtype=krows.dtype)
        cur = np.empty(ns, dtype=krows.dtype)
        _reset(prev, soff)
        li = 0
        for i in range(nrows):
            _sweep(krows[pos[s] + i], prev, cur, lyg, koff, soff, warp)
            prev, cur = cur, prev
            while li < nl and lengths[li] == i + 1:
                for e in range(ly.size):
                    out_lanes[s, li, e] = prev[ridx[e]] / (i + 1 + ly[e])
                li += 1


#: Frames per block of :func:`vq_assign` (SIMD lanes run across the frames of a block).
VQ_BLOCK = 64


@njit(cache=True, fastmath={"contract"})
def vq_assign(xt, xn, c, cn, codes, dist, sums, counts):
    """Nearest codeword of every frame, with the sums and counts of every cell, in one pass.

    xt (D, T) the frames transposed, xn (T,) their squared norms, c (K, D) the codebook and cn (K,)
    its squared norms; writes codes (T,), dist (T,) the squared distance to the nearest codeword
    (clamped at 0), sums (K, D) and counts (K,). The same arithmetic as the torch reference
    (``addmm(cn, x, c.T, alpha=-2).min(1)``: the dot product accumulated in dimension order with
    fused multiply-adds, the first codeword on ties; the sums accumulated in frame order, as
    ``index_add_`` does), so the results are the same bit for bit where the BLAS kernel
    accumulates that way (checked against torch's MKL on AVX-512); elsewhere distances may differ
    in the last bit. The distance loops run over the frames of a block, which LLVM vectorises
    (unsigned indices, as in :func:`_sweep`).
    """
    d_all, t_all = xt.shape
    k_all = c.shape[0]
    w = np.uint64(VQ_BLOCK)
    best = np.empty(VQ_BLOCK, dtype=xt.dtype)
    arg = np.empty(VQ_BLOCK, dtype=np.int64)
    dot = np.empty(VQ_BLOCK, dtype=xt.dtype)
    sums[:] = 0.0
    counts[:] = 0
    for i0 in range(np.uint64(0), np.uint64(t_all), w):
        n = min(w, np.uint64(t_all) - i0)
        for j in range(n):
            best[j] = np.inf
            arg[j] = 0
        for k in range(np.uint64(k_all)):
            for j in range(n):
                dot[j] = 0.0
            for d in range(np.uint64(d_all)):
                ckd = c[k, d]
                row = xt[d]
                for j in range(n):
                    dot[j] += row[i0 + j] * ckd
            ck, kk = cn[k], np.int64(k)
            for j in range(n):
                v = ck + -2.0 * dot[j]
                closer = v < best[j]
                best[j] = v if closer else best[j]
                arg[j] = kk if closer else arg[j]
        for j in range(n):
            i = i0 + j
            code = arg[j]
            codes[i] = code
            v = best[j] + xn[i]
            dist[i] = v if v > 0.0 else 0.0
            counts[code] += 1
            for d in range(np.uint64(d_all)):
                sums[code, d] += xt[d, i]
