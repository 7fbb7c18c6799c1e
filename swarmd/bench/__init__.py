"""Benchmarks run by ``swarmd bench NAME``."""

import os


def cpu_seconds() -> float:
    """CPU seconds of this process and its finished children (a simulation's camera workers)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system
