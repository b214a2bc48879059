"""Inference for the constrained DBN: Gaussian log-densities, batched forward–backward and Viterbi
with constraint-dependent transitions, and slerp smoothing of synthesized Euler angles.

A batch is ``B`` sequences padded to ``T`` frames: ``log_b`` is ``(B, T, S)`` emission
log-densities, ``constraint`` ``(B, T)`` long constraint values (any valid value in the padding)
and ``lengths`` ``(B,)``. The transition into frame ``t`` is ``transition[constraint[:, t]]``;
the first frame draws from ``prior[constraint[:, 0]]``.

The forward–backward recursions are the scaled ones (Rabiner 1989): each ``alpha_t`` is normalised
to sum to one and the normalisers give the log-likelihood. Emissions are shifted by their per-frame
maximum before ``exp``, and the relative densities are floored at ``exp(-700)``; the floor keeps the
normalisers positive (so nothing underflows to 0/0) and only matters when every reachable state is
more than 700 nats less likely than the best one. The numba kernel stops each sequence at its
length; the torch loop gives padded frames emission 1, so they propagate ``alpha`` and
``beta = 1`` unchanged without masks inside the loop.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

from ..rotations import (
    REGION_ORDER,
    euler_to_matrix,
    matrix_to_euler,
    matrix_to_quaternion,
    quaternion_slerp,
    quaternion_to_matrix,
)

__all__ = ["DEFAULT_SMOOTHING", "ForwardBackward", "SlerpSmooth", "deltas", "expand_durations", "forward_backward", "gaussian_log_prob", "mlpg", "quadratic_features", "quadratic_weights", "sample_paths", "slerp_smooth", "viterbi"]

#: Default slerp time constant (s) of synthesized motion. The zero-phase filter passes a
#: fraction ``1 / (1 + (2 pi f tau)^2)`` of the amplitude at ``f`` Hz; the paper's gestures
#: oscillate at up to 3.5 Hz (nods), which 0.03 s keeps at about 70 % (0.1 s: 17 %; the
#: smoothing removed the gestures, see docs/dbn.md).
DEFAULT_SMOOTHING = 0.03
_LOG_FLOOR = -700.0
_BETA_MAX = 1e300


def quadratic_features(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Per-frame features that make every Gaussian log-density one matmul.

    With ``y = x - ref``: ``[y_i y_j for i <= j, y, 1]``, ``(N, D(D+1)/2 + D + 1)``. Centring on
    ``ref`` (a point near the data, e.g. its mean) keeps the expanded quadratic form accurate.

    >>> quadratic_features(torch.tensor([[1.0, 2.0]]), torch.zeros(2))
    tensor([[1., 2., 4., 1., 2., 1.]])
    """
    y = x - ref
    i, j = torch.triu_indices(x.shape[1], x.shape[1], device=x.device)
    return torch.cat([y[:, i] * y[:, j], y, torch.ones_like(y[:, :1])], 1)


