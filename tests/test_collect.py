"""Dataset collection (stage 5): the plan, the scheduled tracking task, what is recorded per frame,
local multi-process and distributed (localhost) collectors, kill -9 + resume, a worker that
crashes on one motion, refusals, the recipe's errors and the Warp CPU path.

The latent model is a small untrained PULSE (the same checkpoint format as ``export_pulse``), so
some clips are tracked to their end and some fail: both kinds of sequence are exercised."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import export_small_pulse

from collectors import CollectCfg, DistributedCfg, MakeEnv, ScheduledTrackingTask, collect
from collectors.schedule import plan_slots
from uniphys_rl import config as config_lib
from uniphys_rl.dataset import DatasetError, DatasetReader, frame_schema
from uniphys_rl.envs import EnvCfg, HumanoidEnv
from uniphys_rl.learning.pulse import load_pulse
from uniphys_rl.motion import MotionLib, demo_motion
from uniphys_rl.tasks.observations import proprioception, tracking_goal

REPO = Path(__file__).resolve().parents[1]
CLIPS = ("demo/walk", "demo/jog", "demo/idle", "demo/turn_left", "demo/sidestep_left")


@pytest.fixture(scope="module")
def lib_dir(tmp_path_factory) -> Path:
    return MotionLib.write(
        [demo_motion(n, seconds=1.0) for n in CLIPS], tmp_path_factory.mktemp("lib") / "lib"
    )


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    """A small untrained PULSE model, exported like a trained one (fp16)."""
    return export_small_pulse(tmp_path_factory.mktemp("pulse"))


def _cfg(lib_dir, ckpt, out, **kw) -> CollectCfg:
    base = {"workers": 1, "num_envs": 2, "steps_per_batch": 8}
    return CollectCfg(
        motions=str(lib_dir), checkpoint=str(ckpt), out_dir=str(out), **{**base, **kw}
    )


@pytest.fixture(scope="module")
def reference(lib_dir, ckpt, tmp_path_factory) -> Path:
    """The dataset of an uninterrupted run in this process."""
    out = tmp_path_factory.mktemp("ref") / "ds"
    collect(_cfg(lib_dir, ckpt, out), progress=False)
    return out


def _sequences(root) -> dict[str, dict]:
    """motion -> {status, num_frames, valid_frames, frames}; fails on a motion recorded twice."""
    ds = DatasetReader(root)
    out = {}
    for r in ds.sequences:
        assert r["motion"] not in out, f"{r['motion']} recorded twice"
        fr = ds.frames(r["shard"])[r["start"] : r["start"] + r["num_frames"]]
        out[r["motion"]] = {**r, "frames": fr.to_tensordict()}
    return out


def _same(a: dict, b: dict, atol=1e-5) -> None:
    assert sorted(a) == sorted(b)
    for k in a:
        for f in ("status", "num_frames", "valid_frames", "labels"):
            assert a[k][f] == b[k][f], (k, f)
        for key in (("sim", "body_pos"), ("sim", "qvel"), "z", "action"):
            torch.testing.assert_close(a[k]["frames"][key], b[k]["frames"][key], atol=atol, rtol=0)


def _free_port() -> int:
    while True:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            p = s.getsockname()[1]
        if p < 60000:
            with socket.socket() as s2:
                try:
                    s2.bind(("127.0.0.1", p + 1))
                    return p
                except OSError:
                    continue


# ---------------------------------------------------------------------- plan and task
def test_plan_slots_balances_and_covers():
    costs = [300, 40, 40, 120, 90, 90, 10, 200]
    slots = plan_slots(costs, 3)
    assert sorted(j for s in slots for j in s) == list(range(len(costs)))
    loads = [sum(costs[j] for j in s) for s in slots]
    assert max(loads) - min(loads) <= max(costs)  # LPT's bound
    assert max(loads) == 300  # here LPT reaches the lower bound max(max cost, sum / slots)
    assert plan_slots(costs, 3) == slots  # deterministic
    assert plan_slots([5], 3) == [[0], [], []]
    with pytest.raises(ValueError, match="num_slots"):
        plan_slots(costs, 0)


def test_scheduled_task_runs_each_clip_once_in_order(lib_dir):
    lib = MotionLib.load(lib_dir)
    task = ScheduledTrackingTask(lib, [[2, 3], [4]], success_threshold_m=10.0)
    env = HumanoidEnv(task, EnvCfg(num_envs=2, episode_length=10**9))
    env.reset()
    env.reset()  # a repeated reset (nothing stepped) must not skip a clip
    td = env.rollout(70, break_when_any_done=False)
    ids = td["next", "metrics", "motion_id"]
    times = td["next", "metrics", "motion_time_s"]
    assert torch.unique_consecutive(ids[0]).tolist() == [2, 3, -1]
    assert torch.unique_consecutive(ids[1]).tolist() == [4, -1]
    first = (ids[0] == 3).nonzero()[0, 0]  # clip 3 starts from its first frame
    assert times[0, first] == pytest.approx(1 / 30, abs=1e-4)
    with pytest.raises(ValueError, match="slots for"):
        HumanoidEnv(ScheduledTrackingTask(lib, [[0]]), EnvCfg(num_envs=2))
    with pytest.raises(ValueError, match="outside"):
        ScheduledTrackingTask(lib, [[0], [9]])


# ---------------------------------------------------------------------- what is recorded
def test_every_frame_is_recorded_and_aligned(reference, lib_dir, ckpt):
    man = json.loads((reference / "manifest.json").read_text())
    schema = frame_schema(32)
    assert set(man["schema"]["frames"]) == {
        ".".join(k) if isinstance(k, tuple) else k for k in schema
    }
    assert man["complete"] and man["totals"]["pending"] == 0
    assert man["checkpoint"]["sha256"] and man["config_hash"] and man["source"]["library_sha256"]
    assert man["labels"] == sorted({demo_motion(n, 1.0).labels[0].text for n in CLIPS})
    statuses = {m["name"]: m["status"] for m in man["motions"]}
    assert set(statuses.values()) == {"success", "failed"}  # both kinds exercised

    lib = MotionLib.load(lib_dir)
    model, _ = load_pulse(ckpt)
    seqs = _sequences(reference)
    assert sorted(seqs) == sorted(CLIPS)
    for name, r in seqs.items():
        fr, n, v = r["frames"], r["num_frames"], r["valid_frames"]
        for key, (shape, dtype, _) in schema.items():
            assert fr[key].shape == (n, *shape) and fr[key].dtype == dtype, key
        assert fr["has_action"][:-1].all() and not fr["has_action"][-1]
        assert fr["ref_frame"].tolist() == list(range(n))
        assert (fr["label"] == man["labels"].index(lib.labels(lib.index(name))[0].text)).all()
        assert fr["tracking_ok"][:v].all() and not fr["tracking_ok"][v:].any()
        if r["status"] == "success":
            assert n == v == r["clip_frames"]
            assert (fr["mean_body_error_m"] <= 0.5).all()
        else:
            assert n == v + 1 < r["clip_frames"] and fr["mean_body_error_m"][-1] > 0.5
        # frame 0 is the reference's first frame, placed over the origin
        m = torch.tensor([lib.index(name)])
        start = lib.get_state(m, torch.zeros(1))
        off = torch.cat((-start["root_pos"][:, :2], torch.zeros(1, 1)), -1)
        torch.testing.assert_close(
            fr["sim", "body_pos"][0], start["body_pos"][0] + off, atol=1e-4, rtol=0
        )
        # z_t is the encoder mean of (s_t, goal_t) and action_t the decoder's of (s_t, z_t)
        s = fr["sim"][:-1]
        p = proprioception(s["body_pos"], s["body_rot"], s["body_lin_vel"], s["body_ang_vel"])
        t = torch.arange(1, n) / 30.0
        ref = lib.get_state(m.expand(n - 1), t, offset=off.expand(n - 1, 3))
        g = tracking_goal(
            s["body_pos"], s["body_rot"], s["body_lin_vel"], s["body_ang_vel"],
            ref["body_pos"], ref["body_rot"], ref["body_lin_vel"], ref["body_ang_vel"],
        )  # fmt: skip
        with torch.no_grad():
            z_mu = model.encode(p, g)[0]
            act = model.decode(p, fr["z"][:-1]).clamp(-1, 1)
        torch.testing.assert_close(fr["z"][:-1], z_mu, atol=2e-4, rtol=0)
        torch.testing.assert_close(fr["action"][:-1], act, atol=2e-5, rtol=0)
        assert (fr["z"][-1] == 0).all() and (fr["action"][-1] == 0).all()


def test_worker_processes_record_the_same_dataset(reference, lib_dir, ckpt, tmp_path):
    """MultiSyncCollector; MultiAsyncCollector runs in the kill -9 test."""
    res = collect(_cfg(lib_dir, ckpt, tmp_path / "ds", workers=2), progress=False)
    assert res.collected == len(CLIPS) and res.status.get("pending", 0) == 0
    _same(_sequences(tmp_path / "ds"), _sequences(reference))


def test_distributed_collector_on_localhost(reference, lib_dir, ckpt, tmp_path):
    dist = DistributedCfg(nodes=2, launcher="mp", tcp_port=_free_port())
    cfg = _cfg(lib_dir, ckpt, tmp_path / "ds", collector="distributed", distributed=dist)
    res = collect(cfg, progress=False)
    assert res.collected == len(CLIPS)
    _same(_sequences(tmp_path / "ds"), _sequences(reference))


# ---------------------------------------------------------------------- faults
def _recipe(*args) -> list[str]:
    return [sys.executable, str(REPO / "recipes" / "collect.py"), "--no-progress", *map(str, args)]


def test_kill9_mid_collection_then_resume(reference, lib_dir, ckpt, tmp_path):
    out = tmp_path / "ds"
    common = ["--motions", lib_dir, "--checkpoint", ckpt, "--out", out, "steps_per_batch=8"]
    log = open(tmp_path / "run.log", "w")
    proc = subprocess.Popen(
        _recipe(*common, "--workers", 2, "--collector", "async", "num_envs=1", "shard_frames=1"),
        cwd=REPO,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,  # its own process group: the workers die with it
    )
    try:
        deadline = time.monotonic() + 90
        lock_checked = False
        while not (out / "shards" / "shard_000000").is_dir():
            assert proc.poll() is None, (tmp_path / "run.log").read_text()
            assert time.monotonic() < deadline, "no shard within 90 s"
            if not lock_checked and (out / "manifest.json").is_file():
                with pytest.raises(DatasetError, match=r"another collector \(pid \d+"):
                    collect(_cfg(lib_dir, ckpt, out), resume=True, progress=False)
                lock_checked = True
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
        log.close()
    assert lock_checked
    before = {p.name: (p / "sequences.json").read_text() for p in (out / "shards").glob("shard_*")}
    man = json.loads((out / "manifest.json").read_text())
    assert not man["complete"] and man["totals"]["pending"] > 0, "killed too late to test resume"

    res = collect(_cfg(lib_dir, ckpt, out), resume=True, progress=False)  # --resume
    assert res.done_before >= 1 and res.done_before + res.collected == len(CLIPS)
    after = {p.name: (p / "sequences.json").read_text() for p in (out / "shards").glob("shard_*")}
    assert all(after[k] == v for k, v in before.items())  # completed shards untouched
    assert not list((out / "shards").glob(".tmp-*"))
    _same(_sequences(out), _sequences(reference))  # none lost, none duplicated
    assert json.loads((out / "manifest.json").read_text())["complete"]


class CrashOnMotion(MakeEnv):
    """A worker env that crashes when it starts ``VICTIM``: with an exception in the process
    that made it (the collecting process, for one worker), killed by SIGKILL (like a segfault
    or the OOM killer) anywhere else (the worker process that runs the clip alone)."""

    VICTIM = "demo/walk"  # the first clip of the plan: its crash is attributed at once

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.home_pid = os.getpid()

    def __call__(self):
        env = super().__call__()
        task = env.task
        victim = task.lib.index(self.VICTIM)
        reset = task.reset

        def deadly_reset(mask, generator):
            out = reset(mask, generator)
            if bool((mask & (task._current == victim)).any()):
                if os.getpid() == self.home_pid:
                    raise RuntimeError(f"simulated crash on {self.VICTIM}")
                os.kill(os.getpid(), signal.SIGKILL)
            return out

        task.reset = deadly_reset
        return env


def test_worker_crash_on_one_motion_is_reported_and_the_run_goes_on(
    reference, lib_dir, ckpt, tmp_path, capsys
):
    cfg = _cfg(lib_dir, ckpt, tmp_path / "ds", num_envs=1)
    res = collect(cfg, progress=False, env_maker=CrashOnMotion)
    out = capsys.readouterr().out
    assert "simulated crash on demo/walk" in out and "running them one at a time" in out
    assert [name for name, _ in res.crashes] == [CrashOnMotion.VICTIM]
    assert "worker" in res.crashes[0][1].lower()  # the lone worker process died
    man = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    crashed = {m["name"]: m for m in man["motions"] if m["status"] == "crashed"}
    assert list(crashed) == [CrashOnMotion.VICTIM] and crashed[CrashOnMotion.VICTIM]["error"]
    got, want = _sequences(tmp_path / "ds"), _sequences(reference)
    del want[CrashOnMotion.VICTIM]
    _same(got, want)
    # resume does not retry it: it was reported
    again = collect(cfg, resume=True, progress=False)
    assert again.collected == 0 and again.status["crashed"] == 1


def test_refusals(reference, lib_dir, ckpt, tmp_path):
    with pytest.raises(DatasetError, match="already holds a dataset.*--resume"):
        collect(_cfg(lib_dir, ckpt, reference), progress=False)
    with pytest.raises(DatasetError, match="other settings.*success_threshold_m"):
        collect(_cfg(lib_dir, ckpt, reference, success_threshold_m=0.3), resume=True)
    res = collect(_cfg(lib_dir, ckpt, reference), resume=True, progress=False)
    assert res.collected == 0 and res.done_before == len(CLIPS)
    with pytest.raises(config_lib.ConfigError, match="workers"):
        collect(_cfg(lib_dir, ckpt, tmp_path / "x", workers=0))


def test_recipe_errors_are_one_line(lib_dir, tmp_path, monkeypatch, capsys):
    spec = importlib.util.spec_from_file_location("collect_recipe", REPO / "recipes" / "collect.py")
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    import uniphys_rl.assets as assets

    monkeypatch.setattr(assets, "ASSETS_DIR", tmp_path / "no_assets")  # no shipped pulse.pt
    assert recipe.main(["--out", str(tmp_path / "ds"), "--motions", str(lib_dir)]) == 2
    err = capsys.readouterr().err
    assert "pulse.pt" in err and "train_pulse.py" in err and len(err.strip().splitlines()) == 1
    assert recipe.main(["--out", str(tmp_path / "ds"), "workerz=2"]) == 2
    assert "unknown key workerz" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()


@pytest.mark.slow
def test_warp_backend_on_the_cpu(ckpt, tmp_path):
    pytest.importorskip("mujoco_warp")
    lib = MotionLib.write([demo_motion("demo/idle", seconds=0.3)], tmp_path / "lib")
    env = EnvCfg(backend="warp", device="cpu")
    res = collect(_cfg(lib, ckpt, tmp_path / "ds", num_envs=1, env=env), progress=False)
    assert res.collected == 1
    (r,) = _sequences(tmp_path / "ds").values()
    assert r["num_frames"] == 10 and torch.isfinite(r["frames"]["sim", "qpos"]).all()
