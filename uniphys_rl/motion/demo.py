"""Placeholder: being written (procedural demo motions)."""

DEMO_CLIPS: tuple[str, ...] = ()


def demo_motions():
    raise NotImplementedError
