"""Skeleton profiles (which joint plays which role) and the region-feature geometry.

A :class:`SkeletonProfile` names, for one naming scheme, the joints the region features are
measured on: the torso (chest / upper spine), the head, the upper arms, forearms and hands, and
optionally the neck and the collars. Presets cover Bandai-Namco, CMU (cgspeed), GENEA 2020 /
Trinity (also Mixamo), GENEA 2022-23 / Talking With Hands and torchgesture's own writer skeleton;
your own mapping comes from a YAML or JSON file (:meth:`SkeletonProfile.from_file`).

The feature algebra (shared by the BVH and SMPL-X readers and the BVH writer) lives here too:
:func:`canonical_basis`, :func:`tpose_alignment`, :func:`region_features` and its inverse
:func:`region_targets`. See ``docs/data-formats-motion.md`` for the definitions.
"""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import torch

from ..errors import FormatError
from ..rotations import REGION_ORDER, align_vectors, axis_angle_to_matrix, euler_to_matrix, matrix_to_euler

__all__ = [
    "ROLES", "REQUIRED_ROLES", "OPTIONAL_ROLES", "HAND_SEGMENTS", "TPOSE_DIRECTIONS",
    "SkeletonProfile", "PROFILES", "detect_profile", "resolve_profile",
    "canonical_basis", "tpose_alignment", "region_features", "region_targets",
]

REQUIRED_ROLES = ("torso", "head", "l_upperarm", "l_forearm", "l_hand", "r_upperarm", "r_forearm", "r_hand")
OPTIONAL_ROLES = ("neck", "l_collar", "r_collar")
#: Every role a profile can map, in the order of the :class:`SkeletonProfile` fields.
ROLES = ("torso", "neck", "head", "l_collar", "l_upperarm", "l_forearm", "l_hand",
         "r_collar", "r_upperarm", "r_forearm", "r_hand")
#: The four segments of the ``hands`` region, in column order, and the role each is relative to.
HAND_SEGMENTS = (("l_upperarm", "torso"), ("l_forearm", "l_upperarm"), ("r_upperarm", "torso"), ("r_forearm", "r_upperarm"))
#: Direction of each measured bone in the canonical T-pose (+X = the character's left, +Y = up).
TPOSE_DIRECTIONS = {
    "head": (0.0, 1.0, 0.0),
    "l_upperarm": (1.0, 0.0, 0.0), "l_forearm": (1.0, 0.0, 0.0),
    "r_upperarm": (-1.0, 0.0, 0.0), "r_forearm": (-1.0, 0.0, 0.0),
}
_TWIST_ROLES = ("head", "l_upperarm", "l_forearm", "r_upperarm", "r_forearm")

def _as_names(value, role: str, where) -> tuple[str, ...] | None:
    if value is None:
        return None
    if isinstance(value, str):
        value = (value,)
    if not isinstance(value, (list, tuple)) or not value or not all(isinstance(v, str) and v for v in value):
        raise FormatError(where, f"role {role!r} must be a joint name or a list of alternative names, got {value!r}")
    return tuple(value)


def _strip(name: str) -> str:
    """The comparable form of a joint name: namespace (``mixamorig:``) removed, case folded."""
    return name.rsplit(":", 1)[-1].strip().casefold()


