"""Region features: corpus-wide z-normalisation, frame-rate conversion and kinematic features."""
from __future__ import annotations

from typing import Iterable, Mapping

import torch
from torch import nn

__all__ = ["ZNorm", "resample", "kinematic_features", "KinematicFeatures", "KINEMATIC_CHANNELS", "FEATURE_KINDS"]


class ZNorm(nn.Module):
    """Per-dimension z-normalisation fitted over a whole corpus, as the paper does.

    ``fit`` takes every session's ``(T_i, D)`` tensor at once; the mean and standard deviation
    are computed over all frames of all sessions in float64 (so a long corpus loses no precision).

    Attributes:
        mean_: ``(D,)`` mean.
        std_: ``(D,)`` standard deviation (dimensions that never move get 1, so they pass through).

    >>> z = ZNorm().fit([torch.tensor([[0.0, 10.0], [2.0, 10.0]])])
    >>> z.transform(torch.tensor([[1.0, 10.0]]))
    tensor([[0., 0.]])
    >>> z.inverse_transform(torch.tensor([[1.0, 0.0]]))
    tensor([[ 2., 10.]])
    >>> ZNorm.from_dict(z.to_dict()).std_
    tensor([1., 1.])
    """

    def __init__(self, eps: float = 1e-8):
        super().__init__()
        self.eps = eps
        self.register_buffer("mean_", torch.empty(0))
        self.register_buffer("std_", torch.empty(0))

    def fit(self, sequences: Iterable[torch.Tensor]) -> "ZNorm":
        n, total, total_sq = 0, None, None
        for x in sequences:
            x = torch.as_tensor(x, dtype=torch.float64)
            if x.ndim != 2:
                raise ValueError(f"ZNorm.fit expects (T, D) tensors, got shape {tuple(x.shape)}")
            total = x.sum(0) if total is None else total + x.sum(0)
            total_sq = (x * x).sum(0) if total_sq is None else total_sq + (x * x).sum(0)
            n += x.shape[0]
        if n == 0:
            raise ValueError("ZNorm.fit needs at least one frame")
        mean = total / n
        var = (total_sq / n - mean * mean).clamp_min(0.0)
        std = var.sqrt()
        std = torch.where(std < self.eps, torch.ones_like(std), std)
        self.mean_, self.std_ = mean.float(), std.float()
        return self

    def to_dict(self) -> dict[str, torch.Tensor]:
        """The fitted statistics as ``{"mean": (D,), "std": (D,)}`` (copies): what a checkpoint
        stores; :meth:`from_dict` reads it back."""
        self._check_fitted()
        return {"mean": self.mean_.clone(), "std": self.std_.clone()}

    @classmethod
    def from_dict(cls, state: Mapping[str, torch.Tensor]) -> "ZNorm":
        """A fitted ``ZNorm`` from :meth:`to_dict`'s output.

        Raises:
            ValueError: a key is missing, or ``mean`` and ``std`` are not two ``(D,)`` tensors
                with positive finite ``std``.
        """
        if not isinstance(state, Mapping) or not {"mean", "std"} <= set(state):
            raise ValueError("a ZNorm state needs the keys 'mean' and 'std'")
        mean, std = torch.as_tensor(state["mean"]), torch.as_tensor(state["std"])
        if mean.ndim != 1 or mean.shape != std.shape or mean.numel() == 0:
            raise ValueError(f"a ZNorm state needs 'mean' and 'std' of one shape (D,), got {tuple(mean.shape)} "
                             f"and {tuple(std.shape)}")
        if not (torch.isfinite(mean).all() and torch.isfinite(std).all() and (std > 0).all()):
            raise ValueError("a ZNorm state needs a finite 'mean' and a finite, positive 'std'")
        norm = cls()
        norm.mean_, norm.std_ = mean.float(), std.float()
        return norm

    def _check_fitted(self) -> None:
        if self.mean_.numel() == 0:
            raise RuntimeError("ZNorm is not fitted; call fit() first")

    def _check(self, x: torch.Tensor) -> None:
        self._check_fitted()
        if x.shape[-1] != self.mean_.shape[0]:
            raise ValueError(f"expected last dimension {self.mean_.shape[0]}, got {x.shape[-1]}")

    def transform(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., D)`` → ``(..., D)`` z-scores."""
        self._check(x)
        return (x - self.mean_.to(x)) / self.std_.to(x)

    def inverse_transform(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., D)`` z-scores → original units."""
        self._check(x)
        return x * self.std_.to(x) + self.mean_.to(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.transform(x)


def resample(x: torch.Tensor, fps_in: float, fps_out: float, angles: bool = True) -> torch.Tensor:
    """Change the frame rate of a ``(T, D)`` sequence by linear interpolation.

    The output covers the same duration: ``round(T * fps_out / fps_in)`` frames sampled at
    ``t = k / fps_out``. With ``angles=True`` (degrees), each channel is unwrapped before
    interpolation and wrapped back, so a ±180° crossing is not smeared through zero.

    >>> resample(torch.tensor([[0.0], [1.0], [2.0]]), 30, 60).squeeze(1)
    tensor([0.0000, 0.5000, 1.0000, 1.5000, 2.0000, 2.0000])
    """
    if fps_in <= 0 or fps_out <= 0:
        raise ValueError(f"frame rates must be positive, got {fps_in} and {fps_out}")
    if x.ndim != 2:
        raise ValueError(f"resample expects (T, D), got shape {tuple(x.shape)}")
    T = x.shape[0]
    if fps_in == fps_out or T == 0:
        return x.clone()
    src = x.double()
    if angles:
        src = _unwrap_degrees(src)
    n_out = max(1, int(round(T * fps_out / fps_in)))
    t = torch.arange(n_out, dtype=torch.float64) * (fps_in / fps_out)
    t = t.clamp(max=T - 1)
    lo = t.floor().long()
    hi = (lo + 1).clamp(max=T - 1)
    w = (t - lo).unsqueeze(1)
    out = src[lo] * (1 - w) + src[hi] * w
    if angles:
        out = torch.remainder(out + 180.0, 360.0) - 180.0
    return out.to(x.dtype)


def _unwrap_degrees(x: torch.Tensor) -> torch.Tensor:
    d = torch.diff(x, dim=0)
    d = torch.remainder(d + 180.0, 360.0) - 180.0
    return torch.cat([x[:1], x[:1] + torch.cumsum(d, dim=0)], dim=0)


#: What a retriever can read of a region: its Euler ``"angles"`` (the paper's features) or
#: :func:`kinematic_features`.
FEATURE_KINDS = ("angles", "kinematic")

#: Column names of :func:`kinematic_features` per region.
KINEMATIC_CHANNELS = {
    "head": tuple(f"{axis}_{c}" for axis in ("forward", "up") for c in "xyz"),
    "hands": tuple(f"{side}_{point}_{c}" for side in ("l", "r") for point in ("elbow", "wrist", "hand_back")
                   for c in "xyz"),
}


def kinematic_features(x: torch.Tensor, region: str) -> torch.Tensor:
    """A region's Euler angles as rotation-continuous vectors in the torso's canonical frame.

    Euler angles jump near pitch ±90° (gimbal lock), where yaw and roll mix, and two angle
    triples can put a limb in the same place. These features do neither:

    - ``head``, ``(..., 3)`` → ``(..., 6)``: the directions the face points to (the head
      frame's +Z) and the top of the head points to (+Y), the continuous 6-D form of a rotation;
    - ``hands``, ``(..., 12)`` → ``(..., 18)``: per arm (left, then right), the elbow and wrist
      positions by forward kinematics with unit bones from the shoulder, and the direction the
      back of the hand faces (the forearm frame's +Y, up in the T-pose; it keeps the forearm's
      twist, which the positions lose). The columns are :data:`KINEMATIC_CHANNELS`.

    The angles are those of :mod:`torchgesture.rotations` (degrees, ``"YXZ"``; upper arms
    relative to the torso, forearms relative to the upper arms, as ``docs/data-formats-motion.md``
    defines). In the T-pose (all zeros) the left elbow is at ``+X`` (the character's left) and
    the wrist at ``2X``; the right arm mirrors it. It is differentiable and batched over leading
    dimensions; the output has the input's dtype.

    >>> T_pose = torch.zeros(12)
    >>> kinematic_features(T_pose, "hands").view(6, 3)  # l elbow, l wrist, l back, r elbow, ...
    tensor([[ 1.,  0.,  0.],
            [ 2.,  0.,  0.],
            [ 0.,  1.,  0.],
            [-1.,  0.,  0.],
            [-2.,  0.,  0.],
            [ 0.,  1.,  0.]])
    >>> kinematic_features(torch.tensor([[90.0, 0.0, 0.0]]), "head").round(decimals=4)  # turned left
    tensor([[1., 0., 0., 0., 1., 0.]])
    """
    from .io.session import REGION_DIMS
    from .rotations import euler_to_matrix

    if region not in KINEMATIC_CHANNELS:
        raise ValueError(f"unknown region {region!r}; expected one of {', '.join(sorted(KINEMATIC_CHANNELS))}")
    angles = REGION_DIMS[region]
    if x.ndim < 1 or x.shape[-1] != angles:
        raise ValueError(f"the {region} region has {angles} angles in the last dimension, got shape {tuple(x.shape)}")
    if not x.is_floating_point():
        raise ValueError(f"kinematic_features needs floating-point angles, got {x.dtype}")
    if region == "head":
        R = euler_to_matrix(x)
        return torch.cat([R[..., :, 2], R[..., :, 1]], -1)
    out = []
    for first, sign in ((0, 1.0), (6, -1.0)):  # the left arm points to +X in the T-pose, the right to -X
        upper = euler_to_matrix(x[..., first:first + 3])
        hand = upper @ euler_to_matrix(x[..., first + 3:first + 6])
        elbow = sign * upper[..., :, 0]
        out += [elbow, elbow + sign * hand[..., :, 0], hand[..., :, 1]]
    return torch.cat(out, -1)


class KinematicFeatures(nn.Module):
    """Module form of :func:`kinematic_features` for one region.

    >>> KinematicFeatures("hands")(torch.zeros(2, 100, 12)).shape
    torch.Size([2, 100, 18])
    """

    def __init__(self, region: str):
        super().__init__()
        if region not in KINEMATIC_CHANNELS:
            raise ValueError(f"unknown region {region!r}; expected one of {', '.join(sorted(KINEMATIC_CHANNELS))}")
        self.region = region

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return kinematic_features(x, self.region)

    def extra_repr(self) -> str:
        return f"region={self.region!r}"
