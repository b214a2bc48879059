"""The skinned character: a procedural upper body, and loading/saving one's own mesh.

The default character (:func:`default_character`) is built from lofted tubes and ellipsoids with
trimesh, about 12k faces, in the canonical frame of :mod:`torchgesture.rotations` (metres,
``+X`` = the character's left, ``+Y`` up, ``+Z`` forward: it faces ``+Z``), in the T-pose the
region features are referenced to (arms straight out to the sides, palms down).

Skeleton (:data:`JOINT_NAMES`, parents in :data:`PARENTS`)::

    torso ─ neck ─ head
      ├─ l_shoulder ─ l_upperarm ─ l_forearm ─ l_hand
      └─ r_shoulder ─ r_upperarm ─ r_forearm ─ r_hand

Skin weights blend each pair of neighbouring bones with a smoothstep across the joint (a band
of ±3-6 cm along the limb), so a bent elbow or neck stays closed; every row sums to 1.
"""
from __future__ import annotations

import dataclasses
import functools
import os
from pathlib import Path

import numpy as np

from torchgesture.errors import FormatError
from torchgesture.io.annotations import atomic_path

__all__ = [
    "JOINT_NAMES", "PARENTS", "Character", "default_character", "load_character", "save_character",
]

#: Joints of the default skeleton, parents before children.
JOINT_NAMES = (
    "torso", "neck", "head",
    "l_shoulder", "l_upperarm", "l_forearm", "l_hand",
    "r_shoulder", "r_upperarm", "r_forearm", "r_hand",
)
#: Parent index of each joint of :data:`JOINT_NAMES` (-1: the root).
PARENTS = (-1, 0, 1, 0, 3, 4, 5, 0, 7, 8, 9)

SKIN = (0.93, 0.76, 0.64)
HANDS = (0.90, 0.71, 0.60)
NOSE = (0.90, 0.66, 0.56)
SHIRT = (0.36, 0.52, 0.74)
HAIR = (0.30, 0.20, 0.13)
EYES = (0.07, 0.07, 0.09)


@dataclasses.dataclass(eq=False)
class Character:
    """A mesh bound to a skeleton, in the rest (T-)pose, canonical frame.

    Args:
        vertices: ``(V, 3)`` rest positions.
        faces: ``(Fc, 3)`` vertex indices, counter-clockwise seen from outside.
        joints: ``(J, 3)`` rest positions of the joints (the pivot of each bone).
        parents: ``(J,)`` parent index per joint, ``-1`` for the root; parents come first.
        weights: ``(V, J)`` non-negative skin weights; rows are normalised to sum to 1.
        colors: ``(V, 3)`` or ``(V, 4)`` vertex colours, floats in ``[0, 1]`` or uint8.
        joint_names: ``J`` names; the joints named as in :data:`JOINT_NAMES` are driven by the
            region features, the others follow their parent. Defaults to :data:`JOINT_NAMES`.
        parts: optional ``{part name: vertex indices}`` (the default character has ``"nose"``,
            ``"head"``, ``"r_forearm"``...), for tests and tools.

    >>> import numpy as np
    >>> c = Character(np.zeros((3, 3)), np.array([[0, 1, 2]]), np.zeros((1, 3)), [-1], np.ones((3, 1)),
    ...               np.full((3, 3), 0.5), joint_names=["torso"])
    >>> c.n_vertices, c.n_joints
    (3, 1)
    """

    vertices: np.ndarray
    faces: np.ndarray
    joints: np.ndarray
    parents: np.ndarray
    weights: np.ndarray
    colors: np.ndarray
    joint_names: tuple[str, ...] | None = None
    parts: dict[str, np.ndarray] | None = None

    def __post_init__(self) -> None:
        from .compat import as_float_color

        self.vertices = np.asarray(self.vertices, dtype=np.float32)
        self.faces = np.asarray(self.faces, dtype=np.int64)
        self.joints = np.asarray(self.joints, dtype=np.float32)
        self.parents = np.asarray(self.parents, dtype=np.int64)
        self.weights = np.asarray(self.weights, dtype=np.float32)
        V, J = len(self.vertices), len(self.joints)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise ValueError(f"vertices must be (V, 3), got {self.vertices.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"faces must be (F, 3) triangles, got {self.faces.shape}")
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= V):
            raise ValueError(f"faces index vertices outside [0, {V})")
        if self.joints.ndim != 2 or self.joints.shape[1] != 3:
            raise ValueError(f"joints must be (J, 3), got {self.joints.shape}")
        if self.parents.shape != (J,):
            raise ValueError(f"parents must have one entry per joint ({J}), got shape {self.parents.shape}")
        for j, p in enumerate(self.parents):
            if not (p == -1 and j == 0) and not 0 <= p < j:
                raise ValueError(f"parents must list the root (-1) first and every parent before its child; joint {j} has parent {p}")
        if self.weights.shape != (V, J):
            raise ValueError(f"weights must be (V, J) = ({V}, {J}), got {self.weights.shape}")
        if (self.weights < 0).any():
            raise ValueError("skin weights must be non-negative")
        total = self.weights.sum(axis=1, keepdims=True)
        if (total <= 0).any():
            raise ValueError(f"{int((total <= 0).sum())} vertices have no skin weight")
        self.weights = self.weights / total
        self.colors = as_float_color(self.colors, alpha=True)
        if self.colors.shape != (V, 4):
            raise ValueError(f"colors must be (V, 3) or (V, 4) with V = {V}, got {self.colors.shape}")
        if self.joint_names is None:
            if J != len(JOINT_NAMES):
                raise ValueError(f"a skeleton of {J} joints needs joint_names (the default names fit {len(JOINT_NAMES)})")
            self.joint_names = JOINT_NAMES
        self.joint_names = tuple(str(n) for n in self.joint_names)
        if len(self.joint_names) != J or len(set(self.joint_names)) != J:
            raise ValueError(f"joint_names must be {J} distinct names, got {self.joint_names}")

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @functools.cached_property
    def normals(self) -> np.ndarray:
        """``(V, 3)`` unit rest-pose vertex normals (area-weighted face normals)."""
        normals = np.zeros_like(self.vertices, dtype=np.float64)
        tri = self.vertices[self.faces].astype(np.float64)
        face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        for k in range(3):
            np.add.at(normals, self.faces[:, k], face_n)
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        return (normals / np.where(length > 0, length, 1.0)).astype(np.float32)


