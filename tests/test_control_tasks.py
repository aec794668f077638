"""The controller's tasks (goal, velocity, obstacle), their guidance costs and the motion-quality
metrics, in the base env with fixed actions (no model needed)."""

from __future__ import annotations

import math

import pytest
import torch

from uniphys_rl.behavior_state import (
    STATE_LAYOUT,
    WINDOW_KEYS,
    WindowFrame,
    canonical_state,
    window_frame,
)
from uniphys_rl.control.costs import (
    GoalCost,
    ObstacleCost,
    VelocityCost,
    goal_cost,
    obstacle_cost,
    plan_world,
    velocity_cost,
)
from uniphys_rl.control.metrics import MotionQuality, floating_mm
from uniphys_rl.envs import EnvCfg, HumanoidEnv
from uniphys_rl.kinematics import lowest_foot_height
from uniphys_rl.motion import MotionLib, demo_motion
from uniphys_rl.rotations import heading_angle, quat_from_yaw, quat_to_sixd
from uniphys_rl.tasks import GoalCfg, GoalTask, ObstacleCfg, ObstacleTask, VelocityCfg, VelocityTask

pytestmark = pytest.mark.usefixtures("one_thread")


def env_of(task, n=3, episode_length=50):
    return HumanoidEnv(task, EnvCfg(num_envs=n, episode_length=episode_length))


def hold(env, td):
    """Step with zero actions (PD targets at the rest pose)."""
    td["action"] = torch.zeros(env.batch_size[0], 69)
    return env.step(td)["next"]


# ----------------------------------------------------------------------------------------- goal
def test_goal_task_gives_each_env_its_own_goal_and_resets_only_the_reset_ones():
    env = env_of(GoalTask(GoalCfg.far()), n=4)
    td = env.reset()
    g = td["goal_pos_w"]
    d = g[:, :2].norm(dim=-1)  # the start is above the origin
    assert ((d >= 2.0) & (d <= 6.0)).all() and torch.allclose(g[:, 2], torch.tensor(0.9))
    assert torch.unique(g[:, 0]).numel() == 4
    mask = torch.tensor([True, False, True, False])
    td2 = env.reset(td.set("_reset", mask[:, None]))
    assert torch.equal(td2["goal_pos_w"][~mask], g[~mask])
    assert not torch.equal(td2["goal_pos_w"][mask], g[mask])


def test_goal_success_needs_consecutive_steps_at_the_goal():
    task = GoalTask(GoalCfg(success_steps=5))
    env = env_of(task, n=2)
    td = env.reset()
    root = env.state.body_pos[:, 0].clone()
    task.set_goals(torch.stack((root[0], root[1] + torch.tensor([5.0, 0.0, 0.0]))))
    for step in range(5):
        nxt = hold(env, td)
        td = nxt
        assert bool(nxt["metrics", "success"][0]) == (step == 4)
        assert not nxt["metrics", "success"][1]
    assert nxt["terminated"][0] and not nxt["terminated"][1]
    assert nxt["metrics", "goal_dist_m"][1] > 4.0


def test_goals_of_the_wrong_shape_are_refused():
    task = GoalTask()
    env_of(task, n=2)
    for bad in (torch.zeros(3, 3), torch.zeros(2, 4), torch.zeros(2, 3, 1), torch.zeros(5)):
        with pytest.raises(ValueError, match="goals must be"):
            task.set_goals(bad)
    task.set_goals(torch.tensor([1.0, 2.0]))  # one (x, y) for all: z = the goal height
    torch.testing.assert_close(task.goal_w, torch.tensor([[1.0, 2.0, 0.9]] * 2))


