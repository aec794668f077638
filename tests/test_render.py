"""Headless rendering: frames, ghosts, MP4 / PNG files and the render_motion CLI.

Skipped (with the reason) only when no GL backend can be initialised.
"""

from __future__ import annotations

import importlib.util
import math

import imageio.v3 as iio
import imageio_ffmpeg
import numpy as np
import pytest
import torch
from conftest import REPO

from uniphys_rl.character import BODY_NAMES, build_mjcf
from uniphys_rl.motion import Motion, MotionLib
from uniphys_rl.render import (
    RenderCfg,
    Renderer,
    VideoWriter,
    add_video_args,
    gl_backend,
    render_cfg_from_args,
    render_clip,
    render_mjcf,
    write_png,
)
from uniphys_rl.rotations import euler_xyz_to_quat

W, H = 96, 64
SMALL = RenderCfg(width=W, height=H, track=False, lookat_w=(0.0, 0.0, 0.9), shadow_size=256)


@pytest.fixture(scope="module")
def gl() -> str:
    try:
        return gl_backend()
    except RuntimeError as e:
        pytest.skip(f"no GL backend: {e}")


@pytest.fixture(scope="module")
def renderer(gl):
    with Renderer(SMALL) as r:
        yield r


def _standing_qpos(x: float = 0.0, y: float = 0.0) -> np.ndarray:
    q = np.zeros(76)
    q[:4] = (x, y, 0.94, 1.0)
    return q


def _walk(name: str = "walk", T: int = 8, fps: float = 30.0) -> Motion:
    t = torch.arange(T) / fps
    e = torch.zeros(T, 24, 3)
    s = torch.sin(2 * math.pi * t)
    e[:, BODY_NAMES.index("L_Hip"), 1] = -0.4 * s
    e[:, BODY_NAMES.index("R_Hip"), 1] = 0.4 * s
    e[:, BODY_NAMES.index("L_Shoulder"), 0] = -1.3
    e[:, BODY_NAMES.index("R_Shoulder"), 0] = 1.3
    root = torch.stack((t, torch.zeros(T), torch.full((T,), 0.95)), -1)
    return Motion(name, root, euler_xyz_to_quat(e), fps=fps)


@pytest.fixture(scope="module")
def lib() -> MotionLib:
    return MotionLib.from_motions([_walk(), _walk("walk_b", T=5)])


def test_render_mjcf_adds_non_colliding_ghosts():
    import mujoco

    m = mujoco.MjModel.from_xml_string(render_mjcf(build_mjcf(), num_ghosts=2, cfg=SMALL))
    assert m.nq == 3 * 76
    ghost = [g for g in range(m.ngeom) if m.geom(g).name.startswith("ghost")]
    assert len(ghost) == 2 * 24
    assert all(m.geom(g).name.startswith(("ghost0/", "ghost1/")) for g in ghost)
    assert (m.geom_contype[ghost] == 0).all() and (m.geom_conaffinity[ghost] == 0).all()
    np.testing.assert_allclose(m.geom_rgba[ghost], np.tile(SMALL.ghost_rgba, (len(ghost), 1)))
    assert m.body("ghost1/Pelvis").id > 0 and m.joint("ghost0/root").id > 0
    assert m.vis.global_.offwidth >= W


def test_frame_shows_the_character(renderer, tmp_path):
    seen = renderer.render(_standing_qpos())
    empty = renderer.render(_standing_qpos(x=200.0))  # fixed camera: out of view
    assert seen.shape == (H, W, 3) and seen.dtype == np.uint8
    differs = np.abs(seen.astype(int) - empty.astype(int)).sum(-1) > 30
    assert differs.mean() > 0.03, "the character covers almost no pixels"
    png = write_png(tmp_path / "a" / "still.png", seen)
    back = iio.imread(png)
    assert back.shape == (H, W, 3)
    np.testing.assert_array_equal(back, seen)
    assert [p.name for p in png.parent.iterdir()] == ["still.png"]