@dataclasses.dataclass(frozen=True)
class SkeletonProfile:
    """Which joint of a skeleton plays which role in the region features.

    Each role is a joint name or a tuple of alternatives (the first one present in the file is
    used). Names match exactly, or else ignoring case and a namespace prefix (``mixamorig:Head``
    matches ``Head``). Every required role must exist in the skeleton. ``neck`` and the collars
    are optional and used only when present: whatever lies between the torso and the head (or
    upper arm) is composed into the feature anyway, so they only tell tools the chain.

    Attributes:
        name: the profile's name.
        twist: optional per-bone roll (degrees, about the canonical T-pose bone direction) added
            to the T-pose alignment, for rigs whose rest pose fixes the limb's twist differently
            from "palms down"; keys among ``head, l_upperarm, l_forearm, r_upperarm, r_forearm``.

    >>> p = PROFILES["cmu"]
    >>> p.resolve(["Hips", "Spine1", "Neck", "Head", "LeftArm", "LeftForeArm", "LeftHand",
    ...            "RightArm", "RightForeArm", "RightHand"], "take.bvh")["torso"]
    'Spine1'
    """

    name: str
    torso: str | tuple[str, ...] | None
    head: str | tuple[str, ...] | None
    l_upperarm: str | tuple[str, ...] | None
    l_forearm: str | tuple[str, ...] | None
    l_hand: str | tuple[str, ...] | None
    r_upperarm: str | tuple[str, ...] | None
    r_forearm: str | tuple[str, ...] | None
    r_hand: str | tuple[str, ...] | None
    neck: str | tuple[str, ...] | None = None
    l_collar: str | tuple[str, ...] | None = None
    r_collar: str | tuple[str, ...] | None = None
    twist: Mapping[str, float] = dataclasses.field(default_factory=dict, hash=False)

    def __post_init__(self) -> None:
        where = f"skeleton profile {self.name!r}"
        for role in ROLES:
            names = _as_names(getattr(self, role), role, where)
            if names is None and role in REQUIRED_ROLES:
                raise FormatError(where, f"role {role!r} is required")
            object.__setattr__(self, role, names)
        twist = dict(self.twist or {})
        for role, angle in twist.items():
            if role not in _TWIST_ROLES or not isinstance(angle, (int, float)):
                raise FormatError(where, f"twist must map some of {', '.join(_TWIST_ROLES)} to degrees, got {role!r}: {angle!r}")
        object.__setattr__(self, "twist", {k: float(v) for k, v in twist.items()})

    def roles(self) -> dict[str, tuple[str, ...]]:
        """The roles this profile maps, ``{role: alternative names}``."""
        return {role: getattr(self, role) for role in ROLES if getattr(self, role) is not None}

    def missing(self, joint_names: Iterable[str]) -> list[str]:
        """The required roles (with their names) that ``joint_names`` lacks; empty when the profile fits."""
        lookup = _Lookup(joint_names)
        return [f"{role} ({' or '.join(names)})" for role, names in self.roles().items()
                if role in REQUIRED_ROLES and lookup.find(names) is None]

    def resolve(self, joint_names: Iterable[str], path: str | os.PathLike = "skeleton") -> dict[str, str]:
        """Map each role of this profile to the joint name used in ``joint_names``.

        Raises:
            FormatError: naming ``path`` and every role whose joint is missing.
        """
        lookup = _Lookup(joint_names)
        found, missing = {}, []
        for role, names in self.roles().items():
            hit = lookup.find(names)
            if hit is not None:
                found[role] = hit
            elif role in REQUIRED_ROLES:
                missing.append(f"{role} ({' or '.join(names)})")
        if missing:
            raise FormatError(path, f"skeleton profile {self.name!r} does not fit: missing joint(s) {', '.join(missing)}; "
                              "pass another profile (a preset name or a YAML/JSON mapping, see docs/data-formats-motion.md)")
        return found

    @classmethod
    def from_dict(cls, mapping: Mapping, where: str | os.PathLike = "skeleton profile") -> "SkeletonProfile":
        """Build a profile from ``{role: name or [names], ..., "name": ..., "twist": {...}}``."""
        if not isinstance(mapping, Mapping):
            raise FormatError(where, f"a skeleton profile must be a mapping of roles to joint names, got {type(mapping).__name__}")
        allowed = set(ROLES) | {"name", "twist"}
        unknown = sorted(set(map(str, mapping)) - allowed)
        if unknown:
            raise FormatError(where, f"unknown key(s) {', '.join(unknown)}; expected roles {', '.join(ROLES)} (and name, twist)")
        missing = [r for r in REQUIRED_ROLES if mapping.get(r) is None]
        if missing:
            raise FormatError(where, f"profile lacks the required role(s) {', '.join(missing)}")
        fields = {r: _as_names(mapping.get(r), r, where) for r in ROLES}
        twist = mapping.get("twist") or {}
        if not isinstance(twist, Mapping):
            raise FormatError(where, f"twist must be a mapping of bone roles to degrees, got {twist!r}")
        name = str(mapping.get("name") or Path(os.fspath(where)).stem)
        try:
            return cls(name=name, twist=dict(twist), **fields)
        except FormatError as err:
            raise FormatError(where, err.message) from None

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "SkeletonProfile":
        """Read a profile from a YAML (``.yaml``/``.yml``) or JSON file of ``role: joint name`` pairs.

        Raises:
            FormatError: unreadable file, bad syntax, unknown or missing roles.
        """
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as err:
            raise FormatError(path, f"cannot read skeleton profile: {err}") from None
        if path.suffix.lower() == ".json":
            try:
                mapping = json.loads(text)
            except json.JSONDecodeError as err:
                raise FormatError(path, f"invalid JSON: {err.msg}", line=err.lineno) from None
        else:
            import yaml

            try:
                mapping = yaml.safe_load(text)
            except yaml.YAMLError as err:
                mark = getattr(err, "problem_mark", None)
                raise FormatError(path, f"invalid YAML: {getattr(err, 'problem', None) or err}",
                                  line=None if mark is None else mark.line + 1) from None
        return cls.from_dict(mapping, path)