# ------------------------------------------------------------------------------------- velocity
def test_velocity_targets_change_on_schedule_and_the_error_counts_after_the_transition():
    cfg = VelocityCfg(change_every_steps=6, transition_steps=2, window_steps=3)
    task = VelocityTask(cfg)
    env = env_of(task, n=3)
    td = env.reset()
    t0 = td["target_vel_w"].clone()
    speed = t0[:, :2].norm(dim=-1)
    assert ((speed >= 0) & (speed <= 2)).all() and (t0[:, 2] == 0).all()
    seen = []
    for s in range(1, 13):
        nxt = hold(env, td)
        td = nxt
        seen.append(nxt["target_vel_w"].clone())
        m = nxt["metrics"]
        in_seg = (s - 1) % 6
        assert bool(m["measuring"][0]) == (in_seg >= 2 and s >= 3)
        assert int(m["segment"][0]) == (s - 1) // 6
        if s < 6:
            torch.testing.assert_close(m["target_speed_mps"], speed)
    assert all(torch.equal(seen[i], t0) for i in range(5))  # steps 1..5: the first target
    assert not torch.equal(seen[5], t0) and torch.equal(seen[5], seen[10])  # new at step 6
    # standing still: the error is about the target speed
    torch.testing.assert_close(
        m["velocity_error_mps"], seen[10][:, :2].norm(dim=-1), atol=0.15, rtol=0
    )


def test_velocity_targets_of_the_wrong_shape_are_refused():
    task = VelocityTask()
    env_of(task, n=2)
    with pytest.raises(ValueError, match="targets must be"):
        task.set_targets(torch.zeros(3, 2))
    task.set_targets(torch.tensor([1.0, 0.5]))
    torch.testing.assert_close(task.target, torch.tensor([[1.0, 0.5, 0.0]] * 2))


# ------------------------------------------------------------------------------------- obstacle
def test_obstacle_spawns_about_2m_away_and_pursues_the_character():
    env = env_of(ObstacleTask(ObstacleCfg(speed_mps=(0.6, 0.6))), n=3)
    td = env.reset()
    root = env.state.body_pos[:, 0, :2]
    d0 = (td["obstacle_pos_w"][:, :2] - root).norm(dim=-1)
    assert ((d0 >= 1.8) & (d0 <= 2.2)).all()
    assert torch.unique(td["obstacle_pos_w"][:, 0]).numel() == 3
    nxt = hold(env, td)
    d1 = nxt["metrics", "obstacle_dist_m"]
    torch.testing.assert_close(d0 - d1, torch.full((3,), 0.6 / 30), atol=5e-3, rtol=0)
    assert torch.allclose(nxt["obstacle_radius_m"], torch.tensor(0.4))


def test_obstacle_collision_and_success_end_the_episode():
    task = ObstacleTask(ObstacleCfg(radius_m=0.3))
    env = env_of(task, n=2)
    td = env.reset()
    root = env.state.body_pos[:, 0]
    far = root[1, :2] + torch.tensor([3.5, 0.0])
    task.set_obstacles(torch.stack((root[0, :2], far)), 0.0)  # on the character / far away
    nxt = hold(env, td)
    m = nxt["metrics"]
    assert m["collided"][0] and not m["success"][0]
    assert m["success"][1] and not m["collided"][1]
    assert nxt["terminated"].all()
    with pytest.raises(ValueError, match="obstacle positions must be"):
        task.set_obstacles(torch.zeros(2, 4), 0.5)


# ---------------------------------------------------------------------------------------- costs
def _window(seconds=2.0, frames=29):
    lib = MotionLib.from_motions([demo_motion("demo/walk", seconds=seconds)])
    ids = torch.zeros(frames, dtype=torch.long)
    st = lib.get_state(ids, torch.arange(frames) / 30.0, heading=torch.full((frames,), 0.7))
    return {k: st[k][None] for k in WINDOW_KEYS}


def test_plan_world_places_canonical_states_back_in_the_world():
    window = _window()
    states = canonical_state(window)  # the window frame of frame 0
    frame = window_frame(window["body_pos"][:, 0, 0], window["body_rot"][:, 0, 0])
    plan = plan_world(states, frame)
    torch.testing.assert_close(plan.root_pos_w, window["body_pos"][:, :, 0], atol=1e-5, rtol=0)
    torch.testing.assert_close(
        plan.root_lin_vel_w, window["body_lin_vel"][:, :, 0], atol=1e-5, rtol=0
    )
    yaw = torch.atan2(plan.facing_w[..., 1], plan.facing_w[..., 0])
    h = heading_angle(window["body_rot"][:, :, 0])
    assert (torch.remainder(yaw - h + math.pi, 2 * math.pi) - math.pi).abs().max() < 1e-4


