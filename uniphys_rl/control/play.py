"""Play a task with the trained controller: episodes, metrics, an MP4 (what users run first).

:func:`run_play` builds everything from a :class:`PlayCfg` (the shipped checkpoints by default):
the behaviour model and its latent model, the env of the task (one goal / target / obstacle per
env), the prompt scheduler, the actor; runs ``episodes`` episodes over ``num_envs`` envs; writes
the video of env ``video_env`` when ``video`` is set; and returns the summary (the JSON of
``recipes/play.py``)::

    {"task", "episodes", "num_envs", "success_rate" (None where the task has no success),
     "fall_rate", "mean_episode_length", "max_episode_length", "floating_mm", "jerk", "fps",
     task means (goal_dist_m, velocity_error_mps, speed_error_mps, collision_rate), "controller",
     "per_episode": [{"episode", "env", "length", "floating_mm", "jerk", "success", ...}, ...]}

``fps`` is control steps per second of the whole loop (simulation, decoding, planning), summed
over the batch; ``floating_mm`` and ``jerk`` are means over episodes of the per-episode means
(:mod:`~uniphys_rl.control.metrics`).

Example (the README's first command ends here):
    >>> from uniphys_rl.control.play import PlayCfg, run_play
    >>> res = run_play(PlayCfg(task="goal", video="runs/play/goal.mp4"))   # doctest: +SKIP
    >>> res["success_rate"], res["fps"]                                    # doctest: +SKIP
"""

from __future__ import annotations

import math
import queue
import sys
import threading
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
from tensordict.nn import TensorDictSequential

from .. import config as config_lib
from ..behavior.text import TextEncoder, make_text_encoder
from ..behavior_state import STATE_DIM
from ..character.skeleton import default_skeleton
from ..envs import EnvCfg, HumanoidEnv
from ..motion import MotionLib, demo_motion, demo_motions
from .actor import UniPhysActor
from .config import TASKS
from .env import make_controller_env
from .prompts import PromptSchedule, PromptScheduler
from .rollout import FrameRecorder, RolloutResult, run_episodes
from .tasks import (
    ControlTask,
    GoalSection,
    ObstacleSection,
    TextSection,
    UnconditionalSection,
    VelocitySection,
    build_control_task,
)

__all__ = ["PlayCfg", "Models", "load_models", "build_play", "run_play", "summarize"]


@dataclass(frozen=True)
class PlayCfg:
    """What to play and how.

    Attributes:
        task: one of :data:`~uniphys_rl.control.config.TASKS`.
        episodes: episodes to run (and log).
        num_envs: envs in parallel (each its own goal / target / obstacle).
        device, backend: where the env and the models run (``mujoco`` CPU, ``warp`` GPU).
        seed: seeds the env, the task and the controller's noise.
        uniphys: behaviour checkpoint (``shipped``: the one shipped with the package).
        pulse: latent-model checkpoint (``shipped``: the shipped one).
        text_encoder: override the checkpoint's text encoder (empty: the checkpoint's).
        start: initial states: ``idle`` (frames of the built-in standing clip), ``rest``, ``demo``
            (all built-in clips) or a motion library folder.
        video: MP4 of env ``video_env`` (empty: none); ``video_steps`` frames at most.
        width, height: video size.
        interactive: read new prompts from stdin while running (``quit`` stops).
        progress: print progress lines.
        threads: torch's intra-op threads when ``device`` is the CPU (set by :func:`run_play`
            for the process). 1 by default: small batches gain nothing from more, and OpenMP
            threads spin-waiting beside MuJoCo's made a CPU episode 20x slower on two busy
            cores; 0 leaves torch's setting alone.
        unconditional, text, goal, velocity, obstacle: the tasks' sections.
    """

    task: str = "goal"
    episodes: int = 1
    num_envs: int = 1
    device: str = "cpu"
    backend: str = "mujoco"
    seed: int = 0
    uniphys: str = "shipped"
    pulse: str = "shipped"
    text_encoder: str = ""
    start: str = "idle"
    video: str = ""
    video_steps: int = 600
    video_env: int = 0
    width: int = 640
    height: int = 480
    interactive: bool = False
    progress: bool = False
    threads: int = 1
    unconditional: UnconditionalSection = field(default_factory=UnconditionalSection)
    text: TextSection = field(default_factory=TextSection)
    goal: GoalSection = field(default_factory=GoalSection)
    velocity: VelocitySection = field(default_factory=VelocitySection)
    obstacle: ObstacleSection = field(default_factory=ObstacleSection)

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"unknown task {self.task!r}; known: {', '.join(TASKS)}")
        if self.episodes < 1 or self.num_envs < 1:
            raise ValueError("episodes and num_envs must be >= 1")
        if not 0 <= self.video_env < self.num_envs:
            raise ValueError(f"video_env {self.video_env} is not an env of {self.num_envs}")

    @property
    def section(self):
        return getattr(self, self.task)


