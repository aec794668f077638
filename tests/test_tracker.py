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
