"""BVH motion files: a parser for any skeleton, forward kinematics, region features and a writer.

* :func:`load_bvh` parses a file into :class:`BVHData` (joints, channels, ``(F, C)`` motion);
  :func:`save_bvh` writes one back.
* :func:`forward_kinematics` (and its module twin :class:`ForwardKinematics`) gives global joint
  rotations and positions in torch, differentiably.
* :func:`read_bvh` reads a take as a :class:`~torchgesture.io.Session` with the ``head`` and
  ``hands`` regions; :func:`write_bvh` writes regions onto torchgesture's default upper-body
  skeleton or onto the skeleton of a reference BVH.

BVH semantics: a joint's local rotation is the product of its rotation channels in file order
(``Zrotation Xrotation Yrotation`` → ``R_Z R_X R_Y``, see :func:`~torchgesture.rotations.euler_to_matrix`),
its local translation is its position channels where it has them and its OFFSET otherwise, and
``global = parent_global @ local``. The region definitions are in ``docs/data-formats-motion.md``.
"""
from __future__ import annotations

import dataclasses
import math
import os
import re

from pathlib import Path
from typing import Mapping

import numpy as np
import torch
from torch import nn

from ..errors import FormatError
from ..rotations import euler_to_matrix, matrix_to_euler
from ._atomic import atomic_path
from .session import REGION_DIMS, Session
from .skeletons import SkeletonProfile, canonical_basis, region_features, region_targets, resolve_profile, tpose_alignment

__all__ = [
    "BVHJoint", "BVHData", "load_bvh", "parse_bvh", "save_bvh", "forward_kinematics", "global_rotations",
    "global_positions", "ForwardKinematics",
    "rest_positions", "RegionRig", "region_rig", "bvh_region_features", "read_bvh", "write_bvh", "default_skeleton",
]

#: The six BVH channel names (matched case-insensitively on input).
CHANNEL_NAMES = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
_CHANNEL_LOOKUP = {c.casefold(): c for c in CHANNEL_NAMES}


@dataclasses.dataclass
class BVHJoint:
    """One joint of a BVH hierarchy.

    Attributes:
        name: the joint name.
        parent: index of the parent in :attr:`BVHData.joints`, ``-1`` for a root.
        offset: ``(3,)`` float64 offset from the parent (the rest pose).
        channels: channel names in file order, e.g. ``("Zrotation", "Xrotation", "Yrotation")``.
        end_site: ``(3,)`` offset of the joint's End Site, if it has one.
    """

    name: str
    parent: int
    offset: np.ndarray
    channels: tuple[str, ...]
    end_site: np.ndarray | None = None

    @property
    def rotation_order(self) -> str:
        """The axes of the rotation channels in file order, e.g. ``"ZXY"`` (``""`` for none)."""
        return "".join(c[0] for c in self.channels if c.endswith("rotation"))


@dataclasses.dataclass
class BVHData:
    """A parsed BVH file.

    Attributes:
        joints: the joints in file order (every parent precedes its children).
        frame_time: seconds per frame.
        motion: ``(F, C)`` float64 channel values, columns in joint then channel order.
        path: the file it came from, if any.

    >>> data = default_skeleton()
    >>> data.names[:5], data.n_frames, data.n_channels
    (['Hips', 'Spine', 'Chest', 'Neck', 'Head'], 1, 42)
    """

    joints: list[BVHJoint]
    frame_time: float
    motion: np.ndarray
    path: Path | None = None

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def parents(self) -> list[int]:
        return [j.parent for j in self.joints]

    @property
    def offsets(self) -> np.ndarray:
        """``(J, 3)`` joint offsets."""
        return np.stack([j.offset for j in self.joints])

    @property
    def n_frames(self) -> int:
        return self.motion.shape[0]

    @property
    def n_channels(self) -> int:
        return sum(len(j.channels) for j in self.joints)

    @property
    def fps(self) -> float:
        """Frames per second, ``1 / frame_time`` snapped to an integer within 0.01 % (``0.0333333`` → 30)."""
        return _fps(self.frame_time)

    @property
    def channel_start(self) -> list[int]:
        """The first motion column of each joint."""
        starts, c = [], 0
        for j in self.joints:
            starts.append(c)
            c += len(j.channels)
        return starts

    def index(self, name: str) -> int:
        """The index of a joint by name (``KeyError`` if absent)."""
        for i, j in enumerate(self.joints):
            if j.name == name:
                return i
        raise KeyError(f"no joint {name!r} in {self.path or 'the skeleton'}")

    def where(self) -> str:
        """The name to put in error messages: the file, or ``"BVH data"`` for in-memory data."""
        return os.fspath(self.path) if self.path is not None else "BVH data"


def _fps(frame_time: float) -> float:
    fps = 1.0 / frame_time
    nearest = round(fps)
    return float(nearest) if nearest > 0 and abs(fps - nearest) <= 1e-4 * fps else fps


