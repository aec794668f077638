"""The behaviour model (UniPhys): a Diffusion Forcing causal transformer over (z, state) tokens.

* :mod:`.config`: :class:`UniPhysModelCfg` (network; ``.paper()`` and the small default) and
  :class:`DiffusionCfg` (levels, cosine schedule, noise clip, min-SNR weighting).
* :mod:`.model`: :class:`UniPhysTransformer`, the x0 predictor with text cross-attention.
* :mod:`.diffusion`: :class:`Diffusion`, the per-token noise process, loss and scheduled DDIM
  sampler with classifier-free guidance, stabilisation and a loss-guidance hook.
* :mod:`.schedules`: scheduling matrices (full-sequence, pyramid, autoregressive, trapezoid).
* :mod:`.text`: text encoders (MiniLM default, CLIP from a local checkpoint, hashed words).
"""

from . import schedules
from .config import STATE_DIM, Z_DIM, DiffusionCfg, UniPhysModelCfg
from .diffusion import Diffusion, DiffusionLoss, X0Guidance, cosine_alphas_bar
from .model import UniPhysTransformer, noise_level_embedding, num_parameters, parameter_count
from .text import (
    ClipTextEncoder,
    HashTextEncoder,
    MiniLMTextEncoder,
    TextEncoder,
    TextEncoderUnavailableError,
    make_text_encoder,
)

__all__ = [
    "schedules",
    "Z_DIM",
    "STATE_DIM",
    "UniPhysModelCfg",
    "DiffusionCfg",
    "UniPhysTransformer",
    "noise_level_embedding",
    "num_parameters",
    "parameter_count",
    "Diffusion",
    "DiffusionLoss",
    "X0Guidance",
    "cosine_alphas_bar",
    "TextEncoder",
    "HashTextEncoder",
    "MiniLMTextEncoder",
    "ClipTextEncoder",
    "TextEncoderUnavailableError",
    "make_text_encoder",
]
