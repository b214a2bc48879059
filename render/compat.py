"""GL back-end selection and every workaround ``render/`` needs for pyrender 0.1.45.

Import this module (``render`` does) before anything imports ``OpenGL``: PyOpenGL binds its
platform (GLX, EGL or OSMesa) on first import, for the life of the process.

Back end
--------
:func:`select_backend` sets ``PYOPENGL_PLATFORM``:

* a value the user exported (``egl`` or ``osmesa``) is kept as it is;
* otherwise EGL is tried first (hardware or Mesa's llvmpipe device), then OSMesa. Each is probed
  in a **subprocess**, because a failed EGL initialisation leaves PyOpenGL bound to a dead platform
  in the process that tried it. The result is written to ``os.environ`` so child processes
  (pytest-xdist workers, the probe of a second call) skip the probe.

When neither works, :class:`GLUnavailableError` names the missing system library and the
``apt-get`` line that installs it.

Workarounds (all applied once by :func:`install`)
-------------------------------------------------
1. ``np.infty`` was removed in numpy 2; pyrender's ``Mesh.bounds`` still uses it: alias it to ``np.inf``.
2. pyrender's ``EGLPlatform.delete_context`` calls ``eglTerminate`` on the display, which Mesa shares
   between every context on the same device: deleting one renderer killed all the others. The
   patched version destroys only its own context and terminates the display when the last context
   on it is gone (reference count per display).
3. An EGL context may be current in one thread only, and pyrender never releases it
   (``make_uncurrent`` is a no-op), so a renderer created in one thread failed in another. The
   patched ``make_uncurrent`` releases the context; :class:`render.scene.Renderer` calls it after
   every frame.
4. pyrender hard-codes 4× MSAA for its offscreen framebuffer; :func:`set_msaa_samples` chooses the
   sample count (0 turns anti-aliasing off).
5. pyrender reads the depth buffer back (and linearises it in numpy) on every frame and flips the
   colour image with a negative-stride view. :func:`read_color_only` replaces the read for one
   renderer: it resolves colour only, flips during the blit, and returns a C-contiguous
   ``(H, W, 3)`` uint8 array that encoders accept as is (``contiguous`` covers other arrays).
6. Colours handed to pyrender must be floats in ``[0, 1]`` (integer colours are silently
   treated as 0/1 by its shaders): :func:`as_float_color`.
7. With OSMesa, ``OpenGL.contextdata.getContext()`` returns a new ctypes pointer object on every
   call, and ctypes pointers compare by identity: pyrender's shader cache (keyed on it) missed on
   every frame and compiled a new program each time (~0.9 MB of native memory per frame, and slow).
   The patched ``getContext`` returns the context's address as an int.

OSMesa needs PyOpenGL >= 3.1.5, although pyrender 0.1.45 pins 3.1.0; install a newer one
after pyrender (``pip install 'PyOpenGL>=3.1.5'``).
"""
from __future__ import annotations

import ctypes.util
import os
import subprocess
import sys
import threading

import numpy as np

from torchgesture.errors import TorchGestureError

__all__ = [
    "BACKENDS", "ENV_VAR", "GLUnavailableError", "select_backend", "install",
    "set_msaa_samples", "read_color_only", "as_float_color", "contiguous",
]

#: Back ends tried in order when ``PYOPENGL_PLATFORM`` is not set.
BACKENDS = ("egl", "osmesa")
#: The environment variable PyOpenGL reads.
ENV_VAR = "PYOPENGL_PLATFORM"
#: Debian/Ubuntu packages providing the GL libraries (the CI installs these).
APT_PACKAGES = "libegl1 libgl1 libgles2 libxrender1 libosmesa6"
_LIBRARIES = {"egl": ("EGL", "libegl1"), "osmesa": ("OSMesa", "libosmesa6")}

_PROBE = r"""
import numpy as np
if not hasattr(np, "infty"):
    np.infty = np.inf
import OpenGL, sys
backend = sys.argv[1]
if backend == "egl":
    from pyrender.platforms import egl
    platform = egl.EGLPlatform(8, 8, device=egl.get_device_by_index(0))
else:
    from pyrender.platforms.osmesa import OSMesaPlatform
    platform = OSMesaPlatform(8, 8)
platform.init_context()
platform.make_current()
from OpenGL import GL
print(GL.glGetString(GL.GL_RENDERER).decode(), "|", OpenGL.__version__)
platform.delete_context()
"""


class GLUnavailableError(TorchGestureError, RuntimeError):
    """No offscreen OpenGL back end works in this environment."""


