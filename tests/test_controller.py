"""The guided controller: fast sampler vs the plain path, guidance, the actor in the env, prompts,
play and the evaluation suite, on tiny random models (no trained checkpoint needed)."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import pytest
import torch
from tensordict.nn import TensorDictSequential

from uniphys_rl.behavior import Diffusion, UniPhysModelCfg, UniPhysTransformer, schedules
from uniphys_rl.behavior.text import make_text_encoder
from uniphys_rl.behavior_state import WINDOW_KEYS, Normalizer, WindowFrame, canonical_state
from uniphys_rl.control import (
    ControllerCfg,
    ControllerEvalCfg,
    GoalCost,
    GuidanceCfg,
    LossGuidance,
    Models,
    PlanSampler,
    PlayCfg,
    PromptSchedule,
    PromptScheduler,
    UniPhysActor,
    evaluate_controller,
    format_tables,
    make_controller_env,
    run_play,
    task_preset,
)
from uniphys_rl.envs import EnvCfg, HumanoidEnv
from uniphys_rl.learning.pulse import PulseModel, PulseModelCfg
from uniphys_rl.tasks import GoalTask
from uniphys_rl.tasks.free import FreeTask

D, K = 398, 50
TOL = 1e-4  # the cached path against Diffusion.sample: float rounding of reordered matmuls


pytestmark = pytest.mark.usefixtures("one_thread")


def tiny(depth: int = 2, seed: int = 0) -> UniPhysTransformer:
    torch.manual_seed(seed)
    cfg = UniPhysModelCfg(
        width=32, depth=depth, heads=2, ffn=64, dropout=0.0, max_len=32, text_dim=8
    )
    return UniPhysTransformer(cfg).eval()


def unit_norm() -> Normalizer:
    return Normalizer(torch.zeros(D), torch.ones(D))


@pytest.fixture(scope="module")
def pulse() -> PulseModel:
    torch.manual_seed(1)
    return PulseModel(PulseModelCfg.small())


@pytest.fixture(scope="module")
def models(pulse) -> Models:
    return Models(tiny(1), Diffusion(), unit_norm(), make_text_encoder("hash", dim=8), pulse)


# ------------------------------------------------------------------------------ fast sampler
CASES = [("autoregressive", 8), ("pyramid", 28), ("full_sequence", 8), ("trapezoid", 12)]


@pytest.mark.parametrize("name,horizon", CASES)
@pytest.mark.parametrize("lam,text", [(2.5, True), (1.0, True), (1.0, False)])
def test_cached_sampler_equals_the_plain_path(name, horizon, lam, text):
    model, dif = tiny(), Diffusion()
    g = torch.Generator().manual_seed(3)
    hist, cond = torch.randn(3, 4, D, generator=g), torch.randn(3, 8, generator=g)
    x0 = dif.sample_noise((3, horizon, D), generator=g)
    sched = schedules.make_schedule(name, horizon, 5)
    kw = dict(steps=5, stabilization_level=3, guidance_scale=lam)
    c = cond if text else None
    with torch.no_grad():
        fast = PlanSampler(model, dif, **kw).sample(sched, hist, cond=c, x_init=x0)
        ref = dif.sample(model, sched, 5, history=hist, cond=c, guidance_scale=lam,
                         stabilization_level=3, x_init=x0)  # fmt: skip
    assert fast.shape == (3, horizon, D)
    assert (fast - ref).abs().max() < TOL


@pytest.mark.parametrize("mode", ["plain", "mc"])
@pytest.mark.parametrize("name,horizon", [("pyramid", 12), ("autoregressive", 6)])
def test_cached_sampler_equals_the_plain_path_under_loss_guidance(mode, name, horizon):
    model, dif, norm = tiny(), Diffusion(), unit_norm()
    g = torch.Generator().manual_seed(4)
    hist, cond = torch.randn(2, 4, D, generator=g), torch.randn(2, 8, generator=g)
    x0 = dif.sample_noise((2, horizon, D), generator=g)
    frame = WindowFrame(torch.randn(2, 3, generator=g), torch.randn(2, generator=g))
    goal = [torch.tensor([[3.0, 1.0, 0.9], [-2.0, 0.5, 0.9]])]
    guidance = LossGuidance(GoalCost(), GuidanceCfg(mode, 0.5, 3), norm, dif)
    sched = schedules.make_schedule(name, horizon, 5)
    out = []
    for cached in (True, False):
        hook = guidance.hook(frame, goal, torch.Generator().manual_seed(9))
        s = PlanSampler(model, dif, steps=5, stabilization_level=3, guidance_scale=2.5,
                        kv_cache=cached)  # fmt: skip
        out.append(s.sample(sched, hist, cond=cond, guide=hook, x_init=x0))
    unguided = PlanSampler(model, dif, steps=5, stabilization_level=3, guidance_scale=2.5)
    with torch.no_grad():
        free = unguided.sample(sched, hist, cond=cond, x_init=x0)
    assert (out[0] - out[1]).abs().max() < TOL
    assert (out[0] - free).abs().max() > 1e-3  # the guidance did something


def test_dropped_text_samples_the_null_condition():
    model, dif = tiny(), Diffusion()
    g = torch.Generator().manual_seed(5)
    hist, cond = torch.randn(2, 4, D, generator=g), torch.randn(2, 8, generator=g)
    x0 = dif.sample_noise((2, 8, D), generator=g)
    sched = schedules.autoregressive(8, 5)
    drop = torch.tensor([False, True])
    with torch.no_grad():
        for cached in (True, False):
            s = PlanSampler(model, dif, steps=5, stabilization_level=3, guidance_scale=2.5,
                            kv_cache=cached)  # fmt: skip
            mixed = s.sample(sched, hist, cond=cond, drop_cond=drop, x_init=x0)
            null = s.sample(sched, hist[1:], x_init=x0[1:])
            with_text = s.sample(sched, hist[:1], cond=cond[:1], x_init=x0[:1])
            assert (mixed[1:] - null).abs().max() < TOL
            assert (mixed[:1] - with_text).abs().max() < TOL


# ------------------------------------------------------------------------------------ guidance
@pytest.mark.parametrize("mode", ["plain", "mc"])
def test_guidance_step_lowers_the_cost(mode):
    """With x0 = x_k (an identity predictor) the hook is a gradient step on the cost."""
    dif, norm = Diffusion(), Normalizer(torch.randn(D) * 0.1, torch.rand(D) + 0.5)
    g = LossGuidance(GoalCost(), GuidanceCfg(mode, 0.02, 16), norm, dif)
    frame = WindowFrame.identity((4,))
    goal = [torch.tensor([[4.0, 0.0, 0.9]]).expand(4, 3)]
    x_k = torch.randn(4, 8, D, requires_grad=True)
    before = g.plan_cost(x_k.detach(), frame, goal)
    after = g.plan_cost(g.hook(frame, goal)(x_k * 1.0, x_k, torch.full((8,), 2)), frame, goal)
    assert (after < before).all()


def test_best_of_n_keeps_the_cheapest_plan():
    dif, norm = Diffusion(), unit_norm()
    g = LossGuidance(GoalCost(), GuidanceCfg("best_of_n", 1.0, 3), norm, dif)
    b = 2
    frame = WindowFrame.identity((3 * b,))
    goal = [torch.tensor([[2.0, 0.0, 0.9]]).expand(3 * b, 3)]
    plans = torch.zeros(3 * b, 4, D)
    plans[:, :, 32 + 2] = 0.9  # root height; the root x of plan i of env e is i + e
    for i in range(3):
        for e in range(b):
            plans[i * b + e, :, 32] = float(i + e)
    best, cost = g.select_best(plans, frame, goal)
    assert best[0, 0, 32] == 2.0 and best[1, 0, 32] == 2.0  # the root x closest to 2
    assert torch.allclose(cost, g.plan_cost(best, WindowFrame.identity((b,)), [goal[0][:b]]))


# ------------------------------------------------------------------------------- actor in env
def make_actor(pulse, cfg=None, **kw):
    cfg = cfg or replace(task_preset("text"), horizon=6, execute=3, warmup_steps=2)
    return UniPhysActor(tiny(1), Diffusion(), unit_norm(), cfg, prior=pulse, **kw)


def free_env(n=2, episode_length=7, task=None):
    return HumanoidEnv(
        task or FreeTask(),
        EnvCfg(num_envs=n, observe_sim_state=True, episode_length=episode_length),
    )


def test_actor_keeps_its_state_in_the_tensordict_through_partial_resets(pulse):
    actor = make_actor(pulse)
    env = make_controller_env(free_env(), pulse, actor)
    with torch.no_grad():
        td = env.rollout(20, actor, break_when_any_done=False)
    assert td["z"].shape == (2, 20, 32)
    # clock: plans at calls 2, 5, 8, ... (warmup 2, T_a 3)
    assert actor.num_plans == len(range(2, 20, 3))
    init = td["is_init"][..., 0]
    assert init[:, 0].all() and init[:, 7].all() and init[:, 14].all()
    plan_z = td["next", "uniphys", "plan_z"]  # the plan in force after each call
    prior_mu = pulse.prior_dist(td["proprio"])[0]
    ps = [3, 3]  # expected next plan index per env (3 = T_a: none left)
    for t in range(20):
        if t >= 2 and (t - 2) % 3 == 0:
            ps = [0, 0]
        for e in range(2):
            if init[e, t] and not (t >= 2 and (t - 2) % 3 == 0):
                ps[e] = 3
            want = plan_z[e, t, ps[e]] if ps[e] < 3 else prior_mu[e, t]
            torch.testing.assert_close(td["z"][e, t], want)
            ps[e] = min(ps[e] + 1, 3)
        assert td["next", "uniphys", "plan_step"][:, t].tolist() == ps
    # a reset env restarts its history: the frame repeated h + 1 times
    hist = td["next", "uniphys", "hist_body_pos"][:, 7]
    assert torch.equal(hist, td["sim", "body_pos"][:, 7, None].expand_as(hist))


def test_history_tokens_are_the_datasets_tokens(pulse):
    """Inference tokens = cat(z_t, canonical_state(frames)[t + 1]) with the window's first frame
    as the canonical frame: the dataset builder's convention."""
    actor = make_actor(pulse)
    env = make_controller_env(free_env(episode_length=100), pulse, actor)
    with torch.no_grad():
        td = env.rollout(9, actor, break_when_any_done=False)
    h = actor.cfg.history
    last = td[:, -1]
    st = {k: last["next", "uniphys", k] for k in actor._state_shapes()}
    # the actor's next call pushes frame 9 and z_8: emulate it
    frames = {k: torch.cat((td["sim", k], td["next", "sim", k][:, -1:]), 1) for k in WINDOW_KEYS}
    for k in WINDOW_KEYS:
        st[f"hist_{k}"] = frames[k][:, -(h + 1) :]
    st["hist_z"] = td["z"][:, -h:]
    tokens, _ = actor.history_tokens(st)
    window = {k: v[:, -(h + 1) :] for k, v in frames.items()}
    expect = torch.cat((td["z"][:, -h:], canonical_state(window)[:, 1:]), -1)
    torch.testing.assert_close(tokens, expect, atol=1e-5, rtol=1e-5)
    # and the state the actor carried equals those frames
    torch.testing.assert_close(
        last["next", "uniphys", "hist_body_pos"], frames["body_pos"][:, -(h + 2) : -1]
    )


