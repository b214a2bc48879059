"""Preview rendering for torchgesture: a skinned upper-body mesh driven by the region features,
rendered offscreen with pyrender (EGL, or OSMesa as the fallback) and encoded to H.264 MP4.

The GL back end is chosen when the first :class:`Renderer` is created (or by
:func:`render.compat.install`), before OpenGL is imported; import ``render`` before anything that
imports pyrender or OpenGL, or export ``PYOPENGL_PLATFORM=egl|osmesa``. The core package
:mod:`torchgesture` never imports ``render``. See ``docs/rendering.md``.
"""
from .mesh import JOINT_NAMES, PARENTS, Character, default_character, load_character, save_character
from .scene import Camera, Lighting, Renderer
from .skinning import ARMS_DOWN, LinearBlendSkinning, lbs, pose_from_regions, skin_normals
from .video import VideoWriter, contact_sheet, render_video

__all__ = [
    "JOINT_NAMES", "PARENTS", "Character", "default_character", "load_character", "save_character",
    "ARMS_DOWN", "pose_from_regions", "lbs", "skin_normals", "LinearBlendSkinning",
    "Camera", "Lighting", "Renderer", "VideoWriter", "render_video", "contact_sheet",
]