_lock = threading.RLock()
_installed = False
_msaa_samples = 4
_probe_log: dict[str, str] = {}


def _probe(backend: str, timeout: float = 60.0) -> tuple[bool, str]:
    env = dict(os.environ, **{ENV_VAR: backend})
    try:
        proc = subprocess.run([sys.executable, "-c", _PROBE, backend], env=env, capture_output=True,
                              text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return False, f"probe timed out after {timeout:g} s"
    if proc.returncode == 0:
        return True, proc.stdout.strip()
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    return False, lines[-1] if lines else f"exit status {proc.returncode}"


def _missing_message(details: dict[str, str]) -> str:
    missing = [f"lib{lib} (apt package {pkg})" for lib, pkg in _LIBRARIES.values() if ctypes.util.find_library(lib) is None]
    parts = ["no offscreen OpenGL back end works (tried " + ", ".join(details) + ")."]
    if missing:
        parts.append("Missing system libraries: " + ", ".join(missing) + ".")
    parts.extend(f"{b}: {why}" for b, why in details.items())
    parts.append(f"Install them with `apt-get install {APT_PACKAGES}`; OSMesa also needs "
                 "`pip install 'PyOpenGL>=3.1.5'`. Or set PYOPENGL_PLATFORM=egl|osmesa to force one.")
    return " ".join(parts)


def select_backend() -> str:
    """The GL back end for this process (``"egl"`` or ``"osmesa"``), setting ``PYOPENGL_PLATFORM``.

    Raises:
        GLUnavailableError: no back end works (the message names the missing library), or
            ``OpenGL`` was already imported with another platform.
        ValueError: ``PYOPENGL_PLATFORM`` names a platform other than ``egl``/``osmesa``.
    """
    with _lock:
        chosen = os.environ.get(ENV_VAR, "").strip().lower()
        if chosen:
            if chosen not in BACKENDS:
                raise ValueError(f"{ENV_VAR}={chosen!r} is not an offscreen back end; use one of {', '.join(BACKENDS)}")
            return chosen
        if "OpenGL.platform" in sys.modules:  # PyOpenGL already bound its platform in this process
            bound = type(sys.modules["OpenGL.platform"].PLATFORM).__module__.rsplit(".", 1)[-1]
            if bound in BACKENDS:
                os.environ[ENV_VAR] = bound
                return bound
            raise GLUnavailableError(
                f"OpenGL was imported (platform {bound!r}) before render/ chose an offscreen back end; "
                f"import render before pyrender/OpenGL, or export {ENV_VAR}=egl|osmesa")
        for backend in BACKENDS:
            ok, detail = _probe(backend)
            _probe_log[backend] = detail
            if ok:
                os.environ[ENV_VAR] = backend
                return backend
        raise GLUnavailableError(_missing_message(_probe_log))


def backend_info() -> dict[str, str]:
    """What the probes found: ``{backend: "renderer string | PyOpenGL version" or the failure}``."""
    return dict(_probe_log)


def _patch_egl() -> None:
    from pyrender.platforms import egl as pr_egl

    if getattr(pr_egl.EGLPlatform, "_torchgesture_patched", False):
        return
    refs: dict[int, int] = {}

    def key(display) -> int:
        return ctypes.cast(display, ctypes.c_void_p).value or 0

    original_init = pr_egl.EGLPlatform.init_context

    def init_context(self):
        original_init(self)
        with _lock:
            refs[key(self._egl_display)] = refs.get(key(self._egl_display), 0) + 1

    def make_uncurrent(self):
        from OpenGL.EGL import EGL_NO_CONTEXT, EGL_NO_SURFACE, eglMakeCurrent

        if self._egl_display is not None:
            eglMakeCurrent(self._egl_display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)

    def delete_context(self):
        from OpenGL.EGL import eglDestroyContext, eglTerminate

        if self._egl_display is None:
            return
        make_uncurrent(self)
        if self._egl_context is not None:
            eglDestroyContext(self._egl_display, self._egl_context)
            self._egl_context = None
        with _lock:
            k = key(self._egl_display)
            refs[k] = refs.get(k, 1) - 1
            if refs[k] <= 0:
                refs.pop(k, None)
                eglTerminate(self._egl_display)
        self._egl_display = None

    pr_egl.EGLPlatform.init_context = init_context
    pr_egl.EGLPlatform.make_uncurrent = make_uncurrent
    pr_egl.EGLPlatform.delete_context = delete_context
    pr_egl.EGLPlatform._torchgesture_patched = True


def _patch_msaa() -> None:
    import pyrender.renderer as pr_renderer

    original = pr_renderer.glRenderbufferStorageMultisample
    if getattr(original, "_torchgesture_patched", False):
        return

    def storage(target, samples, internalformat, width, height):
        return original(target, _msaa_samples, internalformat, width, height)

    storage._torchgesture_patched = True
    pr_renderer.glRenderbufferStorageMultisample = storage


def _patch_context_id() -> None:
    import OpenGL.contextdata as contextdata

    original = contextdata.getContext
    if getattr(original, "_torchgesture_patched", False):
        return

    def getContext(context=None):
        context = original(context)
        if isinstance(context, int):
            return context
        try:
            return ctypes.cast(context, ctypes.c_void_p).value or context
        except (TypeError, ctypes.ArgumentError):
            return context

    getContext._torchgesture_patched = True
    contextdata.getContext = getContext


def install() -> str:
    """Choose the back end and apply the workarounds (idempotent); returns the back end."""
    global _installed
    with _lock:
        backend = select_backend()
        if not hasattr(np, "infty"):
            np.infty = np.inf
        if not _installed:
            if backend == "osmesa":
                import OpenGL

                version = tuple(int(p) for p in OpenGL.__version__.split(".")[:3] if p.isdigit())
                if version < (3, 1, 5):
                    raise GLUnavailableError(f"OSMesa needs PyOpenGL >= 3.1.5, found {OpenGL.__version__}: "
                                             "pip install 'PyOpenGL>=3.1.5'")
            import pyrender  # noqa: F401  (after the shim and the platform choice)

            if backend == "egl":
                _patch_egl()
            _patch_msaa()
            _patch_context_id()
            _installed = True
        return backend


def set_msaa_samples(samples: int) -> None:
    """Sample count of the multisample framebuffers pyrender allocates from now on (0, 2 or 4)."""
    global _msaa_samples
    if samples not in (0, 2, 4):
        raise ValueError(f"MSAA samples must be 0, 2 or 4 (llvmpipe's maximum), got {samples}")
    _msaa_samples = int(samples)


def read_color_only(renderer) -> None:
    """Make one ``pyrender.Renderer`` return ``(color, None)`` without touching the depth buffer.

    The multisampled colour buffer is resolved into pyrender's plain framebuffer with a
    vertically flipped blit, so ``glReadPixels`` yields top-down rows directly.
    """
    import types

    from OpenGL import GL

    def _read_main_framebuffer(self, scene, flags):
        width, height = self._main_fb_dims
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._main_fb_ms)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, self._main_fb)
        GL.glBlitFramebuffer(0, 0, width, height, 0, height, width, 0, GL.GL_COLOR_BUFFER_BIT, GL.GL_NEAREST)
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._main_fb)
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)  # rows of 3*W bytes, W need not be a multiple of 4
        out = np.empty((height, width, 3), dtype=np.uint8)
        GL.glReadPixels(0, 0, width, height, GL.GL_RGB, GL.GL_UNSIGNED_BYTE, out)
        return out, None

    renderer._read_main_framebuffer = types.MethodType(_read_main_framebuffer, renderer)