def test_actor_flattens_batch_dims(pulse):
    actor = make_actor(pulse, warmup="mean")
    env = make_controller_env(free_env(n=4), pulse, actor)
    td = env.reset()
    with torch.no_grad():
        flat = actor(td.clone())["z"]
        actor.reset_clock()
        nested = actor(td.clone().reshape(2, 2))["z"]
    assert nested.shape == (2, 2, 32)
    torch.testing.assert_close(nested.reshape(4, 32), flat)


def test_guided_actor_runs_every_mode(pulse):
    for mode in ("plain", "mc", "best_of_n"):
        cfg = replace(
            task_preset("goal"), horizon=10, execute=4, warmup_steps=1,
            guidance=GuidanceCfg(mode, 5.0, 2),
        )  # fmt: skip
        actor = make_actor(pulse, cfg, cost=GoalCost())
        env = make_controller_env(free_env(task=GoalTask(), episode_length=30), pulse, actor)
        with torch.no_grad():
            td = env.rollout(6, actor, break_when_any_done=False)
        cost = td["next", "uniphys", "plan_cost"][:, -1]
        assert torch.isfinite(cost).all() and (cost > 0).all()
        path = td["next", "uniphys", "plan_root_pos_w"][:, -1]
        assert path.shape == (2, 10, 3) and torch.isfinite(path).all()


