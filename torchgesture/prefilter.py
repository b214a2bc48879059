"""One-class SVM prefilter (paper Section 4.3, first step).

One linear one-class SVM (scikit-learn's :class:`~sklearn.svm.OneClassSVM`, which wraps LIBSVM)
per feature dimension, trained on the standard deviation of that angle within each example;
the classifiers are selected by leave-one-out over the examples and fused with AND. A segment
passes when every selected classifier accepts it.

Training and scoring use the same statistic, :func:`segment_std` (population standard deviation,
``ddof = 0``, over the segment's frames). With a linear kernel each classifier is the affine
function ``w_d · x_d + b_d`` of one feature (``b_d = -ρ_d``), so the fitted estimator exports
``weights_`` / ``offsets_`` and :func:`prefilter_mask` scores every (start, length) segment of a
stream at once in torch, bit-identical to :meth:`OneClassPrefilter.predict`. The rules are in
``docs/stages.md``.
"""
from __future__ import annotations

import numpy as np
import torch
from sklearn.base import BaseEstimator, OutlierMixin
from sklearn.svm import OneClassSVM
from sklearn.utils.validation import check_is_fitted, check_non_negative
from torch import nn

try:
    from sklearn.utils.validation import validate_data
except ImportError:  # scikit-learn < 1.6
    def validate_data(estimator, X, **kwargs):
        return estimator._validate_data(X, **kwargs)

__all__ = ["segment_std", "prefilter_mask", "OneClassPrefilter", "Prefilter"]

_KERNELS = ("linear", "poly", "rbf", "sigmoid")


def _as_long_1d(v, what: str) -> torch.Tensor:
    t = torch.as_tensor(v)
    if t.ndim != 1 or t.is_floating_point() or t.is_complex() or t.dtype == torch.bool:
        raise ValueError(f"{what} must be a 1-D tensor of integers, got {t.dtype} of shape {tuple(t.shape)}")
    return t.long()


def segment_std(stream: torch.Tensor, starts, lengths) -> torch.Tensor:
    """Per-dimension standard deviation of every segment ``[starts[s], starts[s] + lengths[l])``.

    O(1) per segment from float64 prefix sums of the mean-centred stream and its square:
    ``std = sqrt(max(0, Σx² / n - (Σx / n)²))`` (population std, ``ddof = 0``; a one-frame
    segment has std 0). Segments running past the end of the stream get NaN, so the ``(S, L)``
    grid of a :class:`~torchgesture.segment.Segmentation` can be passed whole. Differentiable
    with respect to ``stream`` (except at std 0, where the square root is not).

    Args:
        stream: ``(T, D)`` floating-point frames.
        starts: ``(S,)`` integer start frames, ``>= 0``.
        lengths: ``(L,)`` integer lengths, ``>= 1``.

    Returns:
        ``(S, L, D)`` in ``stream``'s dtype.

    >>> x = torch.tensor([[0.0], [2.0], [4.0], [4.0]])
    >>> segment_std(x, torch.tensor([0, 2]), torch.tensor([1, 2, 3])).squeeze(-1)
    tensor([[0.0000, 1.0000, 1.6330],
            [0.0000, 0.0000,    nan]])
    """
    if not isinstance(stream, torch.Tensor) or stream.ndim != 2 or not stream.is_floating_point():
        raise ValueError(f"segment_std expects a (T, D) floating-point tensor, got {getattr(stream, 'shape', type(stream))}")
    starts = _as_long_1d(starts, "starts").to(stream.device)
    lengths = _as_long_1d(lengths, "lengths").to(stream.device)
    if (starts < 0).any() or (lengths < 1).any():
        raise ValueError("starts must be >= 0 and lengths >= 1")
    T, D = stream.shape
    x = stream.to(torch.float64)
    if T:
        x = x - x.detach().mean(0)   # centring keeps the prefix sums small (no cancellation)
    zero = x.new_zeros(1, D)
    c1 = torch.cat([zero, torch.cumsum(x, 0)])
    c2 = torch.cat([zero, torch.cumsum(x * x, 0)])
    end = starts.unsqueeze(1) + lengths.unsqueeze(0)                    # (S, L)
    inside = end <= T
    a, b = starts.clamp(max=T), end.clamp(max=T)
    n = lengths.to(torch.float64).view(1, -1, 1)
    mean = (c1[b] - c1[a].unsqueeze(1)) / n
    var = ((c2[b] - c2[a].unsqueeze(1)) / n - mean * mean).clamp_min(0.0)
    std = torch.where(inside.unsqueeze(-1), var.sqrt(), torch.full_like(var, torch.nan))
    return std.to(stream.dtype)