class _Lookup:
    """Joint-name lookup: exact first, then case- and namespace-insensitive."""

    def __init__(self, joint_names: Iterable[str]):
        self.exact = set()
        self.loose: dict[str, str] = {}
        for name in joint_names:
            self.exact.add(name)
            self.loose.setdefault(_strip(name), name)

    def find(self, names: Sequence[str]) -> str | None:
        for name in names:
            if name in self.exact:
                return name
        for name in names:
            hit = self.loose.get(_strip(name))
            if hit is not None:
                return hit
        return None


def _sided(name: str, torso, head, neck, collar: str, upper: str, fore: str, hand: str,
           sides: tuple[str, str] = ("Left", "Right"), twist: Mapping[str, float] | None = None) -> SkeletonProfile:
    """A profile whose left/right joint names follow one pattern, ``{s}`` standing for the side."""
    L, R = sides
    return SkeletonProfile(
        name=name, torso=torso, head=head, neck=neck,
        l_collar=collar.format(s=L), l_upperarm=upper.format(s=L), l_forearm=fore.format(s=L), l_hand=hand.format(s=L),
        r_collar=collar.format(s=R), r_upperarm=upper.format(s=R), r_forearm=fore.format(s=R), r_hand=hand.format(s=R),
        twist=dict(twist or {}))


#: The preset profiles, in the order :func:`detect_profile` tries them (most specific first).
PROFILES: dict[str, SkeletonProfile] = {
    # Bandai-Namco Research Motion Dataset: every bone of the rest pose lies along +X, so the
    # rest pose fixes no limb twist; the twist below makes the elbow hinge (the forearm's local
    # Y axis) vertical in the T-pose frame, as for a palms-down T-pose (see the docs page).
    "bandai": _sided("bandai", torso="Chest", neck="Neck", head="Head", collar="Shoulder_{s}",
                     upper="UpperArm_{s}", fore="LowerArm_{s}", hand="Hand_{s}", sides=("L", "R"),
                     twist={"l_upperarm": 90.0, "l_forearm": 90.0, "r_upperarm": 90.0, "r_forearm": 90.0}),
    # torchgesture's own writer skeleton (write_bvh without a reference)
    "torchgesture": _sided("torchgesture", torso="Chest", neck="Neck", head="Head", collar="{s}Shoulder",
                           upper="{s}Arm", fore="{s}ForeArm", hand="{s}Hand"),
    # GENEA 2022/2023 (Talking With Hands 16.2M)
    "twh": _sided("twh", torso="b_spine3", neck="b_neck0", head="b_head", collar="b_{s}_shoulder",
                  upper="b_{s}_arm", fore="b_{s}_forearm", hand="b_{s}_wrist", sides=("l", "r")),
    # GENEA 2020 (Trinity Speech-Gesture); Mixamo rigs (Spine2, namespace ignored) fit too
    "genea": _sided("genea", torso=("Spine3", "Spine2"), neck="Neck", head="Head", collar="{s}Shoulder",
                    upper="{s}Arm", fore="{s}ForeArm", hand="{s}Hand"),
    # CMU mocap as converted by cgspeed (Spine1 carries the neck and the clavicles)
    "cmu": _sided("cmu", torso="Spine1", neck="Neck", head="Head", collar="{s}Shoulder",
                  upper="{s}Arm", fore="{s}ForeArm", hand="{s}Hand"),
}