def test_controller_refuses_what_does_not_match(pulse):
    model, dif = tiny(1), Diffusion()
    with pytest.raises(ValueError, match="normaliser"):
        UniPhysActor(model, dif, Normalizer(torch.zeros(10), torch.ones(10)), prior=pulse)
    with pytest.raises(ValueError, match="max_len"):
        UniPhysActor(model, dif, unit_norm(), replace(task_preset("goal"), horizon=29), prior=pulse)
    with pytest.raises(ValueError, match="needs a task cost"):
        UniPhysActor(model, dif, unit_norm(), task_preset("goal"), prior=pulse)
    with pytest.raises(ValueError, match="prior"):
        UniPhysActor(model, dif, unit_norm())
    with pytest.raises(ValueError, match="z is 16-d"):
        UniPhysActor(model, dif, unit_norm(), prior=PulseModel(PulseModelCfg.small(z_dim=16)))
    actor = make_actor(pulse)
    with pytest.raises(ValueError, match="observe_sim_state"):
        make_controller_env(HumanoidEnv(FreeTask(), EnvCfg(num_envs=2)), pulse, actor)
    other = PulseModel(PulseModelCfg.small(z_dim=16))
    with pytest.raises(ValueError, match="16-d"):
        make_controller_env(free_env(), other, actor)
    guided = make_actor(pulse, replace(task_preset("goal"), horizon=8), cost=GoalCost())
    with pytest.raises(ValueError, match="goal_pos_w"):
        make_controller_env(free_env(), pulse, guided)  # a goal cost in a task without goals
    texted = make_actor(pulse, text=True)
    sched = PromptScheduler(make_text_encoder("hash", dim=5), PromptSchedule.constant("walk"))
    env = make_controller_env(free_env(), pulse, sched, texted)
    with pytest.raises(ValueError, match="text embeddings are 5-d"):
        env.rollout(3, TensorDictSequential(sched, texted))


