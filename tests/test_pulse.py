"""PULSE latent action space: model structure, losses, distillation smoke run + resume, latent env,
compatibility errors, evaluation. CPU only; the teacher is a randomly initialised tracker."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from uniphys_rl import config as config_lib
from uniphys_rl.envs import EnvCfg, HumanoidEnv
from uniphys_rl.envs.latent import make_latent_env
from uniphys_rl.learning.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from uniphys_rl.learning.eval_pulse import evaluate_latent_tracking, evaluate_prior
from uniphys_rl.learning.ppo_tracker import TrackerTrainCfg, tracker_compat
from uniphys_rl.learning.pulse import (
    ENCODER_KEYS,
    PulseModel,
    PulseModelCfg,
    ar1_smoothness,
    export_pulse,
    gaussian_kl,
    load_pulse,
)
from uniphys_rl.learning.tracker import TrackerModel
from uniphys_rl.learning.train_pulse import PulseTrainCfg, PulseTrainer
from uniphys_rl.motion import MotionLib, demo_motions
from uniphys_rl.tasks import TrackingTask
from uniphys_rl.tasks.free import FreeTask, fallen

REPO = Path(__file__).resolve().parents[1]
SMALL = PulseModelCfg.small()
TINY = [
    "env.num_envs=2",
    "horizon=8",
    "epochs=1",
    "num_minibatches=2",
    "model.encoder_hidden=[32]",
    "model.prior_hidden=[32]",
    "model.decoder_hidden=[64]",
    "checkpoint_every=1",
]


def _obs(n=3, t=None):
    shape = (n,) if t is None else (n, t)
    return TensorDict(
        {"proprio": torch.randn(*shape, 358), "goal": torch.randn(*shape, 576)}, list(shape)
    )


@pytest.fixture(scope="module")
def teacher_ckpt(tmp_path_factory) -> Path:
    """A randomly initialised tracker with non-trivial observation statistics."""
    cfg = config_lib.from_dict(
        TrackerTrainCfg, {}, ["model.actor_hidden=[32]", "model.critic_hidden=[32]"]
    )
    model = TrackerModel(cfg.model)
    model.obs_norm.update(torch.randn(64, 934) * 2 + 1)
    path = tmp_path_factory.mktemp("teacher") / "last.pt"
    save_checkpoint(
        path,
        {
            "kind": "tracker",
            "compat": tracker_compat(),
            "config": config_lib.to_dict(cfg),
            "model": model.state_dict(),
        },
    )
    return path


@pytest.fixture(scope="module")
def demo2():
    return MotionLib.from_motions(demo_motions()[:2])


# ---------------------------------------------------------------------- model
def test_keys_and_shapes():
    model = PulseModel(SMALL)
    td = model.encoder()(_obs(3))
    for k in ENCODER_KEYS:
        assert td[k].shape == (3, 32), k
    assert model.decoder()(td)["action"].shape == (3, 69)
    seq = model.latent_policy()(_obs(2, 5))  # (N, T) batches work too
    assert seq["action"].shape == (2, 5, 69) and seq["z"].shape == (2, 5, 32)
    pr = model.prior()(_obs(3).exclude("goal"))
    assert pr["z"].shape == (3, 32) and "z_mu" not in pr.keys()


def test_z_follows_exploration_type():
    model = PulseModel(SMALL)
    td = _obs(4)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = model.encoder()(td.clone())
    assert torch.equal(out["z"], out["z_mu"])
    with set_exploration_type(ExplorationType.RANDOM):
        out = model.encoder()(td.clone())
    assert not torch.allclose(out["z"], out["z_mu"])
    out = model.prior(sample=True)(td.clone())
    assert not torch.allclose(out["z"], out["prior_mu"])


def test_encoder_is_a_residual_on_the_prior():
    model = PulseModel(SMALL)
    td = _obs(4)
    z_mu, _, prior_mu, _ = model.encode(td["proprio"], td["goal"])
    mu_e = z_mu - prior_mu
    with torch.no_grad():  # move the prior: the encoder mean moves with it by the same amount
        model.prior_net.net[-1].bias[:32] += 1.5
    z_mu2, _, prior_mu2, _ = model.encode(td["proprio"], td["goal"])
    assert torch.allclose(prior_mu2, prior_mu + 1.5, atol=1e-6)
    assert torch.allclose(z_mu2 - prior_mu2, mu_e, atol=1e-6)
    with torch.no_grad():  # no residual: q's mean is p's
        model.encoder_net.net[-1].weight[:32].zero_()
        model.encoder_net.net[-1].bias[:32].zero_()
    z_mu3, _, prior_mu3, _ = model.encode(td["proprio"], td["goal"])
    assert torch.equal(z_mu3, prior_mu3)


def test_logvar_is_clamped():
    model = PulseModel(SMALL)
    td = _obs(4)
    for bias, bound in ((100.0, 2.0), (-100.0, -5.0)):
        with torch.no_grad():
            model.encoder_net.net[-1].bias[32:] = bias
            model.prior_net.net[-1].bias[32:] = bias
        _, lv, _, plv = model.encode(td["proprio"], td["goal"])
        assert torch.all(lv == bound) and torch.all(plv == bound)


def test_kl():
    mu, lv = torch.randn(5, 32), torch.randn(5, 32).clamp(-5, 2)
    assert gaussian_kl(mu, lv, mu, lv).abs().max() < 1e-6
    mu2, lv2 = torch.randn(5, 32), torch.randn(5, 32)
    q = torch.distributions.Normal(mu, (0.5 * lv).exp())
    p = torch.distributions.Normal(mu2, (0.5 * lv2).exp())
    ref = torch.distributions.kl_divergence(q, p)
    assert torch.allclose(gaussian_kl(mu, lv, mu2, lv2), ref, atol=1e-5)


def test_ar1_masks_across_resets():
    mu = torch.zeros(1, 4, 2)
    mu[0, :2] = 1.0
    mu[0, 2:] = 50.0  # a new episode starts at t = 2: the jump must not count
    cont = torch.tensor([[True, False, True]])
    rho = 0.99
    want = ((1 - rho) ** 2 + (50 - 50 * rho) ** 2) / 2
    assert ar1_smoothness(mu, cont, rho).item() == pytest.approx(want)
    assert ar1_smoothness(mu, torch.ones(1, 3, dtype=torch.bool), rho) > 100
    assert ar1_smoothness(mu, torch.zeros(1, 3, dtype=torch.bool), rho) == 0


# ---------------------------------------------------------------------- distillation
def test_two_iterations_then_resume(tmp_path, teacher_ckpt):
    cfg = config_lib.load(
        PulseTrainCfg,
        REPO / "recipes" / "pulse.yaml",
        [*TINY, f"teacher={teacher_ckpt}", f"out_dir={tmp_path}", "iterations=2"],
    )
    tr = PulseTrainer(cfg)
    teacher_mean = tr.teacher.obs_norm.mean
    assert torch.equal(tr.model.proprio_norm.mean, teacher_mean[:358])
    assert torch.equal(tr.model.goal_norm.mean, teacher_mean[358:])
    stats = tr.train(progress=False)
    tr.close()
    assert tr.iteration == 2 and tr.frames == 2 * 2 * 8
    for k in ("loss_action", "loss_kl", "loss_ar1", "beta", "episode_length", "fps"):
        assert k in stats and stats[k] == stats[k], k  # present and not NaN
    assert stats["beta"] == pytest.approx(0.001)  # the last iteration of the anneal
    ckpt = load_checkpoint(tmp_path / "last.pt", "pulse")
    assert ckpt["iteration"] == 2 and (tmp_path / "config.yaml").is_file()
    assert ckpt["compat"]["z_dim"] == 32 and ckpt["compat"]["skeleton"] == "smpl_neutral"
    assert ckpt["optim"]["state"], "the optimiser state is saved"
    cfg3 = config_lib.from_dict(PulseTrainCfg, ckpt["config"], ["iterations=3"])
    tr2 = PulseTrainer(cfg3, resume=tmp_path / "last.pt")
    assert tr2.iteration == 2 and tr2.frames == 32
    w = "decoder_net.0.weight"
    assert torch.equal(tr2.model.state_dict()[w], ckpt["model"][w])
    tr2.train(progress=False)
    tr2.close()
    assert load_checkpoint(tmp_path / "last.pt", "pulse")["iteration"] == 3
    model, _ = load_pulse(tmp_path / "last.pt", z_dim=32)
    assert not model.training and not any(p.requires_grad for p in model.parameters())
    small = export_pulse(tmp_path / "last.pt", tmp_path / "small.pt")
    assert small.stat().st_size < (tmp_path / "last.pt").stat().st_size
    half, _ = load_pulse(small)
    td = _obs(2)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a, b = model.latent_policy()(td.clone())["action"], half.latent_policy()(td)["action"]
    assert torch.allclose(a, b, atol=1e-2)


def test_distillation_fits_the_teacher_on_a_fixed_batch(tmp_path, teacher_ckpt):
    from uniphys_rl.learning.ppo_tracker import load_tracker

    teacher, _ = load_tracker(teacher_ckpt)
    torch.manual_seed(0)
    torch.nn.init.normal_(teacher.actor_net.net[-1].weight, std=0.05)  # non-trivial labels
    cfg = config_lib.from_dict(PulseTrainCfg, {}, [*TINY, f"out_dir={tmp_path}"])
    tr = PulseTrainer(cfg, teacher=teacher)
    data = next(iter(tr.collector))
    assert data["teacher_action"].shape == data["action"].shape == (2, 8, 69)
    before = {k: v.clone() for k, v in tr.model.state_dict().items()}
    first = tr._learn(data)
    for part in ("encoder_net", "prior_net", "decoder_net"):  # gradients reach all three
        k = f"{part}.net.0.weight" if part != "decoder_net" else "decoder_net.0.weight"
        assert not torch.equal(before[k], tr.model.state_dict()[k]), part
    for _ in range(40):
        last = tr._learn(data)
    tr.close()
    assert last["loss_action"] < 0.2 * first["loss_action"]


def test_bad_settings_fail_clearly(tmp_path, teacher_ckpt):
    cfg = config_lib.from_dict(
        PulseTrainCfg, {}, [*TINY, f"teacher={teacher_ckpt}", "act_with=greedy"]
    )
    with pytest.raises(config_lib.ConfigError, match="act_with"):
        PulseTrainer(cfg)
    cfg = config_lib.from_dict(
        PulseTrainCfg, {}, [*TINY, f"teacher={teacher_ckpt}", "env.knee_scale=3.0"]
    )
    with pytest.raises(CheckpointError, match="knee_scale"):
        PulseTrainer(cfg)
    cfg = config_lib.from_dict(PulseTrainCfg, {}, [*TINY, f"teacher={tmp_path / 'none.pt'}"])
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        PulseTrainer(cfg)


# ---------------------------------------------------------------------- latent env
def test_latent_env_specs_and_decoding(demo2):
    model = PulseModel(SMALL)
    env = make_latent_env(HumanoidEnv(TrackingTask(demo2), EnvCfg(num_envs=2)), model)
    check_env_specs(env)
    spec = env.full_action_spec["z"]
    assert spec.shape == (2, 32) and type(spec).__name__.startswith("Unbounded")
    assert "action" not in env.full_action_spec.keys()
    td = env.reset()
    td["z"] = torch.randn(2, 32)
    sent = {}
    base_step = env.base_env._step

    def spy(t):
        sent["action"] = t["action"].clone()
        return base_step(t)

    env.base_env._step = spy
    want = model.decode(td["proprio"], td["z"])
    env.step(td)
    assert torch.allclose(sent["action"], want)  # decoded from the live proprioception
    # the encoder drives it directly (its "z" is the env's action)
    out = env.rollout(3, model.encoder(), break_when_any_done=False)
    assert out["z"].shape == (2, 3, 32)


def test_latent_env_warp_cpu():
    pytest.importorskip("mujoco_warp")
    model = PulseModel(SMALL)
    env = make_latent_env(
        HumanoidEnv(FreeTask(), EnvCfg(num_envs=2, backend="warp", device="cpu")), model
    )
    check_env_specs(env)


def test_mismatched_decoder_is_refused(tmp_path, demo2):
    with pytest.raises(ValueError, match="proprioception"):
        make_latent_env(
            HumanoidEnv(FreeTask(), EnvCfg(num_envs=2)),
            PulseModel(PulseModelCfg.small(proprio_dim=300)),
        )
    with pytest.raises(ValueError, match="skeleton"):
        make_latent_env(
            HumanoidEnv(FreeTask(), EnvCfg(num_envs=2)), PulseModel(SMALL, skeleton_name="robot")
        )
    model = PulseModel(SMALL)
    good = {
        "kind": "pulse",
        "compat": model.compat,
        "model_cfg": config_lib.to_dict(SMALL),
        "model": model.state_dict(),
    }
    load_pulse(save_checkpoint(tmp_path / "good.pt", good))
    for key, value in (("skeleton", "robot"), ("proprio_dim", 300), ("action_dim", 28)):
        bad = save_checkpoint(
            tmp_path / f"{key}.pt", {**good, "compat": {**model.compat, key: value}}
        )
        with pytest.raises(CheckpointError, match=f"made for {key} = {value!r}"):
            load_pulse(bad)
    with pytest.raises(CheckpointError, match="z_dim"):
        load_pulse(tmp_path / "good.pt", z_dim=16)
    no_compat = save_checkpoint(tmp_path / "old.pt", {**good, "compat": {}})
    with pytest.raises(CheckpointError, match="records no skeleton"):
        load_pulse(no_compat)


# ---------------------------------------------------------------------- free task + evaluation
def test_fall_rule():
    pos = torch.zeros(2, 24, 3)
    pos[..., 2] = 0.5
    contact = torch.zeros(2, 24, dtype=torch.bool)
    non_foot = torch.tensor([0, 1, 2, 3, 4, 5])
    pos[0, 3, 2] = 0.1
    contact[1, 7] = True  # a foot on the floor is no fall
    assert fallen(pos, contact, non_foot).tolist() == [True, False]
    contact[1, 2] = True
    assert fallen(pos, contact, non_foot).tolist() == [True, True]


def test_eval_pulse_small(demo2, teacher_ckpt):
    from uniphys_rl.learning.ppo_tracker import load_tracker

    teacher, _ = load_tracker(teacher_ckpt)
    model = PulseModel(SMALL)
    res = evaluate_latent_tracking(model, demo2, EnvCfg(num_envs=2), teacher=teacher)
    assert res["latent"]["num_clips"] == 2 and res["teacher"]["num_clips"] == 2
    assert [c["clip"] for c in res["latent"]["clips"]] == demo2.names
    assert res["mpjpe_ratio"] > 0
    prior = evaluate_prior(model, EnvCfg(num_envs=2), episodes=2, max_seconds=0.2, lib=demo2)
    assert prior["episodes"] == 2 and len(prior["times_s"]) == 2
    assert 0 < prior["mean_time_to_fall_s"] <= prior["max_time_to_fall_s"] <= 0.2 + 1e-6


def test_prior_video(tmp_path, demo2):
    from uniphys_rl.learning.eval_pulse import record_prior_video
    from uniphys_rl.render import RenderCfg, gl_backend

    try:
        gl_backend()
    except RuntimeError as e:
        pytest.skip(f"no GL backend: {e}")
    small = RenderCfg(width=96, height=64, shadow_size=256)
    path = record_prior_video(
        PulseModel(SMALL), EnvCfg(), tmp_path / "prior.mp4", 0.3, demo2, render_cfg=small
    )
    assert path.stat().st_size > 0


def test_cli_train_and_evaluate(tmp_path, teacher_ckpt):
    def cli(script, *args):
        return subprocess.run(
            [sys.executable, str(REPO / "recipes" / script), *map(str, args)],
            capture_output=True,
            text=True,
            timeout=600,
        )

    res = cli(
        "train_pulse.py", "--teacher", teacher_ckpt, "--iterations", "1", "--out", tmp_path, *TINY
    )
    assert res.returncode == 0, res.stderr
    assert list((tmp_path / "tb").rglob("events.out.tfevents*")), "TensorBoard scalars written"
    out = tmp_path / "eval.json"
    res = cli(
        "evaluate.py",
        "--stage",
        "pulse",
        "--checkpoint",
        tmp_path / "last.pt",
        "--num-envs",
        "11",
        "--prior-episodes",
        "2",
        "--prior-seconds",
        "0.5",
        "--json",
        out,
    )
    assert res.returncode == 0, res.stderr
    data = json.loads(out.read_text())
    assert data["latent"]["num_clips"] == 11 and data["teacher"]["num_clips"] == 11
    assert data["prior"]["episodes"] == 2 and "latent / teacher" in res.stdout
    res = cli("train_pulse.py", "--teacher", tmp_path / "nope.pt", "--out", tmp_path)
    assert res.returncode == 2 and "no such checkpoint" in res.stderr
