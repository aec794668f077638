"""The behaviour model's training recipe on tiny networks and synthetic clips of real states.

Config and CLI, the learning-rate schedule, the EMA, the dataset schema check, checkpoints
(save, export, load, refusals), resume, evaluation hooks, two-process DDP against one process,
and that the model learns: a handful of clips overfit, de-normalised samples inside the data's
range, the same seed giving the same samples.
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from ddp_worker import run as ddp_run
from torch import nn
from uniphys_clips import SyntheticClips

from uniphys_rl import config as config_lib
from uniphys_rl.behavior import Diffusion, UniPhysModelCfg, UniPhysTransformer, schedules
from uniphys_rl.behavior.checkpoint import (
    UniPhysBundle,
    export_uniphys,
    load_uniphys,
    save_uniphys,
)
from uniphys_rl.behavior.ema import load_ema_state, make_ema
from uniphys_rl.behavior.train import (
    UniPhysTrainCfg,
    UniPhysTrainer,
    check_dataset,
    plan_stats_hook,
    warmup_cosine,
)
from uniphys_rl.behavior_state import STATE_LAYOUT
from uniphys_rl.learning.checkpoint import CheckpointError, save_checkpoint
from uniphys_rl.rotations import sixd_to_quat

REPO = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
TINY = dict(width=32, depth=2, heads=4, ffn=64, dropout=0.1, max_len=8, text_dim=8)
TINY_FLAGS = [f"model.{k}={v}" for k, v in TINY.items()]


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = _merge(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


def tiny_cfg(out_dir, **over) -> UniPhysTrainCfg:
    base = {
        "data": {"text_encoder": "hash", "num_workers": 0},
        "model": {**TINY, "cond_drop_prob": 0.2},
        "optim": {"lr": 2e-3, "warmup_steps": 3},
        "ema": {"decay": 0.9},
        "batch_size": 8,
        "steps": 10,
        "log_every": 1,
        "checkpoint_every": 5,
        "device": "cpu",
        "out_dir": str(out_dir),
    }
    return config_lib.from_dict(UniPhysTrainCfg, _merge(base, over))


class Recorder:
    """A TorchRL-logger stand-in: ``rows[name][step] = value``."""

    def __init__(self) -> None:
        self.rows: dict[str, dict[int, float]] = {}

    def log_scalar(self, name: str, value: float, step: int) -> None:
        self.rows.setdefault(name, {})[step] = value


# ------------------------------------------------------------------------- config and schedule


def test_recipes_load_and_config_typos_fail():
    paper = config_lib.load(UniPhysTrainCfg, REPO / "recipes/uniphys_paper.yaml")
    assert paper.model == UniPhysModelCfg.paper() and paper.epochs == 15000 and paper.compile
    small = config_lib.load(UniPhysTrainCfg, REPO / "recipes/uniphys.yaml")
    assert small.model == UniPhysModelCfg() and small.batch_size == 1024
    assert UniPhysTrainCfg().optim.lr == 1.5e-4 and UniPhysTrainCfg().optim.warmup_steps == 10_000
    with pytest.raises(config_lib.ConfigError, match="unknown key optim.lrr"):
        config_lib.load(UniPhysTrainCfg, REPO / "recipes/uniphys.yaml", ["optim.lrr=1e-4"])
    with pytest.raises(config_lib.ConfigError, match="batch_size must be an integer"):
        config_lib.load(UniPhysTrainCfg, None, ["batch_size=big"])
    with pytest.raises(config_lib.ConfigError, match="precision must be one of"):
        config_lib.load(UniPhysTrainCfg, None, ["precision=fp16"])
    with pytest.raises(config_lib.ConfigError, match="exactly one of steps"):
        config_lib.load(UniPhysTrainCfg, None, ["epochs=3"])


def test_warmup_cosine_schedule():
    f = lambda s: warmup_cosine(s, warmup=4, total=14, min_ratio=0.1)  # noqa: E731
    assert [f(s) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert f(4) == 1.0 and f(14) == pytest.approx(0.1) and f(50) == pytest.approx(0.1)
    assert f(9) == pytest.approx(0.55)  # half-way down the cosine
    assert 0.1 < f(13) < 0.13  # the last step still learns a little
    values = [f(s) for s in range(4, 15)]
    assert all(a > b for a, b in zip(values, values[1:], strict=False))


def test_ema_follows_the_warmed_up_decay():
    torch.manual_seed(0)
    net = nn.Linear(3, 2)
    ema = make_ema(net, decay=0.5, warmup=True)
    manual = [p.detach().clone() for p in net.parameters()]
    for n in range(5):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p))
        ema.update_parameters(net)
        d = min(0.5, (1 + n - 1) / (10 + n - 1)) if n else 0.0  # the first update copies
        manual = [
            m * d + p.detach() * (1 - d) for m, p in zip(manual, net.parameters(), strict=True)
        ]
    for m, p in zip(manual, ema.module.parameters(), strict=True):
        torch.testing.assert_close(p, m)
    assert not any(p.requires_grad for p in ema.parameters())
    other = make_ema(nn.Linear(3, 2), decay=0.5)
    load_ema_state(other, ema.state_dict())
    assert other.multi_avg_fn.updates == ema.multi_avg_fn.updates == 4
    torch.testing.assert_close(other.module.weight, ema.module.weight)


# ------------------------------------------------------------------------------- dataset check


def test_a_dataset_that_does_not_fit_is_refused_before_training(tmp_path):
    cfg = tiny_cfg(tmp_path / "run")
    check_dataset(SyntheticClips(), cfg)  # fits
    with pytest.raises(config_lib.ConfigError, match="text_dim is 16 but model.text_dim is 8"):
        UniPhysTrainer(cfg, dataset=SyntheticClips(text_dim=16))
    with pytest.raises(config_lib.ConfigError, match="state_dim is 300 but model.state_dim is 366"):
        UniPhysTrainer(cfg, dataset=SyntheticClips(state_dim=300))
    with pytest.raises(config_lib.ConfigError, match="from 'minilm' but data.text_encoder"):
        check_dataset(SyntheticClips(text_encoder="minilm"), cfg)
    with pytest.raises(config_lib.ConfigError, match="clip_len 12 is more than model.max_len 8"):
        check_dataset(SyntheticClips(clip_len=12), cfg)
    with pytest.raises(config_lib.ConfigError, match="fewer than one batch"):
        check_dataset(SyntheticClips(repeat=1), cfg)
    assert not (tmp_path / "run").exists()


# ---------------------------------------------------------------------------- it learns (tiny)


@pytest.fixture(scope="module")
def overfit(tmp_path_factory):
    """A tiny network trained by the trainer to memorise 4 clips (3 labelled) of 8 tokens."""
    out = tmp_path_factory.mktemp("overfit")
    ds = SyntheticClips()
    cfg = tiny_cfg(
        out / "run",
        model={"width": 64, "ffn": 128, "dropout": 0.0, "cond_drop_prob": 0.0},
        optim={"lr": 3e-3, "warmup_steps": 50, "weight_decay": 0.0},
        ema={"decay": 0.99},
        batch_size=16,
        steps=1200,
        log_every=100,
        checkpoint_every=1200,
    )
    trainer = UniPhysTrainer(cfg, dataset=ds, logger=Recorder())

    def eval_loss() -> float:
        model = trainer.model.eval()
        g = torch.Generator().manual_seed(0)
        batch = [ds[i] for i in range(ds.num_clips)] * 4
        x0 = torch.stack([b["tokens"] for b in batch])
        cond = torch.stack([b["text_emb"] for b in batch])
        drop = ~torch.stack([b["has_text"] for b in batch])
        with torch.no_grad():
            net = lambda x, k, c, cond_mask=None: model(x, k, c, drop_cond=drop)  # noqa: E731
            loss = sum(trainer.diffusion.loss(net, x0, cond, generator=g).loss for _ in range(5))
        model.train()
        return float(loss) / 5

    first = eval_loss()
    stats = trainer.train(progress=False)
    return dict(trainer=trainer, ds=ds, first=first, last=eval_loss(), stats=stats, out=out)


def test_overfits_a_handful_of_clips(overfit):
    assert overfit["first"] > 1.0
    assert overfit["last"] < 0.01 * overfit["first"]  # the min-SNR loss, near zero
    assert overfit["stats"]["mse"] < 0.05  # x0 error in units of the data's std
    rows = overfit["trainer"].logger.rows
    assert rows["loss"][100] > 2 * rows["loss"][1200]
    assert set(rows["loss"]) == set(range(100, 1201, 100))
    assert rows["mse_level/00-04"][1200] < rows["mse_level/45-49"][1200]  # clean tokens are easy
    assert 0 < rows["lr"][1200] < 1e-3 * rows["lr"][100]  # the last step's lr: decayed


def _joint_angles(raw_tokens: torch.Tensor) -> torch.Tensor:
    """``(..., T, 23)`` rotation angle (rad) of every joint in its parent."""
    quat = sixd_to_quat(STATE_LAYOUT.get(raw_tokens[..., 32:], "joint_rot"))
    return 2 * torch.acos(quat[..., 0].abs().clamp(max=1.0))


def test_samples_of_the_trained_model_lie_in_the_data_range(overfit):
    trainer, ds = overfit["trainer"], overfit["ds"]
    bundle = trainer.bundle()
    stats = plan_stats_hook(ds, num_samples=32)(bundle, trainer.step)  # unconditional plans
    assert stats["finite_frac"] == 1.0 and stats["in_range_frac"] > 0.95
    assert stats["in_range_frac_root_lin_vel"] > 0.95 and stats["in_range_frac_joint_rot"] > 0.95
    assert stats["root_speed_mps"] == pytest.approx(stats["data_root_speed_mps"], rel=0.1)
    # text-conditioned plans after a clean history (no guidance extrapolation): root velocities
    # and joint angles
    x0 = ds.tokens[:3]
    g = torch.Generator().manual_seed(0)
    plan = bundle.diffusion.sample(
        bundle.model, schedules.pyramid(4, 5), 5, history=x0[:, :4], cond=ds.text_emb[:3],
        stabilization_level=3, generator=g,
    )  # fmt: skip
    raw, data = ds.normalizer.denormalize(plan), ds.raw
    vel, data_vel = (STATE_LAYOUT.get(t[..., 32:], "root_lin_vel") for t in (raw, data))
    ang, data_ang = _joint_angles(raw), _joint_angles(data)
    for got, ref in ((vel, data_vel), (ang, data_ang)):
        lo, hi = ref.amin(dim=(0, 1)), ref.amax(dim=(0, 1))
        pad = 0.1 * (hi - lo) + 0.02
        assert ((got >= lo - pad) & (got <= hi + pad)).all()
    assert (raw[..., 32:] - data[:3, 4:, 32:]).abs().mean() < 0.1  # each continues its clip


def test_same_seed_same_samples(overfit, tmp_path):
    bundle = overfit["trainer"].bundle()

    def draw(b: UniPhysBundle, seed: int) -> torch.Tensor:
        g = torch.Generator().manual_seed(seed)
        return b.diffusion.sample(b.model, schedules.pyramid(8, 5), 5, batch_size=4, generator=g)

    assert torch.equal(draw(bundle, 1), draw(bundle, 1))
    assert not torch.allclose(draw(bundle, 1), draw(bundle, 2))
    # the checkpoint on disk gives the same model: same samples (fp32) / close ones (fp16)
    loaded = load_uniphys(overfit["out"] / "run" / "last.pt")
    assert torch.equal(draw(loaded, 1), draw(bundle, 1))
    half = load_uniphys(export_uniphys(overfit["out"] / "run/last.pt", tmp_path / "m.pt"))
    assert (draw(half, 1) - draw(bundle, 1)).abs().max() < 0.05


def test_same_seed_same_run(tmp_path):
    def weights(seed: int, name: str) -> list[torch.Tensor]:
        trainer = UniPhysTrainer(tiny_cfg(tmp_path / name, seed=seed), dataset=SyntheticClips())
        trainer.train(6, progress=False)
        return [p.detach().clone() for p in trainer.ema.module.parameters()]

    a, b, c = weights(0, "a"), weights(0, "b"), weights(1, "c")
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(torch.equal(x, y) for x, y in zip(a, c, strict=True))


# ------------------------------------------------------------------------------ resume, ckpts


def test_resume_continues_the_same_run(tmp_path):
    ds = SyntheticClips()  # 32 clips: 4 steps an epoch, so the run crosses epochs
    straight = UniPhysTrainer(tiny_cfg(tmp_path / "a"), logger=Recorder(), dataset=ds)
    straight.train(progress=False)

    first = UniPhysTrainer(tiny_cfg(tmp_path / "b"), logger=Recorder(), dataset=ds)
    first.train(5, progress=False)  # stops mid-epoch, writes last.pt
    assert first.step == 5 and (tmp_path / "b/last.pt").is_file()
    rec = Recorder()
    resumed = UniPhysTrainer(
        tiny_cfg(tmp_path / "b"), resume=tmp_path / "b/last.pt", logger=rec, dataset=ds
    )
    assert (resumed.step, resumed.epoch, resumed.batch_in_epoch) == (5, 1, 1)
    resumed.train(progress=False)
    assert sorted(rec.rows["loss"]) == list(range(6, 11))  # the curves go on
    for name in ("loss", "mse", "lr", "grad_norm", "ema_decay"):
        want = {s: v for s, v in straight.logger.rows[name].items() if s > 5}
        assert rec.rows[name] == want, name
    for a, b in ((straight.model, resumed.model), (straight.ema.module, resumed.ema.module)):
        assert all(torch.equal(x, y) for x, y in zip(a.parameters(), b.parameters(), strict=True))
    assert resumed.samples == straight.samples == 80
    sa, sb = straight.optim.state_dict()["state"], resumed.optim.state_dict()["state"]
    assert all(torch.equal(sa[i]["exp_avg_sq"], sb[i]["exp_avg_sq"]) for i in sa)


def test_resume_refuses_other_runs_and_exports(tmp_path):
    trainer = UniPhysTrainer(tiny_cfg(tmp_path / "a"), dataset=SyntheticClips())
    trainer.train(5, progress=False)
    last = tmp_path / "a/last.pt"
    with pytest.raises(CheckpointError, match=r"model.width: checkpoint 32, this run 48"):
        UniPhysTrainer(tiny_cfg(tmp_path / "b", model={"width": 48}), resume=last)
    with pytest.raises(CheckpointError, match="batch_size: checkpoint 8, this run 16"):
        UniPhysTrainer(tiny_cfg(tmp_path / "b", batch_size=16), resume=last)
    export = export_uniphys(last, tmp_path / "export.pt")
    with pytest.raises(CheckpointError, match="an inference checkpoint"):
        UniPhysTrainer(tiny_cfg(tmp_path / "b"), resume=export)
    with pytest.raises(CheckpointError, match="trained on data with text_encoder = 'hash'"):
        ds = SyntheticClips(text_encoder="minilm")
        UniPhysTrainer(tiny_cfg(tmp_path / "b", data={"text_encoder": "minilm"}), last, dataset=ds)
    assert not (tmp_path / "b").exists()


def test_checkpoint_contract(tmp_path):
    torch.manual_seed(0)
    model = UniPhysTransformer(UniPhysModelCfg())  # the shipped default size
    ds = SyntheticClips(text_dim=384, text_encoder="minilm")
    bundle = UniPhysBundle(model, Diffusion(), ds.normalizer, "minilm", ds.schema, {"seed": 0})
    path = save_uniphys(tmp_path / "small.pt", bundle, half=True)
    assert path.stat().st_size <= 16e6  # the shipping budget (fp16: 13.4 MB)
    want = {"state_dim": 366, "z_dim": 32, "token_dim": 398, "text_dim": 384}
    loaded = load_uniphys(path, expect={**want, "skeleton": "smpl_neutral"})
    assert not loaded.model.training and not any(p.requires_grad for p in loaded.model.parameters())
    assert loaded.text_encoder == "minilm" and loaded.schema == ds.schema
    torch.testing.assert_close(loaded.normalizer.std, ds.normalizer.std)  # kept in fp32
    x, k = torch.randn(2, 8, 398), torch.randint(0, 50, (2, 8))
    with torch.no_grad():
        ref = model.eval()(x, k, torch.randn(2, 384, generator=torch.Generator().manual_seed(0)))
        got = loaded.model(x, k, torch.randn(2, 384, generator=torch.Generator().manual_seed(0)))
    assert (got - ref).abs().max() < 0.05 * ref.abs().max()
    with pytest.raises(CheckpointError, match="made for text_dim = 384, but this setup has 512"):
        load_uniphys(path, expect={**want, "text_dim": 512})
    with pytest.raises(CheckpointError, match="made for skeleton = 'smpl_neutral'"):
        load_uniphys(path, expect={"skeleton": "amp_humanoid"})
    with pytest.raises(CheckpointError, match="records no frame_rate"):
        load_uniphys(path, expect={"frame_rate": 30})
    save_checkpoint(tmp_path / "pulse.pt", {"kind": "pulse", "compat": {}})
    with pytest.raises(CheckpointError, match="is a 'pulse' checkpoint, expected 'uniphys'"):
        load_uniphys(tmp_path / "pulse.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt: not a readable checkpoint"):
        load_uniphys(tmp_path / "junk.pt")
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_uniphys(tmp_path / "missing.pt")
    # a training checkpoint: resumable state, fp32 only; its export drops the optimiser
    trainer = UniPhysTrainer(tiny_cfg(tmp_path / "run"), dataset=SyntheticClips())
    trainer.train(2, progress=False)
    with pytest.raises(ValueError, match="export_uniphys"):
        save_uniphys(tmp_path / "x.pt", trainer.state_dict(), half=True)
    last = tmp_path / "run/last.pt"
    export = export_uniphys(last, tmp_path / "export.pt")
    raw = torch.load(export, weights_only=False)
    assert "train" not in raw and raw["weights"]["head.weight"].dtype == torch.float16
    assert export.stat().st_size < last.stat().st_size / 3
    ema = trainer.ema.module.state_dict()
    assert all(torch.equal(v, ema[k]) for k, v in load_uniphys(last).model.state_dict().items())


# ------------------------------------------------------------------------------- eval hooks


def counting_hook_factory(dataset, *, scale: float = 1.0):
    """An eval-hook factory importable by name (``test_train_uniphys:counting_hook_factory``)."""

    def hook(bundle: UniPhysBundle, step: int) -> dict[str, float]:
        assert not bundle.model.training and bundle.schema == dataset.schema
        return {"score": scale * step, "decoy": -step}

    return hook


def test_eval_hooks_are_pluggable_and_logged(tmp_path):
    over = {"eval": {"every": 4, "hook": f"{__name__}:counting_hook_factory"}}
    bad = tiny_cfg(tmp_path / "x", eval={"every": 4, "hook": "rollouts"})
    with pytest.raises(config_lib.ConfigError, match="eval.hook = 'rollouts': unknown"):
        UniPhysTrainer(bad, dataset=SyntheticClips())
    bad = tiny_cfg(tmp_path / "x", **_merge(over, {"eval": {"options": {"scael": 2}}}))
    with pytest.raises(config_lib.ConfigError, match="scael"):
        UniPhysTrainer(bad, dataset=SyntheticClips())
    cfg = tiny_cfg(
        tmp_path / "run",
        **_merge(over, {"eval": {"options": {"scale": 2.0}, "best_metric": "score"}}),
    )
    rec = Recorder()
    trainer = UniPhysTrainer(cfg, dataset=SyntheticClips(), logger=rec)
    stats = trainer.train(progress=False)
    assert rec.rows["eval/score"] == {4: 8.0, 8: 16.0, 10: 20.0}  # every 4 steps and the end
    assert stats["eval/score"] == 20.0
    assert trainer.best == 20.0 and load_uniphys(tmp_path / "run/best.pt").schema["z_dim"] == 32
    # a hook passed in code; it runs in a forked RNG: training draws are unchanged by it
    plain = UniPhysTrainer(tiny_cfg(tmp_path / "plain"), dataset=SyntheticClips())
    plain.train(progress=False)

    def greedy(bundle, step):
        torch.rand(1000)
        return {"n": 1.0}

    hooked = UniPhysTrainer(
        tiny_cfg(tmp_path / "hooked", eval={"every": 2}), dataset=SyntheticClips(), eval_hook=greedy
    )
    hooked.train(progress=False)
    for a, b in zip(plain.model.parameters(), hooked.model.parameters(), strict=True):
        assert torch.equal(a, b)


# ------------------------------------------------------------------------------------- the CLI


def _cli(*args: str) -> int:
    sys.path.insert(0, str(REPO / "recipes"))
    try:
        import train_uniphys
    finally:
        sys.path.pop(0)
    return train_uniphys.main(list(args))


def test_cli_trains_resumes_and_exports(tmp_path, capsys):
    out = tmp_path / "run"
    common = [
        "--out", str(out), "--no-progress",
        "data.dataset=uniphys_clips:SyntheticClips", "data.text_encoder=hash",
        "data.num_workers=1", "data.clip_len=8", "batch_size=8", "log_every=2", "eval.every=0", *TINY_FLAGS,
    ]  # fmt: skip
    assert _cli(*common, "optim.lrr=1") == 2
    assert "unknown key optim.lrr" in capsys.readouterr().err and not out.exists()
    assert _cli(*common, "model.text_dim=16") == 2
    assert "text_dim is 8 but model.text_dim is 16" in capsys.readouterr().err
    assert not out.exists()
    assert _cli(*common, "--steps", "4", "--export", str(tmp_path / "model.pt")) == 0
    assert "done: step 4" in capsys.readouterr().out
    for name in ("last.pt", "config.yaml", "summary.json", "tb"):
        assert (out / name).exists(), name
    assert load_uniphys(tmp_path / "model.pt").model.cfg.width == 32
    assert _cli(*common, "--steps", "6", "--resume", str(out / "last.pt")) == 0
    assert json.loads((out / "summary.json").read_text())["iteration"] == 6


# ------------------------------------------------------------------------------------ DDP (gloo)


def test_two_process_ddp_matches_one_process(tmp_path):
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join((str(TESTS), str(REPO), os.environ.get("PYTHONPATH", ""))),
        "OMP_NUM_THREADS": "1",
    }
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    proc = subprocess.run(
        [*cmd, str(TESTS / "ddp_worker.py"), str(tmp_path / "ddp")],
        env=env, capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    ddp = json.loads((tmp_path / "ddp/losses.json").read_text())
    assert ddp["world"] == 2
    one = ddp_run(tmp_path / "one")
    other_seed = ddp_run(tmp_path / "seed1", seed=1)
    two = {int(k): v for k, v in ddp["losses"].items()}
    assert sorted(two) == sorted(one) == list(range(1, len(one) + 1))
    for s in one:
        assert two[s] == pytest.approx(one[s], rel=1e-4)
    assert max(abs(other_seed[s] - one[s]) / one[s] for s in one) > 1e-2  # noise-level change
    # the same network (compared by its outputs: Adam turns the rounding noise in the gradients
    # of parameters that cannot change the output, such as the key biases, into full steps)
    g = torch.Generator().manual_seed(0)
    x, k, c = torch.randn(4, 8, 398, generator=g), torch.randint(0, 50, (4, 8), generator=g), None
    out = {
        n: load_uniphys(tmp_path / n / "last.pt").model(x, k, c) for n in ("ddp", "one", "seed1")
    }
    torch.testing.assert_close(out["ddp"], out["one"], atol=1e-4, rtol=1e-4)
    assert (out["seed1"] - out["one"]).abs().max() > 1e-2


# --------------------------------------------------------------------------------------- GPU


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("compiled", [False, True])
def test_gpu_bf16_training_steps(tmp_path, compiled):
    cfg = tiny_cfg(
        tmp_path / "run", device="cuda", precision="auto", compile=compiled, steps=30,
        log_every=10, checkpoint_every=30, data={"num_workers": 2},
    )  # fmt: skip
    rec = Recorder()
    trainer = UniPhysTrainer(cfg, dataset=SyntheticClips(), logger=rec)
    assert trainer.bf16 and trainer.device.type == "cuda"
    trainer.train(progress=False)
    losses = rec.rows["loss"]
    assert all(torch.isfinite(torch.tensor(v)) for v in losses.values())
    assert losses[30] < losses[10]
    bundle = load_uniphys(tmp_path / "run/last.pt", device="cuda")
    plan = bundle.diffusion.sample(
        bundle.model, schedules.pyramid(8, 5), 5, batch_size=2,
        generator=torch.Generator("cuda").manual_seed(0),
    )  # fmt: skip
    assert plan.is_cuda and torch.isfinite(plan).all()
    resumed = UniPhysTrainer(
        tiny_cfg(tmp_path / "run", device="cuda", compile=compiled, steps=40),
        resume=tmp_path / "run/last.pt",
        dataset=SyntheticClips(),
    )
    resumed.train(progress=False)
    assert resumed.step == 40