@dataclass
class Models:
    """The trained parts: behaviour model, its diffusion, token normaliser, text encoder (None:
    the model takes no text), the latent model, and the checkpoint's schema (what it was made
    for; may be empty)."""

    model: torch.nn.Module
    diffusion: torch.nn.Module
    normalizer: torch.nn.Module
    text_encoder: TextEncoder | None
    pulse: torch.nn.Module
    schema: dict = field(default_factory=dict)


def _text_encoder(name: str | None, text_dim: int) -> TextEncoder | None:
    if not name or name.lower() == "none":
        return None
    enc = make_text_encoder(name, **({"dim": text_dim} if name.lower() == "hash" else {}))
    if enc.dim != text_dim:
        raise ValueError(
            f"text encoder {name!r} writes {enc.dim}-d embeddings, the behaviour model reads "
            f"{text_dim}-d: use the checkpoint's encoder"
        )
    return enc


def load_models(cfg: PlayCfg) -> Models:
    """The checkpoints of ``cfg`` (``shipped``: :func:`uniphys_rl.assets.shipped`).

    Raises:
        FileNotFoundError: a shipped checkpoint is missing (the message names the command).
        CheckpointError: a file that is not such a checkpoint, or one made for another body,
            state layout or latent size than this env and latent model.
    """
    from ..assets import shipped
    from ..behavior.checkpoint import load_uniphys
    from ..learning.pulse import load_pulse

    path = shipped("uniphys") if cfg.uniphys == "shipped" else Path(cfg.uniphys)
    expect = {"state_dim": STATE_DIM, "skeleton": default_skeleton().name}
    bundle = load_uniphys(path, cfg.device, expect=expect)
    z_dim = bundle.model.cfg.z_dim
    pulse_path = shipped("pulse") if cfg.pulse == "shipped" else Path(cfg.pulse)
    pulse, _ = load_pulse(pulse_path, device=cfg.device, z_dim=z_dim)
    name = cfg.text_encoder or bundle.text_encoder
    enc = _text_encoder(name, bundle.model.cfg.text_dim)
    return Models(
        bundle.model, bundle.diffusion, bundle.normalizer, enc, pulse, dict(bundle.schema or {})
    )


def _start_library(start: str) -> MotionLib | None:
    if start == "rest":
        return None
    if start == "idle":
        return MotionLib.from_motions([demo_motion("demo/idle")])
    if start == "demo":
        return MotionLib.from_motions(demo_motions())
    if not Path(start).is_dir():
        raise FileNotFoundError(
            f"start {start!r} is neither idle / rest / demo nor a motion library folder"
        )
    return MotionLib.load(start)


def _check_schema(schema: dict, env: HumanoidEnv) -> None:
    """Refuse a behaviour checkpoint made for another body or control rate."""
    skel = schema.get("skeleton")
    if skel is not None and skel != env.skeleton.name:
        raise ValueError(
            f"the behaviour checkpoint was trained on body {skel!r}, the env simulates "
            f"{env.skeleton.name!r}"
        )
    for key in ("control_hz", "fps"):
        hz = schema.get(key)
        if hz is not None and abs(float(hz) * env.control_dt - 1.0) > 1e-3:
            raise ValueError(
                f"the behaviour checkpoint was trained at {hz} Hz, the env controls at "
                f"{1.0 / env.control_dt:g} Hz"
            )


@dataclass
class Play:
    """A built play: env, policy, actor, prompt scheduler (or None) and the task."""

    env: object
    policy: object
    actor: UniPhysActor
    scheduler: PromptScheduler | None
    spec: ControlTask


def build_play(cfg: PlayCfg, models: Models) -> Play:
    """Env, prompt scheduler and actor of ``cfg.task`` from ``models``."""
    spec = build_control_task(cfg.task, cfg.section, _start_library(cfg.start), cfg.video_env)
    base = HumanoidEnv(
        spec.task,
        EnvCfg(
            num_envs=cfg.num_envs,
            backend=cfg.backend,
            device=cfg.device,
            episode_length=spec.episode_steps,
            observe_sim_state=True,
        ),
    )
    base.set_seed(cfg.seed)
    if hasattr(spec.task, "set_seed"):
        spec.task.set_seed(cfg.seed + 1)
    _check_schema(models.schema, base)
    if cfg.task == "goal" and cfg.goal.goal:
        spec.task.set_goals(torch.tensor(cfg.goal.goal))
    text = bool(spec.prompts) or cfg.interactive
    scheduler = None
    if text:
        if models.text_encoder is None:
            raise ValueError("this behaviour checkpoint takes no text: play it without prompts")
        schedule = PromptSchedule.parse(spec.prompts) if spec.prompts else None
        scheduler = PromptScheduler(models.text_encoder, schedule, device=cfg.device)
    gen = torch.Generator(device=cfg.device)
    gen.manual_seed(cfg.seed)
    actor = UniPhysActor(
        models.model, models.diffusion, models.normalizer, spec.controller,
        prior=models.pulse, cost=spec.cost, text=text, device=cfg.device, generator=gen,
    )  # fmt: skip
    modules = [m for m in (scheduler, actor) if m is not None]
    env = make_controller_env(base, models.pulse, *modules)
    policy = TensorDictSequential(*modules) if scheduler is not None else actor
    return Play(env, policy, actor, scheduler, spec)