# ---------------------------------------------------------------------------------------------
# parsing


def _number(path, token: str, lineno: int, what: str) -> float:
    try:
        value = float(token)
    except ValueError:
        raise FormatError(path, f"{what}: {token!r} is not a number", line=lineno) from None
    if not math.isfinite(value):
        raise FormatError(path, f"{what}: {token!r} is not finite", line=lineno)
    return value


@dataclasses.dataclass
class _Block:
    joint: int          # index of the joint (or, for an End Site, of its owner)
    end_site: bool
    line: int
    offset: np.ndarray | None = None
    channels: tuple[str, ...] | None = None
    n_children: int = 0


def _parse_hierarchy(path, lines: list[str]) -> tuple[list[BVHJoint], int]:
    """Parse HIERARCHY ... up to the MOTION keyword; returns the joints and MOTION's line index."""
    joints: list[BVHJoint] = []
    seen: dict[str, int] = {}
    stack: list[_Block] = []
    pending: _Block | None = None
    started = False

    def close(block: _Block, lineno: int) -> None:
        what = "End Site" if block.end_site else f"joint {joints[block.joint].name!r}"
        if block.offset is None:
            raise FormatError(path, f"{what} (opened at line {block.line}) has no OFFSET", line=lineno)
        if block.end_site:
            joints[block.joint].end_site = block.offset
            return
        if block.channels is None:
            raise FormatError(path, f"{what} (opened at line {block.line}) has no CHANNELS line", line=lineno)
        joints[block.joint].offset = block.offset
        joints[block.joint].channels = block.channels

    for index, line in enumerate(lines):
        lineno = index + 1
        tokens = line.split()
        i = 0
        while i < len(tokens):
            token = tokens[i]
            key = token.upper()
            if not started:
                if key != "HIERARCHY":
                    raise FormatError(path, f"a BVH file starts with HIERARCHY, found {token!r}", line=lineno)
                started = True
                i += 1
                continue
            if pending is not None and token != "{":
                raise FormatError(path, f"expected '{{' after {'End Site' if pending.end_site else 'the joint name'}, found {token!r}", line=lineno)
            if key in ("ROOT", "JOINT"):
                rest = tokens[i + 1:]
                cut = rest.index("{") if "{" in rest else len(rest)
                name = " ".join(rest[:cut])
                i += 1 + cut
                if not name:
                    raise FormatError(path, f"{key} without a name", line=lineno)
                if key == "ROOT" and stack:
                    raise FormatError(path, f"ROOT {name!r} inside joint {joints[stack[-1].joint].name!r} (unbalanced braces?)", line=lineno)
                if key == "JOINT":
                    if not stack:
                        raise FormatError(path, f"JOINT {name!r} outside any ROOT (unbalanced braces?)", line=lineno)
                    if stack[-1].end_site:
                        raise FormatError(path, f"JOINT {name!r} inside an End Site", line=lineno)
                if name in seen:
                    raise FormatError(path, f"duplicate joint name {name!r} (first at line {seen[name]})", line=lineno)
                seen[name] = lineno
                parent = stack[-1].joint if stack else -1
                if stack:
                    stack[-1].n_children += 1
                joints.append(BVHJoint(name, parent, np.zeros(3), ()))
                pending = _Block(len(joints) - 1, False, lineno)
            elif key == "END":
                if i + 1 >= len(tokens) or tokens[i + 1].upper() != "SITE":
                    raise FormatError(path, "expected 'End Site'", line=lineno)
                i += 2
                if not stack or stack[-1].end_site:
                    raise FormatError(path, "End Site outside a joint", line=lineno)
                if joints[stack[-1].joint].end_site is not None:
                    raise FormatError(path, f"joint {joints[stack[-1].joint].name!r} has a second End Site", line=lineno)
                stack[-1].n_children += 1
                pending = _Block(stack[-1].joint, True, lineno)
            elif token == "{":
                if pending is None:
                    raise FormatError(path, "unexpected '{' (unbalanced braces?)", line=lineno)
                stack.append(pending)
                pending = None
                i += 1
            elif token == "}":
                if not stack:
                    raise FormatError(path, "unexpected '}' (unbalanced braces)", line=lineno)
                close(stack.pop(), lineno)
                i += 1
            elif key == "OFFSET":
                if not stack:
                    raise FormatError(path, "OFFSET outside a joint", line=lineno)
                values = tokens[i + 1:i + 4]
                if len(values) != 3:
                    raise FormatError(path, f"OFFSET needs 3 numbers, got {len(values)}", line=lineno)
                if stack[-1].offset is not None:
                    raise FormatError(path, "a second OFFSET in one block", line=lineno)
                stack[-1].offset = np.array([_number(path, v, lineno, "OFFSET") for v in values])
                i += 4
            elif key == "CHANNELS":
                if not stack or stack[-1].end_site:
                    raise FormatError(path, "CHANNELS outside a joint", line=lineno)
                if stack[-1].channels is not None:
                    raise FormatError(path, "a second CHANNELS line in one joint", line=lineno)
                if i + 1 >= len(tokens) or not _COUNT.match(tokens[i + 1]):
                    raise FormatError(path, "CHANNELS must be followed by the channel count", line=lineno)
                n = int(tokens[i + 1])
                names = tokens[i + 2:i + 2 + n]
                if n > 6 or len(names) != n:
                    raise FormatError(path, f"CHANNELS {n} lists {len(names)} channel names" if n <= 6
                                      else f"CHANNELS {n}: a joint has at most 6 channels", line=lineno)
                canonical = []
                for name in names:
                    if name.casefold() not in _CHANNEL_LOOKUP:
                        raise FormatError(path, f"unknown channel {name!r}; expected one of {', '.join(CHANNEL_NAMES)}", line=lineno)
                    canonical.append(_CHANNEL_LOOKUP[name.casefold()])
                if len(set(canonical)) != n:
                    raise FormatError(path, f"repeated channel in {' '.join(names)}", line=lineno)
                stack[-1].channels = tuple(canonical)
                i += 2 + n
            elif key == "MOTION":
                if stack:
                    raise FormatError(path, f"MOTION before the hierarchy is closed: {len(stack)} unclosed block(s), "
                                      f"the innermost opened at line {stack[-1].line} (unbalanced braces)", line=lineno)
                if not joints:
                    raise FormatError(path, "the hierarchy has no joints", line=lineno)
                if len(tokens) > i + 1:
                    raise FormatError(path, f"unexpected {tokens[i + 1]!r} after MOTION", line=lineno)
                return joints, index
            elif key == "HIERARCHY":
                raise FormatError(path, "a second HIERARCHY keyword", line=lineno)
            else:
                raise FormatError(path, f"unexpected {token!r} in the hierarchy", line=lineno)
    if not started:
        raise FormatError(path, "empty file (no HIERARCHY)")
    if stack:
        raise FormatError(path, f"file ends inside the hierarchy (truncated?): {len(stack)} unclosed block(s), "
                          f"the innermost opened at line {stack[-1].line}", line=len(lines))
    raise FormatError(path, "no MOTION section (truncated?)", line=len(lines))