def _straight_plan(heading: float, speed: float, n: int = 6):
    """Canonical states of a root moving at ``speed`` along ``heading`` from the origin."""
    s = torch.zeros(1, n, STATE_LAYOUT.dim)
    t = torch.arange(1, n + 1) / 30.0
    d = torch.tensor([math.cos(heading), math.sin(heading)])
    terms = STATE_LAYOUT.split(s)
    terms["root_pos"] = torch.cat((t[:, None] * speed * d, torch.full((n, 1), 0.9)), -1)[None]
    q = quat_from_yaw(torch.tensor(heading))
    terms["root_rot"] = quat_to_sixd(q).expand(1, n, 6)
    terms["root_lin_vel"] = torch.cat((speed * d, torch.zeros(1)))[None, None].expand(1, n, 3)
    return plan_world(STATE_LAYOUT.join(terms), WindowFrame.identity((1,)))


def test_goal_cost_rewards_approaching_and_facing_the_goal():
    goal = torch.tensor([[4.0, 0.0, 0.9]])
    toward = goal_cost(_straight_plan(0.0, 1.0), goal)
    away = goal_cost(_straight_plan(math.pi, 1.0), goal)
    side = goal_cost(_straight_plan(math.pi / 2, 0.0), goal, w_pos=0.0)
    assert (toward < away).all()
    torch.testing.assert_close(side, torch.ones_like(side), atol=1e-4, rtol=0)  # 1 - cos 90°
    assert GoalCost()(_straight_plan(0.0, 1.0), [goal]).shape == (1, 6)


def test_velocity_cost_is_zero_at_the_target_and_grows_off_it():
    target = torch.tensor([[0.0, 1.2, 0.0]])
    at = velocity_cost(_straight_plan(math.pi / 2, 1.2), target)
    assert at.abs().max() < 1e-3
    slow = velocity_cost(_straight_plan(math.pi / 2, 0.6), target, w_dir=0, w_facing=0)
    torch.testing.assert_close(slow, torch.full_like(slow, 0.36), atol=1e-3, rtol=0)
    wrong = velocity_cost(_straight_plan(0.0, 1.2), target, w_speed=0, w_facing=0)
    torch.testing.assert_close(wrong, torch.ones_like(wrong), atol=1e-3, rtol=0)
    zero = velocity_cost(_straight_plan(0.0, 0.0), torch.zeros(1, 3))  # no direction at 0 m/s
    assert zero.abs().max() < 1e-2
    assert VelocityCost()(_straight_plan(0.0, 1.0), [target]).shape == (1, 6)


def test_obstacle_cost_is_the_softplus_of_the_clearance():
    plan = _straight_plan(0.0, 0.0)  # the root stays at the origin
    for d in (0.5, 1.5, 4.0):
        obs = torch.tensor([[d, 0.0, 0.4]])
        c = obstacle_cost(plan, obs, torch.tensor([0.4]), margin_m=1.0)
        torch.testing.assert_close(c, torch.full_like(c, math.log1p(math.exp(-(d - 1.4)))))
    near = ObstacleCost()(plan, [torch.tensor([[0.5, 0, 0.4]]), torch.tensor([0.4])])
    far = ObstacleCost()(plan, [torch.tensor([[3.0, 0, 0.4]]), torch.tensor([0.4])])
    assert (near > far).all()


# -------------------------------------------------------------------------------------- quality
def test_floating_and_jerk_follow_their_formulas():
    env = env_of(GoalTask(), n=2)
    env.reset()
    pos, rot = env.state.body_pos.clone(), env.state.body_rot.clone()
    lifted = pos + torch.tensor([0.0, 0.0, 0.1])
    low = lowest_foot_height(lifted, rot).amin(-1)
    torch.testing.assert_close(floating_mm(lifted, rot), 1000 * (low - 0.005).clamp_min(0))
    assert (floating_mm(lifted, rot) > 90).all()
    q = MotionQuality(2, "cpu", dt=0.1)
    q.start(torch.ones(2, dtype=torch.bool), pos, rot)
    a = torch.tensor([1.0, 0.0, 0.0])
    for i in range(1, 7):  # p = a t^3: jerk 6 |a|
        q.update(pos + a * (0.1 * i) ** 3, rot)
    torch.testing.assert_close(q.means()["jerk"], torch.full((2,), 6.0), atol=1e-3, rtol=0)
    q.start(torch.tensor([True, False]), pos, rot)
    assert torch.isnan(q.means()["jerk"][0]) and not torch.isnan(q.means()["jerk"][1])
