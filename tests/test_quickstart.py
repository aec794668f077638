"""The README's first command (the main job) on the shipped checkpoints, shortened."""

import json
import subprocess
import sys
from pathlib import Path

from uniphys_rl.assets import SHIPPED, has_shipped

ROOT = Path(__file__).resolve().parents[1]


def test_every_checkpoint_ships_within_budget():
    budget_mb = {"tracker": 10, "pulse": 10, "uniphys": 16}
    for name in SHIPPED:
        assert has_shipped(name), f"uniphys_rl/assets/{SHIPPED[name]} is missing"
        size = (ROOT / "uniphys_rl" / "assets" / SHIPPED[name]).stat().st_size / 2**20
        assert size <= budget_mb[name], f"{name}: {size:.1f} MB > {budget_mb[name]} MB"


def test_quickstart_plays_a_text_episode(tmp_path):
    res = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "quickstart.py"), "--out", str(tmp_path),
         "--steps", "24", "--prompts", "walk:0,run:12", "--no-video"],
        capture_output=True, text=True, timeout=600, cwd=tmp_path,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads((tmp_path / "play_text.json").read_text())
    assert out["task"] == "text" and out["episodes"] == 1
    assert 1 <= out["mean_episode_length"] <= 24
    for k in ("floating_mm", "jerk", "fps"):
        assert out[k] == out[k] and out[k] >= 0  # present, finite, not negative
    assert "text control (walk:0,run:12)" in res.stdout
    assert (tmp_path / "demo_lib").is_dir()