def test_ghost_is_drawn_and_hidden_again(renderer):
    q = _standing_qpos()
    plain = renderer.render(q)
    ghost = renderer.render(q, ghost_qpos=torch.tensor(_standing_qpos(y=0.6)))
    assert np.abs(plain.astype(int) - ghost.astype(int)).sum(-1).astype(bool).mean() > 0.01
    np.testing.assert_array_equal(renderer.render(q), plain)  # no ghost_qpos: hidden
    np.testing.assert_array_equal(renderer.render(torch.tensor(q, dtype=torch.float32)), plain)
    with pytest.raises(ValueError, match="76"):
        renderer.render(np.zeros(75))
    with pytest.raises(ValueError, match="ghost"):
        renderer.render(q, ghost_qpos=np.stack([q, q]))


def test_video_writer_pads_odd_sizes_and_aborts(tmp_path):
    frames = [np.full((21, 33, 3), 40 * i, np.uint8) for i in range(3)]
    with VideoWriter(tmp_path / "v" / "odd.mp4", fps=10) as vid:
        for f in frames:
            vid.append(f)
    reader = imageio_ffmpeg.read_frames(str(tmp_path / "v" / "odd.mp4"))
    meta = next(reader)
    assert meta["size"] == (34, 22) and len(list(reader)) == 3
    with pytest.raises(RuntimeError, match="boom"), VideoWriter(tmp_path / "bad.mp4") as vid:
        vid.append(frames[0])
        raise RuntimeError("boom")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v"]


def test_render_clip_writes_mp4_and_png(gl, lib, tmp_path):
    out, png = tmp_path / "vid" / "walk.mp4", tmp_path / "img" / "walk.png"
    res = render_clip(lib, "walk", out, png, RenderCfg(width=W, height=H, shadow_size=256))
    assert res.video == out and res.png == png and res.num_frames == 8
    reader = imageio_ffmpeg.read_frames(str(out))
    meta = next(reader)
    assert meta["size"] == (W, H) and len(list(reader)) == 8
    still = iio.imread(png)
    assert still.shape == (H, W, 3) and still.std() > 5
    assert sorted(p.name for p in out.parent.iterdir()) == ["walk.mp4"]


def test_video_args_round_trip():
    import argparse

    p = argparse.ArgumentParser()
    add_video_args(p)
    args = p.parse_args(["--video", "x.mp4", "--video-width", "320", "--video-fps", "15"])
    cfg = render_cfg_from_args(args)
    assert str(args.video) == "x.mp4" and (cfg.width, cfg.height, cfg.fps) == (320, 480, 15.0)
    assert p.parse_args([]).video is None


# ------------------------------------------------------------------------------ the CLI
def _tool():
    spec = importlib.util.spec_from_file_location("render_motion", REPO / "tools/render_motion.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_cli_user_errors_are_one_line(lib, tmp_path, capsys):
    tool = _tool()
    lib.save(tmp_path / "lib")
    out = str(tmp_path / "x.mp4")
    assert tool.main([str(tmp_path / "lib"), "--clip", "wlak", "--out", out]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "wlak" in err[0] and "walk_b" in err[0]
    assert tool.main([str(tmp_path / "nope"), "--clip", "walk", "--out", out]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope" in err[0]
    assert tool.main([str(tmp_path / "lib"), "--out", out, "--start", "2", "--end", "1"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert not (tmp_path / "x.mp4").exists()


def test_cli_renders_a_clip(gl, lib, tmp_path, capsys):
    tool = _tool()
    lib.save(tmp_path / "lib")
    out, png = tmp_path / "o" / "c.mp4", tmp_path / "o" / "c.png"
    argv = [str(tmp_path / "lib"), "--clip", "walk_b", "--out", str(out), "--png", str(png)]
    assert tool.main([*argv, "--width", "64", "--height", "48", "--end", "0.1"]) == 0
    printed = capsys.readouterr().out
    assert str(out) in printed and str(png) in printed
    assert out.stat().st_size > 0 and iio.imread(png).shape == (48, 64, 3)