_COUNT = re.compile(r"^[0-9]{1,9}$")
_FRAMES = re.compile(r"^\s*frames\s*:\s*(\S+)\s*$", re.IGNORECASE)
_FRAME_TIME = re.compile(r"^\s*frame\s+time\s*:\s*(\S+)\s*$", re.IGNORECASE)


def _next_content(lines: list[str], start: int) -> int:
    while start < len(lines) and not lines[start].strip():
        start += 1
    return start


def _parse_motion(path, lines: list[str], motion_index: int, n_channels: int) -> tuple[float, np.ndarray]:
    i = _next_content(lines, motion_index + 1)
    m = _FRAMES.match(lines[i]) if i < len(lines) else None
    if m is None:
        raise FormatError(path, "expected 'Frames: N' after MOTION", line=min(i, len(lines) - 1) + 1)
    if not _COUNT.match(m.group(1)):
        raise FormatError(path, f"Frames: {m.group(1)!r} is not a whole number", line=i + 1)
    n_frames, frames_line = int(m.group(1)), i + 1
    i = _next_content(lines, i + 1)
    m = _FRAME_TIME.match(lines[i]) if i < len(lines) else None
    if m is None:
        raise FormatError(path, "expected 'Frame Time: seconds' after Frames", line=min(i, len(lines) - 1) + 1)
    frame_time = _number(path, m.group(1), i + 1, "Frame Time")
    if frame_time <= 0:
        raise FormatError(path, f"Frame Time must be positive, got {frame_time}", line=i + 1)
    first = i + 1
    rows = [line for line in lines[first:] if line.strip()]
    if len(rows) != n_frames:
        if len(rows) < n_frames:
            raise FormatError(path, f"Frames: {n_frames} but the file has {len(rows)} motion line(s) (truncated?)", line=frames_line)
        extra = [k for k in range(first, len(lines)) if lines[k].strip()][n_frames]
        raise FormatError(path, f"more motion lines than Frames: {n_frames}", line=extra + 1)
    if n_frames == 0:
        return frame_time, np.zeros((0, n_channels))
    try:
        motion = np.loadtxt(rows, dtype=np.float64, comments=None, ndmin=2)
    except (ValueError, TypeError, OverflowError):  # the slow path below names the line
        motion = None
    if motion is None or motion.shape[1] != n_channels or not np.isfinite(motion).all():
        _diagnose_motion(path, lines, first, n_channels)
    return frame_time, motion


