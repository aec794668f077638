"""Tracker training (PPO) and evaluation: CPU smoke runs, resume, and clear errors."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from uniphys_rl import config as config_lib
from uniphys_rl.learning.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from uniphys_rl.learning.normalizer import RunningNorm
from uniphys_rl.learning.ppo_tracker import (
    TrackerTrainCfg,
    TrackerTrainer,
    export_tracker,
    load_tracker,
)

REPO = Path(__file__).resolve().parents[1]
TINY = [
    "env.num_envs=2",
    "ppo.horizon=8",
    "ppo.minibatch_size=8",
    "ppo.epochs=1",
    "model.actor_hidden=[32]",
    "model.critic_hidden=[32]",
    "checkpoint_every=1",
]


def _cli(script, *args):
    return subprocess.run(
        [sys.executable, str(REPO / "recipes" / script), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_running_norm_matches_batch_statistics():
    x = (
        torch.randn(1000, 5, dtype=torch.float64)
        * torch.tensor([1.0, 2, 3, 4, 5], dtype=torch.float64)
        + 3
    )
    norm = RunningNorm(5).double()
    for chunk in x.split(137):
        norm.update(chunk)
    assert torch.allclose(norm.mean, x.mean(0), atol=1e-9)
    assert torch.allclose(norm.var, x.var(0, unbiased=False), atol=1e-9)
    assert norm(x).abs().max() <= 5.0


def test_two_iterations_then_resume(tmp_path):
    cfg = config_lib.load(
        TrackerTrainCfg,
        REPO / "recipes" / "tracker.yaml",
        [*TINY, f"out_dir={tmp_path}", "iterations=2"],
    )
    tr = TrackerTrainer(cfg)
    stats = tr.train(progress=False)
    tr.close()
    assert tr.iteration == 2 and tr.frames == 2 * 2 * 8
    for k in ("reward", "episode_length", "success_rate", "loss_objective", "loss_critic", "fps"):
        assert k in stats and stats[k] == stats[k]  # present and not NaN
    ckpt = load_checkpoint(tmp_path / "last.pt", "tracker")
    assert ckpt["iteration"] == 2 and (tmp_path / "config.yaml").is_file()
    assert ckpt["model"]["obs_norm.count"] > 0
    cfg3 = config_lib.from_dict(TrackerTrainCfg, ckpt["config"], ["iterations=3"])
    tr2 = TrackerTrainer(cfg3, resume=tmp_path / "last.pt")
    assert tr2.iteration == 2 and tr2.frames == 32
    assert torch.equal(tr2.model.obs_norm.mean, ckpt["model"]["obs_norm.mean"])
    tr2.train(progress=False)
    tr2.close()
    assert load_checkpoint(tmp_path / "last.pt", "tracker")["iteration"] == 3
    model, _ = load_tracker(tmp_path / "last.pt")
    assert not model.training
    # the shipped form: actor + normaliser only, fp16; same actions to fp16 precision
    small = export_tracker(tmp_path / "last.pt", tmp_path / "small.pt")
    assert small.stat().st_size < 0.6 * (tmp_path / "last.pt").stat().st_size
    model16, ck16 = load_tracker(small)
    assert ck16["actor_only"] and "optim" not in ck16
    td = TensorDict({"proprio": torch.randn(4, 358), "goal": torch.randn(4, 576)}, [4])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a32 = model.actor()(td.clone())["action"]
        a16 = model16.actor()(td.clone())["action"]
    torch.testing.assert_close(a16, a32, atol=2e-3, rtol=0)


def test_cli_train_and_evaluate(tmp_path):
    res = _cli(
        "train_tracker.py", "--iterations", "1", "--out", tmp_path, "--no-tensorboard", *TINY
    )
    assert res.returncode == 0, res.stderr
    out = tmp_path / "eval.json"
    res = _cli(
        "evaluate.py",
        "--stage",
        "tracker",
        "--checkpoint",
        tmp_path / "last.pt",
        "--json",
        out,
        "--num-envs",
        "11",
    )
    assert res.returncode == 0, res.stderr
    data = json.loads(out.read_text())
    for k in ("success_rate", "mpjpe_global_mm", "mpjpe_local_mm", "clips"):
        assert k in data
    assert len(data["clips"]) == 11 and "demo/walk" in res.stdout


def test_clear_errors_before_simulation(tmp_path):
    res = _cli("train_tracker.py", "--motions", tmp_path / "nope", "--out", tmp_path)
    assert (
        res.returncode == 2
        and "no such motion library" in res.stderr
        and "Traceback" not in res.stderr
    )
    res = _cli("train_tracker.py", "ppo.lrr=1", "--out", tmp_path)
    assert res.returncode == 2 and "unknown key ppo.lrr" in res.stderr
    res = _cli("train_tracker.py", "ppo.lr=fast", "--out", tmp_path)
    assert res.returncode == 2 and "ppo.lr must be a number" in res.stderr
    bad = save_checkpoint(
        tmp_path / "other.pt", {"kind": "tracker", "compat": {"proprio_dim": 300}}
    )
    res = _cli("train_tracker.py", "--resume", bad, "--out", tmp_path)
    assert res.returncode == 2 and "proprio_dim" in res.stderr
    res = _cli("evaluate.py", "--stage", "tracker", "--checkpoint", tmp_path / "missing.pt")
    assert res.returncode == 2 and "no such checkpoint" in res.stderr
    with pytest.raises(CheckpointError, match="expected 'tracker'"):
        load_checkpoint(save_checkpoint(tmp_path / "p.pt", {"kind": "pulse"}), "tracker")


def test_hard_negative_weights_follow_failures(tmp_path):
    cfg = config_lib.from_dict(TrackerTrainCfg, {}, [*TINY, f"out_dir={tmp_path}", "iterations=1"])
    tr = TrackerTrainer(cfg)
    from tensordict import TensorDict

    n = tr.lib.num_motions
    ids = torch.arange(n)
    data = TensorDict(
        {
            "next": {
                "done": torch.ones(n, 1, dtype=torch.bool),
                "terminated": (ids == 3)[:, None],
                "metrics": {"motion_id": ids},
            }
        },
        batch_size=[n],
    )
    for _ in range(50):
        tr._update_clip_weights(data)
    w = tr.lib.weights
    assert w[3] == w.max() and w[0] == pytest.approx(cfg.hard_negative.floor)
    tr.close()


def test_residual_tracker_starts_on_the_reference_and_trains(tmp_path):
    from uniphys_rl.character.skeleton import default_skeleton
    from uniphys_rl.envs.humanoid_env import pd_action_map
    from uniphys_rl.learning.tracker import TrackerModel, TrackerModelCfg
    from uniphys_rl.learning.train_pulse import teacher_module

    model = TrackerModel(TrackerModelCfg(actor_hidden=(32,), critic_hidden=(32,), residual=True))
    assert model.actor_in_keys == ["proprio", "goal", "ref_dof"]
    ref = (torch.rand(3, 69) * 2 - 1) * 2.5
    td = TensorDict(
        {"proprio": torch.randn(3, 358), "goal": torch.randn(3, 576), "ref_dof": ref}, [3]
    )
    _, scale = pd_action_map(default_skeleton())
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a = model.actor()(td.clone())["action"]
    # the near-zero initial MLP leaves the action that PD-targets the reference pose
    torch.testing.assert_close(a, ref / scale, atol=0.05, rtol=0)
    assert teacher_module(model).in_keys == ["proprio", "goal", "ref_dof"]
    with pytest.raises(ValueError, match="ref_dof"):
        model.actor_net(td["proprio"], td["goal"])
    # trains, adapts its learning rate to the KL target, exports and reloads as residual
    cfg = config_lib.load(
        TrackerTrainCfg,
        REPO / "recipes" / "tracker.yaml",
        [*TINY, f"out_dir={tmp_path}", "iterations=2", "model.residual=true",
         "ppo.desired_kl=1e-9", "ppo.lr=1e-4", "ppo.lr_min=1e-5"],
    )  # fmt: skip
    tr = TrackerTrainer(cfg)
    stats = tr.train(progress=False)
    tr.close()
    assert stats["lr"] < 1e-4 and stats["lr"] >= 1e-5  # KL far above a 1e-9 target: lowered
    model2, _ = load_tracker(export_tracker(tmp_path / "last.pt", tmp_path / "small.pt"))
    assert model2.cfg.residual and model2.actor_in_keys[-1] == "ref_dof"
    bad = config_lib.load(
        TrackerTrainCfg,
        REPO / "recipes" / "tracker.yaml",
        [*TINY, f"out_dir={tmp_path}", "model.residual=true", "env.knee_scale=3.0"],
    )
    with pytest.raises(config_lib.ConfigError, match="knee_scale"):
        TrackerTrainer(bad)
    with pytest.raises(config_lib.ConfigError, match="desired_kl"):
        TrackerTrainer(
            config_lib.load(
                TrackerTrainCfg,
                REPO / "recipes" / "tracker.yaml",
                [*TINY, f"out_dir={tmp_path}", "ppo.desired_kl=-1"],
            )  # fmt: skip
        )


def test_collected_observations_are_what_the_policy_saw():
    from tensordict.nn import TensorDictModule
    from torchrl.collectors import Collector

    from uniphys_rl.envs import EnvCfg, HumanoidEnv
    from uniphys_rl.motion import MotionLib, demo_motions
    from uniphys_rl.tasks import TrackingTask

    keys = ("proprio", "goal", "ref_dof")

    def policy(*obs):  # zero actions (envs fall and reset at different steps); a copy of the obs
        return (torch.zeros(obs[0].shape[0], 69), *(o.clone() for o in obs))

    env = HumanoidEnv(TrackingTask(MotionLib.from_motions(demo_motions())), EnvCfg(num_envs=3))
    module = TensorDictModule(
        policy, in_keys=list(keys), out_keys=["action", *(f"seen_{k}" for k in keys)]
    )
    collector = Collector(
        env, module, frames_per_batch=120, total_frames=240, auto_register_policy_transforms=False
    )
    for data in collector:
        assert int(data["next", "done"].sum()) >= 2
        # partial resets rewrite the task's reference rows in place: the stored observations
        # (PPO recomputes log-probabilities from them) must still be the ones the policy acted on
        for k in keys:
            assert torch.equal(data[k], data[f"seen_{k}"]), k
    collector.shutdown()


def test_cli_resume_uses_the_checkpoint_config(tmp_path):
    res = _cli(
        "train_tracker.py", "--iterations", "1", "--out", tmp_path, "--no-tensorboard", *TINY,
        "model.residual=true", "model.actor_hidden=[16]",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    # no --recipe: the run's own config (residual, 16 units), overrides on top
    res = _cli(
        "train_tracker.py",
        "--resume",
        tmp_path / "last.pt",
        "--iterations",
        "2",
        "--no-tensorboard",
    )
    assert res.returncode == 0, res.stderr
    ckpt = load_checkpoint(tmp_path / "last.pt", "tracker")
    assert ckpt["iteration"] == 2 and ckpt["config"]["model"]["residual"] is True
    # another network than the checkpoint's: one clear line, no traceback
    res = _cli(
        "train_tracker.py", "--recipe", REPO / "recipes" / "tracker.yaml", "--resume",
        tmp_path / "last.pt", "--out", tmp_path / "other", "--no-tensorboard", *TINY,
    )  # fmt: skip
    assert res.returncode == 2 and "does not match this run's config" in res.stderr
    assert "Traceback" not in res.stderr
