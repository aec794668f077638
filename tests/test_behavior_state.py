import math

import pytest
import torch

from uniphys_rl.behavior_state import (
    STATE_DIM,
    STATE_LAYOUT,
    WINDOW_FACING_YAW,
    WINDOW_KEYS,
    Normalizer,
    StateLayout,
    canonical_state,
    reframe,
    to_global,
    window_frame,
)
from uniphys_rl.motion import MotionLib, demo_motion
from uniphys_rl.rotations import heading_angle, quat_apply, quat_from_yaw, quat_mul, wrap_angle

T = 33  # raw frames of one training clip (32 tokens)


@pytest.fixture(scope="module")
def lib():
    return MotionLib.from_motions(
        [demo_motion("demo/walk_turn_left", seconds=3.0), demo_motion("demo/jog", seconds=3.0)]
    )


def _window(lib, ids, starts, frames=T, heading=None, offset=None):
    """Reference states of clips ``ids (n,)`` from frame ``starts (n,)``: ``{key: (n, T, ...)}``."""
    n = ids.shape[0]
    t = (starts[:, None] + torch.arange(frames)[None]).float() / lib.fps
    kw = {}
    if heading is not None:
        kw["heading"] = heading[:, None].expand(n, frames).reshape(-1)
    if offset is not None:
        kw["offset"] = offset[:, None].expand(n, frames, 3).reshape(-1, 3)
    st = lib.get_state(ids[:, None].expand(n, frames).reshape(-1), t.reshape(-1), **kw)
    return {k: st[k].reshape(n, frames, *st[k].shape[1:]) for k in (*WINDOW_KEYS, "root_rot")}


@pytest.fixture(scope="module")
def window(lib):
    return _window(lib, torch.tensor([0, 1, 0]), torch.tensor([0, 10, 40]))


def test_layout_sums_to_366():
    assert STATE_DIM == STATE_LAYOUT.dim == 366
    sizes = {n: s.stop - s.start for n, s in STATE_LAYOUT.slices.items()}
    assert sizes == {
        "root_pos": 3,
        "root_rot": 6,
        "root_lin_vel": 3,
        "root_ang_vel": 3,
        "local_body_pos": 72,
        "local_body_vel": 72,
        "joint_rot": 138,
        "joint_ang_vel": 69,
    }
    bounds = [(s.start, s.stop) for s in STATE_LAYOUT.slices.values()]
    assert bounds[0][0] == 0 and bounds[-1][1] == 366
    assert all(a[1] == b[0] for a, b in zip(bounds[:-1], bounds[1:], strict=True))
    x = torch.randn(2, 5, 366)
    assert torch.equal(STATE_LAYOUT.join(STATE_LAYOUT.split(x)), x)
    assert StateLayout(15).dim == 15 * 15 + 6
    with pytest.raises(ValueError):
        STATE_LAYOUT.get(torch.zeros(3, 365), "root_pos")


def test_shapes_with_batch_dims(window):
    s = canonical_state(window)
    assert s.shape == (3, T, 366) and s.dtype == torch.float32 and torch.isfinite(s).all()
    w4 = {k: v[None].expand(2, *v.shape) for k, v in window.items()}  # (2, 3, T, ...)
    s4 = canonical_state(w4)
    assert s4.shape == (2, 3, T, 366)
    assert torch.allclose(s4[1], s, atol=1e-6)
    g = to_global(s4, window_frame(w4["body_pos"][..., 0, 0, :], w4["body_rot"][..., 0, 0, :]))
    assert g["body_pos"].shape == (2, 3, T, 24, 3) and g["heading"].shape == (2, 3, T)


def test_window_frame_convention(window):
    s = canonical_state(window)
    root = STATE_LAYOUT.get(s, "root_pos")
    assert torch.allclose(root[:, 0, :2], torch.zeros(3, 2), atol=1e-5)
    assert torch.allclose(root[:, 0, 2], window["body_pos"][:, 0, 0, 2])  # height absolute
    # the first frame's root faces +y: its rotated x axis (6-D column 0) has heading +y
    col0 = STATE_LAYOUT.get(s, "root_rot")[:, 0, :3]
    yaw0 = torch.atan2(col0[:, 1], col0[:, 0])
    assert torch.allclose(yaw0, torch.full((3,), WINDOW_FACING_YAW), atol=1e-5)
    # local body positions: the root is at xy 0, its height kept
    local = STATE_LAYOUT.get(s, "local_body_pos")
    assert local[..., 0, :2].abs().max() < 1e-6
    assert torch.equal(local[..., 0, 2], window["body_pos"][..., 0, 2])


def test_invariant_to_yaw_and_xy_translation(lib, window):
    ids, starts = torch.tensor([0, 1, 0]), torch.tensor([0, 10, 40])
    heading = torch.tensor([0.7, -2.5, math.pi])
    offset = torch.tensor([[3.0, -4.0, 0.0], [-10.0, 2.0, 0.0], [0.5, 0.5, 0.0]])
    moved = _window(lib, ids, starts, heading=heading, offset=offset)
    assert (moved["body_pos"] - window["body_pos"]).abs().max() > 1.0  # really moved
    assert torch.allclose(canonical_state(moved), canonical_state(window), atol=2e-5)
    # the same by transforming the tensors directly (not through the library)
    q = quat_from_yaw(torch.tensor(1.3))
    direct = {
        "body_pos": quat_apply(q.expand(*window["body_pos"].shape[:-1], 4), window["body_pos"])
        + torch.tensor([7.0, -1.0, 0.0]),
        "body_rot": quat_mul(q.expand(window["body_rot"].shape), window["body_rot"]),
        "body_lin_vel": quat_apply(q.expand(3, T, 24, 4), window["body_lin_vel"]),
        "body_ang_vel": quat_apply(q.expand(3, T, 24, 4), window["body_ang_vel"]),
    }
    assert torch.allclose(canonical_state(direct), canonical_state(window), atol=2e-5)


