"""Shared fixtures.

``shared_data``: the real motion capture in ``../shared/data`` (CMU BVH clips, AMP poselib
clips). It is never copied into the project. On CI (``CI`` set) a missing folder fails the run;
elsewhere the tests that need it are skipped with the reason.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

# Tiny tensors gain nothing from intra-op threads, and OpenMP threads spin-waiting beside MuJoCo's
# worker threads on a 2-core machine slow some tests down by 40x (seen here).
torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("UNIPHYS_SHARED_DATA", REPO.parent / "shared" / "data"))


def _need(path: Path) -> Path:
    if not path.exists():
        msg = f"real motion data not found at {path} (set UNIPHYS_SHARED_DATA)"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return path


@pytest.fixture(scope="session")
def shared_data() -> Path:
    return _need(SHARED_DATA)


@pytest.fixture(scope="session")
def cmu_dir(shared_data) -> Path:
    return _need(shared_data / "cmu")


@pytest.fixture(scope="session")
def amp_dir(shared_data) -> Path:
    return _need(shared_data / "amp")


def smooth_motion(name: str = "smooth", frames: int = 90, fps: float = 30.0, seed: int = 0):
    """A synthetic clip with smooth random joint motion, a turning root and forward travel."""
    import math

    import torch

    from uniphys_rl.kinematics import local_rot_from_dof
    from uniphys_rl.motion import LabelSegment, Motion
    from uniphys_rl.rotations import quat_from_yaw

    g = torch.Generator().manual_seed(seed)
    t = torch.arange(frames, dtype=torch.float64)[:, None] / fps
    amp = torch.rand(1, 69, generator=g, dtype=torch.float64) * 0.5
    freq = 0.5 + torch.rand(1, 69, generator=g, dtype=torch.float64)
    phase = torch.rand(1, 69, generator=g, dtype=torch.float64) * 2 * math.pi
    dof = amp * torch.sin(2 * math.pi * freq * t + phase)
    yaw = 0.4 * t[:, 0]
    root_rot = quat_from_yaw(yaw)
    root = torch.stack(
        (1.1 * t[:, 0], 0.2 * torch.sin(t[:, 0]), 0.95 + 0.02 * torch.sin(6 * t[:, 0])), -1
    )
    return Motion(
        name,
        root.float(),
        local_rot_from_dof(root_rot, dof).float(),
        fps,
        source="synthetic",
        labels=[LabelSegment(0.0, (frames - 1) / fps, "walk")],
    )


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a module's tests, restored after (``run_play`` sets its own count;
    use with ``pytestmark = pytest.mark.usefixtures("one_thread")``)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def export_small_pulse(folder: Path) -> Path:
    """A small untrained PULSE model (seed 0), exported like a trained one (fp16).

    Writes ``folder/last.pt`` (a ``"pulse"`` training checkpoint) and returns ``folder/pulse.pt``.
    """
    from uniphys_rl import config as config_lib
    from uniphys_rl.learning.checkpoint import save_checkpoint
    from uniphys_rl.learning.pulse import PulseModel, PulseModelCfg, export_pulse

    torch.manual_seed(0)
    cfg = PulseModelCfg.small()
    m = PulseModel(cfg)
    run = {"kind": "pulse", "compat": m.compat, "config": {}, "model_cfg": config_lib.to_dict(cfg)}
    save_checkpoint(folder / "last.pt", {**run, "model": m.state_dict(), "iteration": 0})
    return export_pulse(folder / "last.pt", folder / "pulse.pt")
