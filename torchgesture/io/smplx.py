"""SMPL-X / SMPL-H / SMPL pose sequences (AMASS, BEAT2 ``.npz``) as region features.

The body models' rest pose is already the canonical frame (+Y up, +Z forward, +X the
character's left, a palms-down T-pose), so the basis and the T-pose alignments are identities and
the features are Euler angles of composed local rotations:

* head = neck (12) ∘ head (15), relative to spine3 (9);
* upper arm = collar (13 / 14) ∘ shoulder (16 / 17), relative to spine3;
* forearm = elbow (18 / 19), relative to the upper arm.

The first 22 joints are shared by SMPL (72 pose values), SMPL-H (156) and SMPL-X (165).
"""
from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np
import torch

from ..errors import FormatError
from ..rotations import axis_angle_to_matrix
from .session import Session
from .skeletons import region_features

__all__ = ["SMPL_JOINTS", "POSE_WIDTHS", "smplx_region_features", "read_smplx"]

#: Indices of the body joints the features use (same in SMPL, SMPL-H and SMPL-X).
SMPL_JOINTS = {"spine3": 9, "neck": 12, "l_collar": 13, "r_collar": 14, "head": 15,
               "l_shoulder": 16, "r_shoulder": 17, "l_elbow": 18, "r_elbow": 19}
#: Width of the ``poses`` array of each body model (joints × 3 axis-angle values).
POSE_WIDTHS = {165: "SMPL-X", 156: "SMPL-H", 72: "SMPL"}
_FPS_KEYS = ("mocap_frame_rate", "mocap_framerate", "fps")


def smplx_region_features(poses: torch.Tensor) -> dict[str, torch.Tensor]:
    """Region features from SMPL-family poses.

    Args:
        poses: ``(..., 3 n_joints)`` axis-angle local rotations (radians), joint ``i`` in columns
            ``3i:3i+3`` (at least the 22 body joints).

    Returns:
        ``{"head": (..., 3), "hands": (..., 12)}`` degrees, in the dtype of ``poses``.

    >>> poses = torch.zeros(2, 165, dtype=torch.float64)
    >>> poses[:, 3 * 18 + 1] = -0.5  # left elbow about +Y: the forearm swings forward
    >>> smplx_region_features(poses)["hands"][0, 3:6].round(decimals=2)  # left forearm yaw
    tensor([-28.6500,   0.0000,   0.0000], dtype=torch.float64)
    """
    if poses.shape[-1] < 66 or poses.shape[-1] % 3:
        raise ValueError(f"poses must be (..., 3 * n_joints) with at least 22 joints, got shape {tuple(poses.shape)}")
    R = axis_angle_to_matrix(poses.unflatten(-1, (-1, 3)))
    j = SMPL_JOINTS
    eye = torch.eye(3, dtype=R.dtype, device=R.device).expand(R.shape[:-3] + (3, 3))
    # globals relative to spine3 (the torso): the torso is then the identity
    l_upper = R[..., j["l_collar"], :, :] @ R[..., j["l_shoulder"], :, :]
    r_upper = R[..., j["r_collar"], :, :] @ R[..., j["r_shoulder"], :, :]
    G = {
        "torso": eye,
        "head": R[..., j["neck"], :, :] @ R[..., j["head"], :, :],
        "l_upperarm": l_upper, "l_forearm": l_upper @ R[..., j["l_elbow"], :, :],
        "r_upperarm": r_upper, "r_forearm": r_upper @ R[..., j["r_elbow"], :, :],
    }
    return region_features(G)


def read_smplx(path: str | os.PathLike) -> Session:
    """Read an SMPL-X / SMPL-H / SMPL ``.npz`` (AMASS, BEAT2) as a session.

    Keys: ``poses`` ``(T, 165 | 156 | 72)`` and the frame rate in ``mocap_frame_rate`` (BEAT2),
    ``mocap_framerate`` (AMASS) or ``fps``.

    Raises:
        FormatError: unreadable file, no ``poses``, an unknown pose width, no frame rate,
            non-finite values.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            keys = set(npz.files)
            if "poses" not in keys:
                raise FormatError(path, f"no 'poses' array (keys: {', '.join(sorted(keys)) or 'none'})")
            poses = np.asarray(npz["poses"])
            fps_key = next((k for k in _FPS_KEYS if k in keys), None)
            if fps_key is None:
                raise FormatError(path, f"no frame rate: expected one of {', '.join(_FPS_KEYS)} (keys: {', '.join(sorted(keys))})")
            fps_value = np.asarray(npz[fps_key])
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        if isinstance(err, FormatError):
            raise
        raise FormatError(path, f"cannot read the npz: {err}") from None
    if poses.ndim != 2 or poses.shape[1] not in POSE_WIDTHS or not np.issubdtype(poses.dtype, np.number):
        raise FormatError(path, f"'poses' must be (T, 165) SMPL-X, (T, 156) SMPL-H or (T, 72) SMPL numbers, "
                          f"got {poses.shape} {poses.dtype}")
    if not np.isfinite(poses).all():
        raise FormatError(path, "'poses' has non-finite values")
    if fps_value.size != 1 or not np.issubdtype(fps_value.dtype, np.number) or not float(fps_value.reshape(())) > 0:
        raise FormatError(path, f"{fps_key!r} must be a positive number, got {fps_value!r}")
    regions = smplx_region_features(torch.from_numpy(poses.astype(np.float64)))
    return Session(path.stem, float(fps_value.reshape(())), {k: v.float() for k, v in regions.items()}, source=path)