# ----------------------------------------------------------------------------------- prompts
def test_prompt_schedules_parse_and_refuse():
    s = PromptSchedule.parse("walk:0, jog:150 ,turn left:300")
    assert s.starts == (0, 150, 300) and s.prompts == ("walk", "jog", "turn left")
    assert PromptSchedule.parse("wave the hand").prompts == ("wave the hand",)
    for bad, msg in [("", "empty"), ("walk:0,:10", "empty"), ("walk:0,jog:x", "not an integer"),
                     ("walk:10,jog:5", "increasing"), ("walk,jog", "no start step")]:  # fmt: skip
        with pytest.raises(ValueError, match=msg):
            PromptSchedule.parse(bad)


def test_prompt_scheduler_follows_each_envs_clock(pulse):
    enc = make_text_encoder("hash", dim=8)
    sched = PromptScheduler(enc, PromptSchedule.parse("walk:0,jog:4"))
    actor = make_actor(pulse, text=True)
    env = make_controller_env(free_env(episode_length=6), pulse, sched, actor)
    policy = TensorDictSequential(sched, actor)
    with torch.no_grad():
        td = env.rollout(9, policy, break_when_any_done=False)
    walk, jog = sched.prompts.index("walk"), sched.prompts.index("jog")
    expect = torch.tensor([walk] * 4 + [jog] * 2 + [walk] * 3)  # reset at step 6
    assert torch.equal(td["prompt_id"][0], expect)
    torch.testing.assert_close(td["text_emb"][0, 0], enc.encode(["walk"])[0])
    assert td["has_text"].all()
    pid = sched.set_prompt("turn left", env_ids=[1])
    with torch.no_grad():
        td2 = env.rollout(2, policy, break_when_any_done=False)
    assert (td2["prompt_id"][1] == pid).all() and (td2["prompt_id"][0] != pid).all()
    with pytest.raises(ValueError, match="empty"):
        sched.set_prompt("  ")


