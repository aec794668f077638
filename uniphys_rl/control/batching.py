"""Running a one-batch-dimension control module on a TensorDict of several batch dimensions.

The controller's modules (:class:`~uniphys_rl.control.actor.UniPhysActor`,
:class:`~uniphys_rl.control.prompts.PromptScheduler`) keep per-env state of shape ``(N, ...)``.
A ``ParallelEnv`` hands them ``(workers, envs)`` batches: :func:`forward_flat` runs the module on
the flattened ``(workers * envs,)`` batch and writes its outputs back in the original shape.

Example:
    >>> def forward(self, tensordict):
    ...     if tensordict.batch_dims != 1:
    ...         return forward_flat(self, tensordict)
    ...     ...  # the (N,) case
"""

from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["forward_flat"]


def forward_flat(module: TensorDictModuleBase, tensordict: TensorDictBase) -> TensorDictBase:
    """``module.forward`` on ``tensordict`` flattened to one batch dimension.

    Args:
        module: a module whose ``forward`` takes a ``(N,)`` batch.
        tensordict: any batch shape ``(*B,)``.

    Returns:
        ``tensordict``, with each of ``module.out_keys`` set in shape ``(*B, ...)``.
    """
    flat = module.forward(tensordict.reshape(-1))
    for key in module.out_keys:
        v = flat.get(key)
        tensordict.set(key, v.reshape(*tensordict.batch_size, *v.shape[1:]))
    return tensordict