def test_round_trip_to_global(window):
    frame = window_frame(window["body_pos"][:, 0, 0], window["body_rot"][:, 0, 0])
    s = canonical_state(window, frame)
    g = to_global(s, frame)
    assert torch.allclose(g["root_pos"], window["body_pos"][..., 0, :], atol=1e-5)
    dh = wrap_angle(g["heading"] - heading_angle(window["root_rot"]))
    assert dh.abs().max() < 1e-5
    for k in WINDOW_KEYS:
        ref = window[k]
        if k == "body_rot":  # q and -q are one rotation
            err = 1.0 - (g[k] * ref).sum(-1).abs()
            assert err.max() < 1e-6, k
        else:
            assert (g[k] - ref).abs().max() < 1e-4, k
    # and back again: a fixed point
    assert torch.allclose(canonical_state(g, frame), s, atol=1e-5)


def test_to_global_is_differentiable(window):
    frame = window_frame(window["body_pos"][:, 0, 0], window["body_rot"][:, 0, 0])
    s = canonical_state(window, frame).requires_grad_(True)
    g = to_global(s, frame)
    cost = g["root_pos"][..., :2].norm(dim=-1).sum() + torch.cos(g["heading"]).sum()
    cost = cost + g["body_pos"][..., 2].sum()
    cost.backward()
    assert torch.isfinite(s.grad).all() and s.grad.abs().sum() > 0


def test_train_inference_parity(lib):
    """A dataset clip computed in one batch == the controller's frame-by-frame computation."""
    full = _window(lib, torch.tensor([0, 1]), torch.tensor([5, 0]), frames=48)
    h, stride = 4, 8
    # training: every clip of T frames at the stride, computed in one batch
    starts = list(range(0, 48 - T + 1, stride))
    clips = {k: torch.stack([v[:, s : s + T] for s in starts], 1) for k, v in full.items()}
    train = canonical_state(clips)  # (2, num_clips, T, 366)
    for c, s0 in enumerate(starts):
        # inference: the window frame is fixed by the first history frame; each new simulator
        # state is turned into its token as it arrives (a window of one frame)
        frame = window_frame(full["body_pos"][:, s0, 0], full["body_rot"][:, s0, 0])
        live = [
            canonical_state({k: full[k][:, t : t + 1] for k in WINDOW_KEYS}, frame)
            for t in range(s0, s0 + T)
        ]
        live = torch.cat(live, dim=1)
        ref = train[:, c]
        torch.testing.assert_close(live, ref, rtol=1e-6, atol=1e-6)
        # bit-for-bit except where the per-frame heading's atan2/sin/cos run vectorised in one
        # batch and scalar in the other (at most an ulp of the heading)
        for name in ("root_pos", "root_rot", "root_lin_vel", "root_ang_vel"):
            assert torch.equal(STATE_LAYOUT.get(live, name), STATE_LAYOUT.get(ref, name)), name
        for name in ("joint_rot", "joint_ang_vel"):
            assert torch.equal(STATE_LAYOUT.get(live, name), STATE_LAYOUT.get(ref, name)), name
    # re-planning: the history of the previous window, carried into the next window's frame,
    # equals the dataset clip that starts at the new history
    f0 = window_frame(full["body_pos"][:, 0, 0], full["body_rot"][:, 0, 0])
    s1 = stride - h
    f1 = window_frame(full["body_pos"][:, s1, 0], full["body_rot"][:, s1, 0])
    old = canonical_state({k: full[k][:, :T] for k in WINDOW_KEYS}, f0)
    moved = reframe(old[:, s1 : s1 + h], f0, f1)
    direct = canonical_state({k: full[k][:, s1 : s1 + T] for k in WINDOW_KEYS})[:, :h]
    assert (moved - direct).abs().max() < 1e-5


def test_normalizer_fit_streamed_and_saved(tmp_path):
    g = torch.Generator().manual_seed(0)
    data = torch.randn(4000, 398, generator=g) * torch.linspace(0.1, 3.0, 398) + 2.0
    data[:, 5] = 0.0  # a constant dimension: std floored
    whole = Normalizer.fit(data)
    streamed = Normalizer.fit(data.split(700))
    assert torch.allclose(whole.mean, data.mean(0), atol=1e-5)
    assert torch.allclose(whole.std[6:], data.std(0, unbiased=False)[6:], rtol=1e-4)
    assert torch.allclose(streamed.mean, whole.mean, atol=1e-5)
    assert torch.allclose(streamed.std, whole.std, rtol=1e-5)
    assert whole.std[5] == pytest.approx(1e-2)
    x = data[:10].reshape(2, 5, 398)
    assert torch.allclose(whole.denormalize(whole.normalize(x)), x, atol=1e-5)
    whole.save(tmp_path / "norm.pt")
    back = Normalizer.load(tmp_path / "norm.pt")
    assert set(whole.state_dict()) == {"mean", "std"}
    assert torch.equal(back.mean, whole.mean) and torch.equal(back.std, whole.std)
    with pytest.raises(ValueError):
        Normalizer.fit([])
