"""The constrained DBN: hmmlearn as the oracle for one constraint, brute force for the recursions,
EM behaviour, shards, synthesis, structure, persistence and errors."""
from __future__ import annotations

import copy
import itertools
import math

import numpy as np
import pytest
import torch

from torchgesture.dbn import (
    DEFAULT_SMOOTHING,
    ConstrainedDBN,
    SlerpSmooth,
    deltas,
    expand_durations,
    forward_backward,
    gaussian_log_prob,
    mlpg,
    sample_paths,
    slerp_smooth,
    viterbi,
)
from torchgesture.dbn.inference import (
    _closest_euler,
    quadratic_features,
    quadratic_weights,
)
from torchgesture.errors import FormatError
from torchgesture.features import ZNorm
from torchgesture.rotations import euler_to_matrix

DS, DM = 6, 3
PARAMS = ("prior_", "transition_", "speech_mean_", "speech_cov_", "motion_mean_", "motion_cov_")


def random_model(S: int, G: int, rng: np.random.Generator, covariance: str = "full", **kw) -> ConstrainedDBN:
    m = ConstrainedDBN(n_states=S, n_constraints=G, covariance=covariance, reg_covar=0.0, **kw)
    m.prior_ = torch.from_numpy(rng.dirichlet(np.ones(S), size=G))
    m.transition_ = torch.from_numpy(rng.dirichlet(np.ones(S), size=(G, S)))
    m.speech_mean_ = torch.from_numpy(rng.standard_normal((S, DS)))
    m.motion_mean_ = torch.from_numpy(rng.standard_normal((S, DM)))

    def spd(d):
        a = rng.standard_normal((S, d, d))
        c = a @ a.transpose(0, 2, 1) / d + np.eye(d)
        return torch.from_numpy(c if covariance == "full" else np.eye(d) * np.diagonal(c, axis1=1, axis2=2)[:, None])

    m.speech_cov_, m.motion_cov_ = spd(DS), spd(DM)
    m.mean_posture_ = torch.zeros(DM, dtype=torch.float64)
    return m


def random_data(lengths, G: int, rng: np.random.Generator):
    speech, motion, constraint = [], [], []
    for n in lengths:
        x = rng.standard_normal((n, DS + DM))
        x[:, 0] += 3 * np.sin(np.arange(n) / 5)
        speech.append(torch.from_numpy(x[:, :DS]))
        motion.append(torch.from_numpy(x[:, DS:]))
        constraint.append(torch.from_numpy(rng.integers(G, size=n)))
    return speech, motion, constraint


def to_hmmlearn(m: ConstrainedDBN, covariance: str):
    hmm = pytest.importorskip("hmmlearn.hmm")  # the oracle is a benchmark extra
    h = hmm.GaussianHMM(m.n_states, covariance_type=covariance, init_params="", params="stmc", n_iter=1,
                        implementation="scaling", covars_prior=0.0, covars_weight=1.0 if covariance == "diag" else 0.0,
                        min_covar=0.0)
    h.startprob_ = m.prior_[0].numpy()
    h.transmat_ = m.transition_[0].numpy()
    h.means_ = np.concatenate([m.speech_mean_.numpy(), m.motion_mean_.numpy()], 1)
    S, D = h.means_.shape
    cov = np.zeros((S, D, D))
    cov[:, :DS, :DS], cov[:, DS:, DS:] = m.speech_cov_.numpy(), m.motion_cov_.numpy()
    h.covars_ = cov if covariance == "full" else np.diagonal(cov, axis1=1, axis2=2).copy()
    return h


def assert_params_close(a: ConstrainedDBN, b: ConstrainedDBN, rtol=1e-10, atol=1e-12):
    for name in PARAMS:
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=rtol, atol=atol, msg=name)