def detect_profile(joint_names: Iterable[str], path: str | os.PathLike = "skeleton") -> SkeletonProfile:
    """The first preset of :data:`PROFILES` whose every role is present in ``joint_names``.

    Raises:
        FormatError: no preset fits; the message lists what each preset misses.

    >>> detect_profile(["Hips", "Chest", "Neck", "Head", "Shoulder_L", "UpperArm_L", "LowerArm_L",
    ...                 "Hand_L", "Shoulder_R", "UpperArm_R", "LowerArm_R", "Hand_R"]).name
    'bandai'
    """
    names = list(joint_names)
    reasons = []
    for profile in PROFILES.values():
        missing = profile.missing(names)
        if not missing:
            return profile
        reasons.append(f"{profile.name} lacks {', '.join(m.split(' ')[0] for m in missing)}")
    raise FormatError(path, "no skeleton profile fits these joint names (" + "; ".join(reasons) + "); pass profile= "
                      "a preset name or a YAML/JSON file mapping roles to joints (see docs/data-formats-motion.md)")


def resolve_profile(profile, joint_names: Iterable[str], path: str | os.PathLike = "skeleton") -> tuple[SkeletonProfile, dict[str, str]]:
    """Turn whatever the user gave into a profile and its role → joint-name mapping.

    Args:
        profile: ``None`` (detect from ``joint_names``), a preset name, a path to a YAML/JSON
            profile, a :class:`SkeletonProfile`, or a ``{role: joint name}`` mapping.
        joint_names: the skeleton's joint names.
        path: the motion file, for error messages.

    Raises:
        FormatError: unknown preset, unreadable profile file, or a mapped joint that is missing.

    >>> resolve_profile("genea", ["Spine2", "Neck", "Head", "LeftArm", "LeftForeArm", "LeftHand",
    ...                           "RightArm", "RightForeArm", "RightHand"])[1]["torso"]
    'Spine2'
    """
    names = list(joint_names)
    if profile is None:
        profile = detect_profile(names, path)
    elif isinstance(profile, SkeletonProfile):
        pass
    elif isinstance(profile, Mapping):
        profile = SkeletonProfile.from_dict(profile)
    elif isinstance(profile, (str, os.PathLike)):
        key = os.fspath(profile)
        if key in PROFILES:
            profile = PROFILES[key]
        elif Path(key).suffix.lower() in (".yaml", ".yml", ".json"):
            if not Path(key).is_file():
                raise FormatError(key, "skeleton profile file does not exist")
            profile = SkeletonProfile.from_file(key)
        else:
            raise FormatError(path, f"unknown skeleton profile {key!r}; presets: {', '.join(PROFILES)}, "
                              "or a path to a .yaml/.yml/.json profile")
    else:
        raise TypeError(f"profile must be None, a preset name, a path, a mapping or a SkeletonProfile, got {type(profile).__name__}")
    return profile, profile.resolve(names, path)


# ---------------------------------------------------------------------------------------------
# feature geometry


