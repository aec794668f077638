"""Headless rendering of the humanoid (and semi-transparent "ghost" copies) to MP4 / PNG.

Only kinematics run (``mj_kinematics`` + ``mj_comPos`` + ``mj_camlight``); nothing is stepped.
The render model is the humanoid MJCF with ``num_ghosts`` extra copies of the character appended
(names prefixed ``ghost{k}/``, no collisions, tinted and transparent), a shadow-casting key light
that follows the character, and an offscreen buffer as large as the image.

GL backend: ``MUJOCO_GL`` if the user set it (``egl``, ``osmesa`` or ``glfw``), else EGL, then
OSMesa. The GL context is created here from the chosen backend module (``mujoco.egl`` ...), so it
does not matter whether ``mujoco`` was imported before this module or with which ``MUJOCO_GL``.

Example:
    >>> from uniphys_rl.render import Renderer, RenderCfg, VideoWriter
    >>> with Renderer(RenderCfg(width=320, height=240)) as r, VideoWriter("out.mp4", 30) as vid:
    ...     for qpos, ref_qpos in rollout:              # (76,) arrays or tensors
    ...         vid.append(r.render(qpos, ghost_qpos=ref_qpos))
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import platform
import sys
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NamedTuple
from xml.etree import ElementTree as ET

import mujoco
import numpy as np
import torch

from .character.mjcf import HumanoidCfg, build_mjcf
from .character.skeleton import FOOT_BODIES, Skeleton

__all__ = [
    "RenderCfg",
    "Renderer",
    "VideoWriter",
    "ClipRender",
    "gl_backend",
    "render_mjcf",
    "write_png",
    "render_clip",
    "resolve_clip",
    "clip_not_found_message",
    "add_video_args",
    "render_cfg_from_args",
]

# MUJOCO_GL as the user left it (we set it to the chosen backend, for child processes)
_USER_MUJOCO_GL = os.environ.get("MUJOCO_GL")
_INSTALL_HINT = {
    "egl": "libegl1 + a GL driver (libegl-mesa0, or the NVIDIA driver)",
    "osmesa": "libosmesa6",
    "glfw": "libglfw3 and a display",
    "cgl": "macOS OpenGL",
}
_gl_context_cls: type | None = None
_gl_name: str | None = None


def _backend_candidates() -> tuple[str, ...]:
    if _USER_MUJOCO_GL:
        name = _USER_MUJOCO_GL.strip().lower()
        if name in ("disable", "disabled", "off", "false", "0"):
            raise RuntimeError(f"rendering is disabled (MUJOCO_GL={_USER_MUJOCO_GL})")
        return (
            ("glfw",)
            if name in ("glx", "glfw", "enable", "enabled", "on", "true", "1")
            else (name,)
        )
    system = platform.system()
    if system == "Linux":
        return ("egl", "osmesa")
    return ("cgl", "glfw") if system == "Darwin" else ("glfw",)


def _forget_gl_modules(name: str, pyopengl_platform: str | None, had_opengl: bool) -> None:
    """Undo a failed backend import so that the next backend can set PYOPENGL_PLATFORM."""
    if pyopengl_platform is None:
        os.environ.pop("PYOPENGL_PLATFORM", None)
    else:
        os.environ["PYOPENGL_PLATFORM"] = pyopengl_platform
    for mod in list(sys.modules):
        if mod == f"mujoco.{name}" or mod.startswith(f"mujoco.{name}."):
            del sys.modules[mod]
        elif not had_opengl and (mod == "OpenGL" or mod.startswith("OpenGL.")):
            del sys.modules[mod]


def _try_backend(name: str) -> type:
    if name not in _INSTALL_HINT:
        raise RuntimeError(f"unknown MUJOCO_GL={name!r} (use egl, osmesa or glfw)")
    pyopengl_platform = os.environ.get("PYOPENGL_PLATFORM")
    had_opengl = "OpenGL" in sys.modules
    try:
        with warnings.catch_warnings():  # glfw warns (no display) instead of raising
            warnings.simplefilter("ignore")
            cls = importlib.import_module(f"mujoco.{name}").GLContext
            ctx = cls(16, 16)
            try:
                ctx.make_current()
                mujoco.MjrContext(mujoco.MjModel.from_xml_string("<mujoco/>"), 100).free()
            finally:
                ctx.free()
        return cls
    except Exception:
        _forget_gl_modules(name, pyopengl_platform, had_opengl)
        raise


def gl_backend() -> str:
    """The GL backend used for rendering (chosen on the first call; see the module docstring).

    Raises:
        RuntimeError: no backend works; the message names what to install.
    """
    global _gl_context_cls, _gl_name
    if _gl_name is not None:
        return _gl_name
    errors = []
    for name in _backend_candidates():
        try:
            _gl_context_cls = _try_backend(name)
        except Exception as e:  # noqa: BLE001 - every failure means "try the next one"
            errors.append(f"{name}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
            continue
        _gl_name = name
        os.environ.setdefault("MUJOCO_GL", name)
        return name
    hints = " or ".join(_INSTALL_HINT.get(n, n) for n in _backend_candidates())
    how = (
        f"unset MUJOCO_GL (now {_USER_MUJOCO_GL!r}) to try egl, then osmesa"
        if _USER_MUJOCO_GL
        else "set MUJOCO_GL to another backend"
    )
    raise RuntimeError(
        f"no OpenGL backend for headless rendering works (tried {'; '.join(errors)}); "
        f"install {hints}, or {how}"
    )


@dataclass(frozen=True)
class RenderCfg:
    """How frames look.

    Attributes:
        width, height: image size in pixels (videos are padded to even sizes).
        fps: video frame rate; also sets the camera-smoothing step.
        distance_m: camera distance from the look-at point.
        elevation_deg: camera pitch (negative looks down).
        azimuth_deg: camera yaw in the world frame (the character faces +x; 150 sees it from
            its front right).
        track: follow the main character's pelvis; else look at ``lookat_w``.
        track_tau_s: time constant of the exponential smoothing of the tracked point.
        lookat_w: fixed look-at point (m) when ``track`` is off.
        lookat_dz_m: added to the tracked pelvis height.
        show_ghost: draw ``ghost_qpos`` when given.
        ghost_rgba: colour and opacity of ghost copies.
        contact_markers: colour the main character's foot geoms (``FOOT_BODIES``) that touch
            the ground, i.e. whose lowest point is below ``contact_height_m``.
        marker_rgba, marker_radius_m: colour of contact feet and markers; marker size.
        reflection: mirror the character in the floor.
        shadows, shadow_size: cast shadows from the key light; its shadow-map size (pixels).
    """

    width: int = 640
    height: int = 480
    fps: float = 30.0
    distance_m: float = 3.5
    elevation_deg: float = -15.0
    azimuth_deg: float = 150.0
    track: bool = True
    track_tau_s: float = 0.3
    lookat_w: tuple[float, float, float] = (0.0, 0.0, 0.9)
    lookat_dz_m: float = -0.05
    show_ghost: bool = True
    ghost_rgba: tuple[float, float, float, float] = (0.3, 0.6, 1.0, 0.3)
    contact_markers: bool = False
    contact_height_m: float = 0.02
    marker_rgba: tuple[float, float, float, float] = (1.0, 0.2, 0.2, 1.0)
    marker_radius_m: float = 0.03
    reflection: bool = False
    shadows: bool = True
    shadow_size: int = 1024

    def __post_init__(self):
        if self.width < 1 or self.height < 1:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if not self.fps > 0:
            raise ValueError(f"fps must be positive, got {self.fps}")


def _character_root(world: ET.Element) -> ET.Element:
    for body in world.findall("body"):
        if body.find("freejoint") is not None or any(
            j.get("type") == "free" for j in body.findall("joint")
        ):
            return body
    raise ValueError("the MJCF has no free-floating body in its worldbody")


def render_mjcf(mjcf: str, num_ghosts: int, cfg: RenderCfg = RenderCfg()) -> str:
    """The render model: ``mjcf`` plus ``num_ghosts`` non-colliding, tinted copies of its character.

    The character is the first body of the worldbody with a free joint. Copy ``k`` has every
    ``name`` prefixed ``ghost{k}/``, geoms with ``contype = conaffinity = 0`` and
    ``rgba = cfg.ghost_rgba``, and no lights. A spotlight that tracks the character casts the
    shadows (the model's own lights keep lighting but cast none).
    """
    root = ET.fromstring(mjcf)
    world = root.find("worldbody")
    if world is None:
        raise ValueError("the MJCF has no worldbody")
    char = _character_root(world)
    char.set("name", char.get("name") or "character")
    for light in root.iter("light"):
        light.set("castshadow", "false")
    for k in range(num_ghosts):
        ghost = ET.fromstring(ET.tostring(char))
        for parent in list(ghost.iter()):
            for child in [c for c in parent if c.tag in ("light", "camera")]:
                parent.remove(child)
        for e in ghost.iter():
            if e.get("name"):
                e.set("name", f"ghost{k}/{e.get('name')}")
            if e.tag == "geom":
                e.attrib.pop("material", None)
                e.set("contype", "0")
                e.set("conaffinity", "0")
                e.set("group", "1")
                e.set("rgba", " ".join(f"{x:g}" for x in cfg.ghost_rgba))
        world.append(ghost)
    ET.SubElement(
        char, "light", name="render_key", mode="trackcom", pos="2 2.4 5.5",
        dir="-2 -2.4 -5.5", diffuse="0.55 0.55 0.55", specular="0.2 0.2 0.2", cutoff="70",
        exponent="1", castshadow="true",
    )  # fmt: skip
    visual = root.find("visual")
    if visual is None:
        visual = ET.SubElement(root, "visual")
    glob = visual.find("global")
    if glob is None:
        glob = ET.SubElement(visual, "global")
    glob.set("offwidth", str(max(cfg.width, int(glob.get("offwidth", "0")))))
    glob.set("offheight", str(max(cfg.height, int(glob.get("offheight", "0")))))
    quality = visual.find("quality")
    if quality is None:
        quality = ET.SubElement(visual, "quality")
    quality.set("shadowsize", str(cfg.shadow_size))
    return ET.tostring(root, encoding="unicode")


def _as_array(x, name: str) -> np.ndarray:
    if torch.is_tensor(x):
        x = x.detach().to("cpu", torch.float64).numpy()
    a = np.asarray(x, dtype=np.float64)
    if not np.isfinite(a).all():
        raise ValueError(f"{name} has NaN or infinite values")
    return a


class Renderer:
    """Draws the humanoid, and optional ghost copies, from ``qpos``; frame by frame.

    Args:
        cfg: image size, camera and colours.
        mjcf: the base model XML (default: :func:`build_mjcf` of ``humanoid`` / ``skeleton``).
        num_ghosts: ghost copies to build (default: 1 if ``cfg.show_ghost`` else 0).
        humanoid, skeleton: used to build the default ``mjcf``.

    Example:
        >>> with Renderer(RenderCfg(width=160, height=120)) as r:
        ...     rgb = r.render(qpos, ghost_qpos=ref_qpos)  # (120, 160, 3) uint8
    """

    def __init__(
        self,
        cfg: RenderCfg = RenderCfg(),
        *,
        mjcf: str | None = None,
        num_ghosts: int | None = None,
        humanoid: HumanoidCfg | None = None,
        skeleton: Skeleton | None = None,
    ):
        self.cfg = cfg
        self._gl = None
        self._con = None
        self.num_ghosts = (1 if cfg.show_ghost else 0) if num_ghosts is None else int(num_ghosts)
        xml = render_mjcf(
            mjcf or build_mjcf(humanoid or HumanoidCfg(), skeleton), self.num_ghosts, cfg
        )
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._root_id = int(m.body_rootid[m.light("render_key").bodyid[0]])
        root_name = m.body(self._root_id).name
        ghost_roots = [m.body(f"ghost{k}/{root_name}").id for k in range(self.num_ghosts)]
        self._ghost_qposadr = [int(m.jnt_qposadr[m.body_jntadr[b]]) for b in ghost_roots]
        self.nq = self._ghost_qposadr[0] if ghost_roots else m.nq  # qpos of the base model
        self._char_nq = (m.nq - self.nq) // max(self.num_ghosts, 1)
        root_of_geom = m.body_rootid[m.geom_bodyid]
        self._ghost_geoms = [np.flatnonzero(root_of_geom == b) for b in ghost_roots]
        names = {m.body(b).name for b in range(m.nbody)}
        feet = [m.body(n).id for n in FOOT_BODIES if n in names]
        self._foot_geoms = np.flatnonzero(np.isin(m.geom_bodyid, feet))
        self._foot_rgba = m.geom_rgba[self._foot_geoms].copy()

        gl_backend()
        self._gl = _gl_context_cls(cfg.width, cfg.height)
        self._gl.make_current()
        self._scene = mujoco.MjvScene(m, maxgeom=max(1000, 4 * m.ngeom))
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(cfg.reflection)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(cfg.shadows)
        self._con = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._opt = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, cfg.width, cfg.height)
        self._rgb = np.zeros((cfg.height, cfg.width, 3), dtype=np.uint8)
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.distance = cfg.distance_m
        self.camera.elevation = cfg.elevation_deg
        self.camera.azimuth = cfg.azimuth_deg
        self.camera.lookat[:] = cfg.lookat_w
        self._lookat: np.ndarray | None = None

    def reset_camera(self) -> None:
        """Snap the tracking camera to the character on the next frame (e.g. at an env reset)."""
        self._lookat = None

    def _set_qpos(self, qpos, ghost_qpos) -> None:
        q = _as_array(qpos, "qpos").reshape(-1)
        if q.shape[0] != self.nq:
            raise ValueError(f"qpos must have {self.nq} numbers, got {q.shape[0]}")
        self.data.qpos[: self.nq] = q
        shown = 0
        if ghost_qpos is not None and self.cfg.show_ghost:
            g = _as_array(ghost_qpos, "ghost_qpos").reshape(-1, self._char_nq)
            if g.shape[0] > self.num_ghosts:
                raise ValueError(
                    f"{g.shape[0]} ghost poses given, the renderer has {self.num_ghosts}"
                )
            for k, gq in enumerate(g):
                self.data.qpos[self._ghost_qposadr[k] : self._ghost_qposadr[k] + self._char_nq] = gq
            shown = g.shape[0]
        for k, ids in enumerate(self._ghost_geoms):
            self.model.geom_rgba[ids, 3] = self.cfg.ghost_rgba[3] if k < shown else 0.0  # 0: hidden

    def _update_camera(self) -> None:
        if not self.cfg.track:
            return
        target = self.data.xpos[self._root_id] + (0.0, 0.0, self.cfg.lookat_dz_m)
        if self._lookat is None:
            self._lookat = target.copy()
        else:
            a = 1.0 - math.exp(-1.0 / (self.cfg.fps * max(self.cfg.track_tau_s, 1e-6)))
            self._lookat += a * (target - self._lookat)
        self.camera.lookat[:] = self._lookat

    def render(self, qpos, ghost_qpos=None, markers=None) -> np.ndarray:
        """One frame.

        Args:
            qpos: ``(76,)`` numpy array or tensor (any device): the main character.
            ghost_qpos: ``(76,)`` or ``(k, 76)`` poses of the ghost copies (``k <= num_ghosts``);
                ``None`` hides them.
            markers: ``(n, 3)`` world points drawn as small spheres.

        Returns:
            ``(height, width, 3)`` uint8 RGB image (a new array).
        """
        if self._con is None:
            raise RuntimeError("the renderer is closed")
        m, d = self.model, self.data
        self._set_qpos(qpos, ghost_qpos)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_camlight(m, d)
        self._update_camera()
        if self.cfg.contact_markers:
            self._tint_contacts()
        self._gl.make_current()
        mujoco.mjv_updateScene(
            m, d, self._opt, None, self.camera, mujoco.mjtCatBit.mjCAT_ALL, self._scene
        )
        if markers is not None:
            self._add_markers(_as_array(markers, "markers").reshape(-1, 3))
        mujoco.mjr_render(self._rect, self._scene, self._con)
        mujoco.mjr_readPixels(self._rgb, None, self._rect, self._con)
        return np.flipud(self._rgb).copy()

    def _tint_contacts(self) -> None:
        """Colour the foot geoms whose lowest point is below ``cfg.contact_height_m``."""
        for k, g in enumerate(self._foot_geoms):
            low = _geom_lowest_z(self.model, self.data, g)
            touch = low < self.cfg.contact_height_m
            self.model.geom_rgba[g] = self.cfg.marker_rgba if touch else self._foot_rgba[k]

    def _add_markers(self, points: np.ndarray) -> None:
        scn = self._scene
        size = np.array([self.cfg.marker_radius_m, 0.0, 0.0])
        mat = np.eye(3).reshape(-1)
        rgba = np.asarray(self.cfg.marker_rgba, dtype=np.float32)
        for p in points:
            if scn.ngeom >= scn.maxgeom:
                break
            mujoco.mjv_initGeom(
                scn.geoms[scn.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE, size, p, mat, rgba
            )
            scn.ngeom += 1

    def close(self) -> None:
        """Free the GL context (safe to call twice)."""
        if self._con is not None:
            with self._gl.as_current():
                self._con.free()
            self._con = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


def _geom_lowest_z(m: mujoco.MjModel, d: mujoco.MjData, g: int) -> float:
    """Lowest world z of a box or capsule geom."""
    R = d.geom_xmat[g].reshape(3, 3)
    size = m.geom_size[g]
    if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
        return float(d.geom_xpos[g, 2] - np.abs(R[2]) @ size)
    if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return float(d.geom_xpos[g, 2] - abs(R[2, 2]) * size[1] - size[0])
    return float(d.geom_xpos[g, 2] - m.geom_rbound[g])


# --------------------------------------------------------------------------------- files
def _temp_name(path: Path) -> Path:
    return path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")


def write_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an ``(H, W, 3)`` uint8 image as PNG atomically, creating parent folders."""
    import imageio.v3 as iio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_name(path.with_suffix(".png"))
    try:
        iio.imwrite(tmp, np.ascontiguousarray(image, dtype=np.uint8), extension=".png")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


class VideoWriter:
    """MP4 (H.264, yuv420p) written to a temporary file and renamed to ``path`` on :meth:`close`.

    Frames are ``(H, W, 3)`` uint8, all of one size; odd sizes are padded to even ones by
    repeating the last row / column. Leaving the ``with`` block by an exception deletes the
    partial file.

    Args:
        path: the ``.mp4`` to write (parent folders are created).
        fps: frame rate.
        quality: imageio-ffmpeg quality, 1 (worst) to 10 (best).
    """

    def __init__(self, path: str | Path, fps: float = 30.0, quality: float = 7.0):
        self.path = Path(path)
        self.fps = float(fps)
        self.quality = float(quality)
        self.num_frames = 0
        self._tmp = _temp_name(self.path.with_suffix(".mp4"))
        self._gen = None
        self._size: tuple[int, int] | None = None

    def append(self, frame: np.ndarray) -> None:
        """Add one ``(H, W, 3)`` uint8 frame."""
        import imageio_ffmpeg

        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise ValueError(f"frames must be (H, W, 3) uint8, got {frame.shape} {frame.dtype}")
        h, w = frame.shape[:2]
        if self._gen is None:
            self._size = (w, h)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._gen = imageio_ffmpeg.write_frames(
                str(self._tmp), size=(w + w % 2, h + h % 2), fps=self.fps, codec="libx264",
                pix_fmt_in="rgb24", pix_fmt_out="yuv420p", quality=self.quality,
                macro_block_size=1, output_params=["-movflags", "+faststart"],
            )  # fmt: skip
            self._gen.send(None)
        elif (w, h) != self._size:
            raise ValueError(f"frame size {w}x{h} differs from the first frame's {self._size}")
        if w % 2 or h % 2:
            frame = np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
        self._gen.send(np.ascontiguousarray(frame))
        self.num_frames += 1

    def close(self) -> Path:
        """Finish the file and move it to ``path``."""
        if self._gen is None:
            raise ValueError(f"{self.path}: no frames were written")
        self._gen.close()
        self._gen = None
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Stop and delete the partial file."""
        if self._gen is not None:
            try:
                self._gen.close()
            finally:
                self._gen = None
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


# --------------------------------------------------------------------------------- clips
class ClipRender(NamedTuple):
    """What :func:`render_clip` wrote."""

    video: Path | None
    png: Path | None
    num_frames: int
    duration_s: float


def clip_not_found_message(lib, clip) -> str:
    """One line: the unknown clip, close matches and some available names."""
    import difflib

    names = lib.names
    close = difflib.get_close_matches(str(clip), names, n=3)
    hint = f" (did you mean {', '.join(close)}?)" if close else ""
    shown = ", ".join(names[:10]) + (", ..." if len(names) > 10 else "")
    return f"no clip {clip!r}{hint}; the library has {len(names)}: {shown}"


def resolve_clip(lib, clip: int | str) -> int:
    """Clip index of a name or index; ``KeyError`` (one-line message) when there is none."""
    if isinstance(clip, str) and clip in lib.names:
        return lib.names.index(clip)
    if isinstance(clip, int | np.integer) or (isinstance(clip, str) and clip.isdigit()):
        i = int(clip)
        if 0 <= i < lib.num_motions:
            return i
    raise KeyError(clip_not_found_message(lib, clip))


def render_clip(
    lib,
    clip: int | str,
    out: str | Path | None,
    png: str | Path | None = None,
    cfg: RenderCfg = RenderCfg(),
    *,
    start_s: float = 0.0,
    end_s: float | None = None,
) -> ClipRender:
    """Kinematic replay of one clip of a :class:`~uniphys_rl.motion.MotionLib` to MP4 / PNG.

    Frames are sampled at ``cfg.fps`` from ``start_s`` to ``end_s`` (default: the clip's end),
    interpolated by ``lib.get_state``. The PNG is the middle frame.

    Raises:
        KeyError: unknown clip. ValueError: an empty time range.
    """
    if out is None and png is None:
        raise ValueError("nothing to write: give a video path, a PNG path or both")
    i = resolve_clip(lib, clip)
    duration = float(lib.durations[i])
    end = duration if end_s is None else min(float(end_s), duration)
    start = max(float(start_s), 0.0)
    if not end >= start:
        raise ValueError(f"empty time range {start:g}..{end:g} s (the clip lasts {duration:.2f} s)")
    n = int(math.floor((end - start) * cfg.fps + 1e-6)) + 1
    mid = n // 2
    if out is None:  # a still only
        times = torch.tensor([start + mid / cfg.fps])
        mid, n = 0, 1
    else:
        times = start + torch.arange(n, dtype=torch.float64) / cfg.fps
    still = None
    with Renderer(replace(cfg, show_ghost=False), skeleton=lib.skeleton) as r:
        writer = VideoWriter(out, cfg.fps) if out is not None else None
        try:
            for c0 in range(0, len(times), 256):
                t = times[c0 : c0 + 256].float().to(lib.device)
                qpos = lib.get_state(torch.full(t.shape, i, device=lib.device), t)["qpos"].cpu()
                for j, q in enumerate(qpos):
                    frame = r.render(q)
                    if writer is not None:
                        writer.append(frame)
                    if c0 + j == mid:
                        still = frame
        except BaseException:
            if writer is not None:
                writer.abort()
            raise
        video = writer.close() if writer is not None else None
    png_path = write_png(png, still) if png is not None else None
    return ClipRender(video, png_path, n, (n - 1) / cfg.fps)


# --------------------------------------------------------------------------------- CLI
def add_video_args(parser: argparse.ArgumentParser, cfg: RenderCfg = RenderCfg()) -> None:
    """Add the uniform ``--video out.mp4`` options (``--video-width/-height/-fps``) to a CLI."""
    g = parser.add_argument_group("video")
    g.add_argument("--video", type=Path, metavar="OUT.mp4", help="write an MP4 of the run")
    g.add_argument("--video-width", type=int, default=cfg.width, metavar="W")
    g.add_argument("--video-height", type=int, default=cfg.height, metavar="H")
    g.add_argument("--video-fps", type=float, default=cfg.fps, metavar="F")


def render_cfg_from_args(args: argparse.Namespace, cfg: RenderCfg = RenderCfg()) -> RenderCfg:
    """``cfg`` with the size and rate of :func:`add_video_args`' options."""
    return replace(cfg, width=args.video_width, height=args.video_height, fps=args.video_fps)