# ---------------------------------------------------------------------------- construction


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _chain_weights(coord: np.ndarray, centres, half_widths) -> np.ndarray:
    """``(N, K+1)`` weights of the K+1 bones of a chain split at K joints along one coordinate."""
    steps = [_smoothstep((coord - c + h) / (2.0 * h)) for c, h in zip(centres, half_widths)]
    cols = [1.0 - steps[0]] + [steps[k - 1] - steps[k] for k in range(1, len(steps))] + [steps[-1]]
    return np.stack(cols, axis=1)


def _oriented(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces wound so the (closed) part has a positive volume, i.e. normals point outwards."""
    tri = vertices[faces]
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()
    return faces if volume > 0 else faces[:, ::-1].copy()


def _tube(centres: np.ndarray, u, v, ra: np.ndarray, rb: np.ndarray, n_around: int, exponent: float = 2.0):
    """A closed tube: rings ``centre + ra cos t u + rb sin t v`` (superellipse for exponent > 2)."""
    t = np.linspace(0.0, 2.0 * np.pi, n_around, endpoint=False)
    c, s = np.cos(t), np.sin(t)
    c = np.sign(c) * np.abs(c) ** (2.0 / exponent)
    s = np.sign(s) * np.abs(s) ** (2.0 / exponent)
    u, v = np.asarray(u, float), np.asarray(v, float)
    rings = centres[:, None, :] + ra[:, None, None] * c[None, :, None] * u + rb[:, None, None] * s[None, :, None] * v
    R, n = rings.shape[:2]
    vertices = np.concatenate([rings.reshape(-1, 3), centres[[0, -1]]])
    r = np.arange(R - 1)[:, None] * n
    k = np.arange(n)[None, :]
    a, b, cc, d = r + k, r + (k + 1) % n, r + n + k, r + n + (k + 1) % n
    side = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, cc], -1).reshape(-1, 3)])
    first, last = R * n, R * n + 1
    ring0, ring1 = np.arange(n), (R - 1) * n + np.arange(n)
    caps = np.concatenate([
        np.stack([np.full(n, first), np.roll(ring0, -1), ring0], -1),
        np.stack([np.full(n, last), ring1, np.roll(ring1, -1)], -1),
    ])
    faces = np.concatenate([side, caps])
    return vertices, _oriented(vertices, faces)


def _ellipsoid(centre, radii, n_lat: int, n_lon: int, rotation: np.ndarray | None = None):
    """An ellipsoid as a tube of latitude rings along its first axis (poles closed by fans)."""
    phi = np.linspace(0.0, np.pi, n_lat + 2)[1:-1]
    radii = np.asarray(radii, float)
    axis = np.cos(phi) * radii[0]
    centres = np.stack([axis, np.zeros_like(axis), np.zeros_like(axis)], -1)
    vertices, faces = _tube(centres, (0, 1, 0), (0, 0, 1), np.sin(phi) * radii[1], np.sin(phi) * radii[2], n_lon)
    vertices[-2:, 0] = [radii[0], -radii[0]]  # the fans' apexes are the poles
    if rotation is not None:  # may be a reflection (an axis swap): re-orient afterwards
        vertices = vertices @ np.asarray(rotation, float).T
    return vertices + np.asarray(centre, float), _oriented(vertices, faces)


def _profile(knots, n: int) -> np.ndarray:
    """``(n, D)`` samples of a monotone-cubic profile through ``knots`` rows ``(s, value...)``."""
    from scipy.interpolate import PchipInterpolator

    knots = np.asarray(knots, float)
    s = np.linspace(knots[0, 0], knots[-1, 0], n)
    return np.column_stack([s, PchipInterpolator(knots[:, 0], knots[:, 1:], axis=0)(s)])


def _rot_y(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


# rest joint positions (metres): shoulder, elbow and wrist of the left arm on one horizontal line
_SHOULDER_Y = 1.42
_ARM_X = {"l_shoulder": 0.06, "l_upperarm": 0.20, "l_forearm": 0.48, "l_hand": 0.73}
_JOINTS = {
    "torso": (0.0, 1.00, 0.0),
    "neck": (0.0, 1.47, 0.0),
    "head": (0.0, 1.60, 0.0),
    **{name: (x, _SHOULDER_Y, 0.0) for name, x in _ARM_X.items()},
    **{"r" + name[1:]: (-x, _SHOULDER_Y, 0.0) for name, x in _ARM_X.items()},
}


def _build() -> Character:
    J = {name: i for i, name in enumerate(JOINT_NAMES)}
    parts: list[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []  # name, verts, faces, colours, weights

    def add(name, vertices, faces, color, weights):
        colors = np.broadcast_to(np.asarray(color, np.float32), (len(vertices), 3)).copy()
        parts.append((name, vertices, faces, colors, weights))

    def rigid(vertices, joint):
        w = np.zeros((len(vertices), len(JOINT_NAMES)), np.float32)
        w[:, J[joint]] = 1.0
        return w

    def central(vertices):  # torso → neck → head along y
        w = np.zeros((len(vertices), len(JOINT_NAMES)), np.float32)
        w[:, [J["torso"], J["neck"], J["head"]]] = _chain_weights(vertices[:, 1], (1.47, 1.60), (0.035, 0.03))
        return w

    def arm(vertices, side):  # shoulder → upper arm → forearm → hand along ±x
        w = np.zeros((len(vertices), len(JOINT_NAMES)), np.float32)
        sign = 1.0 if side == "l" else -1.0
        cols = [J[f"{side}_{b}"] for b in ("shoulder", "upperarm", "forearm", "hand")]
        w[:, cols] = _chain_weights(sign * vertices[:, 0], [_ARM_X[f"l_{b}"] for b in ("upperarm", "forearm", "hand")],
                                    (0.06, 0.05, 0.03))
        return w

    # torso: superelliptic cross-sections (y, half-width, half-depth), domed at the neck
    prof = _profile([(0.88, 0.150, 0.105), (1.00, 0.140, 0.100), (1.10, 0.135, 0.100), (1.22, 0.150, 0.110),
                     (1.32, 0.165, 0.115), (1.40, 0.175, 0.105), (1.45, 0.160, 0.090), (1.485, 0.110, 0.070),
                     (1.505, 0.050, 0.040), (1.512, 0.010, 0.010)], 34)
    centres = np.column_stack([np.zeros(len(prof)), prof[:, 0], np.zeros(len(prof))])
    v, f = _tube(centres, (1, 0, 0), (0, 0, 1), prof[:, 1], prof[:, 2], 40, exponent=2.6)
    add("torso", v, f, SHIRT, central(v))

    prof = _profile([(1.44, 0.052, 0.056), (1.54, 0.050, 0.054), (1.64, 0.052, 0.056)], 12)
    centres = np.column_stack([np.zeros(len(prof)), prof[:, 0], np.zeros(len(prof))])
    v, f = _tube(centres, (1, 0, 0), (0, 0, 1), prof[:, 1], prof[:, 2], 24)
    add("neck", v, f, SKIN, central(v))

    # head: skull with hair on the crown and the back, jaw, nose, eyes, ears; all rigid on "head"
    head_c, head_r = np.array([0.0, 1.70, 0.01]), np.array([0.082, 0.108, 0.098])
    v, f = _ellipsoid(head_c, head_r[[1, 0, 2]], 24, 36, rotation=[[0, 1, 0], [1, 0, 0], [0, 0, 1]])
    d = (v - head_c) / head_r
    hair = (d[:, 1] > 0.5) | ((d[:, 2] < -0.25) & (d[:, 1] > -0.6))
    add("head", v, f, SKIN, rigid(v, "head"))
    parts[-1][3][hair] = HAIR
    v, f = _ellipsoid((0.0, 1.632, 0.038), (0.042, 0.052, 0.052), 12, 20, rotation=[[0, 1, 0], [1, 0, 0], [0, 0, 1]])
    add("jaw", v, f, SKIN, rigid(v, "head"))
    v, f = _ellipsoid((0.0, 1.685, 0.105), (0.028, 0.024, 0.014), 10, 14, rotation=[[0, 0, 1], [0, 1, 0], [1, 0, 0]])
    add("nose", v, f, NOSE, rigid(v, "head"))
    for side, x in (("l", 1.0), ("r", -1.0)):
        v, f = _ellipsoid((0.030 * x, 1.712, 0.096), (0.012, 0.012, 0.012), 8, 12)
        add(f"{side}_eye", v, f, EYES, rigid(v, "head"))
        v, f = _ellipsoid((0.080 * x, 1.695, 0.0), (0.026, 0.012, 0.018), 8, 12, rotation=[[0, 1, 0], [1, 0, 0], [0, 0, 1]])
        add(f"{side}_ear", v, f, SKIN, rigid(v, "head"))

    # arms: one tapered tube from inside the torso to the wrist so elbows bend without seams
    arm_prof = _profile([(0.13, 0.030, 0.030), (0.15, 0.046, 0.046), (0.22, 0.048, 0.050), (0.33, 0.043, 0.046),
                         (0.48, 0.036, 0.038), (0.58, 0.036, 0.040), (0.71, 0.026, 0.031), (0.745, 0.020, 0.024),
                         (0.75, 0.006, 0.006)], 44)
    for side, x in (("l", 1.0), ("r", -1.0)):
        centres = np.column_stack([x * arm_prof[:, 0], np.full(len(arm_prof), _SHOULDER_Y), np.zeros(len(arm_prof))])
        v, f = _tube(centres, (0, 1, 0), (0, 0, 1), arm_prof[:, 1], arm_prof[:, 2], 20)
        w = arm(v, side)
        colors = np.where((x * v[:, 0] < 0.42)[:, None], SHIRT, SKIN)  # short sleeves
        parts.append((f"{side}_arm", v, f, colors.astype(np.float32), w))
        v, f = _ellipsoid((x * (_ARM_X["l_upperarm"] - 0.01), _SHOULDER_Y + 0.004, 0.0), (0.058, 0.052, 0.055), 12, 18)
        add(f"{side}_deltoid", v, f, SHIRT, arm(v, side))
        v, f = _ellipsoid((x * 0.805, _SHOULDER_Y - 0.002, 0.0), (0.075, 0.017, 0.042), 14, 20)
        add(f"{side}_hand", v, f, HANDS, arm(v, side))
        rot = _rot_y(-40.0 if side == "l" else -140.0)
        v, f = _ellipsoid((x * 0.7595, _SHOULDER_Y - 0.006, 0.0506), (0.032, 0.012, 0.013), 8, 12, rotation=rot)
        add(f"{side}_thumb", v, f, HANDS, arm(v, side))

    vertices, faces, colors, weights, index = [], [], [], [], {}
    offset = 0
    for name, v, f, c, w in parts:
        vertices.append(v), faces.append(f + offset), colors.append(c), weights.append(w)
        index[name] = np.arange(offset, offset + len(v))
        offset += len(v)
    vertices = np.concatenate(vertices)
    # the forearm, for tests and tools: arm-tube vertices past the elbow, before the wrist
    for side, x in (("l", 1.0), ("r", -1.0)):
        tube = index[f"{side}_arm"]
        along = x * vertices[tube, 0]
        index[f"{side}_forearm"] = tube[(along > _ARM_X["l_forearm"] + 0.05) & (along < _ARM_X["l_hand"] - 0.03)]
    return Character(
        vertices=vertices, faces=np.concatenate(faces), joints=np.array([_JOINTS[n] for n in JOINT_NAMES]),
        parents=np.array(PARENTS), weights=np.concatenate(weights), colors=np.concatenate(colors),
        joint_names=JOINT_NAMES, parts=index,
    )


@functools.lru_cache(maxsize=1)
def _cached() -> Character:
    character = _build()
    for array in (character.vertices, character.faces, character.joints, character.parents,
                  character.weights, character.colors, *character.parts.values()):
        array.flags.writeable = False
    return character


def default_character() -> Character:
    """The procedural upper-body character (shared, read-only arrays; built once per process).

    >>> c = default_character()
    >>> c.joint_names[:3], 10_000 <= len(c.faces) <= 20_000
    (('torso', 'neck', 'head'), True)
    >>> bool(c.vertices[c.parts["nose"], 2].max() > c.vertices[c.parts["head"], 2].max())  # the nose faces +Z
    True
    """
    return _cached()


# ---------------------------------------------------------------------------- files


def _skin_path(mesh_path: Path) -> Path:
    return mesh_path.with_name(mesh_path.stem + ".skin.npz")


def save_character(character: Character, path: str | os.PathLike) -> tuple[Path, Path]:
    """Write the mesh (format from the suffix: ``.ply`` keeps vertex colours and order) and its
    skin beside it as ``NAME.skin.npz`` (keys ``joints, parents, weights, joint_names, colors``).

    Returns:
        ``(mesh path, skin path)``; both written atomically.
    """
    import trimesh

    path = Path(path)
    mesh = trimesh.Trimesh(character.vertices, character.faces, process=False,
                           vertex_colors=(character.colors * 255).round().astype(np.uint8))
    skin = _skin_path(path)
    with atomic_path(path) as tmp:
        mesh.export(tmp, file_type=path.suffix.lstrip(".").lower())
    with atomic_path(skin) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, joints=character.joints, parents=character.parents, weights=character.weights,
                            joint_names=np.array(character.joint_names), colors=character.colors)
    return path, skin


def load_character(path: str | os.PathLike, skin: str | os.PathLike | None = None) -> Character:
    """Load a character from a mesh file (PLY/OBJ/glTF/GLB/STL...: anything trimesh reads) and
    a skin npz.

    The mesh must be in the rest pose the features are referenced to (T-pose, canonical frame,
    metres, facing ``+Z``). The skin npz (default: ``NAME.skin.npz`` beside the mesh) holds
    ``joints (J, 3)``, ``parents (J,)``, ``weights (V, J)`` with V the mesh's vertex count in
    file order, ``joint_names (J,)`` (driven joints use the names of :data:`JOINT_NAMES`), and
    optionally ``colors (V, 3|4)``; without it the mesh's vertex colours (or a skin tone) are used.
    Scenes with several meshes are concatenated in file order.

    Raises:
        FormatError: unreadable files, missing keys, or shapes that do not match.
    """
    import trimesh

    path = Path(path)
    skin_path = Path(skin) if skin is not None else _skin_path(path)
    for p in (path, skin_path):
        if not p.is_file():
            raise FormatError(p, "no such file" + (" (the skin weights npz beside the mesh)" if p == skin_path else ""))
    try:
        mesh = trimesh.load(path, force="mesh", process=False, maintain_order=True)
    except Exception as err:  # trimesh raises many types for corrupt files
        raise FormatError(path, f"cannot read the mesh: {err}") from err
    try:
        data = dict(np.load(skin_path, allow_pickle=False))
    except Exception as err:
        raise FormatError(skin_path, f"cannot read the skin npz: {err}") from err
    missing = [k for k in ("joints", "parents", "weights") if k not in data]
    if missing:
        raise FormatError(skin_path, f"missing keys {missing}; a skin npz holds joints, parents, weights, joint_names[, colors]")
    colors = data.get("colors")
    if colors is None:
        visual = getattr(mesh, "visual", None)
        if visual is not None and getattr(visual, "kind", None) == "vertex":
            colors = np.asarray(visual.vertex_colors)
        else:
            colors = np.broadcast_to(np.asarray(SKIN, np.float32), (len(mesh.vertices), 3))
    names = data.get("joint_names")
    try:
        return Character(np.asarray(mesh.vertices), np.asarray(mesh.faces), data["joints"], data["parents"],
                         data["weights"], colors, joint_names=None if names is None else [str(n) for n in names])
    except ValueError as err:
        raise FormatError(skin_path, f"{err} (mesh {path.name} has {len(mesh.vertices)} vertices)") from err
