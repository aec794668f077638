"""TorchRL envs of the simulated humanoid."""

from .humanoid_env import EnvCfg, HumanoidEnv, pd_action_map

__all__ = ["EnvCfg", "HumanoidEnv", "pd_action_map"]