def as_float_color(color, alpha: bool = False) -> np.ndarray:
    """RGB(A) colour(s) as float32 in ``[0, 1]``; uint8 input is divided by 255.

    >>> [round(float(v), 3) for v in as_float_color([255, 128, 0])]
    [1.0, 0.502, 0.0]
    >>> as_float_color((0.5, 0.5, 0.5), alpha=True).tolist()
    [0.5, 0.5, 0.5, 1.0]
    """
    c = np.asarray(color)
    if c.dtype.kind in "ui" or (c.size and c.max() > 1.0):
        c = c.astype(np.float32) / 255.0
    c = c.astype(np.float32)
    if c.shape[-1] not in (3, 4):
        raise ValueError(f"colours must have 3 or 4 channels, got shape {c.shape}")
    if alpha and c.shape[-1] == 3:
        c = np.concatenate([c, np.ones(c.shape[:-1] + (1,), np.float32)], axis=-1)
    return np.clip(c, 0.0, 1.0)


def contiguous(frame: np.ndarray) -> np.ndarray:
    """A C-contiguous uint8 copy of a frame only when it is not one already (encoders need it).

    >>> contiguous(np.zeros((4, 6, 3), np.uint8)[::-1]).flags.c_contiguous
    True
    """
    return np.ascontiguousarray(frame, dtype=np.uint8)
