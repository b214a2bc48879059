"""Offscreen rendering of the skinned character with pyrender.

One :class:`Renderer` owns one GL context, one scene (the character and a camera) and one
vertex buffer. Each frame is skinned *and lit* in torch, batched over frames: Lambert and
Blinn-Phong terms for a key and a fill light fixed to the camera, evaluated per vertex
(:class:`Lighting`); the lit colours are uploaded with the positions, overwriting the vertex
buffer in place (``glBufferSubData``), and pyrender draws them with its unlit ``FLAT`` pipeline,
then only the colour image is read back. Why not pyrender's lights: on Mesa's software
rasterizer (llvmpipe) its per-pixel PBR shader took most of the frame; per-vertex lighting on a
~6k-vertex mesh is smooth at preview sizes and drew 4× MSAA frames 4-7× faster (figures in
``docs/rendering.md``).

Example::

    with Renderer(size=(320, 240)) as r:
        frames = list(r.render_regions(head=torch.tensor([[30.0, 0.0, 0.0]])))
"""
from __future__ import annotations

import dataclasses
from typing import Iterator

import numpy as np
import torch

from torchgesture._runtime import torch_threads

from . import compat
from .mesh import Character, default_character
from .skinning import LinearBlendSkinning

__all__ = ["Camera", "Lighting", "Renderer"]


@dataclasses.dataclass(frozen=True)
class Camera:
    """A perspective camera orbiting a target on the character.

    Attributes:
        azimuth: degrees about the vertical axis; 0 = straight in front (on ``+Z``), positive =
            toward the character's left (``+X``). The default, 30°, is a front three-quarter view.
        elevation: degrees above the target.
        distance: metres from the target.
        target: the point looked at (canonical frame, metres): the upper chest by default.
        yfov: vertical field of view, degrees.

    >>> Camera().position().round(3).tolist()
    [1.492, 1.614, 2.584]
    """

    azimuth: float = 30.0
    elevation: float = 6.0
    distance: float = 3.0
    target: tuple[float, float, float] = (0.0, 1.30, 0.0)
    yfov: float = 27.0
    znear: float = 0.5
    zfar: float = 10.0

    def position(self) -> np.ndarray:
        az, el = np.deg2rad(self.azimuth), np.deg2rad(self.elevation)
        direction = np.array([np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el)])
        return np.asarray(self.target, float) + self.distance * direction

    def pose(self) -> np.ndarray:
        """``(4, 4)`` camera-to-world matrix (the camera looks down its ``-Z``, ``+Y`` up)."""
        eye = self.position()
        back = eye - np.asarray(self.target, float)
        back /= np.linalg.norm(back)
        right = np.cross([0.0, 1.0, 0.0], back)
        right /= np.linalg.norm(right)
        up = np.cross(back, right)
        pose = np.eye(4)
        pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, up, back, eye
        return pose


def _direction(azimuth: float, elevation: float) -> torch.Tensor:
    az, el = np.deg2rad(azimuth), np.deg2rad(elevation)
    return torch.tensor([np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el)], dtype=torch.float32)


