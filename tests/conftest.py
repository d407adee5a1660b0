"""Shared fixtures: one smoke runs folder per test session, built lazily and reused.

``smoke_runs`` is a session-wide runs folder; ``smoke_model(env, method)`` trains (once per
session) a smoke-preset model there and returns its run folder. Tests that need their own clean
folder use ``tmp_path``.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def smoke_runs(tmp_path_factory):
    from harness.logs import quiet_libraries

    quiet_libraries()
    return tmp_path_factory.mktemp("runs")


@pytest.fixture(scope="session")
def smoke_cfg():
    from harness.config import make_config

    def make(env: str = "tworoom", *overrides: str):
        from harness.config import apply_overrides

        return apply_overrides(make_config("smoke", env), list(overrides))

    return make


@pytest.fixture(scope="session")
def smoke_model(smoke_runs, smoke_cfg):
    """``smoke_model(env, method)`` -> run folder of a smoke-trained model (cached)."""
    from harness.pipeline import ensure_model

    def get(env: str = "tworoom", method: str = "rwm", seed: int = 0):
        return ensure_model(smoke_cfg(env), method, seed, smoke_runs)

    return get