def prefilter_mask(stds: torch.Tensor, weights: torch.Tensor, offsets: torch.Tensor,
                   selected: torch.Tensor) -> torch.Tensor:
    """AND of the selected per-dimension linear one-class SVMs: ``(..., D)`` stds → ``(...)`` bool.

    A segment passes when ``weights[d] · stds[..., d] + offsets[d] >= 0`` for every selected
    ``d`` (computed in float64, as :meth:`OneClassPrefilter.predict` does). Segments with a NaN
    std (outside the stream) never pass; with no dimension selected every other segment passes.

    >>> stds = torch.tensor([[[0.5, 3.0], [2.0, 3.0]]])
    >>> prefilter_mask(stds, torch.tensor([1.0, 1.0]), torch.tensor([-1.0, -5.0]),
    ...                torch.tensor([True, False]))
    tensor([[False,  True]])
    """
    if stds.ndim < 1 or not (weights.shape == offsets.shape == selected.shape == stds.shape[-1:]):
        raise ValueError(f"stds (..., D) and weights/offsets/selected (D,) disagree: {tuple(stds.shape)}, "
                         f"{tuple(weights.shape)}, {tuple(offsets.shape)}, {tuple(selected.shape)}")
    sel = selected.to(device=stds.device, dtype=torch.bool)
    x = stds.to(torch.float64)
    dec = x[..., sel] * weights.to(x)[sel] + offsets.to(x)[sel]
    return (dec >= 0).all(-1) & ~torch.isnan(x).any(-1)


