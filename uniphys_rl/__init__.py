"""uniphys-rl: UniPhys on MuJoCo and TorchRL."""

__version__ = "0.1.0"
