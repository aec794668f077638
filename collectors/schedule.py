"""Which env tracks which motions: a balanced plan, and the tracking task that follows it.

:func:`plan_slots` shares the motions out over the env *slots* of all workers (longest
processing time first: each clip goes to the least loaded slot), so that every slot finishes at
about the same time. :class:`ScheduledTrackingTask` is the PHC tracking task
(:class:`~uniphys_rl.tasks.TrackingTask`) in evaluation mode -- every clip from its first frame,
no random heading, no early termination but the success rule -- where env ``i`` runs the clips
of its slot in order, each once. A slot that has run all its clips is *idle*: it keeps
stepping (a batched env steps all envs) and reports ``motion_id = -1``.

Example:
    >>> plan_slots([100, 50, 50, 40], 2)
    [[0, 3], [1, 2]]
"""

from __future__ import annotations

import heapq
from collections.abc import Sequence
from dataclasses import replace

import torch

from uniphys_rl.motion import MotionLib
from uniphys_rl.tasks import TrackingCfg, TrackingTask

__all__ = ["plan_slots", "ScheduledTrackingTask", "tracking_cfg"]


def plan_slots(costs: Sequence[float], num_slots: int) -> list[list[int]]:
    """Indices ``0 .. len(costs) - 1`` shared out over ``num_slots`` lists of similar total cost.

    Longest first, each to the least loaded slot (ties: the lower slot); within a slot the
    order is the assignment order. Deterministic.
    """
    if num_slots < 1:
        raise ValueError(f"num_slots must be >= 1, got {num_slots}")
    slots: list[list[int]] = [[] for _ in range(num_slots)]
    heap = [(0.0, i) for i in range(num_slots)]
    for j in sorted(range(len(costs)), key=lambda j: (-costs[j], j)):
        load, i = heapq.heappop(heap)
        slots[i].append(j)
        heapq.heappush(heap, (load + float(costs[j]), i))
    return slots


def tracking_cfg(success_threshold_m: float = 0.5) -> TrackingCfg:
    """The task settings of collection: each clip from frame 0, no random heading, and only
    PHC's failure rule (mean body error above ``success_threshold_m``) ends it early."""
    return replace(
        TrackingCfg(),
        random_start=False,
        random_heading=False,
        termination_distance_m=None,
        success_threshold_m=success_threshold_m,
    )


class ScheduledTrackingTask(TrackingTask):
    """Tracking where env ``i`` runs the clips ``slots[i]`` in order, each once from frame 0.

    Args:
        motion_lib: the clips.
        slots: one list of clip indices per env.
        success_threshold_m: see :func:`tracking_cfg`.

    A clip is taken from the slot when its env is reset after having stepped, so a reset that
    repeats the previous one (nothing stepped in between) starts the same clip again instead of
    skipping one. The ``"motion_id"`` metric is ``-1`` for idle envs.
    """

    def __init__(
        self, motion_lib: MotionLib, slots: Sequence[Sequence[int]], success_threshold_m=0.5
    ):
        super().__init__(motion_lib, tracking_cfg(success_threshold_m))
        self.slots = [[int(j) for j in s] for s in slots]
        bad = [j for s in self.slots for j in s if not 0 <= j < motion_lib.num_motions]
        if bad:
            raise ValueError(
                f"clip indices {bad[:5]} outside the library's {motion_lib.num_motions}"
            )

    def bind(self, num_envs, device, control_dt):
        if len(self.slots) != num_envs:
            raise ValueError(f"{len(self.slots)} slots for {num_envs} envs")
        super().bind(num_envs, device, control_dt)
        width = max(len(s) for s in self.slots) + 1  # a last column of -1: idle
        table = torch.full((num_envs, width), -1, dtype=torch.long)
        for i, s in enumerate(self.slots):
            table[i, : len(s)] = torch.tensor(s, dtype=torch.long)
        self._table = table.to(device)
        self._cursor = torch.zeros(num_envs, dtype=torch.long, device=device)
        self._current = torch.full((num_envs,), -1, dtype=torch.long, device=device)
        self._fresh = torch.zeros(num_envs, dtype=torch.bool, device=device)

    def reset(self, mask, generator):
        take = mask & ~self._fresh
        nxt = self._table.gather(1, self._cursor.clamp(max=self._table.shape[1] - 1)[:, None])
        self._current = torch.where(take, nxt[:, 0], self._current)
        self._cursor = self._cursor + take.long()
        self._fresh = self._fresh | mask
        self._forced_ids = self._current.clamp_min(0)  # an idle env replays clip 0, unreported
        return super().reset(mask, generator)

    def after_step(self):
        self._fresh = torch.zeros_like(self._fresh)
        super().after_step()

    def metrics(self, state):
        out = super().metrics(state)
        out["motion_id"] = self._current
        return out