# -------------------------------------------------------------------------------- play, eval
def small_play(task: str, **kw) -> PlayCfg:
    cfg = PlayCfg(task=task, episodes=3, num_envs=2, width=96, height=72, **kw)
    return replace(cfg, **{task: replace(getattr(cfg, task), episode_steps=12)})


def test_run_play_writes_metrics_and_a_video(models, tmp_path):
    video = tmp_path / "goal.mp4"
    res = run_play(small_play("goal", video=str(video), video_steps=20), models)
    for key in ("task", "episodes", "success_rate", "mean_episode_length", "floating_mm",
                "jerk", "fps", "per_episode"):  # fmt: skip
        assert key in res
    assert res["task"] == "goal" and res["episodes"] == 3 and len(res["per_episode"]) == 3
    assert [e["episode"] for e in res["per_episode"]] == [0, 1, 2]
    assert {e["env"] for e in res["per_episode"]} == {0, 1}
    assert all(e["length"] == 12 for e in res["per_episode"])  # no fall, no success: the limit
    assert 0.0 <= res["success_rate"] <= 1.0 and res["fps"] > 0
    assert video.stat().st_size > 1000
    json.dumps(res)
    text = run_play(replace(small_play("text"), text=replace(small_play("text").text,
                                                            prompts="walk:0,jog:6")), models)  # fmt: skip
    assert text["success_rate"] is None and text["prompts"] == "walk:0,jog:6"


def test_run_play_gives_each_env_its_own_goal(models):
    from uniphys_rl.control.play import build_play

    play = build_play(replace(small_play("goal"), num_envs=3), models)
    td = play.env.reset()
    goals = td["goal_pos_w"]
    assert goals.shape == (3, 3) and torch.allclose(goals[:, 2], torch.tensor(0.9))
    d = goals[:, :2].norm(dim=-1)
    assert ((d >= 1.0) & (d <= 2.0)).all() and torch.unique(goals[:, 0]).numel() == 3
    fixed = build_play(replace(small_play("goal"), goal=replace(small_play("goal").goal,
                                                                  goal=(2.0, -1.0))), models)  # fmt: skip
    torch.testing.assert_close(fixed.env.reset()["goal_pos_w"][0], torch.tensor([2.0, -1.0, 0.9]))


def test_evaluation_quick_suite_runs_every_part(models):
    cfg = replace(ControllerEvalCfg.quick(), robust_steps=8, goal_steps=8, obstacle_steps=8,
                  text_steps=8, fps_steps=6, velocity_steps=12, velocity_change_steps=6,
                  velocity_transition_steps=1)  # fmt: skip
    res = evaluate_controller(cfg, models)
    assert len(res["robustness"]) == 6
    assert {(r["schedule"], r["stabilization_level"]) for r in res["robustness"]} == {
        (s, n) for s in ("full_sequence", "pyramid", "autoregressive") for n in (3, 0)
    }
    assert set(res["goal"]) == {"walk_near", "walk_far", "jog"}
    assert res["obstacle"]["episodes"] == 2 and "collision_rate" in res["obstacle"]
    assert set(res["fps_batch1"]) == {"full_sequence", "pyramid", "autoregressive"}
    table = format_tables(res)
    assert "Autoregressive" in table and "[walk]-far" in table and "Formulas" in table
    json.dumps(res)


