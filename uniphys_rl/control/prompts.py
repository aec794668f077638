"""Text conditions of the controller: a schedule of prompts per episode, and live changes.

:class:`PromptSchedule` is a list of ``(start step, prompt)``; ``"walk:0,jog:150,turn left:300"``
parses to it. :class:`PromptScheduler` is a TensorDict module placed before the
:class:`~uniphys_rl.control.actor.UniPhysActor`: it counts each env's steps since its reset (state
in the TensorDict, like the actor's) and writes the embedding of the prompt in force. Keys:

==================== ================ ==================================================
key                  shape            meaning
==================== ================ ==================================================
``"text_emb"``       ``(N, text_dim)`` embedding of the prompt in force (zeros: none)
``"has_text"``       ``(N,)`` bool     False before the first prompt (unconditional)
``"prompt_id"``      ``(N,)`` long     index into :attr:`PromptScheduler.prompts` (-1: none)
``("prompt", "step")`` ``(N,)`` long   steps since the env's reset (state, via the primer)
==================== ================ ==================================================

:meth:`PromptScheduler.set_prompt` switches envs to a new prompt now (the interactive mode of
``recipes/play.py``); every prompt is embedded once (the text encoder's cache) and kept on the
device, so a step only gathers rows: no host sync.

Example:
    >>> from uniphys_rl.behavior.text import make_text_encoder
    >>> sched = PromptSchedule.parse("walk:0,jog:150,turn left:300")
    >>> sched.starts, sched.prompts
    ((0, 150, 300), ('walk', 'jog', 'turn left'))
    >>> ps = PromptScheduler(make_text_encoder("hash", dim=8), sched)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Composite, Unbounded

from ..behavior.text import TextEncoder
from .batching import forward_flat

__all__ = ["PromptSchedule", "PromptScheduler", "STEP_KEY"]

STEP_KEY = ("prompt", "step")


@dataclass(frozen=True)
class PromptSchedule:
    """Prompts by start step (steps since the env's reset), ascending.

    Attributes:
        starts: ``(P,)`` first step of each prompt (strictly increasing, >= 0).
        prompts: ``(P,)`` non-empty prompts. Before ``starts[0]`` there is no text.
    """

    starts: tuple[int, ...]
    prompts: tuple[str, ...]

    def __post_init__(self) -> None:
        if len(self.starts) != len(self.prompts):
            raise ValueError("a prompt schedule needs one start step per prompt")
        for p in self.prompts:
            if not isinstance(p, str) or not p.strip():
                raise ValueError(f"empty prompt in the schedule: {p!r}")
        if any(s < 0 for s in self.starts):
            raise ValueError(f"prompt start steps must be >= 0, got {list(self.starts)}")
        if any(b <= a for a, b in zip(self.starts, self.starts[1:], strict=False)):
            raise ValueError(
                f"prompt start steps must be strictly increasing, got {list(self.starts)}"
            )

    @classmethod
    def constant(cls, prompt: str) -> PromptSchedule:
        """One prompt from step 0."""
        return cls((0,), (prompt,))

    @classmethod
    def parse(cls, text: str) -> PromptSchedule:
        """``"walk:0,jog:150,turn left:300"`` (or one prompt, ``"walk"``, from step 0).

        Raises:
            ValueError: an empty prompt, a start that is not an integer, or starts out of order.
        """
        if not text or not text.strip():
            raise ValueError("empty prompt: give a text such as 'walk' or 'walk:0,jog:150'")
        starts, prompts = [], []
        for i, item in enumerate(text.split(",")):
            prompt, sep, step = item.rpartition(":")
            if not sep:  # no ":step": only allowed as the first (and then from step 0)
                if i > 0:
                    raise ValueError(
                        f"prompt {item.strip()!r} has no start step; write it as "
                        f"'{item.strip()}:STEP' (e.g. 'walk:0,jog:150')"
                    )
                prompt, step = item, "0"
            try:
                start = int(step.strip())
            except ValueError:
                raise ValueError(
                    f"prompt schedule entry {item.strip()!r}: the start step {step.strip()!r} "
                    "is not an integer (write 'prompt:STEP')"
                ) from None
            if not prompt.strip():
                raise ValueError(f"empty prompt in the schedule entry {item.strip()!r}")
            starts.append(start)
            prompts.append(prompt.strip())
        return cls(tuple(starts), tuple(prompts))


class PromptScheduler(TensorDictModuleBase):
    """Writes the text condition of every env from a :class:`PromptSchedule` (see module doc).

    Args:
        encoder: the behaviour model's text encoder (its ``dim`` must be the model's text_dim).
        schedule: prompts by step since reset (None: no text until :meth:`set_prompt`).
        device: where the embeddings live.
    """

    def __init__(
        self,
        encoder: TextEncoder,
        schedule: PromptSchedule | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        super().__init__()
        self.encoder = encoder
        self.device = torch.device(device)
        self.in_keys = ["is_init", STEP_KEY]
        self.out_keys = ["text_emb", "has_text", "prompt_id", ("next", *STEP_KEY)]
        self.prompts: list[str] = []
        self._emb = torch.zeros(0, encoder.dim, device=self.device)
        self._override: torch.Tensor | None = None  # (N,) long, -1: follow the schedule
        self.set_schedule(schedule)

    @property
    def dim(self) -> int:
        return self.encoder.dim

    def prompt_index(self, prompt: str) -> int:
        """The index of ``prompt`` in :attr:`prompts`, embedding it if new."""
        if not isinstance(prompt, str) or not prompt.strip():
            raise ValueError(f"empty prompt: {prompt!r}")
        prompt = prompt.strip()
        if prompt not in self.prompts:
            emb = self.encoder.encode([prompt]).to(self.device)
            self._emb = torch.cat((self._emb, emb))
            self.prompts.append(prompt)
        return self.prompts.index(prompt)

    def set_schedule(self, schedule: PromptSchedule | None) -> None:
        """Replace the schedule (every env follows it by its own step count)."""
        self.schedule = schedule
        starts = schedule.starts if schedule else ()
        ids = [self.prompt_index(p) for p in schedule.prompts] if schedule else []
        self._starts = torch.tensor(starts, dtype=torch.long, device=self.device)
        self._ids = torch.tensor(ids, dtype=torch.long, device=self.device)

    def set_prompt(self, prompt: str, env_ids: Sequence[int] | torch.Tensor | None = None) -> int:
        """From now on, envs ``env_ids`` (default: all) use ``prompt`` (kept across resets).

        Returns:
            The prompt's index.
        """
        pid = self.prompt_index(prompt)
        if self._override is None:
            raise RuntimeError("set_prompt needs the batch: call the module once first")
        if env_ids is None:
            self._override.fill_(pid)
        else:
            self._override[torch.as_tensor(env_ids, device=self.device)] = pid
        return pid

    def state_spec(self, num_envs: int) -> Composite:
        """Spec of the state this module keeps in the TensorDict (for the env's primer)."""
        return Composite(
            {STEP_KEY: Unbounded(shape=(num_envs,), dtype=torch.long, device=self.device)},
            shape=(num_envs,),
            device=self.device,
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims != 1:  # e.g. a ParallelEnv's (workers, envs)
            return forward_flat(self, tensordict)
        n = tensordict.batch_size[0]
        if self._override is None or self._override.shape[0] != n:
            self._override = torch.full((n,), -1, dtype=torch.long, device=self.device)
        is_init = tensordict.get("is_init").reshape(n)
        step = tensordict.get(STEP_KEY, None)
        step = torch.zeros(n, dtype=torch.long, device=self.device) if step is None else step
        step = torch.where(is_init, torch.zeros_like(step), step)
        if self._ids.numel():
            slot = torch.searchsorted(self._starts, step, right=True) - 1
            sched = torch.where(slot >= 0, self._ids[slot.clamp_min(0)], -1)
        else:
            sched = torch.full_like(step, -1)
        pid = torch.where(self._override >= 0, self._override, sched)
        has = pid >= 0
        if self._emb.shape[0]:
            emb = self._emb[pid.clamp_min(0)] * has[:, None]
        else:
            emb = torch.zeros(n, self.dim, device=self.device)
        tensordict.set("text_emb", emb)
        tensordict.set("has_text", has)
        tensordict.set("prompt_id", pid)
        tensordict.set(("next", *STEP_KEY), step + 1)
        return tensordict
