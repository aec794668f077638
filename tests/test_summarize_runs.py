"""tools/summarize_runs.py: curves of several runs side by side, clear errors on bad folders."""

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _run(*args):
    return subprocess.run(
        [sys.executable, str(REPO / "tools" / "summarize_runs.py"), *map(str, args)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def test_window_means_at_frame_counts(tmp_path):
    run = tmp_path / "r1"
    run.mkdir()
    rows = [{"iteration": i, "frames": 100 * i, "episode_length": float(i)} for i in range(1, 11)]
    (run / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    out = tmp_path / "s.json"
    res = _run(
        run, "--at-frames", 550, 5000, "--keys", "episode_length", "--window", 3, "--json", out
    )
    assert res.returncode == 0, res.stderr
    s = json.loads(out.read_text())["runs"][0]
    assert s["at"]["550"]["frames"] == 500 and s["at"]["550"]["episode_length"] == 4.0  # (3+4+5)/3
    assert s["at"]["5000"] is None  # past the run's end
    assert s["end"]["episode_length"] == 9.0 and "r1" in res.stdout


def test_bad_folders_are_named(tmp_path):
    res = _run(tmp_path / "nope")
    assert res.returncode == 2 and "nope: no metrics.jsonl" in res.stderr
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "metrics.jsonl").write_text('{"frames": 1}\nnot json\n')
    res = _run(tmp_path / "bad")
    assert res.returncode == 2 and "metrics.jsonl:2: not JSON" in res.stderr