def _mean(values) -> float | None:
    vals = [v for v in values if v is not None and not math.isnan(v)]
    return sum(vals) / len(vals) if vals else None


def summarize(cfg: PlayCfg, spec: ControlTask, res: RolloutResult) -> dict:
    """The JSON summary of a run (see the module docstring)."""
    eps = res.episodes
    out = {
        "task": cfg.task,
        "episodes": len(eps),
        "num_envs": cfg.num_envs,
        "success_rate": _mean([float(e["success"]) for e in eps]) if spec.has_success else None,
        "fall_rate": _mean([float(e["fallen"]) for e in eps]),
        "mean_episode_length": _mean([e["length"] for e in eps]),
        "max_episode_length": max((e["length"] for e in eps), default=None),
        "floating_mm": _mean([e["floating_mm"] for e in eps]),
        "jerk": _mean([e["jerk"] for e in eps]),
        "fps": res.fps,
        "env_steps": res.env_steps,
        "seconds": res.seconds,
    }
    for key in ("goal_dist_m", "velocity_error_mps", "speed_error_mps", "obstacle_dist_m"):
        if eps and key in eps[0]:
            out[key] = _mean([e[key] for e in eps])
    if eps and "collided" in eps[0]:
        out["collision_rate"] = _mean([float(e["collided"]) for e in eps])
    out["prompts"] = spec.prompts
    out["controller"] = config_lib.to_dict(spec.controller)
    out["per_episode"] = eps
    return out


def _stdin_prompts(scheduler: PromptScheduler):
    """``on_step`` of the interactive mode: new prompts from stdin (a reader thread)."""
    lines: queue.Queue[str | None] = queue.Queue()

    def reader() -> None:
        for line in sys.stdin:
            lines.put(line.strip())
        lines.put(None)

    threading.Thread(target=reader, daemon=True).start()
    print("interactive: type a prompt and press enter (quit to stop)", flush=True)

    def on_step(step: int) -> bool:
        while True:
            try:
                line = lines.get_nowait()
            except queue.Empty:
                return True
            if line is None:
                continue
            if line.lower() in ("q", "quit", "exit"):
                return False
            if line:
                scheduler.set_prompt(line)
                print(f"[step {step}] prompt: {line}", flush=True)

    return on_step


def write_video(cfg: PlayCfg, spec: ControlTask, recorder: FrameRecorder, path: str) -> Path:
    """Render the recorded frames to ``path`` (MP4)."""
    from ..render import RenderCfg, Renderer, VideoWriter

    qpos, points = recorder.frames()
    rcfg = RenderCfg(
        width=cfg.width, height=cfg.height, show_ghost=False, marker_radius_m=spec.marker_radius_m
    )
    with Renderer(rcfg, num_ghosts=0) as r, VideoWriter(path, fps=rcfg.fps) as video:
        for i, q in enumerate(qpos):
            video.append(r.render(q, markers=None if points is None else points[i]))
    return Path(path)


def run_play(cfg: PlayCfg, models: Models | None = None) -> dict:
    """Run ``cfg`` and return its summary (see the module docstring); writes ``cfg.video``.

    Args:
        cfg: what to play.
        models: the trained parts (default: :func:`load_models` of ``cfg``).

    Raises:
        FileNotFoundError: a checkpoint is missing (the shipped ones name the command that
            makes them).
        ValueError: an unknown task, an empty prompt, a goal of the wrong shape, or a checkpoint
            that does not match the env.
    """
    if cfg.threads > 0 and torch.device(cfg.device).type == "cpu":
        torch.set_num_threads(cfg.threads)
    models = models if models is not None else load_models(cfg)
    if cfg.interactive and cfg.task in ("unconditional",):
        raise ValueError("interactive prompts need a text task (e.g. --task text)")
    play = build_play(cfg, models)
    recorder = None
    if cfg.video:
        recorder = FrameRecorder(cfg.video_env, cfg.video_steps, play.spec.markers)
    on_step = _stdin_prompts(play.scheduler) if cfg.interactive else None
    res = run_episodes(
        play.env, play.policy, play.actor, cfg.episodes, play.spec.metrics,
        recorder=recorder, on_step=on_step, progress=cfg.progress,
    )  # fmt: skip
    out = summarize(cfg, play.spec, res)
    if recorder is not None:
        out["video"] = str(write_video(cfg, play.spec, recorder, cfg.video))
    out["stopped"] = res.stopped
    return out


def play_cfg(task: str, **kw) -> PlayCfg:
    """A :class:`PlayCfg` of ``task`` with top-level fields ``kw`` (a convenience)."""
    return replace(PlayCfg(task=task), **kw)