def _diagnose_motion(path, lines: list[str], first: int, n_channels: int) -> None:
    """Find the first bad motion line (the slow path, only after the fast parse failed)."""
    for k in range(first, len(lines)):
        values = lines[k].split()
        if not values:
            continue
        if len(values) != n_channels:
            raise FormatError(path, f"motion line has {len(values)} value(s), the hierarchy has {n_channels} channel(s)", line=k + 1)
        for v in values:
            _number(path, v, k + 1, "motion value")
    raise FormatError(path, "unreadable MOTION block", line=first + 1)


def parse_bvh(text: str, path: str | os.PathLike | None = None) -> BVHData:
    """Parse BVH text (see :func:`load_bvh`); ``path`` (if any) names it in error messages.

    >>> text = '''HIERARCHY
    ... ROOT Hips
    ... {
    ...   OFFSET 0 0 0
    ...   CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
    ...   End Site
    ...   {
    ...     OFFSET 0 10 0
    ...   }
    ... }
    ... MOTION
    ... Frames: 2
    ... Frame Time: 0.04
    ... 0 90 0 0 0 0
    ... 0 90 0 0 0 45
    ... '''
    >>> d = parse_bvh(text)
    >>> d.names, d.joints[0].rotation_order, d.motion.shape, d.fps
    (['Hips'], 'ZXY', (2, 6), 25.0)
    """
    where = "<BVH text>" if path is None else path
    lines = text.split("\n")
    joints, motion_index = _parse_hierarchy(where, lines)
    n_channels = sum(len(j.channels) for j in joints)
    frame_time, motion = _parse_motion(where, lines, motion_index, n_channels)
    return BVHData(joints, frame_time, motion, None if path is None else Path(path))


def load_bvh(path: str | os.PathLike) -> BVHData:
    """Parse a BVH file of any skeleton (3- or 6-channel joints, any channel order).

    The MOTION block is parsed by numpy in one call; a 150 KB take loads in a few milliseconds.

    Raises:
        FormatError: naming the file and line: truncated file, unbalanced braces, missing
            MOTION / Frames / Frame Time, unknown channels, a motion line with the wrong number
            of values or a non-numeric value, a Frames count that disagrees with the lines.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise FormatError(path, f"cannot read the file: {err.strerror or err}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    return parse_bvh(text, path)


# ---------------------------------------------------------------------------------------------
# writing


def _atomic_write_text(path: Path, write) -> None:
    """Call ``write(file)`` on a temporary file beside ``path``, then move it into place."""
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as f:
        write(f)


def _format_hierarchy(data: BVHData) -> list[str]:
    children: dict[int, list[int]] = {}
    for i, j in enumerate(data.joints):
        children.setdefault(j.parent, []).append(i)
    out = ["HIERARCHY"]

    def vec(v) -> str:
        return " ".join(f"{x:.6f}" for x in v)

    def emit(i: int, depth: int) -> None:
        pad = "\t" * depth
        joint = data.joints[i]
        out.append(f"{pad}{'ROOT' if joint.parent < 0 else 'JOINT'} {joint.name}")
        out.append(pad + "{")
        out.append(f"{pad}\tOFFSET {vec(joint.offset)}")
        out.append(f"{pad}\tCHANNELS {len(joint.channels)} {' '.join(joint.channels)}".rstrip())
        for c in children.get(i, []):
            emit(c, depth + 1)
        if joint.end_site is not None:
            out.extend([f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\tOFFSET {vec(joint.end_site)}", f"{pad}\t}}"])
        out.append(pad + "}")

    for root in children.get(-1, []):
        emit(root, 0)
    return out


def save_bvh(path: str | os.PathLike, data: BVHData) -> Path:
    """Write :class:`BVHData` as a standard BVH file (tabs, 6 decimals), atomically.

    >>> import tempfile, os
    >>> out = save_bvh(os.path.join(tempfile.mkdtemp(), "rest.bvh"), default_skeleton())
    >>> load_bvh(out).names == default_skeleton().names
    True
    """
    path = Path(path)
    motion = np.asarray(data.motion, dtype=np.float64)
    if motion.ndim != 2 or motion.shape[1] != data.n_channels:
        raise ValueError(f"motion must be (F, {data.n_channels}), got {motion.shape}")
    if not np.isfinite(motion).all():
        raise ValueError("motion has non-finite values")

    def write(f) -> None:
        f.write("\n".join(_format_hierarchy(data)) + "\n")
        f.write(f"MOTION\nFrames: {motion.shape[0]}\nFrame Time: {data.frame_time:.9g}\n")
        if motion.shape[0]:
            np.savetxt(f, motion, fmt="%.6f", delimiter=" ")

    _atomic_write_text(path, write)
    return path


# ---------------------------------------------------------------------------------------------
# forward kinematics


def _gather_plan(data: BVHData):
    """Column indices for the rotation angles (padded to 3 axes) and the translations."""
    C = data.n_channels
    start = data.channel_start
    rot_index, orders, pos_index = [], [], []
    for j, (joint, s) in enumerate(zip(data.joints, start)):
        axes = joint.rotation_order
        cols = [s + k for k, c in enumerate(joint.channels) if c.endswith("rotation")]
        # pad with the missing axes at angle 0 (column C is a zero column): same product
        for axis in "XYZ":
            if axis not in axes:
                axes += axis
                cols.append(C)
        rot_index.append(cols)
        orders.append(axes)
        pos = [C + 1 + 3 * j + k for k in range(3)]  # default: the OFFSET (appended after the zero column)
        for k, c in enumerate(joint.channels):
            if c.endswith("position"):
                pos["XYZ".index(c[0])] = s + k
        pos_index.append(pos)
    return rot_index, orders, pos_index


def _local_transforms(data: BVHData, motion: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Local rotations ``(..., J, 3, 3)`` and translations ``(..., J, 3)``."""
    rot_index, orders, pos_index = _gather_plan(data)
    offsets = torch.as_tensor(data.offsets, dtype=motion.dtype, device=motion.device).reshape(-1)
    lead = motion.shape[:-1]
    ext = torch.cat([motion, motion.new_zeros(lead + (1,)), offsets.expand(lead + offsets.shape)], dim=-1)
    J = len(data.joints)
    L = motion.new_empty(lead + (J, 3, 3))
    for order in sorted(set(orders)):
        js = [j for j, o in enumerate(orders) if o == order]
        idx = torch.tensor([rot_index[j] for j in js], device=motion.device)
        L[..., js, :, :] = euler_to_matrix(ext[..., idx], order)
    t = ext[..., torch.tensor(pos_index, device=motion.device)]
    return L, t


