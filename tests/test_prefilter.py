"""One-class SVM prefilter: segment stds, LOO selection, sklearn API, torch inference."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from sklearn.datasets import make_blobs
from sklearn.utils.estimator_checks import parametrize_with_checks

from torchgesture.prefilter import OneClassPrefilter, Prefilter, prefilter_mask, segment_std
from torchgesture.segment import multiscale_segments


def naive_std(stream, starts, lengths):
    T, D = stream.shape
    out = torch.full((len(starts), len(lengths), D), float("nan"), dtype=torch.float64)
    for i, s in enumerate(starts.tolist()):
        for j, l in enumerate(lengths.tolist()):
            if s + l <= T:
                out[i, j] = stream[s:s + l].double().std(0, unbiased=False)
    return out


def correlated_examples(n=10, seed=0):
    """dims 0 and 1 scale with one amplitude per example; dim 2 is independent noise."""
    rng = np.random.default_rng(seed)
    amp = rng.permutation(np.linspace(5.0, 15.0, n))
    noise = rng.permutation(np.linspace(1.0, 20.0, n))
    noise[np.argmin(amp)], noise[np.argmin(noise)] = noise[np.argmin(noise)], noise[np.argmin(amp)]
    noise = np.roll(noise, 1)               # its smallest value sits on another example than amp's
    assert np.argmin(noise) != np.argmin(amp)
    return np.stack([amp * 1.0, amp * 0.5 + 1.0, noise], 1)


# ---- segment_std ----------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_segment_std_matches_naive(dtype):
    g = torch.Generator().manual_seed(0)
    stream = (torch.randn(80, 3, generator=g, dtype=torch.float64) * 5 + 170.0).to(dtype)  # big offset
    starts, lengths = torch.tensor([0, 3, 10, 41, 70, 79]), torch.tensor([1, 2, 7, 10, 40])
    got = segment_std(stream, starts, lengths)
    assert got.shape == (6, 5, 3) and got.dtype == dtype
    ref = naive_std(stream, starts, lengths).to(dtype)
    assert torch.equal(torch.isnan(got), torch.isnan(ref))
    # prefix-sum rounding is absolute (~sqrt(eps * sum x^2)), so it shows only near std 0
    rtol = 1e-9 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(got, ref, rtol=rtol, atol=1e-5, equal_nan=True)
    assert got[:, 0].max() < 1e-5                                  # one-frame segments: 0 up to rounding


def test_segment_std_gradcheck():
    stream = torch.randn(12, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: segment_std(x, torch.tensor([0, 4]), torch.tensor([3, 6])), (stream,))


@pytest.mark.parametrize("args, match", [
    ((torch.zeros(10), [0], [2]), "floating-point"),
    ((torch.zeros(10, 2, dtype=torch.long), [0], [2]), "floating-point"),
    ((torch.zeros(10, 2), [-1], [2]), ">= 0"),
    ((torch.zeros(10, 2), [0], [0]), ">= 1"),
    ((torch.zeros(10, 2), [0.5], [2]), "integers"),
    ((torch.zeros(10, 2), [[0]], [2]), "1-D"),
])
def test_segment_std_errors(args, match):
    with pytest.raises(ValueError, match=match):
        segment_std(args[0], torch.as_tensor(args[1]), torch.as_tensor(args[2]))


# ---- leave-one-out selection ----------------------------------------------------------------

@pytest.mark.parametrize("n, nu", [(5, 0.05), (10, 0.05), (12, 0.1), (20, 0.1), (30, 0.2)])
def test_single_classifier_loo_accuracy_is_rank_based(n, nu):
    X = np.random.default_rng(n).gamma(3.0, 2.0, size=(n, 2))
    pf = OneClassPrefilter(nu=nu).fit(X)
    np.testing.assert_allclose(pf.loo_accuracy_, 1 - math.ceil(nu * (n - 1)) / n)


def test_selection_drops_the_noise_dimension():
    X = correlated_examples()
    pf = OneClassPrefilter().fit(X)
    np.testing.assert_allclose(pf.loo_accuracy_, 0.9)              # a tie: LOO per dim is rank-based
    assert pf.selected_.tolist() == [True, True, False]
    assert pf.fused_accuracy_ == pytest.approx(0.9) and pf.target_met_
    # the paper's primary key: the dimension with the lowest individual accuracy goes first
    X2 = np.concatenate([X, X[:, :1] * 1.5], 1)
    X2[np.argsort(X2[:, 3])[:3], 3] = 0.0                           # 3 tied zeros: dim 3 rejects more
    pf2 = OneClassPrefilter().fit(X2)
    assert pf2.loo_accuracy_[3] < 0.9 and not pf2.selected_[3] and pf2.target_met_


def test_all_kept_when_target_met_and_best_kept_when_not():
    X = correlated_examples()[:, :2]
    pf = OneClassPrefilter().fit(X)
    assert pf.selected_.all() and pf.fused_accuracy_ >= 0.85
    few = OneClassPrefilter().fit(correlated_examples(n=5))        # 1 - 1/5 < 0.85 for any dimension
    assert few.selected_.sum() == 1 and not few.target_met_
    assert few.fused_accuracy_ == pytest.approx(0.8)
    none = OneClassPrefilter(target_accuracy=0.0).fit(correlated_examples())
    assert none.selected_.all()


def test_linear_export_matches_estimators():
    pf = OneClassPrefilter().fit(correlated_examples())
    for d, est in enumerate(pf.estimators_):
        x = np.linspace(0, 20, 7)
        np.testing.assert_allclose(pf.weights_[d] * x + pf.offsets_[d], est.decision_function(x[:, None]), atol=1e-9)
    # a 1-D linear one-class SVM on positive data is a lower threshold near the smallest example
    thresholds = -pf.offsets_ / pf.weights_
    np.testing.assert_allclose(thresholds, correlated_examples().min(0), rtol=1e-6)


@pytest.mark.parametrize("X, kw, match", [
    (np.ones((0, 3)), {}, "0 sample"),
    (np.array([[1.0, np.nan], [2.0, 1.0]]), {}, "NaN"),
    (np.array([[1.0, -2.0], [2.0, 1.0]]), {}, "Negative"),
    (np.ones((5, 2)), dict(nu=0.0), "nu"),
    (np.ones((5, 2)), dict(target_accuracy=1.5), "target_accuracy"),
    (np.ones((5, 2)), dict(kernel="precomputed"), "kernel"),
])
def test_fit_errors(X, kw, match):
    with pytest.raises(ValueError, match=match):
        OneClassPrefilter(**kw).fit(X)


def test_outlier_api_on_non_negative_data():
    # check_outliers_train / check_outliers_fit_predict on blobs shifted to be non-negative
    X, _ = make_blobs(n_samples=120, random_state=0)
    X = X - X.min()
    pf = OneClassPrefilter().fit(X)
    y = pf.predict(X)
    assert y.dtype.kind == "i" and set(np.unique(y)) == {-1, 1}
    dec = pf.decision_function(X)
    np.testing.assert_array_equal(np.where(dec >= 0, 1, -1), y)
    np.testing.assert_allclose(pf.score_samples(X) - pf.offset_, dec)
    np.testing.assert_array_equal(OneClassPrefilter().fit_predict(X), y)


def test_rbf_kernel_runs_in_sklearn_only():
    X = correlated_examples()
    pf = OneClassPrefilter(kernel="rbf", gamma=0.1).fit(X)
    assert pf.predict(np.zeros((2, 3))).shape == (2,) and not hasattr(pf, "weights_")
    with pytest.raises(ValueError, match="linear"):
        Prefilter.from_estimator(pf)


# The two outlier checks fit on make_blobs data, which has negative values; the prefilter's input
# is standard deviations and fit rejects negative values (positive_only tag), a tag these two
# checks do not honour. test_outlier_api_on_non_negative_data runs their assertions on shifted data.
_EXPECTED_FAILED = {
    "check_outliers_train": "fits on blobs with negative values; the input is non-negative stds",
    "check_outliers_fit_predict": "fits on blobs with negative values; the input is non-negative stds",
}


@parametrize_with_checks([OneClassPrefilter()], expected_failed_checks=lambda est: _EXPECTED_FAILED)
def test_sklearn_compatible(estimator, check):
    check(estimator)


# ---- torch inference ------------------------------------------------------------------------

def test_torch_mask_equals_sklearn_predict():
    pf = OneClassPrefilter().fit(correlated_examples())
    g = torch.Generator().manual_seed(3)
    stds = torch.rand(40, 7, 3, generator=g, dtype=torch.float64) * 20
    stds[0, 0] = torch.from_numpy(correlated_examples()[0])          # a training example itself
    mask = prefilter_mask(stds, torch.from_numpy(pf.weights_), torch.from_numpy(pf.offsets_),
                          torch.from_numpy(pf.selected_))
    ref = pf.predict(stds.reshape(-1, 3).numpy()).reshape(40, 7) == 1
    assert mask.shape == (40, 7) and np.array_equal(mask.numpy(), ref)
    assert 0 < mask.sum() < mask.numel()


def test_prefilter_mask_rules():
    w, b = torch.tensor([1.0, 2.0]), torch.tensor([-1.0, -2.0])
    stds = torch.tensor([[1.0, 1.0], [0.5, 5.0], [float("nan"), 5.0]])
    assert prefilter_mask(stds, w, b, torch.tensor([True, True])).tolist() == [True, False, False]
    assert prefilter_mask(stds, w, b, torch.tensor([False, True])).tolist() == [True, True, False]
    assert prefilter_mask(stds, w, b, torch.tensor([False, False])).tolist() == [True, True, False]
    with pytest.raises(ValueError, match="disagree"):
        prefilter_mask(stds, w[:1], b, torch.tensor([True, True]))


def test_prefilter_module_on_a_segmented_stream():
    g = torch.Generator().manual_seed(0)
    t = torch.arange(400.0).unsqueeze(1)
    moving = torch.cat([(t / 3).sin(), (t / 5).cos(), torch.randn(400, 1, generator=g)], 1) * 10
    stream = torch.cat([torch.zeros(200, 3), moving[:200], torch.zeros(100, 3)])     # still / moving / still
    seg = multiscale_segments(stream.shape[0], [20, 25])
    est = OneClassPrefilter().fit(segment_std(moving, torch.arange(0, 180, 18), torch.tensor([22]))[:, 0].numpy())
    module = Prefilter.from_estimator(est)
    assert set(dict(module.named_buffers())) == {"weights", "offsets", "selected"}
    mask = module(stream, seg.starts, seg.lengths)
    assert mask.shape == seg.mask.shape
    stds = segment_std(stream, seg.starts, seg.lengths)
    ref = est.predict(stds.reshape(-1, 3).double().nan_to_num(-1.0).clamp_min(0).numpy()).reshape(mask.shape) == 1
    valid = ~torch.isnan(stds).any(-1)
    assert torch.equal(mask[valid], torch.from_numpy(ref)[valid]) and not mask[~valid].any()
    still = seg.starts[:, None] + seg.lengths[None] <= 200
    moving_only = (seg.starts >= 200)[:, None] & (seg.starts[:, None] + seg.lengths <= 400) & seg.mask
    assert not mask[still].any() and mask[moving_only].float().mean() > 0.8
    state = module.state_dict()
    clone = Prefilter(torch.zeros(3), torch.zeros(3), torch.zeros(3, dtype=torch.bool))
    clone.load_state_dict(state)
    assert torch.equal(clone(stream, seg.starts, seg.lengths), mask)
    with pytest.raises(ValueError, match=r"\(D,\)"):
        Prefilter(torch.zeros(3), torch.zeros(2), torch.zeros(3, dtype=torch.bool))