class OneClassPrefilter(OutlierMixin, BaseEstimator):
    """Per-dimension one-class SVMs on segment stds, selected by leave-one-out, fused with AND.

    ``fit`` runs, for every example ``i`` and dimension ``d``, a one-class SVM on the other
    examples' ``X[:, d]`` and records whether it accepts ``X[i, d]`` (decision ``>= 0``);
    ``loo_accuracy_[d]`` is the accepted fraction and the fused accuracy of a set of dimensions is
    the fraction of examples accepted by all of them. Starting from all dimensions, while the
    fused accuracy is below ``target_accuracy`` and more than one dimension is left, the dimension
    with the lowest ``loo_accuracy_`` is removed; ties go to the one whose removal leaves the
    highest fused accuracy, then to the highest index. The last dimension is never removed (if it
    alone misses the target, ``target_met_`` is False). The final classifiers are trained on all
    examples.

    With a linear kernel a 1-D one-class SVM is a lower threshold on the std, ``x_d >= -b_d / w_d``,
    at the ``ceil(nu·n)``-th smallest training value. So the leave-one-out accuracy of every single
    classifier is ``1 - ceil(nu·(n-1)) / n`` whatever the data (it rejects the held-out example
    when it ranks among the lowest), and the selection keeps the dimensions whose rejections fall
    on the same examples. The default ``nu=0.05`` thresholds at the least-moving example (for up to
    20 examples) and meets the paper's 85 % target for a single classifier from 7 examples on;
    LIBSVM's default 0.5 would reject half of the examples in every dimension.

    Args:
        nu: LIBSVM's ν, an upper bound on the fraction of training examples rejected.
        target_accuracy: the fused leave-one-out accuracy to reach (0.85 in the paper).
        kernel, gamma, degree, coef0, tol: passed to :class:`~sklearn.svm.OneClassSVM`; only the
            linear kernel exports ``weights_`` / ``offsets_`` for :class:`Prefilter`.

    Attributes:
        selected_: ``(D,)`` bool, the dimensions kept.
        estimators_: one fitted :class:`~sklearn.svm.OneClassSVM` per dimension (all of them).
        loo_accuracy_: ``(D,)`` leave-one-out accuracy of each dimension.
        fused_accuracy_: leave-one-out accuracy of the AND of the selected dimensions.
        target_met_: ``fused_accuracy_ >= target_accuracy``.
        weights_, offsets_: ``(D,)`` ``w_d`` and ``b_d`` (linear kernel only).
        offset_: 0.0 — ``score_samples`` and ``decision_function`` coincide (sklearn convention).

    >>> rng = np.random.default_rng(0)
    >>> X = np.abs(rng.normal(5.0, 1.0, size=(12, 3)))
    >>> pf = OneClassPrefilter().fit(X)
    >>> pf.predict(np.zeros((1, 3))).tolist(), pf.predict(X * 2).tolist() == [1] * 12
    ([-1], True)
    >>> pf.loo_accuracy_.round(3).tolist(), pf.selected_.tolist(), pf.fused_accuracy_ >= 0.85
    ([0.917, 0.917, 0.917], [...], True)
    """

    def __init__(self, nu: float = 0.05, target_accuracy: float = 0.85, kernel: str = "linear",
                 gamma: str | float = "scale", degree: int = 3, coef0: float = 0.0, tol: float = 1e-3):
        self.nu = nu
        self.target_accuracy = target_accuracy
        self.kernel = kernel
        self.gamma = gamma
        self.degree = degree
        self.coef0 = coef0
        self.tol = tol

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.positive_only = True   # standard deviations
        return tags

    def _svm(self) -> OneClassSVM:
        return OneClassSVM(kernel=self.kernel, nu=self.nu, gamma=self.gamma, degree=self.degree,
                           coef0=self.coef0, tol=self.tol)

    def _dim_decision(self, est: OneClassSVM, x: np.ndarray) -> np.ndarray:
        """Decision of one per-dimension classifier on ``x (n,)``; affine for the linear kernel."""
        if self.kernel == "linear":
            return x * est.coef_[0, 0] + est.intercept_[0]
        return est.decision_function(x.reshape(-1, 1))

    def fit(self, X, y=None) -> "OneClassPrefilter":
        """Fit on ``X (n_examples, D)``, the per-dimension stds of the examples (``y`` is ignored).

        With a single example there is no leave-one-out: every dimension's classifier is kept
        (``selected_`` all True), ``loo_accuracy_`` is NaN, ``fused_accuracy_`` NaN and
        ``target_met_`` False; each classifier then accepts a std at least the example's.

        Raises:
            ValueError: no example, NaN/inf or negative values, bad parameters.
        """
        X = validate_data(self, X, dtype=np.float64, ensure_min_samples=1)
        check_non_negative(X, "OneClassPrefilter.fit (X holds standard deviations)")
        if not 0.0 < self.nu <= 1.0:
            raise ValueError(f"nu must be in (0, 1], got {self.nu}")
        if not 0.0 <= self.target_accuracy <= 1.0:
            raise ValueError(f"target_accuracy must be in [0, 1], got {self.target_accuracy}")
        if self.kernel not in _KERNELS:
            raise ValueError(f"kernel must be one of {_KERNELS}, got {self.kernel!r}")
        n, D = X.shape
        if n == 1:  # nothing to leave out: no selection possible, keep every dimension
            self.loo_accuracy_ = np.full(D, np.nan)
            self.selected_ = np.ones(D, dtype=bool)
            self.fused_accuracy_ = float("nan")
            self.target_met_ = False
        else:
            accepted = np.zeros((n, D), dtype=bool)
            rest = ~np.eye(n, dtype=bool)
            for d in range(D):
                col = X[:, d]
                for i in range(n):
                    est = self._svm().fit(col[rest[i]].reshape(-1, 1))
                    accepted[i, d] = self._dim_decision(est, col[i:i + 1])[0] >= 0
            self.loo_accuracy_ = accepted.mean(0)
            self.selected_ = self._select(accepted, self.loo_accuracy_)
            self.fused_accuracy_ = float(accepted[:, self.selected_].all(1).mean())
            self.target_met_ = self.fused_accuracy_ >= self.target_accuracy
        self.estimators_ = [self._svm().fit(X[:, [d]]) for d in range(D)]
        if self.kernel == "linear":
            self.weights_ = np.array([e.coef_[0, 0] for e in self.estimators_], dtype=np.float64)
            self.offsets_ = np.array([e.intercept_[0] for e in self.estimators_], dtype=np.float64)
        self.offset_ = 0.0
        return self

    def _select(self, accepted: np.ndarray, acc: np.ndarray) -> np.ndarray:
        selected = np.ones(accepted.shape[1], dtype=bool)
        while selected.sum() > 1 and accepted[:, selected].all(1).mean() < self.target_accuracy:
            left = np.flatnonzero(selected)
            worst = left[acc[left] == acc[left].min()]
            fused_without = np.array([np.delete(accepted[:, left], np.searchsorted(left, d), 1).all(1).mean() for d in worst])
            best = np.flatnonzero(fused_without == np.max(fused_without))
            selected[worst[best[-1]]] = False
        return selected

    def decision_function(self, X) -> np.ndarray:
        """``(n,)`` min over the selected dimensions of ``w_d x_d + b_d``; ``>= 0`` ⇔ accepted."""
        check_is_fitted(self)
        X = validate_data(self, X, dtype=np.float64, reset=False)
        dims = np.flatnonzero(self.selected_)
        dec = np.stack([self._dim_decision(self.estimators_[d], X[:, d]) for d in dims], 1)
        return dec.min(1)

    def score_samples(self, X) -> np.ndarray:
        """Same as :meth:`decision_function` (``offset_ = 0``)."""
        return self.decision_function(X) + self.offset_

    def predict(self, X) -> np.ndarray:
        """``(n,)`` +1 where every selected classifier accepts, −1 elsewhere."""
        return np.where(self.decision_function(X) >= 0, 1, -1)