def _play_recipe():
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "play_recipe", Path(__file__).resolve().parents[1] / "recipes" / "play.py"
    )
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    return recipe


def test_play_recipe_overrides_keep_the_task_preset():
    recipe = _play_recipe()
    argv = ["--task", "goal", "--prompt", "jog", "--goal", "3,1", "--episodes", "4",
            "goal.controller.guidance.samples=3", "goal.controller.horizon=20"]  # fmt: skip
    cfg = recipe.build_cfg(recipe.parser().parse_args(argv))
    c = cfg.goal.controller
    assert (c.horizon, c.schedule, c.stabilization_level) == (20, "pyramid", 5)
    assert c.guidance == GuidanceCfg("mc", 15.0, 3)
    assert cfg.goal.prompt == "jog" and cfg.goal.goal == (3.0, 1.0) and cfg.episodes == 4
    assert cfg.obstacle.controller.guidance == GuidanceCfg("mc", 100.0, 5)


def test_play_recipe_errors_name_the_problem(capsys):
    recipe = _play_recipe()
    cases = [
        (["--task", "dance"], "unknown task 'dance'"),
        (["--task", "text", "--prompts", "walk:0,:30"], "empty prompt"),
        (["--task", "goal", "--goal", "1,2,3,4"], "'x,y' or 'x,y,z'"),
        (["--task", "goal", "goal.goal=[1]"], "a goal is (x, y) or (x, y, z)"),
        (["--task", "goal", "goal.controller.horizn=3"], "unknown key goal.controller.horizn"),
    ]
    for argv, msg in cases:
        assert recipe.main(argv) == 2
        assert msg in capsys.readouterr().err


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("name,horizon", [("pyramid", 28), ("autoregressive", 8)])
def test_fast_paths_equal_the_plain_path_on_cuda(name, horizon):
    torch.backends.cuda.matmul.allow_tf32 = False
    model, dif = tiny().cuda(), Diffusion().cuda()
    g = torch.Generator(device="cuda").manual_seed(0)
    hist = torch.randn(64, 4, D, device="cuda", generator=g)
    cond = torch.randn(64, 8, device="cuda", generator=g)
    sched = schedules.make_schedule(name, horizon, 5)
    kw = dict(steps=5, stabilization_level=3, guidance_scale=2.5)
    graphed = PlanSampler(model, dif, cuda_graph=True, **kw)
    with torch.no_grad():
        for _ in range(2):  # the second call replays the captured graph with new inputs
            x0 = dif.sample_noise((64, horizon, D), device="cuda", generator=g)
            ref = dif.sample(model, sched, 5, history=hist, cond=cond, guidance_scale=2.5,
                             stabilization_level=3, x_init=x0)  # fmt: skip
            fast = PlanSampler(model, dif, **kw).sample(sched, hist, cond=cond, x_init=x0)
            replay = graphed.sample(sched, hist, cond=cond, x_init=x0)
            assert (fast - ref).abs().max() < 1e-3  # fused attention kernels differ
            assert (replay - fast).abs().max() < 1e-5
            hist = hist + 0.1
    assert len(graphed._graphs) == 1


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_actor_runs_on_cuda():
    model, pulse = tiny(1).cuda(), PulseModel(PulseModelCfg.small()).cuda()
    cfg = replace(task_preset("text"), horizon=6, execute=3, warmup_steps=2)
    actor = UniPhysActor(model, Diffusion(), unit_norm(), cfg, prior=pulse, device="cuda")
    env = make_controller_env(
        HumanoidEnv(FreeTask(), EnvCfg(num_envs=4, device="cuda", observe_sim_state=True,
                                       episode_length=7)),
        pulse, actor,
    )  # fmt: skip
    with torch.no_grad():
        td = env.rollout(12, actor, break_when_any_done=False)
    assert td["z"].is_cuda and torch.isfinite(td["z"]).all()


