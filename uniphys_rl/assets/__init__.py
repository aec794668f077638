"""The checkpoints shipped with the project (fp16, produced by the commands in ``BENCHMARKS.md``).

* ``tracker.pt`` — the PPO motion tracker trained on all the real clips (stage 3); the default
  teacher of the latent action space.
* ``pulse.pt`` — the PULSE-style encoder / prior / decoder distilled from it (stage 4); the default
  latent model of dataset collection and of the controller.
* ``uniphys.pt`` — the behaviour model (stage 6), trained on the dataset collected with it.

:func:`shipped` returns the path of one of them, or raises a clear error naming the file and the
command that makes it when this copy of the project does not have it.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["ASSETS_DIR", "SHIPPED", "shipped", "has_shipped"]

ASSETS_DIR = Path(__file__).resolve().parent

SHIPPED: dict[str, str] = {
    "tracker": "tracker.pt",
    "pulse": "pulse.pt",
    "uniphys": "uniphys.pt",
}

_MAKE = {
    "tracker": "python recipes/train_tracker.py --recipe recipes/tracker_gpu.yaml --motions LIB",
    "pulse": "python recipes/train_pulse.py --teacher TRACKER",
    "uniphys": "python recipes/train_uniphys.py --data DATASET",
}


def has_shipped(name: str) -> bool:
    return (ASSETS_DIR / SHIPPED[name]).is_file()


def shipped(name: str) -> Path:
    """Path of the shipped checkpoint ``name`` (``"tracker"``, ``"pulse"``, ``"uniphys"``)."""
    if name not in SHIPPED:
        raise KeyError(f"no shipped checkpoint named {name!r}; known: {sorted(SHIPPED)}")
    path = ASSETS_DIR / SHIPPED[name]
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: the shipped {name} checkpoint is missing from this copy of uniphys-rl; "
            f"pass a checkpoint explicitly or make one with `{_MAKE[name]}`"
        )
    return path