class Prefilter(nn.Module):
    """The fitted linear prefilter as buffers; ``forward(stream, starts, lengths)`` → ``(S, L)`` bool.

    ``forward`` is :func:`prefilter_mask` of :func:`segment_std`.

    >>> rng = np.random.default_rng(0)
    >>> est = OneClassPrefilter().fit(np.abs(rng.normal(1.0, 0.2, size=(10, 2))))
    >>> pf = Prefilter.from_estimator(est)
    >>> t = torch.arange(40.0).unsqueeze(1)
    >>> stream = torch.cat([torch.zeros(40, 2), torch.cat([(t / 4).sin(), (t / 4).cos()], 1)])
    >>> pf(stream, torch.tensor([0, 40]), torch.tensor([20, 41]))  # still / moving / past the end
    tensor([[False, False],
            [ True, False]])
    """

    def __init__(self, weights: torch.Tensor, offsets: torch.Tensor, selected: torch.Tensor):
        super().__init__()
        self.register_buffer("weights", torch.as_tensor(weights, dtype=torch.float64))
        self.register_buffer("offsets", torch.as_tensor(offsets, dtype=torch.float64))
        self.register_buffer("selected", torch.as_tensor(selected, dtype=torch.bool))
        if not self.weights.shape == self.offsets.shape == self.selected.shape or self.weights.ndim != 1:
            raise ValueError(f"weights, offsets and selected must be (D,), got {tuple(self.weights.shape)}, "
                             f"{tuple(self.offsets.shape)}, {tuple(self.selected.shape)}")

    @classmethod
    def from_estimator(cls, estimator: OneClassPrefilter) -> "Prefilter":
        """The torch twin of a fitted linear-kernel :class:`OneClassPrefilter`."""
        check_is_fitted(estimator)
        if estimator.kernel != "linear":
            raise ValueError(f"only a linear-kernel prefilter can run in torch, got kernel={estimator.kernel!r}")
        return cls(torch.from_numpy(estimator.weights_), torch.from_numpy(estimator.offsets_),
                   torch.from_numpy(estimator.selected_))

    def forward(self, stream: torch.Tensor, starts, lengths) -> torch.Tensor:
        return prefilter_mask(segment_std(stream, starts, lengths), self.weights, self.offsets, self.selected)

    def extra_repr(self) -> str:
        return f"n_dims={self.weights.numel()}, selected={self.selected.tolist()}"