def canonical_basis(up: torch.Tensor, left: torch.Tensor) -> torch.Tensor:
    """The rest-frame → canonical-frame basis ``B`` from an up and a left direction.

    ``forward = left × up`` and then ``left = up × forward`` (up is kept exactly).

    Args:
        up, left: ``(3,)`` directions in the skeleton's rest coordinates (any length).

    Returns:
        ``(3, 3)`` orthonormal ``B`` with rows ``(left, up, forward)``, so ``B @ v`` expresses a
        rest-frame vector in canonical coordinates.

    Raises:
        ValueError: a zero-length or parallel up/left.

    >>> canonical_basis(torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 0.0, 1.0]))
    tensor([[0., 0., 1.],
            [1., 0., 0.],
            [0., 1., 0.]])
    """
    up = torch.as_tensor(up)
    left = torch.as_tensor(left, dtype=up.dtype)
    if not (torch.isfinite(up).all() and torch.isfinite(left).all()):
        raise ValueError("up and left directions must be finite")
    if up.norm() < 1e-9 or left.norm() < 1e-9:
        raise ValueError("up and left directions must be non-zero")
    up = up / up.norm()
    left = left / left.norm()
    forward = torch.linalg.cross(left, up)
    if forward.norm() < 1e-6:
        raise ValueError("up and left directions are parallel")
    forward = forward / forward.norm()
    left = torch.linalg.cross(up, forward)
    return torch.stack([left, up, forward])


def tpose_alignment(basis: torch.Tensor, bones: Mapping[str, torch.Tensor | None],
                    twist: Mapping[str, float] | None = None) -> dict[str, torch.Tensor]:
    """Per-bone rotations ``A`` from the canonical T-pose bone directions to the rest pose.

    ``A_bone = align(T-pose direction → B @ rest bone vector) @ R(T-pose direction, twist)``:
    the minimal rotation, after an optional roll about the bone (``twist``, degrees).

    Args:
        basis: ``(3, 3)`` from :func:`canonical_basis`.
        bones: ``{role: (3,) rest-frame bone vector}`` for roles of :data:`TPOSE_DIRECTIONS`; a
            missing, ``None`` or zero-length vector gives the twist alone (no alignment).
        twist: optional ``{role: degrees}``.

    Returns:
        ``{role: (3, 3)}`` for every role of :data:`TPOSE_DIRECTIONS`.

    >>> A = tpose_alignment(torch.eye(3), {"l_upperarm": torch.tensor([0.0, -1.0, 0.0])})
    >>> (A["l_upperarm"] @ torch.tensor([1.0, 0.0, 0.0])).round(decimals=4) + 0.0  # the rest arm hangs
    tensor([ 0., -1.,  0.])
    """
    twist = twist or {}
    out = {}
    for role, direction in TPOSE_DIRECTIONS.items():
        d = torch.tensor(direction, dtype=basis.dtype)
        A = torch.eye(3, dtype=basis.dtype)
        bone = bones.get(role)
        if bone is not None:
            bone = basis @ torch.as_tensor(bone, dtype=basis.dtype)
            if bone.norm() > 1e-9:
                A = align_vectors(d, bone)
        if twist.get(role):
            A = A @ axis_angle_to_matrix(d * torch.deg2rad(torch.tensor(twist[role], dtype=basis.dtype)))
        out[role] = A
    return out


def _canonical(G: Mapping[str, torch.Tensor], basis, align) -> dict[str, torch.Tensor]:
    """``Q_j = B G_j Bᵀ A_j`` for every role in ``G``."""
    Q = {}
    for role, R in G.items():
        if basis is not None:
            R = basis.to(R) @ R @ basis.to(R).transpose(-1, -2)
        if align is not None and role in align:
            R = R @ align[role].to(R)
        Q[role] = R
    return Q


