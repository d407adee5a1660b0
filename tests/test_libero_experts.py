"""``harness libero experts``: its argument handling (no simulator needed) and, with the
simulator (``harness libero setup``; slow), the scripted experts of the repaired LIBERO-Goal
tasks on a few init states."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from envs.libero_venv import available, unavailable_reason
from harness.cli import app
from harness.cli_libero import parse_ids

needs_libero = pytest.mark.skipif(not available(), reason=f"LIBERO unavailable: "
                                  f"{unavailable_reason()}")


def test_parse_ids_accepts_lists_ranges_and_all():
    assert parse_ids("all", 0, 9, "task") == list(range(10))
    assert parse_ids("0-4,9", 0, 49, "init state") == [0, 1, 2, 3, 4, 9]
    assert parse_ids(" 3 ", 0, 9, "task") == [3]
    assert parse_ids("2,2,1", 0, 9, "task") == [1, 2]
    for bad, msg in (("12", "task 12 out of range 0..9"), ("5-2", "runs backwards"),
                     ("x", "bad task 'x'"), ("-1", "bad task '-1'"), ("", "bad task ''"),
                     ("1-", "bad task '1-'")):
        with pytest.raises(ValueError, match=msg):
            parse_ids(bad, 0, 9, "task")


@pytest.mark.parametrize("args, msg", [
    (["--tasks", "10"], "task 10 out of range 0..9"),
    (["--inits", "0-50"], "init state 50 out of range 0..49"),
    (["--inits", "7-3"], "runs backwards"),
    (["--tasks", "one"], "bad task 'one'"),
    (["--noise", "-0.1"], "--noise must be >= 0"),
])
def test_experts_bad_input_is_one_line_and_exit_2(args, msg):
    res = CliRunner().invoke(app, ["libero", "experts", *args])
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and msg in lines[0]


def test_experts_without_libero_says_so_in_one_line(monkeypatch, tmp_path):
    from envs import libero_venv as libero

    monkeypatch.setenv("RWM_LIBERO_PYTHON", str(tmp_path / "missing-python"))
    libero._check.cache_clear()
    try:
        res = CliRunner().invoke(app, ["libero", "experts", "--tasks", "0", "--inits", "0"])
        assert res.exit_code == 1, res.output
        lines = res.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("LIBERO unavailable:")
        assert "harness libero setup" in lines[0]
    finally:
        libero._check.cache_clear()


@pytest.mark.slow
@needs_libero
@pytest.mark.parametrize("task, init", [(0, 0), (0, 1), (3, 0), (7, 0), (7, 1), (9, 0)])
def test_repaired_experts_succeed(task, init):
    """The strategies of SCRIPT_VERSION 2 (drawers with a pitched gripper, the bowl set aside
    before the top drawer opens, the stove knob grasped and turned) from LIBERO's init states,
    without noise."""
    from envs.libero import LiberoGoal
    from envs.libero_demos import expert_episode

    env = LiberoGoal(resolution=16, task=task)
    try:
        ok, steps = expert_episode(env, task, init, noise=0.0, max_steps=600)
    finally:
        env.close()
    assert ok, f"T{task} init {init}: no success in {steps} steps"