def quadratic_weights(mean: torch.Tensor, chol: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """``(F, S)`` weights with ``quadratic_features(x, ref) @ W = log N(x; mean_s, L_s L_s^T)``.

    The precision ``P = L^-T L^-1`` and the log-determinant come from the Cholesky factors.
    """
    S, D = mean.shape
    eye = torch.eye(D, dtype=chol.dtype, device=chol.device).expand(S, D, D)
    Linv = torch.linalg.solve_triangular(chol, eye, upper=False)
    P = Linv.transpose(-1, -2) @ Linv
    m = mean - ref
    Pm = (P @ m[..., None])[..., 0]
    i, j = torch.triu_indices(D, D, device=mean.device)
    quad = -0.5 * P[:, i, j] * torch.where(i == j, 1.0, 2.0).to(P)
    const = (-0.5 * D * math.log(2 * math.pi) - torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
             - 0.5 * (m * Pm).sum(-1))
    return torch.cat([quad, Pm, const[:, None]], 1).T


def gaussian_log_prob(x: torch.Tensor, mean: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
    """Log-density of every frame under every state's full-covariance Gaussian, via Cholesky.

    Computed as one ``(N, F) @ (F, S)`` matmul of :func:`quadratic_features` (centred on the
    data mean) and :func:`quadratic_weights`.

    Args:
        x: ``(N, D)`` frames.
        mean: ``(S, D)`` means.
        chol: ``(S, D, D)`` lower Cholesky factors of the covariances.

    Returns:
        ``(N, S)`` natural-log densities.

    >>> x = torch.zeros(2, 3, dtype=torch.float64)
    >>> lp = gaussian_log_prob(x, torch.zeros(1, 3, dtype=torch.float64), torch.eye(3, dtype=torch.float64)[None])
    >>> torch.allclose(lp, torch.full((2, 1), -1.5 * math.log(2 * math.pi), dtype=torch.float64))
    True
    """
    ref = x.mean(0)
    return quadratic_features(x, ref) @ quadratic_weights(mean, chol, ref)


class ForwardBackward(NamedTuple):
    """Result of :func:`forward_backward`.

    Attributes:
        log_likelihood: ``(B,)`` log-likelihood of each sequence.
        gamma: ``(B, T, S)`` posterior state marginals (zero in the padding), or ``None``.
        xi: ``(G, S, S)`` expected transition counts per constraint, summed over the batch, or ``None``.
    """

    log_likelihood: torch.Tensor
    gamma: torch.Tensor | None
    xi: torch.Tensor | None


def _fb_kernel():
    """The numba forward–backward kernel, compiled on first use (and cached on disk)."""
    global _FB_KERNEL
    if _FB_KERNEL is not None:
        return _FB_KERNEL
    import numba
    import numpy as np

    FLOOR = _LOG_FLOOR

    @numba.njit(parallel=True, cache=True)
    def kernel(log_b, g, lengths, prior, A, backward, gamma, scale, shift, xi_blocks):  # pragma: no cover
        B, _, S = log_b.shape
        n_blocks = xi_blocks.shape[0]
        # blocks take every n_blocks-th sequence, so long and short ones spread over the threads
        for blk in numba.prange(n_blocks):
            b = np.empty(S)
            beta = np.empty(S)
            prev = np.empty(S)
            u = np.empty(S)
            for k in range(blk, B, n_blocks):
                L = lengths[k]
                alpha = gamma[k]  # alpha is turned into gamma in place by the backward pass
                for t in range(L):
                    m = log_b[k, t, 0]
                    for j in range(1, S):
                        m = max(m, log_b[k, t, j])
                    shift[k, t] = m
                    for j in range(S):
                        b[j] = np.exp(max(log_b[k, t, j] - m, FLOOR))
                    c = 0.0
                    if t == 0:
                        for j in range(S):
                            alpha[0, j] = prior[g[k, 0], j] * b[j]
                            c += alpha[0, j]
                    else:
                        Ag = A[g[k, t]]
                        for j in range(S):
                            acc = 0.0
                            for i in range(S):
                                acc += alpha[t - 1, i] * Ag[i, j]
                            acc *= b[j]
                            alpha[t, j] = acc
                            c += acc
                    for j in range(S):
                        alpha[t, j] /= c
                    scale[k, t] = c
                if not backward:
                    continue
                for j in range(S):
                    beta[j] = 1.0
                xb = xi_blocks[blk]
                for t in range(L - 1, 0, -1):
                    Ag = A[g[k, t]]
                    xk = xb[g[k, t]]
                    for j in range(S):
                        u[j] = np.exp(max(log_b[k, t, j] - shift[k, t], FLOOR)) * beta[j] / scale[k, t]
                    for i in range(S):
                        acc = 0.0
                        ai = alpha[t - 1, i]
                        for j in range(S):
                            v = Ag[i, j] * u[j]
                            acc += v
                            xk[i, j] += ai * v
                        prev[i] = min(acc, 1e300)
                    for i in range(S):
                        beta[i] = prev[i]
                        alpha[t - 1, i] *= prev[i]

    _FB_KERNEL = kernel
    return kernel


_FB_KERNEL = None


def _fb_numba(log_b, g, lengths, prior, transition, backward):
    import numba

    B, T, S = log_b.shape
    G = prior.shape[0]
    gamma = torch.zeros(B, T, S, dtype=torch.float64)
    scale = torch.ones(B, T, dtype=torch.float64)
    shift = torch.zeros(B, T, dtype=torch.float64)
    xi_blocks = torch.zeros(min(B, 4 * numba.get_num_threads()), G, S, S, dtype=torch.float64)
    _fb_kernel()(log_b.contiguous().numpy(), g.contiguous().numpy(), lengths.long().contiguous().numpy(),
                 prior.contiguous().numpy(), transition.contiguous().numpy(), backward, gamma.numpy(),
                 scale.numpy(), shift.numpy(), xi_blocks.numpy())
    return gamma, torch.log(scale) + shift, xi_blocks.sum(0)


def _fb_torch(log_b, g, lengths, prior, transition, backward):
    """The same recursions as torch ops over the batch, time-major (for GPUs)."""
    B, T, S = log_b.shape
    valid = torch.arange(T, device=log_b.device)[None, :] < lengths[:, None]
    shift = torch.where(valid, log_b.amax(-1), torch.zeros((), dtype=log_b.dtype, device=log_b.device))
    b = torch.exp((log_b - shift[..., None]).clamp_min(_LOG_FLOOR))
    b = torch.where(valid[..., None], b, torch.ones((), dtype=b.dtype, device=b.device))
    G = prior.shape[0]
    bt, gt = b.transpose(0, 1).contiguous(), g.T.contiguous()
    idx = gt[:, :, None, None].expand(T, B, 1, S)

    def select(p, t):  # p = (B, G*S), the product with every constraint's matrix; keep each row's own
        return p if G == 1 else p.view(B, G, S).gather(1, idx[t]).squeeze(1)

    A_cat = transition.permute(1, 0, 2).reshape(S, G * S)  # [i, g*S + j] = A[g, i, j]
    alpha = torch.empty(T, B, S, dtype=b.dtype, device=b.device)
    scale = torch.empty(T, B, dtype=b.dtype, device=b.device)
    a = prior[gt[0]] * bt[0]
    scale[0] = a.sum(-1)
    alpha[0] = a / scale[0, :, None]
    for t in range(1, T):
        a = select(alpha[t - 1] @ A_cat, t) * bt[t]
        c = a.sum(-1, keepdim=True)
        alpha[t] = a / c
        scale[t] = c[:, 0]
    log_scale = torch.log(scale.T) + shift
    if not backward:
        return None, log_scale, None
    AT_cat = transition.permute(2, 0, 1).reshape(S, G * S)  # [j, g*S + i] = A[g, i, j]
    beta = torch.empty_like(alpha)
    u = torch.empty_like(alpha)  # b_t * beta_t / c_t, the xi factor
    beta[T - 1] = 1.0
    for t in range(T - 1, 0, -1):
        ut = bt[t] * beta[t] / scale[t, :, None]
        u[t] = ut
        beta[t - 1] = select(ut @ AT_cat, t).clamp_max(_BETA_MAX)
    gamma = (alpha * beta).transpose(0, 1) * valid[..., None]
    # xi per constraint: A_g * sum_t alpha_{t-1}^T u_t over the frames with G_t = g, never (B, T, S, S)
    xi = torch.zeros(G, S, S, dtype=b.dtype, device=b.device)
    pair = (torch.arange(1, T, device=b.device)[:, None] < lengths[None, :])
    a_prev, u_next, g_next = alpha[:-1][pair], u[1:][pair], gt[1:][pair]
    for k in range(G):
        sel = g_next == k
        if sel.any():
            xi[k] = (a_prev[sel].T @ u_next[sel]) * transition[k]
    return gamma, log_scale, xi


def forward_backward(log_b: torch.Tensor, constraint: torch.Tensor, lengths: torch.Tensor,
                     prior: torch.Tensor, transition: torch.Tensor, backward: bool = True,
                     backend: str = "auto") -> ForwardBackward:
    """Scaled forward–backward over a padded batch with constraint-dependent transitions.

    Everything runs in float64.

    Args:
        log_b: ``(B, T, S)`` emission log-densities.
        constraint: ``(B, T)`` long constraint per frame.
        lengths: ``(B,)`` valid frames per sequence (``>= 1``).
        prior: ``(G, S)`` ``P(H_1 | G_1)``.
        transition: ``(G, S, S)`` ``P(H_t = j | H_{t-1} = i, G_t)`` at ``[g, i, j]``.
        backward: also run the backward pass and return ``gamma`` and ``xi`` (else only the
            log-likelihood).
        backend: ``"numba"`` (a compiled kernel, parallel over sequences; CPU only), ``"torch"``
            (the time loop in torch ops, batched over sequences; any device) or ``"auto"``
            (numba on the CPU). On a shared 2-core CPU numba is 2-10x faster: torch's per-step
            overhead and thread synchronisation dominate ``S = 16``.

    >>> log_b = torch.zeros(1, 4, 2, dtype=torch.float64)
    >>> prior = torch.tensor([[0.5, 0.5]], dtype=torch.float64)
    >>> A = torch.tensor([[[0.9, 0.1], [0.1, 0.9]]], dtype=torch.float64)
    >>> fb = forward_backward(log_b, torch.zeros(1, 4, dtype=torch.long), torch.tensor([4]), prior, A)
    >>> float(fb.log_likelihood), fb.gamma.shape, float(fb.xi.sum())
    (0.0, torch.Size([1, 4, 2]), 3.0)
    """
    if backend not in ("auto", "numba", "torch"):
        raise ValueError(f"backend must be 'auto', 'numba' or 'torch', got {backend!r}")
    T = log_b.shape[1]
    device = log_b.device
    log_b = log_b.double()
    lengths = lengths.to(device)
    valid = torch.arange(T, device=device)[None, :] < lengths[:, None]
    g = torch.where(valid, constraint, torch.zeros_like(constraint)).long()
    prior, transition = prior.double().to(device), transition.double().to(device)
    if backend == "numba" and device.type != "cpu":
        raise ValueError("the numba backend runs on the CPU only")
    if backend == "numba" or (backend == "auto" and device.type == "cpu"):
        gamma, log_scale, xi = _fb_numba(log_b, g, lengths, prior, transition, backward)
    else:
        gamma, log_scale, xi = _fb_torch(log_b, g, lengths, prior, transition, backward)
    log_likelihood = torch.where(valid, log_scale, torch.zeros((), dtype=torch.float64, device=device)).sum(1)
    if not backward:
        return ForwardBackward(log_likelihood, None, None)
    return ForwardBackward(log_likelihood, gamma, xi)


def _viterbi_kernel():
    """The numba Viterbi kernel (compiled on first use, cached on disk)."""
    global _VITERBI_KERNEL
    if _VITERBI_KERNEL is not None:
        return _VITERBI_KERNEL
    import numba
    import numpy as np

    @numba.njit(parallel=True, cache=True)
    def kernel(log_b, g, lengths, log_prior, log_A, paths, log_prob):  # pragma: no cover
        B, _, S = log_b.shape
        for k in numba.prange(B):
            L = lengths[k]
            delta = np.empty((L, S))
            back = np.zeros((L, S), dtype=np.int64)
            for j in range(S):
                delta[0, j] = log_prior[g[k, 0], j] + log_b[k, 0, j]
            for t in range(1, L):
                Ag = log_A[g[k, t]]
                for j in range(S):
                    best, arg = delta[t - 1, 0] + Ag[0, j], 0
                    for i in range(1, S):
                        v = delta[t - 1, i] + Ag[i, j]
                        if v > best:  # ties go to the lowest state, as torch's max
                            best, arg = v, i
                    delta[t, j] = best + log_b[k, t, j]
                    back[t, j] = arg
            state = 0
            for j in range(1, S):
                if delta[L - 1, j] > delta[L - 1, state]:
                    state = j
            log_prob[k] = delta[L - 1, state]
            for t in range(L - 1, -1, -1):
                paths[k, t] = state
                state = back[t, state]

    _VITERBI_KERNEL = kernel
    return kernel


_VITERBI_KERNEL = None


def viterbi(log_b: torch.Tensor, constraint: torch.Tensor, lengths: torch.Tensor,
            prior: torch.Tensor, transition: torch.Tensor, backend: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
    """Most likely state path of each padded sequence (log-space max-product).

    The arguments are those of :func:`forward_backward`; ``backend``: ``"numba"``, a compiled
    kernel parallel over sequences, CPU only; ``"torch"``, a loop of batched torch ops over time;
    ``"auto"``: numba on the CPU.

    Returns:
        ``(paths (B, T) long, log_probs (B,))``; the padding of ``paths`` is 0.

    >>> log_b = torch.log(torch.tensor([[[0.9, 0.1], [0.2, 0.8], [0.9, 0.1]]], dtype=torch.float64))
    >>> A = torch.full((1, 2, 2), 0.5, dtype=torch.float64)
    >>> viterbi(log_b, torch.zeros(1, 3, dtype=torch.long), torch.tensor([3]), A[:, 0], A)[0]
    tensor([[0, 1, 0]])
    """
    if backend not in ("auto", "numba", "torch"):
        raise ValueError(f"backend must be 'auto', 'numba' or 'torch', got {backend!r}")
    B, T, S = log_b.shape
    device, dtype = log_b.device, log_b.dtype
    if backend == "numba" and device.type != "cpu":
        raise ValueError("the numba backend runs on the CPU only")
    valid = torch.arange(T, device=device)[None, :] < lengths[:, None]
    g = torch.where(valid, constraint, torch.zeros_like(constraint))
    log_prior, log_A = torch.log(prior.to(dtype)), torch.log(transition.to(dtype))
    if backend == "numba" or (backend == "auto" and device.type == "cpu"):
        paths = torch.zeros(B, T, dtype=torch.long)
        log_prob = torch.empty(B, dtype=torch.float64)
        _viterbi_kernel()(log_b.double().contiguous().numpy(), g.long().contiguous().numpy(),
                          lengths.long().contiguous().numpy(), log_prior.double().contiguous().numpy(),
                          log_A.double().contiguous().numpy(), paths.numpy(), log_prob.numpy())
        return paths, log_prob.to(dtype)
    delta = torch.empty(B, T, S, dtype=dtype, device=device)
    back = torch.zeros(B, T, S, dtype=torch.long, device=device)
    delta[:, 0] = log_prior[g[:, 0]] + log_b[:, 0]
    for t in range(1, T):
        best, arg = (delta[:, t - 1, :, None] + log_A[g[:, t]]).max(1)
        delta[:, t] = best + log_b[:, t]
        back[:, t] = arg
    rows = torch.arange(B, device=device)
    last = lengths - 1
    log_prob, final = delta[rows, last].max(-1)
    paths = torch.zeros(B, T, dtype=torch.long, device=device)
    paths[:, T - 1] = torch.where(last == T - 1, final, torch.zeros_like(final))
    for t in range(T - 2, -1, -1):
        prev = back[rows, t + 1].gather(1, paths[:, t + 1, None])[:, 0]
        state = torch.where(t == last, final, prev)
        paths[:, t] = torch.where(t <= last, state, torch.zeros_like(state))
    return paths, log_prob


def sample_paths(log_b: torch.Tensor, constraint: torch.Tensor, lengths: torch.Tensor, prior: torch.Tensor,
                 transition: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """State paths drawn from the posterior ``P(H_1..T | observations)`` (forward filtering,
    backward sampling).

    The filtered ``alpha_t`` come from the scaled forward pass of :func:`forward_backward`; then
    ``H_T ~ alpha_T`` and ``H_t ~ alpha_t(i) A_{g_{t+1}}(i, H_{t+1})`` backwards. Unlike the Viterbi
    path (the single most likely one, which prefers staying in a state) a sample keeps the
    switching rate of the transition model.

    Args: as :func:`forward_backward`; ``generator`` seeds the draws (CPU).

    Returns:
        ``(B, T)`` long paths; the padding is 0.

    >>> log_b = torch.zeros(1, 6, 2, dtype=torch.float64)
    >>> A = torch.tensor([[[0.0, 1.0], [1.0, 0.0]]], dtype=torch.float64)  # must alternate
    >>> path = sample_paths(log_b, torch.zeros(1, 6, dtype=torch.long), torch.tensor([6]),
    ...                     torch.tensor([[1.0, 0.0]], dtype=torch.float64), A)
    >>> path.tolist()
    [[0, 1, 0, 1, 0, 1]]
    """
    B, T, S = log_b.shape
    device = log_b.device
    valid = torch.arange(T, device=device)[None, :] < lengths[:, None]
    g = torch.where(valid, constraint, torch.zeros_like(constraint)).long()
    prior, transition = prior.double().to(device), transition.double().to(device)
    if device.type == "cpu":  # without the backward pass the kernel leaves the normalised alphas
        alpha = _fb_numba(log_b, g, lengths, prior, transition, False)[0]
    else:
        alpha = _forward_torch(log_b, g, prior, transition)
    u = torch.rand(B, T, generator=generator, dtype=torch.float64).to(device)

    def draw(w: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        cdf = torch.cumsum(w, -1)
        return (cdf < v[:, None] * cdf[:, -1:]).sum(-1).clamp(max=S - 1)

    rows = torch.arange(B, device=device)
    last = lengths.to(device) - 1
    paths = torch.zeros(B, T, dtype=torch.long, device=device)
    paths[rows, last] = draw(alpha[rows, last], u[rows, last])
    for t in range(T - 2, -1, -1):
        nxt = paths[:, t + 1]
        w = alpha[:, t] * transition[g[:, t + 1], :, nxt]
        paths[:, t] = torch.where(t < last, draw(w, u[:, t]), paths[:, t])
    return paths


def _forward_torch(log_b, g, prior, transition):
    """Normalised filtered ``alpha`` ``(B, T, S)`` as torch ops (the padding is not masked)."""
    B, T, S = log_b.shape
    b = torch.exp((log_b - log_b.max(-1, keepdim=True).values).clamp_min(_LOG_FLOOR))
    alpha = torch.empty(B, T, S, dtype=torch.float64, device=log_b.device)
    a = prior[g[:, 0]] * b[:, 0]
    alpha[:, 0] = a / a.sum(-1, keepdim=True)
    for t in range(1, T):
        a = torch.einsum("bi,bij->bj", alpha[:, t - 1], transition[g[:, t]]) * b[:, t]
        alpha[:, t] = a / a.sum(-1, keepdim=True)
    return alpha


def expand_durations(prior: torch.Tensor, transition: torch.Tensor,
                     min_frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Expand states into chains of sub-states that share one emission, so that state ``s`` is
    held for at least ``min_frames[s]`` frames (the HMM-synthesis way of imposing durations).

    State ``s`` becomes ``d = min_frames[s]`` sub-states: the first ``d - 1`` must advance, the
    last holds the self-transition and the outgoing transitions. The self-transition of the last
    one is lowered so that the **mean** stay under each constraint is still the learned
    ``1 / (1 - A[g, s, s])`` (zero when ``d`` exceeds it), and the exits are rescaled to keep the
    row normalised: the duration keeps its mean and loses the short stays.

    Args:
        prior: ``(G, S)``; transition: ``(G, S, S)`` (as :func:`forward_backward`).
        min_frames: ``(S,)`` integers ``>= 1`` (1 leaves a state as it is).

    Returns:
        ``(prior (G, S'), transition (G, S', S'), states (S',))`` with ``S' = sum(min_frames)``;
        ``states[k]`` is the original state of sub-state ``k`` (index emissions with it; map a
        decoded path back with ``states[path]``).

    >>> A = torch.tensor([[[0.8, 0.2], [0.5, 0.5]]], dtype=torch.float64)
    >>> p, T, states = expand_durations(torch.tensor([[1.0, 0.0]], dtype=torch.float64), A, torch.tensor([3, 1]))
    >>> states.tolist(), T[0, 0, 1].item(), T[0, 1, 2].item()  # state 0: 3 sub-states, 2 forced steps
    ([0, 0, 0, 1], 1.0, 1.0)
    >>> [round(x, 4) for x in T[0, 2].tolist()]  # mean stay 1/(1 - 0.8) = 5 = 2 + 1/(1 - 2/3)
    [0.0, 0.0, 0.6667, 0.3333]
    """
    min_frames = torch.as_tensor(min_frames, dtype=torch.long)
    G, S = prior.shape
    if min_frames.shape != (S,) or bool((min_frames < 1).any()):
        raise ValueError(f"min_frames must be ({S},) integers >= 1, got {min_frames.tolist()}")
    prior, transition = prior.double(), transition.double()
    first = torch.cumsum(min_frames, 0) - min_frames
    last = first + min_frames - 1
    n = int(min_frames.sum())
    states = torch.repeat_interleave(torch.arange(S), min_frames)
    new_prior = prior.new_zeros(G, n)
    new_prior[:, first] = prior
    new_T = transition.new_zeros(G, n, n)
    inner = torch.nonzero(states[:-1] == states[1:]).flatten()  # sub-state k -> k + 1 inside a state
    new_T[:, inner, inner + 1] = 1.0
    stay = torch.diagonal(transition, dim1=-2, dim2=-1)  # (G, S)
    d = min_frames.to(stay)
    # the remaining stay after d - 1 forced frames has mean 1/(1 - a) - (d - 1); a geometric stay
    # with that mean (>= 1) has self-transition 1 - 1/mean
    rest = 1.0 / (1.0 - stay).clamp_min(1e-12) - (d - 1)
    new_stay = torch.where(rest > 1.0, 1.0 - 1.0 / rest.clamp_min(1.0), torch.zeros_like(stay))
    new_stay = torch.where((stay >= 1.0) | (d == 1), stay, new_stay)  # unexpanded and absorbing states keep theirs
    scale = torch.where(stay < 1.0, (1.0 - new_stay) / (1.0 - stay).clamp_min(1e-300), torch.ones_like(stay))
    exits = transition * scale[:, :, None]
    exits = exits - torch.diag_embed(torch.diagonal(exits, dim1=-2, dim2=-1)) + torch.diag_embed(new_stay)
    new_T[:, last[:, None], first[None, :]] = exits
    # a state's own entry is its first sub-state only through the self-loop of the last one
    fix = torch.nonzero(min_frames > 1).flatten()
    new_T[:, last[fix], first[fix]] = 0.0
    new_T[:, last[fix], last[fix]] = new_stay[:, fix]
    return new_prior, new_T, states


def deltas(x: torch.Tensor) -> torch.Tensor:
    """``(T, D)`` → ``(T, D)`` central-difference deltas ``(x[t+1] - x[t-1]) / 2``, the border
    frames replicated (``x[-1] = x[0]``, ``x[T] = x[T-1]``): the dynamic features of
    :func:`mlpg` (and of ``ConstrainedDBN(deltas=True)``).

    >>> deltas(torch.tensor([[0.0], [1.0], [4.0]])).flatten().tolist()
    [0.5, 2.0, 1.5]
    """
    if x.ndim != 2:
        raise ValueError(f"deltas needs (T, D), got shape {tuple(x.shape)}")
    padded = torch.cat([x[:1], x, x[-1:]])
    return (padded[2:] - padded[:-2]) / 2


def mlpg(mean: torch.Tensor, var: torch.Tensor, delta_mean: torch.Tensor, delta_var: torch.Tensor) -> torch.Tensor:
    """Maximum-likelihood parameter generation (Tokuda et al., ICASSP 2000), per dimension.

    The trajectory ``c (T, D)`` that maximises the Gaussian likelihood of its statics and of its
    :func:`deltas` under per-frame means and variances, ``sum_t (c_t - m_t)^2 / v_t +
    (Δc_t - δ_t)^2 / w_t``: the normal equations ``(P + Wᵀ Q W) c = P m + Wᵀ Q δ`` (``P``, ``Q``
    the precisions, ``W`` the delta operator) are pentadiagonal and solved by a banded Cholesky
    factorisation (scipy, float64), O(T) per dimension. With piecewise-constant state means (a
    decoded state path) the statics alone would jump at every state change; the deltas make the
    trajectory move as the states' velocities say, as in HMM speech synthesis.

    Args:
        mean, var: ``(T, D)`` static means and variances (``var > 0``).
        delta_mean, delta_var: ``(T, D)`` delta means and variances (``delta_var > 0``; ``inf``
            drops a frame's delta term).

    Returns:
        ``(T, D)`` float64.

    >>> t = torch.arange(40.0).unsqueeze(1)
    >>> target = torch.sin(t / 4).double()
    >>> step = torch.where(target > 0, 1.0, -1.0)  # statics: a square wave, loosely held
    >>> c = mlpg(step, torch.full_like(step, 100.0), deltas(target), torch.full_like(step, 1e-6))
    >>> bool((c - c.mean() - (target - target.mean())).abs().max() < 1e-3)  # the deltas shape it
    True
    """
    from scipy.linalg import solveh_banded

    shape = tuple(mean.shape)
    if mean.ndim != 2 or any(tuple(a.shape) != shape for a in (var, delta_mean, delta_var)):
        raise ValueError("mlpg needs mean, var, delta_mean and delta_var of one shape (T, D), got "
                         + ", ".join(str(tuple(a.shape)) for a in (mean, var, delta_mean, delta_var)))
    if not (bool((var > 0).all()) and bool((delta_var > 0).all())):
        raise ValueError("mlpg needs variances > 0")
    T, D = shape
    m, p = mean.double().cpu().numpy(), 1.0 / var.double().cpu().numpy()
    d, q = delta_mean.double().cpu().numpy(), 1.0 / delta_var.double().cpu().numpy()
    # row t of W: lower[t] c[t-1] + diag[t] c[t] + upper[t] c[t+1] (borders replicated)
    lower, diag, upper = np.full(T, -0.5), np.zeros(T), np.full(T, 0.5)
    lower[0] = upper[-1] = 0.0
    diag[0], diag[-1] = -0.5, 0.5
    if T == 1:
        diag[0] = 0.0
    out = np.empty((T, D))
    for k in range(D):
        qk, qd = q[:, k], q[:, k] * d[:, k]
        band = np.zeros((3, T))  # upper form: band[2] diagonal, band[1, 1:] first, band[0, 2:] second superdiagonal
        band[2] = p[:, k] + qk * diag ** 2
        band[2, 1:] += qk[:-1] * upper[:-1] ** 2
        band[2, :-1] += qk[1:] * lower[1:] ** 2
        band[1, 1:] = qk[:-1] * diag[:-1] * upper[:-1] + qk[1:] * lower[1:] * diag[1:]
        band[0, 2:] = qk[1:-1] * lower[1:-1] * upper[1:-1]
        rhs = p[:, k] * m[:, k] + qd * diag
        rhs[1:] += qd[:-1] * upper[:-1]
        rhs[:-1] += qd[1:] * lower[1:]
        out[:, k] = solveh_banded(band, rhs) if T > 1 else rhs / band[2]
    return torch.from_numpy(out)


def _closest_euler(angles: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Of the two Tait–Bryan triplets of each rotation, ``(a, b, c)`` and
    ``(a + 180, 180 - b, c + 180)``, the one nearest ``ref`` (each angle unwrapped to within 180°
    of ``ref``), so smoothing does not change the representation of the input."""
    def near(x):
        return ref + torch.remainder(x - ref + 180.0, 360.0) - 180.0

    a = near(angles)
    alt = near(torch.stack([angles[..., 0] + 180.0, 180.0 - angles[..., 1], angles[..., 2] + 180.0], -1))
    use_alt = ((alt - ref) ** 2).sum(-1, keepdim=True) < ((a - ref) ** 2).sum(-1, keepdim=True)
    return torch.where(use_alt, alt, a)


def _slerp_kernel():
    """The numba forward–backward slerp filter (the arithmetic of
    :func:`~torchgesture.rotations.quaternion_slerp`), compiled on first use."""
    global _SLERP_KERNEL
    if _SLERP_KERNEL is not None:
        return _SLERP_KERNEL
    import numba
    import numpy as np

    @numba.njit(cache=True)
    def step(q0, q1, t, out):  # pragma: no cover
        dot = q0[0] * q1[0] + q0[1] * q1[1] + q0[2] * q1[2] + q0[3] * q1[3]
        sign = -1.0 if dot < 0 else 1.0
        dot = min(abs(dot), 1.0)
        theta = np.arccos(dot)
        sin_theta = np.sin(theta)
        if sin_theta < 1e-6:
            w0, w1 = 1.0 - t, t
        else:
            w0, w1 = np.sin((1.0 - t) * theta) / sin_theta, np.sin(t * theta) / sin_theta
        norm = 0.0
        for i in range(4):
            out[i] = w0 * q0[i] + w1 * sign * q1[i]
            norm += out[i] * out[i]
        norm = np.sqrt(norm)
        for i in range(4):
            out[i] /= norm

    @numba.njit(cache=True)
    def kernel(q, w, out):  # pragma: no cover
        T, J, _ = q.shape
        fwd = np.empty_like(q)
        fwd[0] = q[0]
        for t in range(1, T):
            for j in range(J):
                step(fwd[t - 1, j], q[t, j], w, fwd[t, j])
        out[T - 1] = fwd[T - 1]
        for t in range(T - 2, -1, -1):
            for j in range(J):
                step(out[t + 1, j], fwd[t, j], w, out[t, j])

    _SLERP_KERNEL = kernel
    return kernel


_SLERP_KERNEL = None


def slerp_smooth(angles: torch.Tensor, fps: float, time_constant: float = 0.1, order: str = REGION_ORDER) -> torch.Tensor:
    """Zero-phase recursive slerp smoothing of Euler-angle triplets (degrees).

    Each joint's Euler triplet becomes a quaternion; a first-order recursive filter
    ``q'_t = slerp(q'_{t-1}, q_t, w)`` with ``w = 1 - exp(-1 / (fps * time_constant))`` runs
    forward and then backward (so the result is not delayed), and the quaternions go back to the
    Euler triplet nearest the input frame's.

    Args:
        angles: ``(T, 3J)`` Euler angles in degrees, ``J`` joints of ``order``.
        fps: frame rate.
        time_constant: filter time constant in seconds (``0`` returns a copy).
        order: Euler order of each triplet.

    Returns:
        ``(T, 3J)`` smoothed angles, same dtype.

    >>> x = torch.zeros(10, 3); x[5] = torch.tensor([0.0, 20.0, 0.0])
    >>> y = slerp_smooth(x, fps=30, time_constant=0.05)
    >>> bool(y[5, 1] < 20.0) and bool(y[4, 1] > 0.0) and bool(y[6, 1] > 0.0)
    True
    """
    if angles.ndim != 2 or angles.shape[1] % 3:
        raise ValueError(f"slerp_smooth expects (T, 3J) Euler angles, got shape {tuple(angles.shape)}")
    if not fps > 0 or time_constant < 0:
        raise ValueError(f"need fps > 0 and time_constant >= 0, got {fps} and {time_constant}")
    T = angles.shape[0]
    if time_constant == 0 or T < 2:
        return angles.clone()
    x = angles.double().reshape(T, -1, 3)
    q = matrix_to_quaternion(euler_to_matrix(x, order))  # (T, J, 4)
    w = 1.0 - math.exp(-1.0 / (fps * time_constant))
    if q.requires_grad or q.device.type != "cpu":
        fwd = [q[0]]
        for t in range(1, T):
            fwd.append(quaternion_slerp(fwd[-1], q[t], w))
        out = [fwd[-1]]
        for t in range(T - 2, -1, -1):
            out.append(quaternion_slerp(out[-1], fwd[t], w))
        smoothed = torch.stack(out[::-1])
    else:  # the same recursion compiled: a Python loop of tiny torch ops costs ~0.2 ms a frame
        smoothed = torch.empty_like(q)
        _slerp_kernel()(q.contiguous().numpy(), w, smoothed.numpy())
    euler = matrix_to_euler(quaternion_to_matrix(smoothed), order)
    return _closest_euler(euler, x).reshape(T, -1).to(angles.dtype)


class SlerpSmooth(torch.nn.Module):
    """Module form of :func:`slerp_smooth`.

    >>> SlerpSmooth(fps=30)(torch.zeros(4, 6)).shape
    torch.Size([4, 6])
    """

    def __init__(self, fps: float, time_constant: float = 0.1, order: str = REGION_ORDER):
        super().__init__()
        self.fps, self.time_constant, self.order = fps, time_constant, order

    def forward(self, angles: torch.Tensor) -> torch.Tensor:
        return slerp_smooth(angles, self.fps, self.time_constant, self.order)
