"""Simulation: the physics backends behind one batched interface (see :mod:`.backends`)."""

from .backends import BACKENDS, MAX_QVEL, PhysicsBackend, make_backend, rest_state

__all__ = ["BACKENDS", "MAX_QVEL", "PhysicsBackend", "make_backend", "rest_state"]
