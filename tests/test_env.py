import math

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from uniphys_rl.envs import EnvCfg, HumanoidEnv, pd_action_map
from uniphys_rl.motion import MotionLib, demo_motions
from uniphys_rl.rotations import quat_apply, quat_from_yaw
from uniphys_rl.tasks import TrackingCfg, TrackingTask
from uniphys_rl.tasks.observations import proprioception


@pytest.fixture(scope="module")
def lib():
    return MotionLib.from_motions(demo_motions(seconds=3.0))


def _env(lib, n=2, **task_kw):
    return HumanoidEnv(
        TrackingTask(lib, TrackingCfg(**task_kw)),
        EnvCfg(num_envs=n, backend_kwargs={"num_threads": 1}),
    )


def test_specs_and_rollout(lib):
    env = _env(lib)
    check_env_specs(env)
    td = env.rollout(5, break_when_any_done=False)
    assert td["next", "proprio"].shape == (2, 5, 358)
    assert td["next", "goal"].shape == (2, 5, 576)
    assert td["next", "metrics", "body_pos_error_m"].shape == (2, 5, 24)
    assert set(td["next", "reward_terms"].keys()) == {
        "r_pos",
        "r_rot",
        "r_lin_vel",
        "r_ang_vel",
        "power_penalty",
    }


def test_reset_starts_on_the_reference(lib):
    env = _env(lib)
    env.set_seed(3)
    env.reset()
    ref = env.task.ref
    assert (env.state.body_pos - ref["body_pos"]).norm(dim=-1).max() < 1e-4
    assert env.state.body_pos[:, 0, :2].abs().max() < 1e-5  # each episode starts at the origin


def test_pd_action_map():
    from uniphys_rl.character import default_skeleton

    sk = default_skeleton()
    off, scale = pd_action_map(sk)
    assert scale[sk.dof_index("L_Knee", "y")] == 5.0 and scale[sk.dof_index("R_Knee", "y")] == 5.0
    assert scale[sk.dof_index("L_Hip", "y")] == pytest.approx(math.pi)
    assert (off == 0).all()


def test_tracking_the_reference_with_ideal_targets_gives_high_reward(lib):
    """PD targets at the reference's next DoF positions hold the idle clip closely for a second
    (open-loop PD cannot balance a walk: that is what the tracker learns)."""
    env = _env(lib, random_start=False, random_heading=False)
    idle = lib.index("demo/idle")
    env.task.set_next_motions(torch.tensor([idle, idle]))
    td = env.reset()
    for _ in range(30):
        target = env.task.ref_next["qpos"][:, 7:]
        td["action"] = ((target - env.pd_offset) / env.pd_scale).clamp(-1, 1)
        td = env.step(td)["next"]
        assert not td["done"].any()
    assert td["metrics", "mpjpe_global_mm"].max() < 150
    assert td["reward_terms", "r_pos"].min() > 0.05


def test_partial_reset_only_touches_masked_envs(lib):
    env = _env(lib, n=3)
    td = env.reset()
    td["action"] = torch.zeros(3, 69)
    td = env.step(td)["next"]
    before = env.state.qpos.clone()
    ref_before = env.task.ref.clone()
    steps = env.step_count.clone()
    td["_reset"] = torch.tensor([[False], [True], [False]])
    env.reset(td)
    after = env.state.qpos
    assert (env.task.ref[[0, 2]] == ref_before[[0, 2]]).all()
    assert (env.state.body_pos[1] - env.task.ref["body_pos"][1]).norm(dim=-1).max() < 1e-4
    assert torch.equal(after[0], before[0]) and torch.equal(after[2], before[2])
    assert not torch.equal(after[1], before[1])
    assert env.step_count.tolist() == [steps[0].item(), 0, steps[2].item()]


def test_episode_ends_at_clip_end_and_reports_success(lib):
    env = _env(
        lib,
        random_start=False,
        random_heading=False,
        termination_distance_m=None,
        success_threshold_m=10.0,
    )
    idle = lib.index("demo/idle")  # easy to hold with open-loop PD targets
    env.task.set_next_motions(torch.tensor([idle, idle]))
    td = env.reset()
    n = int(lib.lengths[idle]) - 1
    for t in range(n):
        td["action"] = ((env.task.ref_next["qpos"][:, 7:] - env.pd_offset) / env.pd_scale).clamp(
            -1, 1
        )
        td = env.step(td)["next"]
        if t < n - 1:
            assert not td["truncated"].any()
    assert td["truncated"].all() and td["metrics", "clip_finished"].all()
    assert td["metrics", "tracking_success"].all()


def test_nonfinite_env_is_terminated_and_isolated(lib):
    env = _env(lib, n=2)
    td = env.reset()
    qpos, qvel = env.state.qpos.clone(), env.state.qvel.clone()
    qvel[1, 6:] = float("nan")
    env.sim.reset_mask(torch.tensor([False, True]), qpos, qvel)
    td["action"] = torch.zeros(2, 69)
    out = env.step(td)["next"]
    assert out["nonfinite"].tolist() == [False, True]
    assert out["terminated"][1].item() and not out["terminated"][0].item()
    assert torch.isfinite(out["proprio"]).all() and torch.isfinite(out["reward"]).all()
    assert env.nonfinite_resets == 1
    out["_reset"] = out["done"].clone()
    env.reset(out)
    assert torch.isfinite(env.state.qpos).all()