# ------------------------------------------------------------------------- hmmlearn as oracle
@pytest.mark.parametrize("covariance", ["full", "diag"])
def test_matches_hmmlearn_score_and_one_em_step(covariance):
    rng = np.random.default_rng(0)
    model = random_model(4, 1, rng, covariance)
    lengths = [30, 17, 45, 1, 22]
    speech, motion, _ = random_data(lengths, 1, rng)
    constraint = [torch.zeros(n, dtype=torch.long) for n in lengths]
    X = np.concatenate([torch.cat([s, m], 1).numpy() for s, m in zip(speech, motion)])
    h = to_hmmlearn(model, covariance)

    ours = model.log_likelihood(speech, motion, constraint)
    theirs = h.score(X, lengths)
    assert abs(ours - theirs) <= 1e-8 * abs(theirs)

    assert math.isclose(model.summarize(speech, motion, constraint), theirs, rel_tol=1e-8)
    model.from_summaries()
    h.fit(X, lengths)  # one iteration from the same parameters
    np.testing.assert_allclose(model.prior_[0].numpy(), h.startprob_, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(model.transition_[0].numpy(), h.transmat_, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(torch.cat([model.speech_mean_, model.motion_mean_], 1).numpy(), h.means_, rtol=1e-8, atol=1e-12)
    # hmmlearn estimates the speech-motion cross block too; ours is zero by construction
    np.testing.assert_allclose(model.speech_cov_.numpy(), h.covars_[:, :DS, :DS], rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(model.motion_cov_.numpy(), h.covars_[:, DS:, DS:], rtol=1e-8, atol=1e-12)


# ------------------------------------------------------------------ brute force recursions
def brute_force(log_b, g, prior, A):
    """Enumerate every path of one short sequence."""
    T, S = log_b.shape
    paths, weights = [], []
    for path in itertools.product(range(S), repeat=T):
        lp = math.log(prior[g[0], path[0]]) + log_b[0, path[0]]
        for t in range(1, T):
            lp += math.log(A[g[t], path[t - 1], path[t]]) + log_b[t, path[t]]
        paths.append(path)
        weights.append(lp)
    w = torch.tensor(weights, dtype=torch.float64)
    ll = torch.logsumexp(w, 0)
    post = torch.exp(w - ll)
    gamma = torch.zeros(T, S, dtype=torch.float64)
    xi = torch.zeros(prior.shape[0], S, S, dtype=torch.float64)
    for path, p in zip(paths, post):
        for t in range(T):
            gamma[t, path[t]] += p
            if t:
                xi[g[t], path[t - 1], path[t]] += p
    best = paths[int(w.argmax())]
    return ll, gamma, xi, best, float(w.max())


@pytest.fixture(scope="module")
def tiny_batch():
    g = torch.Generator().manual_seed(3)
    B, T, S, G = 3, 5, 3, 2
    log_b = 3 * torch.randn(B, T, S, generator=g, dtype=torch.float64)
    cons = torch.randint(0, G, (B, T), generator=g)
    lengths = torch.tensor([5, 3, 1])
    prior = torch.rand(G, S, generator=g, dtype=torch.float64)
    prior /= prior.sum(-1, keepdim=True)
    A = torch.rand(G, S, S, generator=g, dtype=torch.float64)
    A /= A.sum(-1, keepdim=True)
    return log_b, cons, lengths, prior, A


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_forward_backward_matches_enumeration(tiny_batch, backend):
    log_b, cons, lengths, prior, A = tiny_batch
    fb = forward_backward(log_b, cons, lengths, prior, A, backend=backend)
    xi_total = torch.zeros_like(fb.xi)
    for b, n in enumerate(lengths.tolist()):
        ll, gamma, xi, _, _ = brute_force(log_b[b, :n], cons[b, :n], prior, A)
        torch.testing.assert_close(fb.log_likelihood[b], ll, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(fb.gamma[b, :n], gamma, rtol=1e-10, atol=1e-12)
        assert (fb.gamma[b, n:] == 0).all()
        xi_total += xi
    torch.testing.assert_close(fb.xi, xi_total, rtol=1e-10, atol=1e-12)
    only_ll = forward_backward(log_b, cons, lengths, prior, A, backward=False, backend=backend)
    torch.testing.assert_close(only_ll.log_likelihood, fb.log_likelihood)
    assert only_ll.gamma is None and only_ll.xi is None


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_viterbi_matches_enumeration(tiny_batch, backend):
    log_b, cons, lengths, prior, A = tiny_batch
    paths, log_prob = viterbi(log_b, cons, lengths, prior, A, backend=backend)
    for b, n in enumerate(lengths.tolist()):
        _, _, _, best, best_lp = brute_force(log_b[b, :n], cons[b, :n], prior, A)
        assert paths[b, :n].tolist() == list(best)
        assert (paths[b, n:] == 0).all()
        assert math.isclose(float(log_prob[b]), best_lp, rel_tol=1e-12)


def test_sampled_paths_follow_the_posterior(tiny_batch):
    from torchgesture.dbn.inference import _fb_numba, _forward_torch

    log_b, cons, lengths, prior, A = tiny_batch
    n = 3000
    rep = lambda x: x.repeat(n, *([1] * (x.ndim - 1)))
    paths = sample_paths(rep(log_b), rep(cons), rep(lengths), prior, A, torch.Generator().manual_seed(0))
    for b, T in enumerate(lengths.tolist()):
        _, gamma, _, _, _ = brute_force(log_b[b, :T], cons[b, :T], prior, A)
        mine = paths[b::3, :T]
        freq = torch.nn.functional.one_hot(mine, 3).double().mean(0)
        torch.testing.assert_close(freq, gamma, rtol=0, atol=0.04)  # 3000 draws: 4 sigma ~ 0.036
        assert (paths[b::3, T:] == 0).all()
        # every sampled transition is possible
        for t in range(1, T):
            assert (A[cons[b, t], mine[:, t - 1], mine[:, t]] > 0).all()
    # the torch forward pass (other devices) gives the kernel's filtered alphas
    g = cons.clone()
    alpha = _fb_numba(log_b, g, lengths, prior, A, False)[0]
    torch.testing.assert_close(_forward_torch(log_b, g, prior, A)[0], alpha[0], rtol=1e-10, atol=1e-12)


def test_backends_agree_on_a_larger_batch():
    g = torch.Generator().manual_seed(1)
    B, T, S, G = 6, 120, 16, 4
    log_b = 20 * torch.randn(B, T, S, generator=g, dtype=torch.float64)
    cons = torch.randint(0, G, (B, T), generator=g)
    lengths = torch.tensor([120, 119, 64, 30, 2, 1])
    prior = torch.softmax(torch.randn(G, S, generator=g, dtype=torch.float64), -1)
    A = torch.softmax(3 * torch.randn(G, S, S, generator=g, dtype=torch.float64), -1)
    a = forward_backward(log_b, cons, lengths, prior, A, backend="numba")
    b = forward_backward(log_b, cons, lengths, prior, A, backend="torch")
    torch.testing.assert_close(a.log_likelihood, b.log_likelihood, rtol=1e-12, atol=1e-9)
    torch.testing.assert_close(a.gamma, b.gamma, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(a.xi, b.xi, rtol=1e-9, atol=1e-9)
    pa, la = viterbi(log_b, cons, lengths, prior, A, backend="numba")
    pb, lb = viterbi(log_b, cons, lengths, prior, A, backend="torch")
    assert torch.equal(pa, pb)
    torch.testing.assert_close(la, lb, rtol=1e-12, atol=0)
    with pytest.raises(ValueError, match="backend"):
        viterbi(log_b, cons, lengths, prior, A, backend="cuda")
    # batch consistency: each sequence alone gives the same answer
    for i in (0, 3, 5):
        n = int(lengths[i])
        one = forward_backward(log_b[i:i + 1, :n], cons[i:i + 1, :n], lengths[i:i + 1], prior, A)
        torch.testing.assert_close(one.gamma[0], a.gamma[i, :n], rtol=1e-10, atol=1e-12)


def test_forward_backward_survives_huge_emission_gaps():
    # the best state is unreachable (transition 0): the reachable ones are 5000 nats worse
    log_b = torch.tensor([[[0.0, -5000.0], [0.0, -5000.0]]], dtype=torch.float64)
    prior = torch.tensor([[0.0, 1.0]], dtype=torch.float64)
    A = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]], dtype=torch.float64)
    for backend in ("numba", "torch"):
        fb = forward_backward(log_b, torch.zeros(1, 2, dtype=torch.long), torch.tensor([2]), prior, A, backend=backend)
        assert torch.isfinite(fb.log_likelihood).all() and torch.isfinite(fb.gamma).all()
        torch.testing.assert_close(fb.gamma[0, :, 1], torch.ones(2, dtype=torch.float64))


def test_forward_backward_errors(tiny_batch):
    log_b, cons, lengths, prior, A = tiny_batch
    with pytest.raises(ValueError, match="backend"):
        forward_backward(log_b, cons, lengths, prior, A, backend="cuda")


def test_gaussian_log_prob_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    S, D = 5, 4
    a = torch.randn(S, D, D, generator=g, dtype=torch.float64)
    cov = a @ a.transpose(1, 2) + 0.1 * torch.eye(D, dtype=torch.float64)
    mean = 10 * torch.randn(S, D, generator=g, dtype=torch.float64)
    x = mean[0] + torch.randn(50, D, generator=g, dtype=torch.float64)
    ref = torch.distributions.MultivariateNormal(mean, covariance_matrix=cov).log_prob(x[:, None, :])
    ours = gaussian_log_prob(x, mean, torch.linalg.cholesky(cov))
    torch.testing.assert_close(ours, ref, rtol=1e-10, atol=1e-8)
    # the reference point is only a shift
    f = quadratic_features(x, torch.zeros(D, dtype=torch.float64)) @ quadratic_weights(mean, torch.linalg.cholesky(cov), torch.zeros(D, dtype=torch.float64))
    torch.testing.assert_close(f, ref, rtol=1e-10, atol=1e-8)


# ---------------------------------------------------------------------------------- planted data
def planted(n_seq: int, seed: int, T: int = 120):
    """Speech alternates between two phases (F0 up/down); under the constraint 'nod' (1) the head
    pitch follows the phase (+-10 degrees), under 'none' (0) it stays near 0."""
    rng = np.random.default_rng(seed)
    speech, motion, constraint = [], [], []
    for i in range(n_seq):
        phase = np.zeros(T, dtype=int)
        t, p = 0, 0
        while t < T:
            n = int(rng.integers(5, 10))
            phase[t:t + n] = p
            t, p = t + n, 1 - p
        nod = i % 2
        s = rng.standard_normal((T, DS)) * 0.3
        s[:, 0] += np.where(phase == 1, 1.0, -1.0)
        m = rng.standard_normal((T, DM)) * 1.0
        if nod:
            m[:, 1] += np.where(phase == 1, 10.0, -10.0)
        speech.append(torch.from_numpy(s).float())
        motion.append(torch.from_numpy(m).float())
        constraint.append(torch.full((T,), nod, dtype=torch.long))
    return speech, motion, constraint


@pytest.fixture(scope="module")
def planted_model():
    s, m, c = planted(16, seed=0)
    model = ConstrainedDBN(n_states=6, n_constraints=2, seed=0, max_iter=30, fps=30.0, region="head",
                           constraint_labels=["none", "nod"])
    return model.fit(s, m, c), (s, m, c)


def test_synthesis_recovers_the_planted_relation(planted_model):
    model, _ = planted_model
    speech, _, _ = planted(2, seed=1)
    for method in ("mmse", "viterbi"):
        nod = model.synthesize(speech[0], "nod", method=method, smoothing=0)
        none = model.synthesize(speech[0], "none", method=method, smoothing=0)
        assert nod.shape == (speech[0].shape[0], DM) and nod.dtype == torch.float32
        corr = np.corrcoef(nod[:, 1].numpy(), speech[0][:, 0].numpy())[0, 1]
        assert corr > 0.8, (method, corr)
        assert nod[:, 1].std() > 6 and none[:, 1].std() < 2, method


def test_em_increases_the_log_likelihood(planted_model):
    model, (s, m, c) = planted_model
    h = np.array(model.history_)
    assert len(h) == model.n_iter_ and np.isfinite(h).all()
    assert (np.diff(h) >= -1e-9 * np.abs(h[1:])).all()
    # the fitted parameters are better than those of the last recorded E-step
    assert model.log_likelihood(s, m, c) >= h[-1] - 1e-9 * abs(h[-1])


def test_tol_stops_early():
    s, m, c = planted(6, seed=2, T=60)
    model = ConstrainedDBN(n_states=4, n_constraints=2, max_iter=200, tol=1e-3).fit(s, m, c)
    assert model.converged_ and model.n_iter_ < 200


def test_shards_add_up(planted_model):
    fitted, (s, m, c) = planted_model
    whole, sharded = copy.deepcopy(fitted), copy.deepcopy(fitted)
    ll = whole.summarize(s, m, c)
    ll_a = sharded.summarize(s[:5], m[:5], c[:5])
    ll_b = sharded.summarize(s[5:], m[5:], c[5:])
    assert math.isclose(ll, ll_a + ll_b, rel_tol=1e-12)
    for k in whole.summaries_:
        torch.testing.assert_close(whole.summaries_[k], sharded.summaries_[k], rtol=1e-10, atol=1e-9)
    whole.from_summaries()
    sharded.from_summaries()
    assert whole.summaries_ is None
    assert_params_close(whole, sharded)


def test_degenerate_data_stays_finite():
    g = torch.Generator().manual_seed(0)
    speech, motion, constraint = [], [], []
    for n in (1, 2, 3, 1, 5, 2):
        s = torch.randn(n, DS, generator=g)
        s[:, 2] = 4.0  # a constant channel
        speech.append(s)
        motion.append(torch.full((n, DM), 7.0))  # motion never moves
        constraint.append(torch.randint(0, 3, (n,), generator=g))
    model = ConstrainedDBN(n_states=16, n_constraints=3, max_iter=50, tol=-math.inf).fit(speech, motion, constraint)
    assert model.n_iter_ == 50 and np.isfinite(model.history_).all()
    for name in PARAMS + ("mean_posture_",):
        assert torch.isfinite(getattr(model, name)).all(), name
    torch.testing.assert_close(model.prior_.sum(-1), torch.ones(3, dtype=torch.float64))
    torch.testing.assert_close(model.transition_.sum(-1), torch.ones(3, 16, dtype=torch.float64))
    out = model.synthesize(speech, constraint, smoothing=0)
    assert all(torch.isfinite(o).all() for o in out)
    torch.testing.assert_close(out[0], torch.full((1, DM), 7.0), atol=1e-4, rtol=0)


def test_empty_states_are_reseeded():
    s, m, c = planted(4, seed=3, T=40)
    model = ConstrainedDBN(n_states=5, n_constraints=2, max_iter=0).fit(s, m, c)
    model.speech_mean_[4] = 1e3  # a state no frame will ever visit
    model.summarize(s, m, c)
    assert model.summaries_["occupancy"][:, 4].sum() < 1
    model.from_summaries()
    assert model.speech_mean_[4].abs().max() < 100
    assert (model.transition_[:, :, 4] > 0).all() and (model.prior_[:, 4] > 0).all()
    torch.testing.assert_close(model.transition_.sum(-1), torch.ones(2, 5, dtype=torch.float64))


def test_structural_zeros_stay_zero():
    s, m, c = planted(8, seed=4, T=60)
    c = [torch.where(torch.arange(60) < 30, x, 2 - x) for x in c]  # all three values, switching mid-sequence
    model = ConstrainedDBN(n_states=6, n_constraints=3, max_iter=10, exclusive_states={"nod": 2},
                           constraint_labels=["none", "nod", "shake"]).fit(s, m, c)
    own = torch.tensor([False] * 4 + [True] * 2)
    others = torch.tensor([0, 2])
    assert (model.prior_[others][:, own] == 0).all()
    assert (model.transition_[others][:, :, own] == 0).all()
    assert (model.transition_[1][:, own] > 0).all()  # 'nod' reaches its own states
    torch.testing.assert_close(model.transition_.sum(-1), torch.ones(3, 6, dtype=torch.float64))
    with pytest.raises(ValueError, match="states"):
        ConstrainedDBN(n_states=4, n_constraints=2, exclusive_states={0: 3, 1: 2})


def test_left_to_right_chain_structure_is_kept_by_em():
    s, m, c = planted(8, seed=4, T=60)
    c = [torch.where(torch.arange(60) < 30, x, 2 - x) for x in c]  # all three values, switching mid-sequence
    model = ConstrainedDBN(n_states=7, n_constraints=3, max_iter=10, exclusive_states={"nod": 3},
                           left_to_right=True, constraint_labels=["none", "nod", "shake"]).fit(s, m, c)
    assert model.n_iter_ > 1
    A, chain, outside = model.transition_[1], [4, 5, 6], [0, 1, 2, 3]
    assert (model.prior_[1, 5:] == 0).all() and model.prior_[1, 4] > 0  # entered at its first state
    assert (A[outside][:, 5:] == 0).all() and (A[outside, 4] > 0).all()
    for k in range(2):  # inside: stay or advance
        i = chain[k]
        assert A[i, i] > 0 and A[i, chain[k + 1]] > 0
        assert float(A[i].sum()) == pytest.approx(float(A[i, i] + A[i, chain[k + 1]]), abs=1e-12)
    assert A[6, 5] == 0 and A[6, 4] > 0 and A[6, outside].sum() > 0  # the last: restart or exit
    assert (model.transition_[[0, 2]][:, :, chain] == 0).all()  # other constraints never enter it
    torch.testing.assert_close(model.transition_.sum(-1), torch.ones(3, 7, dtype=torch.float64))
    with pytest.raises(ValueError, match="left_to_right needs exclusive_states"):
        ConstrainedDBN(n_states=4, n_constraints=2, left_to_right=True)


def test_left_to_right_init_is_a_uniform_segmentation():
    """Every run of the chained constraint is cut into K equal phases in time: phase k's frames
    are state k's (k-means only for the shared states)."""
    rng = np.random.default_rng(0)
    K, speech, motion, constraint, phases = 3, [], [], [], []
    for n_run in (12, 9, 15):  # runs of 'nod' inside 'none'
        T = n_run + 10
        speech.append(torch.from_numpy(rng.standard_normal((T, DS))))
        motion.append(torch.from_numpy(rng.standard_normal((T, DM))))
        c = torch.zeros(T, dtype=torch.long)
        c[5:5 + n_run] = 1
        constraint.append(c)
        ph = torch.full((T,), -1)
        ph[5:5 + n_run] = torch.arange(n_run) * K // n_run
        phases.append(ph)
    model = ConstrainedDBN(n_states=2 + K, n_constraints=2, max_iter=0, exclusive_states={1: K},
                           left_to_right=True, segmentation="time").fit(speech, motion, constraint)
    ph, X = torch.cat(phases), torch.cat(motion)
    for k in range(K):
        torch.testing.assert_close(model.motion_mean_[2 + k], X[ph == k].mean(0))
    # counts of the segmentation: phase k lasts n/K frames, so k -> k stays (n/K - 1) times per run
    stays = sum(n // K - 1 for n in (12, 9, 15)) + 1  # + the add-one smoothing
    torch.testing.assert_close(model.transition_[1, 2, 2], torch.tensor(stays / (stays + 3 + 1), dtype=torch.float64))


def test_phase_segmentation_keeps_the_swing_that_time_segmentation_averages_away():
    """Runs of a swing of 1-3 cycles starting either way: equal arcs of the oscillation phase give
    chain states at the peaks and troughs of the swing; equal intervals of time average it away."""
    rng = np.random.default_rng(0)
    speech, motion, constraint = [], [], []
    for i in range(12):
        cycles, period, sign = 1 + i % 3, int(rng.integers(10, 16)), (-1) ** i
        n = cycles * period
        t = torch.arange(n, dtype=torch.float64)
        m = torch.from_numpy(rng.standard_normal((n + 20, DM)) * 0.1)
        m[10:10 + n, 0] += 10 * sign * torch.sin(2 * math.pi * t / period)
        c = torch.zeros(n + 20, dtype=torch.long)
        c[10:10 + n] = 1
        speech.append(torch.from_numpy(rng.standard_normal((n + 20, DS))))
        motion.append(m)
        constraint.append(c)
    swing = {}
    for seg in ("phase", "time"):
        model = ConstrainedDBN(n_states=6, n_constraints=2, max_iter=0, exclusive_states={1: 4}, left_to_right=True,
                               segmentation=seg).fit(speech, motion, constraint)
        swing[seg] = model.motion_mean_[2:, 0]
    a = swing["phase"]
    assert a.abs().min() > 4  # every phase state sits well out on the swing (amplitude 10)
    assert a[0] * a[3] > 0 and a[1] * a[2] > 0 and a[0] * a[1] < 0  # quarter cycles: +, -, -, + (or the reverse)
    assert swing["time"].abs().max() < 3  # cycles and directions differ between runs: the swing averages out
    with pytest.raises(ValueError, match="segmentation"):
        ConstrainedDBN(n_states=4, n_constraints=2, segmentation="space")


@pytest.mark.parametrize("covariance", ["full", "diag"])
def test_mean_prior_step_matches_hmmlearn_map_update(covariance):
    """One EM step with ``mean_prior`` = hmmlearn's MAP step with ``means_prior`` (the prior means
    on the motion dimensions) and ``means_weight`` (kappa there, 0 on the speech). All frames are
    constraint 1, whose states are all exclusive; state 0 belongs to constraint 0 and is never
    visited, so constraint 1 is a Gaussian HMM on states 1-3."""
    hmm = pytest.importorskip("hmmlearn.hmm")
    rng, kappa = np.random.default_rng(3), 7.0
    model = random_model(4, 2, rng, covariance, exclusive_states={0: 1, 1: 3}, mean_prior=kappa)
    model.prior_[1, 0] = 0
    model.transition_[1, :, 0] = 0
    model.prior_ /= model.prior_.sum(-1, keepdim=True)
    model.transition_ /= model.transition_.sum(-1, keepdim=True)
    model.motion_mean_prior_ = torch.from_numpy(rng.standard_normal((4, DM)) * 2)
    lengths = [30, 17, 45, 1, 22]
    speech, motion, _ = random_data(lengths, 2, rng)
    constraint = [torch.ones(n, dtype=torch.long) for n in lengths]
    X = np.concatenate([torch.cat([s, m], 1).numpy() for s, m in zip(speech, motion)])
    h = hmm.GaussianHMM(3, covariance_type=covariance, init_params="", params="stmc", n_iter=1, implementation="scaling",
                        covars_prior=0.0, covars_weight=1.0 if covariance == "diag" else 0.0, min_covar=0.0,
                        means_prior=np.concatenate([np.zeros((3, DS)), model.motion_mean_prior_[1:].numpy()], 1),
                        means_weight=np.r_[np.zeros(DS), np.full(DM, kappa)])
    h.startprob_, h.transmat_ = model.prior_[1, 1:].numpy(), model.transition_[1, 1:, 1:].numpy()
    h.means_ = np.concatenate([model.speech_mean_[1:].numpy(), model.motion_mean_[1:].numpy()], 1)
    cov = np.zeros((3, DS + DM, DS + DM))
    cov[:, :DS, :DS], cov[:, DS:, DS:] = model.speech_cov_[1:].numpy(), model.motion_cov_[1:].numpy()
    h.covars_ = cov if covariance == "full" else np.diagonal(cov, axis1=1, axis2=2).copy()
    unvisited = (model.motion_mean_[0].clone(), model.motion_cov_[0].clone())

    assert math.isclose(model.summarize(speech, motion, constraint), h.score(X, lengths), rel_tol=1e-8)
    model.from_summaries()
    h.fit(X, lengths)
    np.testing.assert_allclose(model.transition_[1, 1:, 1:].numpy(), h.transmat_, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(torch.cat([model.speech_mean_, model.motion_mean_], 1)[1:].numpy(), h.means_, rtol=1e-8, atol=1e-12)
    got = model.motion_cov_[1:].numpy()
    want = h.covars_[:, DS:, DS:] if covariance == "full" else h._covars_[:, None, DS:] * np.eye(DM)
    np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(model.speech_cov_[1:].numpy(), h.covars_[:, :DS, :DS], rtol=1e-8, atol=1e-12)
    assert torch.equal(model.motion_mean_[0], unvisited[0]) and torch.equal(model.motion_cov_[0], unvisited[1])


def swings_in_noise(rng, n_runs: int = 12):
    """Runs of a +-10 swing (1-3 cycles, either way) under constraint 1, each with 15 rest frames
    on either side inside the run (as a retrieved span holds rest around its gesture)."""
    speech, motion, constraint = [], [], []
    for i in range(n_runs):
        cycles, period, sign = 1 + i % 3, int(rng.integers(10, 16)), (-1) ** i
        n = cycles * period
        m = torch.from_numpy(rng.standard_normal((n + 50, DM)))
        m[25:25 + n, 0] += 10 * sign * torch.sin(2 * math.pi * torch.arange(n, dtype=torch.float64) / period)
        c = torch.zeros(n + 50, dtype=torch.long)
        c[10:40 + n] = 1
        speech.append(torch.from_numpy(rng.standard_normal((n + 50, DS))))
        motion.append(m)
        constraint.append(c)
    return speech, motion, constraint


def test_mean_prior_holds_the_chain_means_and_zero_is_plain_em():
    s, m, c = swings_in_noise(np.random.default_rng(0), n_runs=8)
    kw = {"n_states": 6, "n_constraints": 2, "max_iter": 8, "exclusive_states": {1: 4}, "left_to_right": True}
    plain = ConstrainedDBN(**kw).fit(s, m, c)
    zero = ConstrainedDBN(**kw, mean_prior=0).fit(s, m, c)
    for name in PARAMS + ("mean_posture_",):
        assert torch.equal(getattr(zero, name), getattr(plain, name)), name
    assert zero.history_ == plain.history_
    chain, m0 = [2, 3, 4, 5], plain.motion_mean_prior_
    models = {0.0: plain} | {k: ConstrainedDBN(**kw, mean_prior=k).fit(s, m, c) for k in (30.0, 1e4, math.inf)}
    moved = {}
    for kappa, model in models.items():
        assert torch.equal(model.motion_mean_prior_, m0)  # the same flat start
        moved[kappa] = float((model.motion_mean_[chain] - m0[chain]).norm(dim=1).max())
        h = np.array(model.history_)
        assert (np.diff(h) >= -1e-9 * np.abs(h[1:])).all(), kappa  # the log posterior never decreases
    # here plain EM moves the chain states (it sharpens the swing the rest frames dilute) ...
    assert moved[0.0] > 1.0
    assert moved[0.0] > moved[30.0] > moved[1e4] and moved[1e4] < 0.05  # ... the prior holds them
    assert moved[math.inf] == 0.0
    frozen = models[math.inf]
    assert not torch.equal(frozen.motion_mean_[:2], m0[:2])  # the shared states still move
    assert not torch.equal(frozen.motion_cov_[chain], plain.motion_cov_[chain])
    for bad in (-1.0, math.nan):
        with pytest.raises(ValueError, match="mean_prior"):
            ConstrainedDBN(**kw, mean_prior=bad)
    with pytest.raises(ValueError, match="mean_prior needs exclusive_states"):
        ConstrainedDBN(n_states=4, n_constraints=2, mean_prior=10.0)


def test_expand_durations_keeps_the_mean_stay():
    rng = np.random.default_rng(1)
    prior = torch.from_numpy(rng.dirichlet(np.ones(3), size=2))
    A = torch.from_numpy(rng.dirichlet(np.ones(3), size=(2, 3)))
    A[:, 1, 1] = 0.9  # a slow state: mean stay 10 frames
    A[:, 1] /= A[:, 1].sum(-1, keepdim=True)
    same = expand_durations(prior, A, torch.ones(3, dtype=torch.long))
    assert torch.equal(same[0], prior) and torch.equal(same[1], A) and same[2].tolist() == [0, 1, 2]
    p, T, states = expand_durations(prior, A, torch.tensor([1, 4, 2]))
    assert states.tolist() == [0, 1, 1, 1, 1, 2, 2]
    torch.testing.assert_close(T.sum(-1), torch.ones(2, 7, dtype=torch.float64))
    assert (p[:, [2, 3, 4, 6]] == 0).all()  # entered at the first sub-state only
    for g in range(2):
        for first, last, s in ((1, 4, 1), (5, 6, 2)):
            assert all(T[g, k, k + 1] == 1 for k in range(first, last))  # forced steps
            mean = (last - first) + 1 / (1 - T[g, last, last])
            if 1 / (1 - A[g, s, s]) >= last - first + 1:
                torch.testing.assert_close(mean, 1 / (1 - A[g, s, s]))
            else:  # the learned mean is below the minimum: exactly the minimum
                assert T[g, last, last] == 0
    with pytest.raises(ValueError, match="min_frames"):
        expand_durations(prior, A, torch.tensor([1, 0, 1]))


def test_min_duration_makes_the_path_hold_the_chain_states():
    # speech alternates every frame between chain states 1 and 2; each state's mean stay is 5
    # frames: without durations Viterbi alternates 1, 2, 1, 2; with min_duration 0.6 it holds each >= 3
    m = ConstrainedDBN(n_states=3, n_constraints=2, reg_covar=0.0, exclusive_states={1: 2}, left_to_right=True)
    m.prior_ = torch.tensor([[1.0, 0, 0], [0.5, 0.5, 0]], dtype=torch.float64)
    m.transition_ = torch.tensor([[[1.0, 0, 0]] * 3, [[0.2, 0.8, 0], [0, 0.8, 0.2], [0.1, 0.1, 0.8]]], dtype=torch.float64)
    m.speech_mean_ = torch.zeros(3, DS, dtype=torch.float64)
    m.speech_mean_[1, 0], m.speech_mean_[2, 0], m.speech_mean_[0, 0] = 2.0, -2.0, 8.0
    m.speech_cov_ = torch.eye(DS, dtype=torch.float64).expand(3, DS, DS).clone()
    m.motion_mean_ = torch.arange(3, dtype=torch.float64)[:, None].expand(3, DM).clone()
    m.motion_cov_ = torch.eye(DM, dtype=torch.float64).expand(3, DM, DM).clone()
    m.mean_posture_ = torch.zeros(DM, dtype=torch.float64)
    speech = torch.zeros(40, DS)
    speech[:, 0] = torch.tensor([2.0, -2.0]).repeat(20)

    def runs(path):
        edges = [0, *(torch.nonzero(torch.diff(path)).flatten() + 1).tolist(), len(path)]
        return [b - a for a, b in itertools.pairwise(edges)]

    free = m.synthesize(speech, 1, smoothing=0)[:, 0].round().long()
    held = m.synthesize(speech, 1, smoothing=0, min_duration=0.6)[:, 0].round().long()
    assert set(free.tolist()) == {1, 2} and max(runs(free)) == 1
    assert set(held.tolist()) <= {1, 2} and min(runs(held)[:-1]) >= 3  # the last run may be cut by the end
    assert torch.equal(m.synthesize(speech, 1, smoothing=0, min_duration=0.0), m.synthesize(speech, 1, smoothing=0))
    for method in ("mmse", "sample"):  # every method decodes the expanded model
        assert m.synthesize(speech, 1, smoothing=0, method=method, min_duration=0.6).shape == (40, DM)
    with pytest.raises(ValueError, match="min_duration"):
        m.synthesize(speech, 1, min_duration=-1.0)


# ------------------------------------------------------------------------------------ synthesis
def test_synthesize_speaking_mask_and_outputs(planted_model):
    model, (s, _, c) = planted_model
    speaking = torch.ones(s[0].shape[0], dtype=torch.bool)
    speaking[:20] = False
    speaking[60:70] = False
    out = model.synthesize(s[0], c[0], speaking=speaking, method="mmse", smoothing=0)
    torch.testing.assert_close(out[~speaking], model.mean_posture_.float().expand(30, DM))
    # the MMSE estimate is a convex combination of the motion means
    lo, hi = model.motion_mean_.min(0).values.float(), model.motion_mean_.max(0).values.float()
    assert ((out >= lo - 1e-4) & (out <= hi + 1e-4)).all()
    vit = model.synthesize(s[0], c[0], speaking=speaking, smoothing=0)  # Viterbi, the default
    assert torch.equal(vit, model.synthesize(s[0], c[0], speaking=speaking, method="viterbi", smoothing=0))
    rows = vit[speaking]
    assert (torch.cdist(rows.double(), model.motion_mean_).min(1).values < 1e-4).all()
    drawn = model.synthesize(s[0], c[0], speaking=speaking, method="sample", smoothing=0, seed=1)
    assert (torch.cdist(drawn[speaking].double(), model.motion_mean_).min(1).values < 1e-4).all()
    assert torch.equal(drawn, model.synthesize(s[0], c[0], speaking=speaking, method="sample", smoothing=0, seed=1))
    torch.testing.assert_close(drawn[~speaking], out[~speaking])
    many = model.synthesize(s[:3], 1, smoothing=0)
    assert isinstance(many, list) and len(many) == 3
    torch.testing.assert_close(many[0], model.synthesize(s[0], 1, smoothing=0))


def test_speech_weight_lets_the_constraint_steer_the_path():
    # speech favours state 0 by ~6.75 nats a frame; constraint 1's transitions favour state 1 by
    # log(0.9 / 0.1) = 2.2: the full speech weight keeps state 0, a small one follows the constraint
    m = ConstrainedDBN(n_states=2, n_constraints=2, reg_covar=0.0)
    m.prior_ = torch.tensor([[0.9, 0.1], [0.1, 0.9]], dtype=torch.float64)
    m.transition_ = m.prior_[:, None, :].expand(2, 2, 2).clone()
    m.speech_mean_ = torch.stack([torch.zeros(DS), torch.full((DS,), 1.5)]).double()
    m.speech_cov_ = torch.eye(DS, dtype=torch.float64).expand(2, DS, DS).clone()
    m.motion_mean_ = torch.tensor([[0.0] * DM, [1.0] * DM], dtype=torch.float64)
    m.motion_cov_ = torch.eye(DM, dtype=torch.float64).expand(2, DM, DM).clone()
    m.mean_posture_ = torch.zeros(DM, dtype=torch.float64)
    speech = torch.randn(300, DS, generator=torch.Generator().manual_seed(0))
    for method in ("viterbi", "mmse", "sample"):
        gesture = [float(m.synthesize(speech, 1, method=method, smoothing=0, speech_weight=w)[:, 0].mean())
                   for w in (1.0, 0.5, 0.2, 0.0)]
        assert gesture[0] < 0.2 and gesture[-1] > 0.8, (method, gesture)
        assert all(a <= b + 0.05 for a, b in zip(gesture, gesture[1:])), (method, gesture)
        # under constraint 0 the transitions agree with the speech: state 0 whatever the weight
        assert float(m.synthesize(speech, 0, method=method, smoothing=0, speech_weight=0.2)[:, 0].mean()) < 0.2
    assert torch.equal(m.synthesize(speech, 1, smoothing=0), m.synthesize(speech, 1, smoothing=0, speech_weight=1.0))
    for bad in (-0.5, math.inf, math.nan):
        with pytest.raises(ValueError, match="speech_weight"):
            m.synthesize(speech, 1, speech_weight=bad)


def test_synthesize_smooths_and_denormalises(planted_model):
    model, (s, _, _) = planted_model
    raw = model.synthesize(s[1], 1, method="mmse", smoothing=0)
    smooth = model.synthesize(s[1], 1, method="mmse")  # DEFAULT_SMOOTHING (0.03 s) at the model's 30 fps
    torch.testing.assert_close(smooth, model.synthesize(s[1], 1, method="mmse", smoothing=DEFAULT_SMOOTHING))
    # a jump between states becomes a ramp
    assert torch.diff(smooth, dim=0).abs().max() < 0.8 * torch.diff(raw, dim=0).abs().max()
    assert (smooth - raw).abs().mean() < raw.std()
    normed = copy.deepcopy(model)
    normed.motion_norm = ZNorm().fit([torch.tensor([[0.0, 10.0, -5.0], [2.0, 30.0, -5.0]])])
    torch.testing.assert_close(normed.synthesize(s[1], 1, method="mmse", smoothing=0),
                               normed.motion_norm.inverse_transform(raw))
    bare = copy.deepcopy(model)
    bare.fps = None
    torch.testing.assert_close(bare.synthesize(s[1], 1, method="mmse"), raw)  # no frame rate: not smoothed
    with pytest.raises(ValueError, match="frame rate"):
        bare.synthesize(s[1], 1, smoothing=0.1)


# ------------------------------------------------------------------------------------ slerp
def test_slerp_smooth_properties():
    T = 40
    const = torch.tensor([[10.0, -20.0, 5.0, 0.0, 30.0, 0.0]]).expand(T, 6)
    torch.testing.assert_close(slerp_smooth(const, fps=30), const, atol=1e-4, rtol=0)
    # a step is smoothed symmetrically (zero phase) and stays between the two levels
    step = torch.zeros(T, 3)
    step[T // 2:, 1] = 10.0
    y = slerp_smooth(step, fps=30, time_constant=0.1)
    assert (y[:, 1] >= -1e-4).all() and (y[:, 1] <= 10 + 1e-4).all()
    assert 0 < float(y[T // 2 - 1, 1]) < 5 < float(y[T // 2, 1]) < 10
    # yaw crossing +-180 is smoothed through 180, not through 0
    wrap = torch.zeros(T, 3)
    wrap[:, 0] = torch.where(torch.arange(T) < T // 2, 179.0, -179.0)
    yw = slerp_smooth(wrap, fps=30)
    assert (yw[:, 0].abs() > 178).all()
    assert torch.equal(slerp_smooth(step, fps=30, time_constant=0), step)
    assert SlerpSmooth(fps=30)(step).shape == step.shape
    with pytest.raises(ValueError, match="3J"):
        slerp_smooth(torch.zeros(5, 4), fps=30)


def test_slerp_smooth_compiled_matches_autograd_path():
    # without grad the recursion runs compiled; with grad as torch ops: the same filter
    g = torch.Generator().manual_seed(0)
    x = torch.randn(200, 12, generator=g, dtype=torch.float64).cumsum(0) * 4
    x[:, 1::3] = x[:, 1::3].clamp(-85, 85)
    fast = slerp_smooth(x, fps=30, time_constant=0.1)
    slow = slerp_smooth(x.clone().requires_grad_(), fps=30, time_constant=0.1).detach()
    torch.testing.assert_close(fast, slow, rtol=0, atol=1e-9)
    assert (fast - x).abs().max() > 1.0  # it did smooth


def test_slerp_smooth_gradcheck():
    x = (torch.randn(6, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 20).requires_grad_()
    assert torch.autograd.gradcheck(lambda a: slerp_smooth(a, fps=30, time_constant=0.05), (x,))


def test_closest_euler_is_the_same_rotation():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(100, 3, generator=g, dtype=torch.float64) * torch.tensor([340.0, 170.0, 340.0]) - torch.tensor([170.0, 85.0, 170.0])
    alt = torch.stack([a[:, 0] + 180, 180 - a[:, 1], a[:, 2] + 180], 1)
    torch.testing.assert_close(euler_to_matrix(alt, "YXZ"), euler_to_matrix(a, "YXZ"))
    ref = alt + torch.randn(100, 3, generator=g, dtype=torch.float64)
    torch.testing.assert_close(_closest_euler(a, ref), alt)


# ------------------------------------------------------------------------------- persistence
def test_save_load_keeps_the_chain(tmp_path):
    s, m, c = planted(4, seed=2, T=40)
    model = ConstrainedDBN(n_states=5, n_constraints=2, max_iter=3, exclusive_states={1: 2}, left_to_right=True).fit(s, m, c)
    model.save(tmp_path / "chain.pt")
    back = ConstrainedDBN.load(tmp_path / "chain.pt")
    assert back.left_to_right and back.exclusive_states == {1: 2}
    assert torch.equal(back.synthesize(s[0], 1, min_duration=0.5, smoothing=0), model.synthesize(s[0], 1, min_duration=0.5, smoothing=0))


def test_save_load_keeps_the_mean_prior(tmp_path):
    s, m, c = swings_in_noise(np.random.default_rng(1), n_runs=4)
    model = ConstrainedDBN(n_states=5, n_constraints=2, max_iter=3, exclusive_states={1: 3}, left_to_right=True,
                           mean_prior=50.0).fit(s, m, c)
    model.save(tmp_path / "map.pt")
    back = ConstrainedDBN.load(tmp_path / "map.pt")
    assert back.mean_prior == 50.0 and torch.equal(back.motion_mean_prior_, model.motion_mean_prior_)
    # warm start continues towards the same prior means
    model.fit(s, m, c, warm_start=True)
    back.fit(s, m, c, warm_start=True)
    assert torch.equal(back.motion_mean_, model.motion_mean_)
    # a checkpoint written before mean_prior existed (no prior means) still loads and synthesizes
    del model.motion_mean_prior_
    model.mean_prior = 0.0
    model.save(tmp_path / "old.pt")
    old = ConstrainedDBN.load(tmp_path / "old.pt")
    assert not hasattr(old, "motion_mean_prior_") and old.synthesize(s[0], 1, smoothing=0).shape == m[0].shape


def test_save_load_round_trip(planted_model, tmp_path):
    model, (s, m, c) = planted_model
    model = copy.deepcopy(model)
    model.motion_norm = ZNorm().fit([torch.randn(20, DM)])
    path = tmp_path / "head.pt"
    model.save(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["head.pt"]
    back = ConstrainedDBN.load(path)
    assert_params_close(model, back, rtol=0, atol=0)
    assert (back.region, back.constraint_labels, back.fps, back.n_states) == ("head", ["none", "nod"], 30.0, 6)
    torch.testing.assert_close(back.motion_norm.mean_, model.motion_norm.mean_)
    assert (back.history_, back.n_iter_, back.converged_) == (model.history_, model.n_iter_, model.converged_)
    torch.testing.assert_close(back.synthesize(s[0], "nod"), model.synthesize(s[0], "nod"))
    assert back.log_likelihood(s, m, c) == model.log_likelihood(s, m, c)


def test_load_errors(tmp_path, planted_model):
    with pytest.raises(FormatError, match="no such file"):
        ConstrainedDBN.load(tmp_path / "missing.pt")
    model = copy.deepcopy(planted_model[0])
    model.motion_norm = ZNorm().fit([torch.randn(20, DM)])
    model.save(tmp_path / "m.pt")
    payload = torch.load(tmp_path / "m.pt", weights_only=True)
    payload["motion_norm"]["std"] = torch.zeros(DM)
    torch.save(payload, tmp_path / "bad_norm.pt")
    with pytest.raises(FormatError, match="bad_norm.pt.*motion_norm"):
        ConstrainedDBN.load(tmp_path / "bad_norm.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"junk")
    with pytest.raises(FormatError, match="junk.pt"):
        ConstrainedDBN.load(junk)
    other = tmp_path / "other.pt"
    torch.save({"format": "something else"}, other)
    with pytest.raises(FormatError, match="not a torchgesture.ConstrainedDBN"):
        ConstrainedDBN.load(other)


# ------------------------------------------------------------------------------------ errors
def test_input_errors(planted_model):
    model, (s, m, c) = planted_model
    with pytest.raises(ValueError, match=r"out of range \[0, 2\).*none, nod"):
        model.log_likelihood(s[0], m[0], torch.full_like(c[0], 5))
    with pytest.raises(ValueError, match="unknown constraint 'shake'; known: none, nod"):
        model.synthesize(s[0], "shake")
    with pytest.raises(ValueError, match="features, expected 6"):
        model.synthesize(s[0][:, :5], 0)
    with pytest.raises(ValueError, match="motion sequence 0 has 2 features, expected 3"):
        model.log_likelihood(s[0], m[0][:, :2], c[0])
    with pytest.raises(ValueError, match="to match its speech"):
        model.log_likelihood(s[0], m[0][:-1], c[0])
    with pytest.raises(ValueError, match="to match its speech"):
        model.synthesize(s[0], c[0][:-1])
    with pytest.raises(ValueError, match="integers"):
        model.synthesize(s[0], c[0].float())
    with pytest.raises(ValueError, match="NaN"):
        model.synthesize(torch.full_like(s[0], float("nan")), 0)
    with pytest.raises(ValueError, match="2 speech sequences but 1 motion"):
        ConstrainedDBN(2, 2).fit(s[:2], m[:1], c[:2])
    with pytest.raises(ValueError, match="method"):
        model.synthesize(s[0], 0, method="bogus")
    with pytest.raises(ValueError, match="speaking mask"):
        model.synthesize(s[0], 0, speaking=torch.ones(3, dtype=torch.bool))
    with pytest.raises(RuntimeError, match="not fitted"):
        ConstrainedDBN(2, 2).synthesize(s[0], 0)
    with pytest.raises(ValueError, match="covariance"):
        ConstrainedDBN(covariance="tied")
    with pytest.raises(ValueError, match="labels"):
        ConstrainedDBN(n_constraints=3, constraint_labels=["a", "b"])


def test_fit_accepts_single_tensors_and_labels():
    s, m, _ = planted(1, seed=5, T=50)
    model = ConstrainedDBN(3, 2, max_iter=3, constraint_labels=["none", "nod"], verbose=True).fit(s[0], m[0], "nod")
    assert model.n_iter_ == 3 and model.prior_.shape == (2, 3)
    assert math.isfinite(model.log_likelihood(s[0], m[0], 1))
    model.fit(s[0][:, :4], m[0][:, :2], 0)  # a fresh fit takes the new dimensions
    assert model.speech_mean_.shape == (3, 4) and model.motion_cov_.shape == (3, 2, 2)
    with pytest.raises(ValueError, match="features, expected 4"):
        model.fit(s[0], m[0][:, :2], 0, warm_start=True)


# --------------------------------------------------------------------------- deltas and MLPG
def delta_operator(T: int) -> np.ndarray:
    """The dense ``(T, T)`` matrix of :func:`deltas` (borders replicated), written out row by row."""
    W = np.zeros((T, T))
    for t in range(T):
        W[t, min(t + 1, T - 1)] += 0.5
        W[t, max(t - 1, 0)] -= 0.5
    return W


def test_deltas_matches_the_operator_and_rejects_bad_shapes():
    x = torch.randn(9, 2, dtype=torch.float64)
    torch.testing.assert_close(deltas(x), torch.from_numpy(delta_operator(9) @ x.numpy()))
    assert deltas(x[:1]).abs().max() == 0  # one frame: no motion
    with pytest.raises(ValueError, match=r"\(T, D\)"):
        deltas(torch.zeros(4))


@pytest.mark.parametrize("T", [1, 2, 3, 11])
def test_mlpg_solves_the_weighted_least_squares(T):
    rng = np.random.default_rng(T)
    m, d = rng.normal(size=(T, 2)), rng.normal(size=(T, 2))
    v, w = rng.uniform(0.1, 2.0, size=(T, 2)), rng.uniform(0.1, 2.0, size=(T, 2))
    out = mlpg(*(torch.from_numpy(a) for a in (m, v, d, w)))
    assert out.shape == (T, 2) and out.dtype == torch.float64
    W = delta_operator(T)
    for k in range(2):  # the normal equations, dense
        P, Q = np.diag(1 / v[:, k]), np.diag(1 / w[:, k])
        ref = np.linalg.solve(P + W.T @ Q @ W, P @ m[:, k] + W.T @ Q @ d[:, k])
        np.testing.assert_allclose(out[:, k].numpy(), ref, rtol=1e-9, atol=1e-12)


def test_mlpg_limits_and_errors():
    T = 30
    mean = torch.linspace(-1, 1, T, dtype=torch.float64).reshape(T, 1) ** 3
    inf = torch.full_like(mean, math.inf)
    one = torch.ones_like(mean)
    # deltas without weight: the statics come back; consistent deltas of the statics change nothing
    torch.testing.assert_close(mlpg(mean, one, torch.zeros_like(mean), inf), mean)
    torch.testing.assert_close(mlpg(mean, one, deltas(mean), one * 1e-3), mean)
    # statics held loosely at 0, deltas tight at a constant slope: a ramp of that slope about 0
    # (inside; the replicated borders halve the slope their rows see)
    ramp = mlpg(torch.zeros_like(mean), one * 1e6, torch.full_like(mean, 0.5), one * 1e-8)[:, 0]
    torch.testing.assert_close((ramp[2:] - ramp[:-2])[2:-2] / 2, torch.full((T - 6,), 0.5, dtype=torch.float64), atol=0.02, rtol=0)
    assert abs(float(ramp.mean())) < 0.01
    with pytest.raises(ValueError, match="one shape"):
        mlpg(mean, one, mean[:-1], one)
    with pytest.raises(ValueError, match="> 0"):
        mlpg(mean, one * 0, mean, one)


def test_deltas_model_is_the_plain_model_on_appended_deltas():
    s, m, c = planted(6, seed=3, T=60)
    kw = {"n_states": 4, "n_constraints": 2, "seed": 0, "max_iter": 6}
    dyn = ConstrainedDBN(**kw, deltas=True).fit(s, m, c)
    augmented = [torch.cat([x, deltas(x.double()).float()], 1) for x in m]
    plain = ConstrainedDBN(**kw).fit(s, augmented, c)
    assert dyn.motion_mean_.shape == (4, 2 * DM) and dyn.mean_posture_.shape == (2 * DM,)
    for name in PARAMS:
        assert torch.equal(getattr(dyn, name), getattr(plain, name)), name
    assert dyn.history_ == plain.history_
    assert dyn.log_likelihood(s, m, c) == plain.log_likelihood(s, augmented, c)
    with pytest.raises(ValueError, match=f"expected {DM}"):  # it takes the static motion
        dyn.log_likelihood(s, augmented, c)


def test_deltas_synthesis_is_mlpg_of_the_decoded_states():
    s, m, c = planted(8, seed=4)
    model = ConstrainedDBN(n_states=6, n_constraints=2, seed=0, max_iter=20, deltas=True).fit(s, m, c)
    speech = planted(2, seed=5)[0][0]
    path, _ = viterbi(model._emission(model._batches([speech], None, [torch.ones(len(speech), dtype=torch.long)])[0],
                                      model._device_params(), with_motion=False),
                      torch.ones(1, len(speech), dtype=torch.long), torch.tensor([len(speech)]), model.prior_, model.transition_)
    mean = model.motion_mean_[path[0]]
    var = torch.diagonal(model.motion_cov_, dim1=-2, dim2=-1)[path[0]]
    ref = mlpg(mean[:, :DM], var[:, :DM], mean[:, DM:], var[:, DM:]).float()
    out = model.synthesize(speech, 1, smoothing=0)
    torch.testing.assert_close(out, ref)
    assert out[:, 1].std() > 6  # the planted nod is still there
    for method in ("mmse", "sample"):
        other = model.synthesize(speech, 1, method=method, smoothing=0)
        assert other.shape == (len(speech), DM) and bool(torch.isfinite(other).all())
        assert np.corrcoef(other[:, 1].numpy(), out[:, 1].numpy())[0, 1] > 0.8, method


def test_deltas_synthesis_eases_into_silence_and_round_trips(tmp_path):
    s, m, c = planted(6, seed=6)
    model = ConstrainedDBN(n_states=6, n_constraints=2, seed=0, max_iter=10, deltas=True, fps=30.0).fit(s, m, c)
    speech = s[1]
    speaking = torch.ones(len(speech), dtype=torch.bool)
    speaking[40:80] = False
    out = model.synthesize(speech, 1, speaking=speaking, smoothing=0)
    rest = model.mean_posture_[:DM].float()
    assert (out[55:65] - rest).abs().max() < 1.0  # deep in the silence: the average posture
    assert (out[40] - rest).abs().max() > (out[60] - rest).abs().max()  # eased into, not jumped to
    model.save(tmp_path / "dyn.pt")
    back = ConstrainedDBN.load(tmp_path / "dyn.pt")
    assert back.deltas
    torch.testing.assert_close(back.synthesize(speech, 1, speaking=speaking), model.synthesize(speech, 1, speaking=speaking))


@pytest.fixture(scope="module")
def beat2_runs(beat2):
    """The speaking runs of BEAT2 2_scott_0_1_1 at 30 fps: ``(speech, {region: z-normalised
    motion}, constraint)`` with constraint values painted on alternate runs."""
    from torchgesture.features import resample
    from torchgesture.generators import speaking_runs
    from torchgesture.io import read_motion
    from torchgesture.speech import prosody_from_file

    session = read_motion(beat2 / "2_scott_0_1_1.npz")
    motion = {r: resample(session.region(r), session.fps, 30.0).double() for r in ("head", "hands")}
    prosody = prosody_from_file(beat2 / "2_scott_0_1_1.wav", 30.0, n_frames=motion["head"].shape[0],
                                textgrid=beat2 / "2_scott_0_1_1.TextGrid")
    runs = [(a, b) for a, b in speaking_runs(prosody.speaking) if b - a >= 3]
    assert len(runs) >= 10
    motion = {r: ZNorm().fit([m]).transform(m) for r, m in motion.items()}
    speech = [prosody.features[a:b].double() for a, b in runs]
    moves = {r: [m[a:b] for a, b in runs] for r, m in motion.items()}
    constraint = [torch.full((b - a,), k % 3, dtype=torch.long) for k, (a, b) in enumerate(runs)]
    return speech, moves, constraint


@pytest.mark.parametrize("region,structure", [
    ("head", {}),                                                                  # the paper's DBN
    ("head", {"exclusive_states": {1: 6, 2: 6}, "mean_prior": math.inf, "deltas": True}),
    ("hands", {"exclusive_states": {1: 4, 2: 4}, "mean_prior": math.inf}),         # the recipes' hands DBN
])
def test_fifty_em_iterations_on_real_speech_and_motion(beat2_runs, region, structure):
    """The issue's robustness check on real data: BEAT2 prosody and mocap, 50 EM iterations
    without early stopping: everything stays finite and the log-likelihood never decreases."""
    speech, moves, constraint = beat2_runs
    moves = moves[region]
    model = ConstrainedDBN(n_states=16, n_constraints=3, max_iter=50, tol=-math.inf, **structure)
    model.fit(speech, moves, constraint)
    history = np.asarray(model.history_)
    assert model.n_iter_ == 50 and np.isfinite(history).all()
    assert (np.diff(history) >= -1e-6 * np.abs(history[1:])).all(), np.diff(history).min()
    for name in PARAMS:
        assert torch.isfinite(getattr(model, name)).all(), name
    out = model.synthesize(speech[:2], [c[:1].expand(s.shape[0]) for c, s in zip(constraint, speech[:2])])
    assert all(torch.isfinite(o).all() and o.shape == m.shape for o, m in zip(out, moves[:2]))