def region_features(G: Mapping[str, torch.Tensor], basis: torch.Tensor | None = None,
                    align: Mapping[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
    """Region features (degrees) from the global rotations of the role joints.

    With ``Q_j = B G_j Bᵀ A_j``: ``head = euler_YXZ(Q_torso⁻¹ Q_head)``, and ``hands`` stacks
    ``Q_torso⁻¹ Q_l_upperarm, Q_l_upperarm⁻¹ Q_l_forearm`` and the same on the right. Joints
    between (neck, collars, twist bones) are composed in through the global rotations.

    Args:
        G: ``{role: (..., 3, 3)}`` global rotations (any common reference frame) of at least
            ``torso`` and ``head`` and/or the four arm roles.
        basis: ``(3, 3)`` rest → canonical basis (:func:`canonical_basis`); ``None`` = identity.
        align: ``{role: (3, 3)}`` T-pose alignments (:func:`tpose_alignment`); ``None`` = identity.

    Returns:
        ``{"head": (..., 3)}`` and/or ``{"hands": (..., 12)}``, (yaw, pitch, roll) per segment.

    >>> R = euler_to_matrix(torch.tensor([[20.0, -10.0, 5.0]], dtype=torch.float64))
    >>> region_features({"torso": torch.eye(3, dtype=torch.float64)[None], "head": R})["head"]
    tensor([[ 20., -10.,   5.]], dtype=torch.float64)
    """
    if "torso" not in G:
        raise ValueError("region_features needs the torso rotation")
    Q = _canonical(G, basis, align)
    out = {}
    t_inv = Q["torso"].transpose(-1, -2)
    if "head" in Q:
        out["head"] = matrix_to_euler(t_inv @ Q["head"], REGION_ORDER)
    if all(seg in Q for seg, _ in HAND_SEGMENTS):
        rel = [Q[ref].transpose(-1, -2) @ Q[seg] for seg, ref in HAND_SEGMENTS]
        out["hands"] = torch.cat([matrix_to_euler(r, REGION_ORDER) for r in rel], dim=-1)
    if not out:
        raise ValueError(f"region_features needs head or all of {[s for s, _ in HAND_SEGMENTS]}; got {sorted(G)}")
    return out


def region_targets(regions: Mapping[str, torch.Tensor], G_torso: torch.Tensor, basis: torch.Tensor | None = None,
                   align: Mapping[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
    """The inverse of :func:`region_features`: global rotations that read back as ``regions``.

    Args:
        regions: ``{"head": (..., 3)}`` and/or ``{"hands": (..., 12)}`` in degrees.
        G_torso: ``(..., 3, 3)`` global rotation of the torso.
        basis, align: as in :func:`region_features`.

    Returns:
        ``{role: (..., 3, 3)}`` global rotations for ``head`` and/or the four arm roles.

    >>> regions = {"head": torch.tensor([[30.0, 10.0, -5.0]], dtype=torch.float64)}
    >>> G = region_targets(regions, torch.eye(3, dtype=torch.float64)[None])
    >>> region_features({"torso": torch.eye(3, dtype=torch.float64)[None], **G})["head"]
    tensor([[30., 10., -5.]], dtype=torch.float64)
    """
    Q_t = _canonical({"torso": G_torso}, basis, align)["torso"]
    Q = {}
    if "head" in regions:
        Q["head"] = Q_t @ euler_to_matrix(regions["head"].to(Q_t), REGION_ORDER)
    if "hands" in regions:
        E = euler_to_matrix(regions["hands"].to(Q_t).unflatten(-1, (4, 3)), REGION_ORDER)
        for i, (seg, ref) in enumerate(HAND_SEGMENTS):  # upper arms come before their forearms
            Q[seg] = (Q_t if ref == "torso" else Q[ref]) @ E[..., i, :, :]
    out = {}
    for role, R in Q.items():
        if align is not None and role in align:
            R = R @ align[role].to(R).transpose(-1, -2)
        if basis is not None:
            R = basis.to(R).transpose(-1, -2) @ R @ basis.to(R)
        out[role] = R
    return out