def test_controller_cfg_validates():
    with pytest.raises(ValueError, match="execute T_a"):
        ControllerCfg(horizon=4, execute=5)
    with pytest.raises(ValueError, match="unknown schedule"):
        ControllerCfg(schedule="zigzag")
    with pytest.raises(ValueError, match="unknown guidance mode"):
        GuidanceCfg("magic")
    with pytest.raises(ValueError, match="unknown task"):
        task_preset("dance")
    assert task_preset("goal").guidance == GuidanceCfg("mc", 15.0, 5)
    assert math.isclose(task_preset("text").guidance_scale, 2.5)


def _save_checkpoints(tmp_path, pulse_z: int = 32, skeleton: str | None = None):
    from uniphys_rl import config as config_lib
    from uniphys_rl.behavior.checkpoint import UniPhysBundle, save_uniphys
    from uniphys_rl.learning.checkpoint import save_checkpoint

    schema = {} if skeleton is None else {"skeleton": skeleton}
    bundle = UniPhysBundle(tiny(1), Diffusion(), unit_norm(), "hash", schema=schema)
    up = save_uniphys(tmp_path / "uniphys.pt", bundle)
    torch.manual_seed(2)
    p = PulseModel(PulseModelCfg.small(z_dim=pulse_z))
    pp = save_checkpoint(
        tmp_path / "pulse.pt",
        {"kind": "pulse", "compat": p.compat, "model_cfg": config_lib.to_dict(p.cfg),
         "model": p.state_dict(), "config": {}},
    )  # fmt: skip
    return str(up), str(pp)


def test_play_loads_checkpoints_and_refuses_mismatches(tmp_path):
    from uniphys_rl.learning.checkpoint import CheckpointError

    up, pp = _save_checkpoints(tmp_path)
    res = run_play(replace(small_play("text"), uniphys=up, pulse=pp, episodes=2))
    assert res["episodes"] == 2 and res["fps"] > 0
    actor = UniPhysActor.from_checkpoint(up, prior=PulseModel(PulseModelCfg.small()))
    assert actor.z_dim == 32
    (tmp_path / "bad").mkdir()
    up_bad, pp_bad = _save_checkpoints(tmp_path / "bad", pulse_z=16, skeleton="robot")
    with pytest.raises(CheckpointError, match="skeleton"):
        run_play(replace(small_play("text"), uniphys=up_bad, pulse=pp))
    with pytest.raises(CheckpointError, match="z_dim"):
        run_play(replace(small_play("text"), uniphys=up, pulse=pp_bad))


def test_interactive_prompts_come_from_stdin(models, monkeypatch, capsys):
    import io

    monkeypatch.setattr("sys.stdin", io.StringIO("jog forward\nquit\n"))
    cfg = replace(small_play("text", interactive=True), episodes=50)
    res = run_play(replace(cfg, text=replace(cfg.text, episode_steps=10_000)), models)
    out = capsys.readouterr().out
    assert "prompt: jog forward" in out
    assert res["stopped"] and res["env_steps"] < 10_000


def test_a_torchrl_collector_carries_the_actor_state(pulse):
    from torchrl.collectors import Collector

    actor = make_actor(pulse)
    env = make_controller_env(free_env(episode_length=9), pulse, actor)
    collector = Collector(env, actor, frames_per_batch=2 * 12, total_frames=2 * 24)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    b = batches[1]  # the second batch continues the first: state carried between them
    assert b["z"].shape == (2, 12, 32) and torch.isfinite(b["z"]).all()
    step = b["uniphys", "plan_step"]
    nxt = b["next", "uniphys", "plan_step"]
    carried = ~b["is_init"][:, 1:, 0]  # a reset step starts from the primer's defaults instead
    assert carried.any() and (~carried).any()
    assert torch.equal(step[:, 1:][carried], nxt[:, :-1][carried])  # "next" state -> the root
    assert actor.num_plans == len(range(2, 24, 3))  # 24 steps: plans at 2, 5, ..., 23
