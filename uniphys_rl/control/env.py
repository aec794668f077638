"""The env a controller runs in: latent actions, an init tracker and the controller's state.

:func:`make_controller_env` wraps a :class:`~uniphys_rl.envs.HumanoidEnv` (built with
``EnvCfg(observe_sim_state=True)``) with the latent action space of a PULSE model, an
:class:`~torchrl.envs.InitTracker` (``"is_init"``: the actor restarts its history) and one
:class:`~torchrl.envs.TensorDictPrimer` declaring the state of the policy's modules (the actor's
history and plan, the prompt scheduler's step counter), so ``env.rollout``, ``step_and_maybe_reset``
and collectors carry it from step to step and reset it with the env.

Example:
    >>> env = make_controller_env(HumanoidEnv(FreeTask(), EnvCfg(observe_sim_state=True)), pulse,
    ...                           actor)                                  # doctest: +SKIP
    >>> td = env.rollout(50, actor, break_when_any_done=False)            # doctest: +SKIP
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchrl.data import Composite
from torchrl.envs import InitTracker, TensorDictPrimer, TransformedEnv

from ..envs.humanoid_env import HumanoidEnv
from ..envs.latent import make_latent_env
from .actor import UniPhysActor

if TYPE_CHECKING:
    from ..learning.pulse import PulseModel

__all__ = ["make_controller_env"]


def make_controller_env(env: HumanoidEnv, pulse: PulseModel, *modules) -> TransformedEnv:
    """``env`` acting with ``"z"`` through ``pulse``'s decoder, with the state of ``modules``.

    Args:
        env: the base env (``observe_sim_state=True``).
        pulse: the latent model the behaviour model was trained with.
        modules: the policy's stateful modules (anything with ``state_spec(num_envs)``); every
            :class:`UniPhysActor` among them checks that it can run in the result.

    Raises:
        ValueError: the env does not observe the simulator state, or an actor's checkpoint does
            not match the env (latent size, bodies, the cost's task observations).
    """
    if not env.cfg.observe_sim_state:
        raise ValueError(
            "the controller reads the simulator state: build the env with "
            "EnvCfg(observe_sim_state=True)"
        )
    out = make_latent_env(env, pulse)
    out.append_transform(InitTracker())
    n = env.batch_size[0]
    spec = Composite(shape=(n,), device=env.device)
    for m in modules:
        if hasattr(m, "state_spec"):
            spec.update(m.state_spec(n))
    if len(spec.keys()):
        out.append_transform(TensorDictPrimer(spec, expand_specs=False))
    for m in modules:
        if isinstance(m, UniPhysActor):
            m.check_env(out)
    return out
