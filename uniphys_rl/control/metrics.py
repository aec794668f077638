"""Motion quality of controller rollouts, streamed per env and episode: floating and jerk.

Both come from the simulator state alone (``"sim"``), so every task reports them the same way
(``docs/DESIGN.md`` section 7; PhysDiff / CLoSD's convention, with no reference motion):

* **floating (mm)**: per step, ``1000 max(0, h_foot - tol)`` with ``h_foot`` the height above the
  floor of the lowest corner of the four foot boxes (ankles and toes;
  :func:`~uniphys_rl.kinematics.lowest_foot_height`) and ``tol`` = 5 mm (PhysDiff's tolerance);
  averaged over the episode's steps. It counts flight phases too (a jog), as PhysDiff does for
  generated motion without contact labels.
* **jerk (m/s³)**: per step, the mean over the 24 bodies of ``|p_t - 3 p_{t-1} + 3 p_{t-2} -
  p_{t-3}| / dt³`` (:func:`~uniphys_rl.tasks.rewards.jerk`, the tracking task's formula, body
  origins, world frame), averaged over the episode's steps from its fourth frame on.

Example:
    >>> q = MotionQuality(2, "cpu", dt=1 / 30)
    >>> q.start(torch.ones(2, dtype=torch.bool), body_pos, body_rot)    # doctest: +SKIP
    >>> q.update(body_pos, body_rot)                                     # doctest: +SKIP
    >>> q.means()["floating_mm"].shape                                   # doctest: +SKIP
    torch.Size([2])
"""

from __future__ import annotations

import torch

from ..character.skeleton import Skeleton
from ..kinematics import lowest_foot_height
from ..tasks.rewards import jerk

__all__ = ["MotionQuality", "floating_mm"]


def floating_mm(
    body_pos: torch.Tensor,
    body_rot: torch.Tensor,
    tolerance_m: float = 0.005,
    skeleton: Skeleton | None = None,
) -> torch.Tensor:
    """``(N,)`` floating of one step: ``1000 max(0, lowest foot point - tolerance)`` (mm)."""
    low = lowest_foot_height(body_pos, body_rot, skeleton).amin(-1)
    return 1000.0 * (low - tolerance_m).clamp_min(0.0)


class MotionQuality:
    """Per-env sums of floating and jerk over the running episode (no host syncs).

    Args:
        num_envs: batch size.
        device: where the sums live.
        dt: control step (s).
        tolerance_m: floating tolerance.
        skeleton: the body (default: the built-in one).
    """

    def __init__(
        self,
        num_envs: int,
        device: torch.device | str,
        dt: float,
        tolerance_m: float = 0.005,
        skeleton: Skeleton | None = None,
    ) -> None:
        self.dt, self.tol, self.skeleton = dt, tolerance_m, skeleton
        dev = torch.device(device)
        self.pos_hist = torch.zeros(4, num_envs, 24, 3, device=dev)
        self.frames = torch.zeros(num_envs, dtype=torch.long, device=dev)
        self.float_sum = torch.zeros(num_envs, device=dev)
        self.float_n = torch.zeros(num_envs, device=dev)
        self.jerk_sum = torch.zeros(num_envs, device=dev)
        self.jerk_n = torch.zeros(num_envs, device=dev)

    def start(self, mask: torch.Tensor, body_pos: torch.Tensor, body_rot: torch.Tensor) -> None:
        """New episodes for envs ``mask (N,)`` whose first frame is ``body_pos``/``body_rot``."""
        m = mask.to(torch.bool)
        self.pos_hist = torch.where(m[None, :, None, None], body_pos[None], self.pos_hist)
        self.frames = torch.where(m, torch.ones_like(self.frames), self.frames)
        for name in ("float_sum", "float_n", "jerk_sum", "jerk_n"):
            v = getattr(self, name)
            setattr(self, name, torch.where(m, torch.zeros_like(v), v))

    def update(self, body_pos: torch.Tensor, body_rot: torch.Tensor) -> None:
        """Fold in the frame ``(N, 24, 3|4)`` reached by a step."""
        self.pos_hist = torch.cat((self.pos_hist[1:], body_pos[None]), 0)
        self.frames = self.frames + 1
        self.float_sum = self.float_sum + floating_mm(body_pos, body_rot, self.tol, self.skeleton)
        self.float_n = self.float_n + 1
        ok = self.frames >= 4
        j = jerk(self.pos_hist, self.dt)
        self.jerk_sum = self.jerk_sum + torch.where(ok, j, torch.zeros_like(j))
        self.jerk_n = self.jerk_n + ok.float()

    def means(self) -> dict[str, torch.Tensor]:
        """``{"floating_mm": (N,), "jerk": (N,)}`` of the running episodes (NaN: no steps yet)."""
        nan = torch.full_like(self.float_sum, float("nan"))
        return {
            "floating_mm": torch.where(self.float_n > 0, self.float_sum / self.float_n, nan),
            "jerk": torch.where(self.jerk_n > 0, self.jerk_sum / self.jerk_n, nan),
        }