def test_proprioception_is_heading_invariant(lib):
    env = _env(lib)
    env.reset()
    s = env.state
    q = quat_from_yaw(torch.tensor(0.7)).expand(2, 24, 4)
    rot = lambda v: quat_apply(q, v)  # noqa: E731
    from uniphys_rl.rotations import quat_mul

    p0 = proprioception(s.body_pos, s.body_rot, s.body_lin_vel, s.body_ang_vel)
    p1 = proprioception(
        rot(s.body_pos) + 1.0 * torch.tensor([1.0, 2.0, 0.0]),
        quat_mul(q, s.body_rot),
        rot(s.body_lin_vel),
        rot(s.body_ang_vel),
    )
    assert torch.allclose(p0, p1, atol=1e-4)


def test_pd_hold_30s_does_not_drift(lib):
    env = _env(lib, n=2, termination_distance_m=None, success_threshold_m=100.0)
    from uniphys_rl.sim.backends import rest_state

    env.reset()
    env.sim.reset(*rest_state(2))
    z0 = env.state.body_pos[:, 0, 2].clone()
    for _ in range(30 * 30):
        env.sim.set_targets(torch.zeros(2, 69))
        env.sim.step()
    assert (env.state.body_pos[:, 0, 2] - z0).abs().max() < 0.05
    assert env.state.body_pos[:, 0, :2].abs().max() < 0.05


def test_no_power_penalty_right_after_reset(lib):
    env = _env(lib, n=2, termination_distance_m=None, success_threshold_m=100.0)
    td = env.reset()
    pens = []
    for _ in range(5):
        td["action"] = torch.zeros(2, 69)
        td = env.step(td)["next"]
        pens.append(td["reward_terms", "power_penalty"])
    assert all((p == 0).all() for p in pens[:3])
    assert (pens[4] < 0).all()


def test_sim_state_observation_matches_the_simulator():
    from uniphys_rl.envs.humanoid_env import SIM_STATE_SHAPES
    from uniphys_rl.tasks.free import FreeTask

    env = HumanoidEnv(FreeTask(), EnvCfg(num_envs=2, observe_sim_state=True))
    check_env_specs(env)
    td = env.rollout(3, break_when_any_done=False)
    assert set(td["next", "sim"].keys()) == set(SIM_STATE_SHAPES)
    last = td[:, -1]["next", "sim"]
    torch.testing.assert_close(last["body_pos"], env.state.body_pos.float())
    torch.testing.assert_close(last["qpos"], env.state.qpos.float())
    assert "sim" not in HumanoidEnv(FreeTask(), EnvCfg(num_envs=2)).observation_spec.keys()


def test_forced_start_times_place_the_reference(lib):
    env = _env(lib, random_heading=False)
    walk = lib.index("demo/walk")
    env.task.set_next_motions(torch.tensor([walk, walk]), torch.tensor([0.0, 1.5]))
    env.reset()
    torch.testing.assert_close(env.task.time, torch.tensor([0.0, 1.5]))
    ref = lib.get_state(torch.tensor([walk, walk]), torch.tensor([0.0, 1.5]))
    # same pose (hinges) as the library at those times; the root is moved over the origin
    torch.testing.assert_close(env.state.qpos[:, 7:].float(), ref["qpos"][:, 7:], atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="start_times"):
        env.task.set_next_motions(torch.tensor([walk, walk]), torch.tensor([0.0, 99.0]))
    with pytest.raises(ValueError, match=r"start_times must be \(2,\)"):
        env.task.set_next_motions(torch.tensor([walk, walk]), torch.tensor([0.0]))


def _rollout_outputs(env, steps: int) -> list:
    """``steps`` of ``step_and_maybe_reset`` under fixed random actions (independent of the
    observations, so the physics is the same whatever the task computes)."""
    env.set_seed(5)
    g = torch.Generator().manual_seed(1)
    td = env.reset()
    outs = []
    for _ in range(steps):
        td["action"] = torch.rand(env.batch_size[0], 69, generator=g) * 2 - 1
        out, td = env.step_and_maybe_reset(td)
        outs.append((out["next"].clone(), td.exclude("action").clone()))
    return outs


def test_masked_resets_match_row_resets(lib):
    """The accelerator's reset path (every env computed, kept where masked) gives the numbers
    of the CPU's (only the reset envs computed)."""
    envs = [_env(lib), _env(lib)]
    envs[1].task.masked_resets = True
    a, b = (_rollout_outputs(e, 20) for e in envs)
    assert sum(int(nxt["done"].sum()) for nxt, _ in a) > 0
    for (nxt_a, reset_a), (nxt_b, reset_b) in zip(a, b, strict=True):
        torch.testing.assert_close(nxt_b.to_dict(), nxt_a.to_dict(), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(reset_b.to_dict(), reset_a.to_dict(), atol=1e-5, rtol=1e-5)


@pytest.mark.slow
def test_compiled_task_matches_eager(lib):
    """``EnvCfg(compile_task=True)``: the same numbers as the eager task over 20 steps with
    partial resets, within float32 rounding (fused kernels reorder sums)."""

    def make(compile_task):
        return HumanoidEnv(
            TrackingTask(lib),
            EnvCfg(num_envs=2, backend_kwargs={"num_threads": 1}, compile_task=compile_task),
        )

    eager, compiled = make(False), make(True)
    assert compiled.task.compiled and not eager.task.compiled
    a, b = _rollout_outputs(eager, 20), _rollout_outputs(compiled, 20)
    assert sum(int(nxt["done"].sum()) for nxt, _ in a) > 0  # the masked reset path ran
    for (nxt_a, reset_a), (nxt_b, reset_b) in zip(a, b, strict=True):
        torch.testing.assert_close(nxt_b.to_dict(), nxt_a.to_dict(), atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(reset_b.to_dict(), reset_a.to_dict(), atol=1e-4, rtol=1e-4)
