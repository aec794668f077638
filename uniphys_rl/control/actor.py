"""``UniPhysActor``: the guided Diffusion Forcing controller as a TensorDict module.

It acts in the latent-action env (:func:`~uniphys_rl.envs.latent.make_latent_env`, action
``"z" (N, 32)``) built with ``EnvCfg(observe_sim_state=True)``; every ``T_a`` calls it plans ``H``
tokens ``x_t = (z_t, s_{t+1})`` after the last ``h`` executed ones and then executes the planned
``z`` one per step (each decoded with the *live* proprioception by the env). The history is the
real one: the executed ``z`` and the simulator's states (``"sim"``) turned into tokens by the
dataset's own :func:`~uniphys_rl.dataset.tokens.make_tokens` (``cat(z_t, canonical_state[t+1])``
in the window frame of the history's first frame), normalised with the checkpoint's normaliser.

Keys (batch ``(N,)``). Read: ``("sim", "body_pos" | "body_rot" | "body_lin_vel" |
"body_ang_vel")``, ``"is_init"`` (:class:`~torchrl.envs.InitTracker`), ``"proprio"`` (prior
warm-up), ``"text_emb"`` / ``"has_text"`` (with ``text=True``;
:class:`~uniphys_rl.control.prompts.PromptScheduler`), the
cost's keys (guidance). Written: ``"z" (N, Z)`` and the state under ``"uniphys"`` at ``"next"``
(carried by the primer of :meth:`make_primer`):

================================== ================== =========================================
``("uniphys", key)``               per env            meaning
================================== ================== =========================================
``hist_body_pos`` ... ``_ang_vel`` ``(h + 1, 24, ·)`` the last ``h + 1`` simulator frames
``hist_z``                         ``(h, Z)``         the last ``h`` executed latents
``last_z``                         ``(Z,)``           the latent executed at the last call
``plan_z``                         ``(T_a, Z)``       latents of the current plan to execute
``plan_step``                      ``()`` long        next plan index (``T_a``: none left)
``plan_root_pos_w``                ``(H, 3)``         the plan's predicted root path (world)
``plan_cost``                      ``()``             the plan's guidance cost (0 without)
================================== ================== =========================================

Batched and sync-free: every env re-plans at the same call, decided by the actor's clock (a host
counter of calls: re-plan at calls ``warmup_steps + j T_a``), so no tensor is read on the host. An
env reset in between (``is_init``) starts a fresh history (its first frame repeated, the warm-up
latent) and executes the warm-up latent until the next re-plan. :meth:`reset_clock` restarts the
clock (call it when every env is reset together). One clock per actor: run one actor per env
batch (a collector's workers each own a copy).

Example:
    >>> import torch
    >>> from uniphys_rl.behavior import Diffusion, UniPhysModelCfg, UniPhysTransformer
    >>> from uniphys_rl.behavior_state import Normalizer
    >>> cfg = UniPhysModelCfg(width=32, depth=1, heads=2, ffn=64, text_dim=8)
    >>> actor = UniPhysActor(UniPhysTransformer(cfg).eval(), Diffusion(),
    ...                      Normalizer.fit(torch.randn(64, 398)), warmup="mean")
    >>> env = make_controller_env(base_env, pulse, actor)   # doctest: +SKIP
    >>> td = env.rollout(20, actor, break_when_any_done=False)  # doctest: +SKIP
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Composite, Unbounded

from ..behavior.diffusion import Diffusion, _cfg_of
from ..behavior.schedules import make_schedule
from ..behavior_state import (
    STATE_LAYOUT,
    WINDOW_KEYS,
    Normalizer,
    WindowFrame,
    window_frame,
)
from ..dataset.tokens import make_tokens
from .batching import forward_flat
from .config import ControllerCfg
from .costs import PlanCost, plan_world
from .guidance import LossGuidance, repeat_frame
from .sampler import PlanSampler

if TYPE_CHECKING:
    from ..learning.pulse import PulseModel

__all__ = ["UniPhysActor", "STATE_ROOT"]

STATE_ROOT = "uniphys"
_BODY = {"body_pos": 3, "body_rot": 4, "body_lin_vel": 3, "body_ang_vel": 3}


class UniPhysActor(TensorDictModuleBase):
    """The guided receding-horizon controller (see the module docstring for keys and timing).

    Args:
        model: the behaviour transformer (eval mode; frozen here).
        diffusion: its noise process.
        normalizer: the token normaliser, ``D = z_dim + 366``.
        cfg: horizon, schedule, stabilisation, CFG and loss guidance (default:
            :class:`ControllerCfg`).
        prior: the latent model whose prior mean is the warm-up latent (``cfg.warmup="prior"``).
        cost: the task's guidance cost (needed when ``cfg.guidance`` is on).
        text: read ``"text_emb"`` / ``"has_text"`` (written by a :class:`PromptScheduler`) and
            condition on them with CFG ``cfg.guidance_scale``; else unconditional.
        num_bodies: bodies of the simulated character (24).
        device: where everything runs (default: the model's device).
        generator: for the plans' initial noise and the Monte-Carlo draws.
        warmup: overrides ``cfg.warmup`` (``"mean"`` needs no latent model).
    """

    def __init__(
        self,
        model: torch.nn.Module,
        diffusion: Diffusion,
        normalizer: Normalizer,
        cfg: ControllerCfg | None = None,
        *,
        prior: PulseModel | None = None,
        cost: PlanCost | None = None,
        text: bool = False,
        num_bodies: int = 24,
        device: str | torch.device | None = None,
        generator: torch.Generator | None = None,
        warmup: str | None = None,
    ) -> None:
        super().__init__()
        cfg = cfg if cfg is not None else ControllerCfg()
        if warmup is not None:
            cfg = replace(cfg, warmup=warmup)
        mcfg = _cfg_of(model)
        device = torch.device(device) if device is not None else next(model.parameters()).device
        self.cfg, self.mcfg = cfg, mcfg
        self.z_dim = mcfg.z_dim
        self.num_bodies = num_bodies
        if mcfg.state_dim != STATE_LAYOUT.dim:
            raise ValueError(
                f"the behaviour model's tokens hold {mcfg.state_dim}-d states, this body's "
                f"canonical state is {STATE_LAYOUT.dim}-d (a checkpoint for another body?)"
            )
        if normalizer.dim != mcfg.token_dim:
            raise ValueError(
                f"the normaliser is {normalizer.dim}-d, the model's tokens {mcfg.token_dim}-d"
            )
        if cfg.window > mcfg.max_len:
            raise ValueError(
                f"history {cfg.history} + horizon {cfg.horizon} = {cfg.window} tokens exceed the "
                f"model's max_len {mcfg.max_len}"
            )
        if cfg.stabilization_level >= diffusion.num_levels:
            raise ValueError(
                f"stabilization_level {cfg.stabilization_level} must be < K = {diffusion.num_levels}"
            )
        if cfg.warmup == "prior":
            if prior is None:
                raise ValueError("warmup='prior' needs the latent model (prior=PulseModel)")
            if prior.cfg.z_dim != self.z_dim:
                raise ValueError(
                    f"the latent model's z is {prior.cfg.z_dim}-d, the behaviour model's "
                    f"{self.z_dim}-d: they were not trained together"
                )
        self.model = model.to(device).eval().requires_grad_(False)
        self.diffusion = diffusion.to(device)
        self.normalizer = normalizer.to(device)
        self.prior = prior.to(device) if (prior is not None and cfg.warmup == "prior") else None
        self.device = device
        self.text = text
        self.generator = generator
        self.guidance = None
        if cfg.guidance.active:
            if cost is None:
                raise ValueError(f"guidance {cfg.guidance.mode!r} needs a task cost (cost=...)")
            self.guidance = LossGuidance(
                cost, cfg.guidance, self.normalizer, self.diffusion, self.z_dim
            )
        self.cost = cost
        self.schedule = make_schedule(
            cfg.schedule, cfg.horizon, cfg.sampling_steps, cfg.uncertainty
        )
        self.sampler = PlanSampler(
            self.model, self.diffusion, steps=cfg.sampling_steps,
            stabilization_level=cfg.stabilization_level,
            guidance_scale=cfg.guidance_scale if text else 1.0, kv_cache=cfg.kv_cache,
            cuda_graph=cfg.cuda_graph,
        )  # fmt: skip
        self._clock = 0
        self.num_plans = 0
        sim = [("sim", k) for k in _BODY]
        extra = (["proprio"] if self.prior is not None else []) + (
            ["text_emb", "has_text"] if text else []
        )
        cost_keys = list(cost.in_keys) if self.guidance is not None else []
        self.in_keys = [*sim, "is_init", *extra, *cost_keys, *self._state_keys()]
        self.out_keys = ["z", *[("next", *k) for k in self._state_keys()]]

    # ------------------------------------------------------------------ construction helpers
    @classmethod
    def from_bundle(cls, bundle, cfg: ControllerCfg | None = None, **kw) -> UniPhysActor:
        """From a :class:`~uniphys_rl.behavior.checkpoint.UniPhysBundle` (model, diffusion,
        normaliser); ``kw`` as in the constructor."""
        return cls(bundle.model, bundle.diffusion, bundle.normalizer, cfg, **kw)

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        cfg: ControllerCfg | None = None,
        device: str | torch.device = "cpu",
        **kw,
    ) -> UniPhysActor:
        """Load ``path`` with :func:`~uniphys_rl.behavior.checkpoint.load_uniphys`."""
        from ..behavior.checkpoint import load_uniphys

        return cls.from_bundle(load_uniphys(path, device), cfg, device=device, **kw)

    # ------------------------------------------------------------------ state
    def _state_shapes(self) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
        c, z, f = self.cfg, self.z_dim, torch.float32
        out = {f"hist_{k}": ((c.history + 1, self.num_bodies, d), f) for k, d in _BODY.items()}
        out.update(
            hist_z=((c.history, z), f),
            last_z=((z,), f),
            plan_z=((c.execute, z), f),
            plan_step=((), torch.long),
            plan_root_pos_w=((c.horizon, 3), f),
            plan_cost=((), f),
        )
        return out

    def _state_keys(self) -> list[tuple[str, str]]:
        return [(STATE_ROOT, k) for k in self._state_shapes()]

    def state_spec(self, num_envs: int) -> Composite:
        """Spec of the state kept in the TensorDict, batch ``(num_envs,)`` (for the primer)."""
        specs = {
            (STATE_ROOT, k): Unbounded(shape=(num_envs, *s), dtype=dt, device=self.device)
            for k, (s, dt) in self._state_shapes().items()
        }
        return Composite(specs, shape=(num_envs,), device=self.device)

    def make_primer(self, num_envs: int):
        """A :class:`~torchrl.envs.TensorDictPrimer` declaring the actor's state to the env."""
        from torchrl.envs.transforms import TensorDictPrimer

        return TensorDictPrimer(self.state_spec(num_envs), expand_specs=False)

    def reset_clock(self) -> None:
        """Restart the re-planning clock (the next plan comes after ``warmup_steps`` calls)."""
        self._clock = 0

    # ------------------------------------------------------------------ checks
    def check_env(self, env) -> None:
        """Raise ValueError naming the problem if ``env`` cannot run this controller."""
        obs = env.observation_spec
        if "sim" not in obs.keys():
            raise ValueError(
                "the controller reads the simulator state: build the env with "
                "EnvCfg(observe_sim_state=True)"
            )
        nb = obs["sim", "body_pos"].shape[-2]
        if nb != self.num_bodies:
            raise ValueError(
                f"the env simulates {nb} bodies, the controller expects {self.num_bodies}"
            )
        act = env.full_action_spec
        if "z" not in act.keys():
            raise ValueError(
                "the env's action is not 'z': wrap it with make_latent_env(env, pulse)"
            )
        if act["z"].shape[-1] != self.z_dim:
            raise ValueError(
                f"the env's latent action is {act['z'].shape[-1]}-d, the behaviour model plans "
                f"{self.z_dim}-d latents (a checkpoint for another latent model?)"
            )
        if "is_init" not in obs.keys():
            raise ValueError("the env needs an InitTracker transform (make_controller_env adds it)")
        if self.guidance is not None:
            missing = [k for k in self.cost.in_keys if k not in obs.keys(True)]
            if missing:
                raise ValueError(
                    f"the guidance cost reads {missing}, which the env's task does not observe "
                    f"(cost {type(self.cost).__name__} belongs to another task)"
                )

    # ------------------------------------------------------------------ forward
    def _warmup_z(self, td: TensorDictBase, n: int) -> torch.Tensor:
        if self.prior is not None:
            return self.prior.prior_dist(td.get("proprio"))[0].to(torch.float32)
        return self.normalizer.mean[: self.z_dim].expand(n, -1)

    def _replan_now(self) -> bool:
        c = self.cfg
        t = self._clock - c.warmup_steps
        return t >= 0 and t % c.execute == 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims != 1:  # e.g. a ParallelEnv's (workers, envs)
            return forward_flat(self, tensordict)
        td = tensordict
        n = td.batch_size[0]
        if "is_init" not in td.keys():
            raise KeyError("no 'is_init' in the input: add an InitTracker (make_controller_env)")
        is_init = td.get("is_init").reshape(n)
        st = {}
        for key, (shape, dt) in self._state_shapes().items():
            v = td.get((STATE_ROOT, key), None)
            st[key] = v if v is not None else torch.zeros(n, *shape, dtype=dt, device=self.device)
        pad_z = self._warmup_z(td, n)
        init = is_init.view(n, 1, 1, 1)
        for key in _BODY:
            now = td.get(("sim", key))[:, None]  # (N, 1, B, d)
            hist = st[f"hist_{key}"]
            st[f"hist_{key}"] = torch.where(
                init, now.expand_as(hist), torch.cat((hist[:, 1:], now), 1)
            )
        hz = st["hist_z"]
        st["hist_z"] = torch.where(
            init[..., 0],
            pad_z[:, None].expand_as(hz),
            torch.cat((hz[:, 1:], st["last_z"][:, None]), 1),
        )
        ta = self.cfg.execute
        st["plan_step"] = torch.where(
            is_init, torch.full_like(st["plan_step"], ta), st["plan_step"]
        )
        if self._replan_now():
            self._replan(td, st)
        self._clock += 1
        step = st["plan_step"]
        planned = st["plan_z"][torch.arange(n, device=self.device), step.clamp(max=ta - 1)]
        z = torch.where((step < ta)[:, None], planned, pad_z)
        st["plan_step"] = (step + 1).clamp(max=ta)
        st["last_z"] = z
        td.set("z", z)
        for key, v in st.items():
            td.set(("next", STATE_ROOT, key), v)
        return td

    # ------------------------------------------------------------------ planning
    def history_tokens(self, st: dict[str, torch.Tensor]) -> tuple[torch.Tensor, WindowFrame]:
        """Normalised history tokens ``(N, h, D)`` and the window frame of the state ``st``."""
        frames = {k: st[f"hist_{k}"] for k in WINDOW_KEYS}
        frame = window_frame(frames["body_pos"][:, 0, 0], frames["body_rot"][:, 0, 0])
        tokens = make_tokens(st["hist_z"], frames, frame)  # the dataset's own token function
        return self.normalizer.normalize(tokens), frame

    def _replan(self, td: TensorDictBase, st: dict[str, torch.Tensor]) -> None:
        n = td.batch_size[0]
        hist, frame = self.history_tokens(st)
        cond = drop = None
        if self.text:
            cond = td.get("text_emb")
            if cond.shape[-1] != self.mcfg.text_dim:
                raise ValueError(
                    f"text embeddings are {cond.shape[-1]}-d, the model reads "
                    f"{self.mcfg.text_dim}-d (use the checkpoint's text encoder)"
                )
            drop = ~td.get("has_text").reshape(n)
        g = self.guidance
        reps = 1 if g is None else g.plans_per_env
        plan_frame, inputs = frame, []
        if g is not None:
            if torch.is_inference_mode_enabled():
                raise RuntimeError("loss guidance takes gradients: do not run it in inference_mode")
            inputs = [td.get(k).to(torch.float32) for k in self.cost.in_keys]
        if reps > 1:
            hist = hist.repeat(reps, 1, 1)
            cond = None if cond is None else cond.repeat(reps, 1)
            drop = None if drop is None else drop.repeat(reps)
            plan_frame = repeat_frame(frame, reps)
            inputs = [t.repeat(reps, *[1] * (t.dim() - 1)) for t in inputs]
        guide = None if g is None else g.hook(plan_frame, inputs, self.generator)
        x = self.sampler.sample(
            self.schedule, hist, cond=cond, drop_cond=drop, guide=guide, generator=self.generator
        )
        with torch.no_grad():
            if reps > 1:
                x, cost = g.select_best(x, plan_frame, inputs)
            elif g is not None:
                cost = g.plan_cost(x, frame, inputs)
            else:
                cost = torch.zeros(n, device=self.device)
            raw = self.normalizer.denormalize(x)
            st["plan_z"] = raw[:, : self.cfg.execute, : self.z_dim].to(torch.float32)
            st["plan_root_pos_w"] = plan_world(raw[..., self.z_dim :], frame).root_pos_w
            st["plan_cost"] = cost.to(torch.float32)
            st["plan_step"] = torch.zeros_like(st["plan_step"])
        self.num_plans += 1