def forward_kinematics(data: BVHData, motion: torch.Tensor | np.ndarray | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Global joint rotations and positions (BVH semantics), differentiable in ``motion``.

    Args:
        data: the skeleton (and, by default, its motion).
        motion: ``(..., C)`` channel values to use instead of ``data.motion``.

    Returns:
        ``G`` ``(..., J, 3, 3)`` global rotations and ``P`` ``(..., J, 3)`` global positions, in
        the dtype of ``motion`` (float64 for ``data.motion``). At all-zero rotation channels every
        joint's frame equals the root's.

    >>> G, P = forward_kinematics(default_skeleton(), torch.zeros(2, 42, dtype=torch.float64))
    >>> G.shape, P.shape, torch.allclose(G, torch.eye(3, dtype=torch.float64).expand_as(G))
    (torch.Size([2, 13, 3, 3]), torch.Size([2, 13, 3]), True)
    """
    motion = torch.as_tensor(data.motion if motion is None else motion)
    if not motion.is_floating_point():
        motion = motion.double()
    if motion.shape[-1] != data.n_channels:
        raise ValueError(f"motion must have {data.n_channels} channels in its last dimension, got shape {tuple(motion.shape)}")
    L, t = _local_transforms(data, motion)
    G: list[torch.Tensor] = []
    P: list[torch.Tensor] = []
    for j, parent in enumerate(data.parents):
        if parent < 0:
            G.append(L[..., j, :, :])
            P.append(t[..., j, :])
        else:
            G.append(G[parent] @ L[..., j, :, :])
            P.append(P[parent] + (G[parent] @ t[..., j, :, None])[..., 0])
    return torch.stack(G, dim=-3), torch.stack(P, dim=-2)


def global_rotations(data: BVHData, motion: torch.Tensor | np.ndarray | None = None) -> torch.Tensor:
    """``(..., J, 3, 3)`` global joint rotations (see :func:`forward_kinematics`).

    >>> global_rotations(default_skeleton()).shape
    torch.Size([1, 13, 3, 3])
    """
    return forward_kinematics(data, motion)[0]


def global_positions(data: BVHData, motion: torch.Tensor | np.ndarray | None = None) -> torch.Tensor:
    """``(..., J, 3)`` global joint positions (see :func:`forward_kinematics`).

    >>> global_positions(default_skeleton())[0, 4]  # the head of the neutral pose, cm
    tensor([  0., 152.,   0.], dtype=torch.float64)
    """
    return forward_kinematics(data, motion)[1]


class ForwardKinematics(nn.Module):
    """Module twin of :func:`forward_kinematics` for a fixed skeleton.

    >>> fk = ForwardKinematics(default_skeleton())
    >>> G, P = fk(torch.zeros(42))
    >>> G.shape, P.shape
    (torch.Size([13, 3, 3]), torch.Size([13, 3]))
    """

    def __init__(self, skeleton: BVHData):
        super().__init__()
        self.skeleton = skeleton

    def forward(self, motion: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return forward_kinematics(self.skeleton, motion)


def rest_positions(data: BVHData) -> torch.Tensor:
    """``(J, 3)`` float64 joint positions of the rest pose (accumulated OFFSETs).

    >>> rest_positions(default_skeleton())[4]  # the head
    tensor([  0., 152.,   0.], dtype=torch.float64)
    """
    offsets = torch.as_tensor(data.offsets, dtype=torch.float64)
    pos: list[torch.Tensor] = []
    for j, parent in enumerate(data.parents):
        pos.append(offsets[j] if parent < 0 else pos[parent] + offsets[j])
    return torch.stack(pos)


# ---------------------------------------------------------------------------------------------
# region features


@dataclasses.dataclass(frozen=True)
class RegionRig:
    """Everything needed to turn a skeleton's rotations into region features and back.

    Attributes:
        profile: the skeleton profile used.
        joints: ``{role: joint index}``.
        basis: ``(3, 3)`` rest → canonical basis ``B`` (rows left, up, forward).
        align: ``{bone role: (3, 3)}`` T-pose alignments ``A``.
    """

    profile: SkeletonProfile
    joints: dict[str, int]
    basis: torch.Tensor
    align: dict[str, torch.Tensor]


def _ancestors(parents: list[int], j: int) -> set[int]:
    out = set()
    while parents[j] >= 0:
        j = parents[j]
        out.add(j)
    return out


def _head_bone(data: BVHData, head: int, up: torch.Tensor) -> torch.Tensor | None:
    """The head's rest bone: toward the End Site or child that points most upward (not a jaw/eye)."""
    candidates = [torch.as_tensor(j.offset, dtype=torch.float64) for j in data.joints if j.parent == head]
    if data.joints[head].end_site is not None:
        candidates.append(torch.as_tensor(data.joints[head].end_site, dtype=torch.float64))
    best, best_cos = None, 0.0
    for v in candidates:
        if v.norm() > 1e-9 and float(v @ up) / float(v.norm()) > best_cos:
            best, best_cos = v, float(v @ up) / float(v.norm())
    return best


def region_rig(data: BVHData, profile=None) -> RegionRig:
    """Resolve the profile and compute the canonical basis and T-pose alignments from the rest pose.

    The canonical frame: up = torso → head, left = right upper arm → left upper arm (rest
    positions), orthonormalised (:func:`~torchgesture.io.skeletons.canonical_basis`). Each bone's
    alignment maps its canonical T-pose direction onto its rest direction: upper arm → forearm
    joint, forearm → hand joint, head → its most upward child or End Site.

    Raises:
        FormatError: a missing joint, a role out of its chain (e.g. the forearm not below the upper
            arm), or a degenerate rest pose.
    """
    where = data.where()
    profile, names = resolve_profile(profile, data.names, where)
    joints = {role: data.index(name) for role, name in names.items()}
    parents = data.parents
    for child, parent in (("head", "torso"), ("l_upperarm", "torso"), ("r_upperarm", "torso"), ("l_forearm", "l_upperarm"),
                          ("r_forearm", "r_upperarm"), ("l_hand", "l_forearm"), ("r_hand", "r_forearm")):
        if joints[parent] not in _ancestors(parents, joints[child]):
            raise FormatError(where, f"profile {profile.name!r}: {child} joint {names[child]!r} is not below "
                              f"the {parent} joint {names[parent]!r}")
    rest = rest_positions(data)
    if not torch.isfinite(rest).all():
        raise FormatError(where, "the rest pose (accumulated OFFSETs) overflows")
    up = rest[joints["head"]] - rest[joints["torso"]]
    left = rest[joints["l_upperarm"]] - rest[joints["r_upperarm"]]
    try:
        basis = canonical_basis(up, left)
    except ValueError as err:
        raise FormatError(where, f"degenerate rest pose for the canonical frame (torso → head, right → left upper arm): {err}") from None
    bones = {
        "head": _head_bone(data, joints["head"], up),
        "l_upperarm": rest[joints["l_forearm"]] - rest[joints["l_upperarm"]],
        "l_forearm": rest[joints["l_hand"]] - rest[joints["l_forearm"]],
        "r_upperarm": rest[joints["r_forearm"]] - rest[joints["r_upperarm"]],
        "r_forearm": rest[joints["r_hand"]] - rest[joints["r_forearm"]],
    }
    return RegionRig(profile, joints, basis, tpose_alignment(basis, bones, profile.twist))


def bvh_region_features(data: BVHData, rig: RegionRig | None = None, motion: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """The ``head`` ``(F, 3)`` and ``hands`` ``(F, 12)`` features (float64 degrees) of BVH motion.

    Args:
        data: the parsed file.
        rig: from :func:`region_rig` (default: detect the profile).
        motion: ``(..., C)`` channels to use instead of ``data.motion`` (differentiable).

    >>> d = default_skeleton()
    >>> bvh_region_features(d)["hands"][0, [2, 3, 8, 9]]  # the default pose: arms down, elbows bent
    tensor([-80., -20.,  80.,  20.], dtype=torch.float64)
    """
    rig = rig or region_rig(data)
    G, _ = forward_kinematics(data, motion)
    roles = ("torso", "head", "l_upperarm", "l_forearm", "r_upperarm", "r_forearm")
    return region_features({r: G[..., rig.joints[r], :, :] for r in roles}, rig.basis, rig.align)


def read_bvh(path: str | os.PathLike, profile=None) -> Session:
    """Read a BVH take as a :class:`~torchgesture.io.Session` with the ``head`` and ``hands`` regions.

    Args:
        path: the BVH file.
        profile: ``None`` (detect from the joint names), a preset name (``"bandai"``, ``"cmu"``,
            ``"genea"``, ``"twh"``, ``"torchgesture"``), a YAML/JSON profile path, a mapping or a
            :class:`~torchgesture.io.skeletons.SkeletonProfile`.

    Returns:
        A session named after the file, ``fps = 1 / Frame Time`` (snapped to an integer within
        0.01 %), regions in float32 degrees.

    Raises:
        FormatError: a malformed file or a skeleton the profile does not fit.
    """
    path = Path(path)
    data = load_bvh(path)
    regions = bvh_region_features(data, region_rig(data, profile))
    return Session(path.stem, data.fps, {k: v.float() for k, v in regions.items()}, source=path)


# ---------------------------------------------------------------------------------------------
# the writer

# torchgesture's own upper-body skeleton: Y up, +Z forward, +X = the character's left, a T-pose
# rest, centimetres. Its one frame is the neutral pose (arms down, elbows a little bent) that
# write_bvh keeps for a region it is not given.
_DEFAULT_JOINTS = (
    # name, parent, offset
    ("Hips", None, (0.0, 95.0, 0.0)),
    ("Spine", "Hips", (0.0, 10.0, 0.0)),
    ("Chest", "Spine", (0.0, 15.0, 0.0)),
    ("Neck", "Chest", (0.0, 22.0, 0.0)),
    ("Head", "Neck", (0.0, 10.0, 0.0)),
    ("LeftShoulder", "Chest", (2.0, 19.0, 0.0)),
    ("LeftArm", "LeftShoulder", (15.0, 0.0, 0.0)),
    ("LeftForeArm", "LeftArm", (28.0, 0.0, 0.0)),
    ("LeftHand", "LeftForeArm", (25.0, 0.0, 0.0)),
    ("RightShoulder", "Chest", (-2.0, 19.0, 0.0)),
    ("RightArm", "RightShoulder", (-15.0, 0.0, 0.0)),
    ("RightForeArm", "RightArm", (-28.0, 0.0, 0.0)),
    ("RightHand", "RightForeArm", (-25.0, 0.0, 0.0)),
)
_DEFAULT_END_SITES = {"Head": (0.0, 18.0, 0.0), "LeftHand": (18.0, 0.0, 0.0), "RightHand": (-18.0, 0.0, 0.0)}
#: The default skeleton's neutral frame, as ZXY channel values of the joints that are not zero.
_NEUTRAL = {"LeftArm": (-80.0, 0.0, 0.0), "LeftForeArm": (0.0, 0.0, -20.0),
            "RightArm": (80.0, 0.0, 0.0), "RightForeArm": (0.0, 0.0, 20.0)}


def default_skeleton(fps: float = 30.0) -> BVHData:
    """torchgesture's own upper-body skeleton, with one frame holding its neutral pose.

    Hips (6 channels) → Spine → Chest → Neck → Head, and Chest → Left/RightShoulder → Arm →
    ForeArm → Hand; rotation channels ``Zrotation Xrotation Yrotation``; Y up, +Z forward, +X the
    character's left; a T-pose rest; centimetres (the hips 95 cm above the floor). It matches the
    ``"torchgesture"`` profile. The neutral frame: head upright, arms hanging (upper-arm roll ∓80°),
    elbows bent 20°.

    >>> d = default_skeleton()
    >>> d.joints[0].channels[:3], d.joints[1].channels
    (('Xposition', 'Yposition', 'Zposition'), ('Zrotation', 'Xrotation', 'Yrotation'))
    """
    rot = ("Zrotation", "Xrotation", "Yrotation")
    names = [j[0] for j in _DEFAULT_JOINTS]
    joints = []
    frame: list[float] = []
    for name, parent, offset in _DEFAULT_JOINTS:
        root = parent is None
        end = _DEFAULT_END_SITES.get(name)
        joints.append(BVHJoint(name, -1 if root else names.index(parent), np.array(offset),
                               (("Xposition", "Yposition", "Zposition") if root else ()) + rot,
                               None if end is None else np.array(end)))
        frame += (list(offset) if root else []) + list(_NEUTRAL.get(name, (0.0, 0.0, 0.0)))
    return BVHData(joints, 1.0 / fps, np.array([frame]))


def _check_regions(regions: Mapping[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], int]:
    if not isinstance(regions, Mapping) or not regions:
        raise ValueError("regions must be a non-empty {region: (T, D) tensor} dict")
    out, lengths = {}, set()
    for name, x in regions.items():
        if name not in REGION_DIMS:
            raise ValueError(f"unknown region {name!r}; expected {sorted(REGION_DIMS)}")
        x = torch.as_tensor(x, dtype=torch.float64)
        if x.ndim != 2 or x.shape[1] != REGION_DIMS[name]:
            raise ValueError(f"region {name!r} must be (T, {REGION_DIMS[name]}), got {tuple(x.shape)}")
        if not torch.isfinite(x).all():
            raise ValueError(f"region {name!r} has non-finite values")
        out[name] = x
        lengths.add(x.shape[0])
    if len(lengths) != 1:
        raise ValueError(f"regions have different frame counts: {sorted(lengths)}")
    return out, lengths.pop()


def write_bvh(path: str | os.PathLike, regions: Mapping[str, torch.Tensor], fps: float,
              reference: str | os.PathLike | BVHData | None = None, profile=None) -> Path:
    """Write region features as a BVH take that :func:`read_bvh` reads back as the same features.

    Args:
        path: the output file (written atomically).
        regions: ``{"head": (T, 3), "hands": (T, 12)}`` degrees; a missing region keeps the
            skeleton's neutral pose for its joints.
        fps: frame rate.
        reference: ``None`` for torchgesture's default upper-body skeleton
            (:func:`default_skeleton`), or a BVH file / :class:`BVHData` whose hierarchy is kept.
            Every joint keeps the reference's first frame, except the head, upper arms and
            forearms, whose local rotations are solved so that the features read back as given.
        profile: the reference's skeleton profile (default: detect).

    Returns:
        The path written.

    Raises:
        ValueError: ill-shaped regions or a non-positive fps.
        FormatError: a reference the profile does not fit, or whose solved joints lack three
            rotation channels.

    >>> import tempfile, os
    >>> head = torch.tensor([[10.0, -5.0, 3.0], [20.0, 0.0, -4.0]])
    >>> out = write_bvh(os.path.join(tempfile.mkdtemp(), "nod.bvh"), {"head": head}, fps=30)
    >>> read_bvh(out).regions["head"].round(decimals=3)
    tensor([[10., -5.,  3.],
            [20.,  0., -4.]])
    """
    regions, T = _check_regions(regions)
    if not fps > 0 or not math.isfinite(fps):
        raise ValueError(f"fps must be positive, got {fps}")
    if reference is None:
        ref, profile = default_skeleton(), "torchgesture"
    else:
        ref = reference if isinstance(reference, BVHData) else load_bvh(reference)
    rig = region_rig(ref, profile)
    base = torch.as_tensor(ref.motion[0] if ref.n_frames else np.zeros(ref.n_channels), dtype=torch.float64)
    motion = base.repeat(T, 1)
    solve = {}
    if "head" in regions:
        solve[rig.joints["head"]] = "head"
    if "hands" in regions:
        solve.update({rig.joints[r]: r for r in ("l_upperarm", "l_forearm", "r_upperarm", "r_forearm")})
    for j, role in solve.items():
        if len(ref.joints[j].rotation_order) != 3:
            raise FormatError(ref.where(), f"joint {ref.joints[j].name!r} ({role}) has {len(ref.joints[j].rotation_order)} "
                              "rotation channel(s); write_bvh needs 3 to pose it")
    L_ref, _ = _local_transforms(ref, base)
    start = ref.channel_start
    G: list[torch.Tensor] = []
    targets = None
    for j, parent in enumerate(ref.parents):
        G_parent = G[parent] if parent >= 0 else None
        if j in solve:
            if targets is None:  # the torso is an ancestor of every solved joint: its G is known
                targets = region_targets(regions, G[rig.joints["torso"]].expand(T, 3, 3), rig.basis, rig.align)
            G_j = targets[solve[j]]
            local = G_j if G_parent is None else G_parent.transpose(-1, -2) @ G_j
            joint = ref.joints[j]
            cols = [start[j] + k for k, c in enumerate(joint.channels) if c.endswith("rotation")]
            motion[:, cols] = matrix_to_euler(local, joint.rotation_order)
        else:
            G_j = L_ref[j] if G_parent is None else G_parent @ L_ref[j]
        G.append(G_j)
    out = BVHData(ref.joints, 1.0 / fps, motion.numpy())
    return save_bvh(path, out)
