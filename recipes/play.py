"""Play a task with the trained controller: episodes, metrics JSON, an MP4.

    python recipes/play.py --task {unconditional,text,goal,velocity,obstacle} [options]
        [--episodes N] [--num-envs M] [--json OUT] [--video OUT.mp4] [key.sub=value ...]

Examples:
    python recipes/play.py --task goal --video runs/play/goal.mp4 --json runs/play/goal.json
    python recipes/play.py --task goal --goal 3,1 --prompt jog
    python recipes/play.py --task text --prompts "walk:0,jog:150,turn left:300" --video t.mp4
    python recipes/play.py --task text --interactive       # type prompts while it runs
    python recipes/play.py --task velocity --num-envs 16 --device cuda --backend warp
    python recipes/play.py --task obstacle goal.controller.guidance.samples=3 obstacle.task.radius_m=0.3

Options are shortcuts for keys of ``uniphys_rl.control.play.PlayCfg`` (``--recipe`` YAML files
override its defaults, ``key.sub=value`` arguments override both; a typo is an error naming the
key). The shipped checkpoints are used unless ``--checkpoint`` / ``--pulse`` name others. The JSON
has ``task``, ``episodes``, ``success_rate`` (null where the task has no success),
``mean_episode_length``, ``floating_mm``, ``jerk``, ``fps`` and ``per_episode`` (one entry each).
Exit code 2 with one line on bad input (unknown task, empty prompt, a goal of the wrong shape, a
checkpoint that does not match the env, a missing checkpoint).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

from uniphys_rl import config as config_lib
from uniphys_rl.control.config import TASKS
from uniphys_rl.learning.run_cli import write_json

DEFAULT_RECIPE = Path(__file__).with_name("play.yaml")


def _nested(data: dict, key: str, value) -> None:
    d = data
    *head, last = key.split(".")
    for k in head:
        d = d.setdefault(k, {})
    d[last] = value


def _merge(base: dict, new: dict) -> None:
    """Merge ``new`` into ``base`` key by key (nested mappings merged, other values replaced)."""
    for k, v in new.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            _merge(base[k], v)
        else:
            base[k] = v


def _goal(text: str) -> list[float]:
    try:
        goal = [float(x) for x in text.split(",")]
    except ValueError:
        raise ValueError(
            f"--goal takes numbers 'x,y' or 'x,y,z' (m, world), got {text!r}"
        ) from None
    if len(goal) not in (2, 3):
        raise ValueError(f"--goal takes 'x,y' or 'x,y,z' (m, world), got {len(goal)} numbers")
    return goal


def build_cfg(args: argparse.Namespace):
    """The :class:`PlayCfg` of the command line (recipe, then flags, then overrides)."""
    from uniphys_rl.control.play import PlayCfg

    # start from the resolved defaults: a section's controller defaults are its task's preset,
    # which a partial override (goal.controller.guidance.samples=3) must keep
    data = config_lib.to_dict(PlayCfg())
    if args.recipe:
        p = Path(args.recipe)
        if not p.is_file():
            raise config_lib.ConfigError(f"{p}: no such recipe file")
        recipe = yaml.safe_load(p.read_text()) or {}
        if not isinstance(recipe, dict):
            raise config_lib.ConfigError(f"{p}: a recipe must be a mapping of keys to values")
        _merge(data, recipe)
    flags = {
        "task": args.task,
        "episodes": args.episodes,
        "num_envs": args.num_envs,
        "device": args.device,
        "backend": args.backend,
        "seed": args.seed,
        "uniphys": args.checkpoint,
        "pulse": args.pulse,
        "start": args.start,
        "video": args.video,
        "progress": args.progress or None,
        "interactive": args.interactive or None,
    }
    for key, value in flags.items():
        if value is not None:
            _nested(data, key, value)
    task = data["task"]
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; choose one of {', '.join(TASKS)}")
    if args.prompts is not None:
        _nested(data, "text.prompts", args.prompts)
    if args.prompt is not None:
        if task not in ("goal", "velocity", "obstacle"):
            raise ValueError("--prompt sets the style of goal / velocity / obstacle; use --prompts")
        _nested(data, f"{task}.prompt", args.prompt)
    if args.goal is not None:
        _nested(data, "goal.goal", _goal(args.goal))
    if args.episode_steps is not None:
        _nested(data, f"{task}.episode_steps", args.episode_steps)
    if args.interactive and task != "text":
        raise ValueError("--interactive reads prompts: use it with --task text")
    return config_lib.from_dict(PlayCfg, data, args.overrides, where=args.recipe or "defaults")


def summary_line(res: dict) -> str:
    def f(key, spec=".1f"):
        return "-" if res.get(key) is None else format(res[key], spec)

    sr = "" if res["success_rate"] is None else f"success rate {f('success_rate', '.2f')}, "
    return (
        f"{res['task']}: {res['episodes']} episodes, {sr}mean length "
        f"{f('mean_episode_length')} steps, floating {f('floating_mm')} mm, jerk {f('jerk')} "
        f"m/s^3, {f('fps')} FPS"
    )


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--task", help=f"one of {', '.join(TASKS)} (default: goal)")
    ap.add_argument("--recipe", default=str(DEFAULT_RECIPE), help="YAML recipe ('' for none)")
    ap.add_argument("--episodes", type=int)
    ap.add_argument("--num-envs", type=int, help="envs in parallel (each its own goal/target)")
    ap.add_argument("--episode-steps", type=int, help="episode length of the task (steps)")
    ap.add_argument("--prompts", help="text: 'prompt:start_step,...' (e.g. 'walk:0,jog:150')")
    ap.add_argument("--prompt", help="goal/velocity/obstacle: a style prompt (e.g. jog)")
    ap.add_argument("--goal", help="goal: a fixed goal 'x,y[,z]' (m, world; the start is 0,0)")
    ap.add_argument("--interactive", action="store_true", help="text: read prompts from stdin")
    ap.add_argument("--checkpoint", help="behaviour model checkpoint (default: shipped)")
    ap.add_argument("--pulse", help="latent model checkpoint (default: shipped)")
    ap.add_argument("--device")
    ap.add_argument("--backend", help="mujoco (CPU) or warp (GPU)")
    ap.add_argument("--seed", type=int)
    ap.add_argument("--start", help="initial states: idle, rest, demo or a motion library")
    ap.add_argument("--json", help="write the metrics here")
    ap.add_argument("--video", help="write an MP4 of env 0 here")
    ap.add_argument("--progress", action="store_true")
    ap.add_argument("overrides", nargs="*", help="key.sub=value (PlayCfg keys)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    from uniphys_rl.behavior.text import TextEncoderUnavailableError
    from uniphys_rl.control.play import run_play
    from uniphys_rl.learning.checkpoint import CheckpointError

    try:
        cfg = build_cfg(args)
        res = run_play(cfg)
    except (ValueError, FileNotFoundError, CheckpointError, TextEncoderUnavailableError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(summary_line(res))
    if "video" in res:
        print(f"video: {res['video']}")
    write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
