"""Tasks for pool tests that import nothing heavy (a spawned worker imports the module of its
task, and a test module importing torch costs seconds per worker)."""

from __future__ import annotations

import os
import time


def env_after(name: str, wait: float = 0.5) -> str | None:
    """``os.environ[name]`` in this worker, after ``wait`` s (so that several workers are busy at
    once and each takes one task)."""
    time.sleep(wait)
    return os.environ.get(name)
