"""Shared fixtures: one smoke runs folder per test session, built lazily and reused.

``smoke_runs`` is a session-wide runs folder; ``smoke_model(env, method)`` trains (once per
session) a smoke-preset model there and returns its run folder. Tests that need their own clean
folder use ``tmp_path``.
"""

from __future__ import annotations

import pytest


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
    from harness.scheduler import build

    def get(env: str = "tworoom", method: str = "rwm", seed: int = 0):
        return build(smoke_cfg(env), method, seed, smoke_runs, "train")

    return get


@pytest.fixture(scope="session")
def smoke_dataset(smoke_runs, smoke_cfg):
    """``smoke_dataset(env, *overrides)`` -> the opened smoke dataset (collected once)."""
    from harness.stages import collect, open_dataset

    def get(env: str = "tworoom", *overrides: str):
        cfg = smoke_cfg(env, *overrides)
        collect(cfg, smoke_runs)
        return open_dataset(cfg, smoke_runs, verify=False)

    return get


def run_python(code: str) -> str:
    """Run ``code`` in a fresh interpreter at the repository root; return its stdout (the test
    fails with its stderr if it does not exit 0). For checks of what a module imports."""
    import subprocess
    import sys
    from pathlib import Path

    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=Path(__file__).parent.parent, timeout=300)
    assert res.returncode == 0, res.stderr
    return res.stdout


def seal_results(folder) -> None:
    """Record a results folder's checksums again after a test rewrote its rows or meta.json (the
    test plays the harness's writer, ``harness.experiments.run``)."""
    import hashlib
    import json
    from pathlib import Path

    folder = Path(folder)
    meta = json.loads((folder / "meta.json").read_text())
    files = [meta["rows"]] + sorted(str(p.relative_to(folder))
                                    for p in (folder / "strips").glob("*.png"))
    meta["checksums"] = {f: hashlib.sha256((folder / f).read_bytes()).hexdigest() for f in files
                         if (folder / f).exists()}
    (folder / "meta.json").write_text(json.dumps(meta))