@dataclasses.dataclass(frozen=True)
class Lighting:
    """Per-vertex lighting: ambient + two directional lights (Lambert, Blinn-Phong highlight).

    Light directions are given relative to the camera (azimuth/elevation in degrees added to the
    camera's), so the character is lit the same way from any view; the view direction is taken
    as constant over the character (the camera is ~3 m away), so all terms come from one small
    matrix product per frame. Colours are sRGB in ``[0, 1]``; shading is done in linear light.

    >>> c = Lighting()(torch.tensor([[[0.0, 0.0, 1.0]]]), torch.tensor([[0.5, 0.5, 0.5]]), Camera())
    >>> c.shape, bool((c > 0).all() and (c <= 1).all())
    (torch.Size([1, 1, 3]), True)
    """

    ambient: float = 0.32
    key: tuple[float, float, float] = (35.0, 40.0, 0.80)   # azimuth, elevation, intensity
    fill: tuple[float, float, float] = (-70.0, 10.0, 0.30)
    specular: float = 0.10
    shininess: float = 24.0

    def __call__(self, normals: torch.Tensor, albedo: torch.Tensor, camera: Camera) -> torch.Tensor:
        """``(F, V, 3)`` lit sRGB colours for posed unit normals ``(F, V, 3)`` and albedo ``(V, 3)``."""
        view = _direction(camera.azimuth, camera.elevation)
        lights = [(_direction(camera.azimuth + az, camera.elevation + el), power) for az, el, power in (self.key, self.fill)]
        half = [(d + view) / (d + view).norm() for d, _ in lights]
        axes = torch.stack([d for d, _ in lights] + half, dim=1).to(normals.dtype)  # (3, 4)
        power = torch.tensor([p for _, p in lights], dtype=normals.dtype)
        cos = normals @ axes  # (F, V, 4): n·l for both lights, then n·h
        lit = cos[..., :2].clamp_min(0)
        diffuse = self.ambient + lit @ power
        highlight = ((cos[..., 2:].clamp_min(0) ** self.shininess) * (lit > 0)) @ (power * self.specular)
        base = albedo.to(normals.dtype).clamp(0, 1) ** 2.2
        return (base * diffuse[..., None] + highlight[..., None]).clamp(0, 1) ** (1 / 2.2)


