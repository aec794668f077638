"""The controller's evaluation as the paper reports it (``docs/DESIGN.md`` section 7).

:func:`evaluate_controller` runs one suite (:meth:`ControllerEvalCfg.paper` or ``.quick()``, a
CPU-sized smoke version) with one behaviour model and no per-task tuning, and returns the numbers
as a dict; :func:`format_tables` prints them shaped like the paper's tables.

* **Robustness** (Table 4): unconditional rollouts from random standing frames until a fall or
  3000 steps (100 s), 150 episodes, for the full-sequence, gradual and autoregressive schedules
  with and without stabilisation (``h = 4, H = 8, T_a = 8``); mean / max episode length.
* **Goal reaching** (Table 2): pelvis goal at 0.9 m, success within 0.3 m for 5 consecutive
  steps; walk-near (1-2 m, "walk"), walk-far (2-6 m, "walk"), jog (1-6 m, "jog"); success rate.
* **Velocity control** (Table 2): a uniform direction and speed in 0-2 m/s every 500 steps; the
  error ``|v_bar - v*|`` (m/s) of the 1-s mean pelvis velocity, over the steps from 120 after
  each change to the next.
* **Obstacle avoidance**: a sphere spawned about 2 m away pursuing the character; success when
  the pelvis is 3 m from it with no collision and no fall; 50 episodes.
* **Text control** (Table 1): prompts from standing, floating and jerk (no semantic score: the
  paper's is a user study).
* **FPS**: control steps per second at batch 1, per schedule, classifier-free guidance on
  (simulation, decoding and planning; the device of the run).

Every part reports floating (mm; per step ``1000 max(0, lowest foot point - 5 mm)``, mean per
episode) and jerk (m/s³; per step the mean over bodies of ``|third backward difference of the
position| / dt³``, mean per episode), then means over episodes (:mod:`.metrics`).

Example:
    >>> res = evaluate_controller(ControllerEvalCfg.quick(), models)   # doctest: +SKIP
    >>> print(format_tables(res))                                      # doctest: +SKIP
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch

from .. import config as config_lib
from .play import Models, PlayCfg, build_play, summarize
from .rollout import run_episodes

__all__ = ["ControllerEvalCfg", "SUITES", "evaluate_controller", "format_tables", "FORMULAS"]

SUITES = ("paper", "quick")

FORMULAS = {
    "floating_mm": "per step 1000*max(0, min over foot-box corners of height - 0.005); "
    "mean over the episode's steps, then over episodes",
    "jerk": "per step mean over the 24 bodies of |p_t - 3p_{t-1} + 3p_{t-2} - p_{t-3}| / dt^3 "
    "(m/s^3, dt = 1/30 s), from the 4th frame; mean over the episode, then over episodes",
    "goal_success": "pelvis within 0.3 m (3-D) of the goal (height 0.9 m) for 5 consecutive steps "
    "before a fall or the episode's end",
    "velocity_error_mps": "|v_bar - v*| with v_bar the pelvis xy velocity averaged over the last "
    "30 steps, over the steps 120..499 after each target change; mean per episode",
    "obstacle_success": "pelvis >= 3 m (xy) from the sphere's centre with no body origin within "
    "radius + 0.08 m of it and no fall",
    "episode_length": "steps until a fall (a non-foot body below 0.15 m or touching the floor) "
    "or the limit",
    "fps": "control steps per second of the whole loop (physics, decoder, planning), batch 1",
}

SCHEDULE_ROWS = (
    ("full_sequence", "Full-sequence"),
    ("pyramid", "Gradual"),
    ("autoregressive", "Autoregressive"),
)


@dataclass(frozen=True)
class ControllerEvalCfg:
    """Episode counts and lengths of a suite (the paper's by default).

    Attributes:
        num_envs: envs in parallel per part (at most the part's episodes).
        robust_episodes, robust_steps: robustness rollouts.
        stabilization_level: ``n`` of the "with stabilisation" rows.
        goal_episodes, goal_steps: per goal setting.
        velocity_episodes, velocity_steps, velocity_change_steps, velocity_transition_steps:
            velocity control (``velocity_steps / velocity_change_steps`` targets per episode).
        obstacle_episodes, obstacle_steps: obstacle avoidance.
        text_prompts, text_episodes, text_steps: text control (episodes per prompt).
        fps_steps: steps of each batch-1 FPS run.
    """

    num_envs: int = 64
    robust_episodes: int = 150
    robust_steps: int = 3000
    stabilization_level: int = 3
    goal_episodes: int = 100
    goal_steps: int = 600
    velocity_episodes: int = 5
    velocity_steps: int = 10000
    velocity_change_steps: int = 500
    velocity_transition_steps: int = 120
    obstacle_episodes: int = 50
    obstacle_steps: int = 600
    text_prompts: tuple[str, ...] = (
        "walk forward", "jog", "turn left", "turn right", "walk backward", "wave the right hand",
        "jump", "sidestep to the left", "stand idle", "kick with the right leg",
    )  # fmt: skip
    text_episodes: int = 15
    text_steps: int = 300
    fps_steps: int = 96

    @classmethod
    def paper(cls) -> ControllerEvalCfg:
        return cls()

    @classmethod
    def quick(cls) -> ControllerEvalCfg:
        """Tiny counts for a CPU smoke run (CI): every part, a few short episodes."""
        return cls(
            num_envs=2, robust_episodes=2, robust_steps=24, goal_episodes=2, goal_steps=24,
            velocity_episodes=1, velocity_steps=40, velocity_change_steps=20,
            velocity_transition_steps=4, obstacle_episodes=2, obstacle_steps=24,
            text_prompts=("walk forward",), text_episodes=2, text_steps=24, fps_steps=16,
        )  # fmt: skip

    @classmethod
    def suite(cls, name: str) -> ControllerEvalCfg:
        if name not in SUITES:
            raise ValueError(f"unknown suite {name!r}; known: {', '.join(SUITES)}")
        return cls.paper() if name == "paper" else cls.quick()


@dataclass
class _Runner:
    base: PlayCfg
    models: Models
    cfg: ControllerEvalCfg
    log: list = field(default_factory=list)

    def run(self, task: str, episodes: int, section, *, max_steps: int | None = None) -> dict:
        n = max(1, min(self.cfg.num_envs, episodes))
        pc = replace(self.base, task=task, episodes=episodes, num_envs=n, video="")
        pc = replace(pc, **{task: section})
        play = build_play(pc, self.models)
        res = run_episodes(
            play.env, play.policy, play.actor, episodes, play.spec.metrics, max_steps=max_steps,
            progress=self.base.progress,
        )  # fmt: skip
        out = summarize(pc, play.spec, res)
        if self.base.progress:
            print(f"{task}: {episodes} episodes in {res.seconds:.1f} s", flush=True)
        return out


def _robustness(r: _Runner) -> list[dict]:
    rows = []
    for schedule, _ in SCHEDULE_ROWS:
        for n in (r.cfg.stabilization_level, 0):
            ctrl = replace(
                r.base.unconditional.controller, schedule=schedule, stabilization_level=n
            )
            sec = replace(r.base.unconditional, controller=ctrl, episode_steps=r.cfg.robust_steps)
            out = r.run("unconditional", r.cfg.robust_episodes, sec)
            rows.append({"schedule": schedule, "stabilization_level": n, **_brief(out)})
    return rows


def _brief(out: dict) -> dict:
    keep = (
        "episodes", "success_rate", "fall_rate", "mean_episode_length", "max_episode_length",
        "floating_mm", "jerk", "fps", "goal_dist_m", "velocity_error_mps", "speed_error_mps",
        "collision_rate",
    )  # fmt: skip
    return {k: out[k] for k in keep if k in out}


def _goal(r: _Runner) -> dict:
    settings = {
        "walk_near": ("walk", (1.0, 2.0)),
        "walk_far": ("walk", (2.0, 6.0)),
        "jog": ("jog", (1.0, 6.0)),
    }
    out = {}
    for key, (prompt, dist) in settings.items():
        sec = replace(
            r.base.goal, prompt=prompt, episode_steps=r.cfg.goal_steps,
            task=replace(r.base.goal.task, distance_m=dist), goal=(),
        )  # fmt: skip
        out[key] = _brief(r.run("goal", r.cfg.goal_episodes, sec))
    return out


def _velocity(r: _Runner) -> dict:
    c = r.cfg
    task = replace(
        r.base.velocity.task,
        change_every_steps=c.velocity_change_steps,
        transition_steps=c.velocity_transition_steps,
    )
    sec = replace(r.base.velocity, task=task, episode_steps=c.velocity_steps)
    return _brief(r.run("velocity", c.velocity_episodes, sec))


def _obstacle(r: _Runner) -> dict:
    sec = replace(r.base.obstacle, episode_steps=r.cfg.obstacle_steps)
    return _brief(r.run("obstacle", r.cfg.obstacle_episodes, sec))


def _text(r: _Runner) -> dict:
    per = {}
    for prompt in r.cfg.text_prompts:
        sec = replace(r.base.text, prompts=f"{prompt}:0", episode_steps=r.cfg.text_steps)
        per[prompt] = _brief(r.run("text", r.cfg.text_episodes, sec))

    def mean(key):
        vals = [v[key] for v in per.values() if v.get(key) is not None]
        return sum(vals) / len(vals) if vals else None

    return {
        "floating_mm": mean("floating_mm"),
        "jerk": mean("jerk"),
        "fall_rate": mean("fall_rate"),
        "mean_episode_length": mean("mean_episode_length"),
        "per_prompt": per,
    }


def _fps(r: _Runner) -> dict:
    out = {}
    for schedule, _ in SCHEDULE_ROWS:
        ctrl = replace(r.base.text.controller, schedule=schedule)
        sec = replace(r.base.text, controller=ctrl, episode_steps=10**6)
        base = replace(r.cfg, num_envs=1)
        runner = _Runner(r.base, r.models, base)
        res = runner.run("text", 1, sec, max_steps=r.cfg.fps_steps)
        out[schedule] = res["fps"]
    return out


def evaluate_controller(
    cfg: ControllerEvalCfg, models: Models, base: PlayCfg | None = None
) -> dict:
    """Run every part of the suite; the numbers as a dict (``format_tables`` prints them).

    Args:
        cfg: episode counts and lengths.
        models: the trained parts (:func:`~uniphys_rl.control.play.load_models`).
        base: device, backend, seed, initial states and the tasks' sections (controller
            settings, costs) every part starts from (default: :class:`PlayCfg`).
    """
    base = base if base is not None else PlayCfg()
    if base.threads > 0 and torch.device(base.device).type == "cpu":
        torch.set_num_threads(base.threads)  # as run_play (see PlayCfg.threads)
    r = _Runner(base, models, cfg)
    text = models.text_encoder is not None
    res = {
        "suite": config_lib.to_dict(cfg),
        "robustness": _robustness(r),
        "goal": _goal(r) if text else None,
        "velocity": _velocity(r),
        "obstacle": _obstacle(r),
        "text": _text(r) if text else None,
        "fps_batch1": _fps(r) if text else None,
        "formulas": FORMULAS,
        "device": base.device,
        "backend": base.backend,
    }
    return res


def _f(x, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    """Right-aligned columns (the first left-aligned) under ``header``."""
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]

    def line(r):
        return "  ".join(
            c.ljust(w) if i == 0 else c.rjust(w)
            for i, (c, w) in enumerate(zip(r, widths, strict=True))
        )

    return [line(header), *[line(r) for r in rows]]


def _mean_of(parts: list[dict], key: str) -> float | None:
    vals = [p[key] for p in parts if p.get(key) is not None]
    return sum(vals) / len(vals) if vals else None


def format_tables(res: dict) -> str:
    """The results as text tables shaped like the paper's (Tables 1, 2 and 4, obstacle, FPS)."""
    names = dict(SCHEDULE_ROWS)
    suite = res["suite"]
    out = [
        f"Robustness: unconditional rollouts, {suite['robust_episodes']} episodes of at most "
        f"{suite['robust_steps']} steps"
    ]
    rows = [
        [
            names[r["schedule"]],
            f"n={r['stabilization_level']}" if r["stabilization_level"] else "off",
            _f(r["mean_episode_length"], ".1f"),
            _f(r["max_episode_length"], "d"),
            _f(r["floating_mm"]),
            _f(r["jerk"], ".1f"),
            _f(r["fps"], ".1f"),
        ]
        for r in res["robustness"]
    ]
    head = ["schedule", "stabilisation", "mean length", "max length", "floating mm", "jerk", "FPS"]
    out += _table(head, rows)
    g, v = res.get("goal"), res["velocity"]
    goal = list(g.values()) if g else []
    sr = [_f(g[k]["success_rate"]) if g else "-" for k in ("walk_near", "walk_far", "jog")]
    out += ["", "Multi-task control: goal reaching (success rate) | velocity control"]
    head = ["", "[walk]-near", "[walk]-far", "[jog]", "floating mm", "jerk", "|", "error m/s",
            "floating mm", "jerk"]  # fmt: skip
    row = ["UniPhys", *sr, _f(_mean_of(goal, "floating_mm")), _f(_mean_of(goal, "jerk"), ".1f"),
           "|", _f(v.get("velocity_error_mps"), ".3f"), _f(v["floating_mm"]), _f(v["jerk"], ".1f")]  # fmt: skip
    out += _table(head, [row])
    o = res["obstacle"]
    out += ["", f"Obstacle avoidance: {o['episodes']} episodes"]
    head = ["", "success", "collisions", "falls", "floating mm", "jerk"]
    row = ["UniPhys", _f(o["success_rate"]), _f(o.get("collision_rate")), _f(o["fall_rate"]),
           _f(o["floating_mm"]), _f(o["jerk"], ".1f")]  # fmt: skip
    out += _table(head, [row])
    t = res.get("text")
    if t is not None:
        out += ["", "Text control (from standing)"]
        head = ["", "floating mm", "jerk", "falls", "mean length"]
        row = ["UniPhys", _f(t["floating_mm"]), _f(t["jerk"], ".1f"), _f(t["fall_rate"]),
               _f(t["mean_episode_length"], ".1f")]  # fmt: skip
        out += _table(head, [row])
    fps = res.get("fps_batch1")
    if fps is not None:
        out += ["", f"FPS at batch 1, CFG on ({res['device']}, {res['backend']})"]
        out += _table(
            ["", *[names[k] for k in fps]], [["FPS", *[_f(x, ".1f") for x in fps.values()]]]
        )
    out += ["", "Formulas:", *[f"  {k}: {v}" for k, v in res["formulas"].items()]]
    return "\n".join(out)
