"""The latent-action env: act with ``z`` in R^32, executed through the frozen PULSE decoder.

:class:`LatentActionTransform` is a TorchRL transform over a :class:`HumanoidEnv` (any task, any
backend). The transformed env's action is ``"z" (N, Z)`` (``Unbounded``); at every step it reads
the *live* proprioception ``"proprio" (N, 358)`` of the current observation, decodes
``action = D(proprio, z) (N, 69)`` and hands that to the base env, which clamps it to
``[-1, 1]`` and turns it into PD targets. The action key is ``"z"``, the key the PULSE encoder and
prior write, so :meth:`PulseModel.prior` or :meth:`PulseModel.encoder` drive this env directly,
and rollouts, collector batches and datasets store the latent under the same name. The decoded
69-d action is not stored (it is ``D(proprio, z)`` of the stored entries).

The decoder is frozen (no gradient to its parameters; gradients still flow to ``z``). Attaching
a decoder made for another body, observation layout or action size fails with a clear message.

Example:
    >>> from uniphys_rl.envs import EnvCfg, HumanoidEnv
    >>> from uniphys_rl.envs.latent import make_latent_env
    >>> from uniphys_rl.learning.pulse import PulseModel, PulseModelCfg
    >>> from uniphys_rl.tasks.free import FreeTask
    >>> model = PulseModel(PulseModelCfg.small())
    >>> env = make_latent_env(HumanoidEnv(FreeTask(), EnvCfg(num_envs=2)), model)
    >>> env.full_action_spec["z"].shape
    torch.Size([2, 32])
    >>> td = env.rollout(3, model.prior(sample=True))
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import Transform

from .humanoid_env import HumanoidEnv

if TYPE_CHECKING:  # envs do not depend on learning at run time: any model with this API works
    from ..learning.pulse import PulseModel

__all__ = ["LatentActionTransform", "make_latent_env"]


class LatentActionTransform(Transform):
    """Replace the env's ``"action" (N, 69)`` by ``"z" (N, Z)``, decoded every step.

    Args:
        model: the trained latent model; only its decoder (and proprioception normaliser) is used.
        z_key: the action key of the transformed env.
        proprio_key: the observation the decoder reads.
        action_key: the base env's action key.
    """

    def __init__(
        self,
        model: PulseModel,
        z_key: str = "z",
        proprio_key: str = "proprio",
        action_key: str = "action",
    ):
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[z_key])
        self.model = model.eval().requires_grad_(False)
        self.z_key, self.proprio_key, self.action_key = z_key, proprio_key, action_key

    # ------------------------------------------------------------------ data
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        z = tensordict.get(self.z_key)
        proprio = tensordict.get(self.proprio_key)
        tensordict.set(self.action_key, self.model.decode(proprio, z.to(proprio.dtype)))
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        return tensordict_reset

    # ------------------------------------------------------------------ specs
    def transform_action_spec(self, action_spec: Composite) -> Composite:
        cfg = self.model.cfg
        if self.action_key not in action_spec.keys():
            raise KeyError(f"the base env has no action {self.action_key!r} to decode into")
        base = action_spec[self.action_key]
        if base.shape[-1] != cfg.action_dim:
            raise ValueError(
                f"the decoder writes {cfg.action_dim}-d actions, the env takes "
                f"{base.shape[-1]}-d ones (made for another body?)"
            )
        out = action_spec.clone()
        del out[self.action_key]
        out[self.z_key] = Unbounded(
            shape=(*base.shape[:-1], cfg.z_dim), device=base.device, dtype=base.dtype
        )
        return out

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        cfg = self.model.cfg
        if self.proprio_key not in observation_spec.keys():
            raise KeyError(
                f"the decoder reads {self.proprio_key!r}, which this env's task does not observe"
            )
        d = observation_spec[self.proprio_key].shape[-1]
        if d != cfg.proprio_dim:
            raise ValueError(
                f"the decoder was made for {cfg.proprio_dim}-d proprioception, this env "
                f"observes {d}-d (another observation layout)"
            )
        return observation_spec


def make_latent_env(env: HumanoidEnv, model: PulseModel, z_key: str = "z") -> TransformedEnv:
    """``env`` with the latent action space of ``model`` (moved to the env's device), acting
    with ``z_key``.

    Raises:
        ValueError: ``model`` was made for another body (``model.skeleton_name``) or the env's
            observation or action sizes differ from the decoder's.
    """
    skel = getattr(env, "skeleton", None)
    if skel is not None and skel.name != model.skeleton_name:
        raise ValueError(
            f"the decoder was made for skeleton {model.skeleton_name!r}, the env simulates "
            f"{skel.name!r}"
        )
    out = TransformedEnv(env, LatentActionTransform(model.to(env.device), z_key=z_key))
    _ = out.full_action_spec, out.full_observation_spec  # a mismatch fails here, not mid-rollout
    return out