class Renderer:
    """Renders posed frames of a character offscreen; a context manager that frees its GL context.

    Args:
        size: ``(width, height)`` in pixels.
        character: the mesh (default: :func:`~render.mesh.default_character`).
        camera: the view (default: front three-quarter view of the upper body).
        lighting: the per-vertex lighting (default: :class:`Lighting`).
        antialias: MSAA samples, 0 (off), 2 or 4 (default).
        background: RGB in ``[0, 1]`` (or uint8).

    Raises:
        GLUnavailableError: no offscreen GL back end works (the message says what to install).

    Frames are ``(height, width, 3)`` C-contiguous uint8 arrays. A renderer is used by one
    thread at a time (any thread: the context is released after every frame); many may exist
    at once, and closing one leaves the others working.
    """

    def __init__(self, size: tuple[int, int] = (640, 480), character: Character | None = None,
                 camera: Camera | None = None, lighting: Lighting | None = None, antialias: int = 4,
                 background=(0.94, 0.95, 0.97)):
        width, height = (int(s) for s in size)
        if width < 1 or height < 1:
            raise ValueError(f"size must be positive (width, height), got {size}")
        compat.set_msaa_samples(antialias)  # validates before any GL work
        self.backend = compat.install()
        import pyrender

        self.size = (width, height)
        self.antialias = int(antialias)
        self.character = character or default_character()
        self.camera = camera or Camera()
        self.lighting = lighting or Lighting()
        self.skin = LinearBlendSkinning(self.character)
        self._albedo = torch.as_tensor(self.character.colors[:, :3].copy())
        c = self.character
        # one primitive with positions and colours only: pyrender interleaves them as (x, y, z, r, g, b, a)
        self._primitive = pyrender.Primitive(positions=c.vertices.copy(), color_0=c.colors.copy(),
                                             indices=c.faces.astype(np.uint32),
                                             material=pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0]))
        self._scene = pyrender.Scene(bg_color=compat.as_float_color(background, alpha=True))
        self._scene.add(pyrender.Mesh([self._primitive]))
        self._cam = pyrender.PerspectiveCamera(yfov=np.deg2rad(self.camera.yfov), znear=self.camera.znear,
                                               zfar=self.camera.zfar, aspectRatio=width / height)
        self._scene.add(self._cam, pose=self.camera.pose())
        self._offscreen = pyrender.OffscreenRenderer(width, height)  # leaves its context current
        from OpenGL import GL

        #: the OpenGL renderer string, e.g. ``"llvmpipe (LLVM 15.0.6, 256 bits)"``
        self.gl_renderer = GL.glGetString(GL.GL_RENDERER).decode(errors="replace")
        self._flags = pyrender.RenderFlags.OFFSCREEN | pyrender.RenderFlags.FLAT
        compat.read_color_only(self._offscreen._renderer)
        self._offscreen._platform.make_uncurrent()
        self._closed = False

    # -------------------------------------------------------------- lifetime

    def close(self) -> None:
        """Free the GL context and buffers (idempotent)."""
        if not getattr(self, "_closed", True):
            self._closed = True
            self._offscreen.delete()

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: GL may already be gone
            pass

    # -------------------------------------------------------------- posing

    def pose(self, head: torch.Tensor | None = None, hands: torch.Tensor | None = None, **kwargs) -> torch.Tensor:
        """``(F, J, 3, 3)`` global rotations for this character (see :func:`~render.skinning.pose_from_regions`)."""
        return self.skin.pose(head, hands, **kwargs)

    def vertex_data(self, rotations: torch.Tensor) -> np.ndarray:
        """``(F, V, 7)`` float32 posed positions and lit RGBA colours for ``(F, J, 3, 3)`` rotations."""
        with torch.no_grad(), torch_threads(1):
            positions = self.skin(rotations.float())
            colors = self.lighting(self.skin.normals(rotations.float()), self._albedo, self.camera)
            alpha = torch.ones(colors.shape[:-1] + (1,))
            return torch.cat([positions, colors, alpha], dim=-1).numpy()

    # -------------------------------------------------------------- rendering

    def render_data(self, data: np.ndarray) -> np.ndarray:
        """One frame from ``(V, 7)`` interleaved positions and RGBA colours (see :meth:`vertex_data`)."""
        if self._closed:
            raise RuntimeError("this Renderer is closed")
        data = np.ascontiguousarray(data, dtype=np.float32)
        if data.shape != (self.character.n_vertices, 7):
            raise ValueError(f"vertex data must be ({self.character.n_vertices}, 7), got {data.shape}")
        from OpenGL import GL

        platform = self._offscreen._platform
        platform.make_current()
        try:
            compat.set_msaa_samples(self.antialias)  # read when the framebuffer is (re)allocated
            if self._primitive._vaid is None:  # not uploaded yet: pyrender uploads these on the first render
                self._primitive.positions, self._primitive.color_0 = data[:, :3], data[:, 3:]
            else:
                GL.glBindBuffer(GL.GL_ARRAY_BUFFER, self._primitive._buffers[0])
                GL.glBufferSubData(GL.GL_ARRAY_BUFFER, 0, data.nbytes, data)
            color, _ = self._offscreen._renderer.render(self._scene, self._flags)
        finally:
            platform.make_uncurrent()
        return color

    def render_pose(self, rotations: torch.Tensor) -> np.ndarray:
        """One frame for ``(J, 3, 3)`` global joint rotations."""
        return self.render_data(self.vertex_data(rotations[None])[0])

    def render_rotations(self, rotations: torch.Tensor, batch: int = 32) -> Iterator[np.ndarray]:
        """Frames for ``(F, J, 3, 3)`` rotations, skinned and lit ``batch`` frames at a time."""
        for start in range(0, rotations.shape[0], batch):
            for data in self.vertex_data(rotations[start:start + batch]):
                yield self.render_data(data)

    def render_regions(self, head: torch.Tensor | None = None, hands: torch.Tensor | None = None,
                       n_frames: int | None = None, batch: int = 32) -> Iterator[np.ndarray]:
        """Frames for region features ``head (F, 3)`` / ``hands (F, 12)`` (degrees; None = rest)."""
        return self.render_rotations(self.pose(head, hands, n_frames=n_frames), batch=batch)

    def project(self, points) -> np.ndarray:
        """``(N, 2)`` pixel coordinates (x right, y down) of ``(N, 3)`` world points."""
        width, height = self.size
        points = np.asarray(points, np.float64).reshape(-1, 3)
        view = np.linalg.inv(self.camera.pose())
        P = self._cam.get_projection_matrix(width, height)
        clip = np.c_[points, np.ones(len(points))] @ (P @ view).T
        ndc = clip[:, :2] / clip[:, 3:4]
        return np.column_stack([(ndc[:, 0] + 1) * 0.5 * width, (1 - ndc[:, 1]) * 0.5 * height])
