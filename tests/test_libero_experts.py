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


def _plate_poses(plate_z: float = 0.902) -> dict:
    """The poses T5's plan reads (init state 0's, rounded), the plate at height ``plate_z``."""
    import numpy as np

    return {"body:plate_1_main": np.array([0.052, -0.028, plate_z]),
            "body:cream_cheese_1_main": np.array([-0.039, 0.13, 0.909]),
            "body:akita_black_bowl_1_main": np.array([-0.075, -0.011, 0.898]),
            "body:wine_bottle_1_main": np.array([-0.21, -0.062, 0.899]),
            "site:main_table_stove_front_region": np.array([-0.05, 0.21, 0.895]),
            "eef": np.array([0.05, 0.03, 1.11])}


def test_plate_plan_pinches_the_rim_and_grasps_again_if_it_slips():
    """T5's plan (no simulator): the open gripper down over the rim 6 cm along +y of the plate's
    centre, closed there; after the lift, the carry (laid down in the region) if the plate
    came up, else let go and grasp again from the plate's pose then, 3 tries in all."""
    import numpy as np

    from envs.libero import GRIP_CLOSE, GRIP_OPEN
    from envs.libero_scripted import PLATE_RIM, SCRIPT_VERSION, task_waypoints

    assert SCRIPT_VERSION == 5
    p = _plate_poses()
    plan = task_waypoints(5, p)
    assert [w[1] for w in plan[:4]] == [GRIP_OPEN, GRIP_OPEN, GRIP_CLOSE, GRIP_CLOSE]
    np.testing.assert_allclose(plan[1][0][:2], [0.052, -0.028 + PLATE_RIM])
    assert plan[1][0][2] < 0.92 and plan[3][0][2] > 1.05 and callable(plan[4])
    carried = plan[4](_plate_poses(0.97))  # lifted: carried over the region and let go
    assert all(not callable(w) for w in carried) and carried[-1][1] == GRIP_OPEN
    lay = carried[2][0]
    assert abs(lay[0] + 0.05) < 1e-9 and 0.21 < lay[1] - 0.056 < 0.25  # the plate's centre
    n = 1
    stage = plan[4]
    while True:
        out = stage(_plate_poses())  # slipped: the plate still on the table
        if all(not callable(w) for w in out):
            break
        assert out[0][1] == GRIP_OPEN and callable(out[-1])
        stage = out[-1](_plate_poses())[-1]  # the next attempt's own check
        n += 1
    assert n == 3  # after the third slip it goes on with the carry


def test_bottle_to_the_cabinet_is_held_by_the_neck_and_carried_slowly():
    """T2's plan (SCRIPT_VERSION 4; no simulator): grasped 11.5 cm up the bottle (its neck, the
    palm clear of its top at 16 cm), lifted above the cabinet and carried over it through
    waypoints at most 3 cm apart (at full speed the bottle swung out of the fingers: 20/25
    without noise, 11/25 with it, under version 3)."""
    import numpy as np

    from envs.libero import GRIP_CLOSE
    from envs.libero_scripted import task_waypoints

    p = _plate_poses()
    p["site:wooden_cabinet_1_top_side"] = np.array([0.027, -0.264, 1.127])
    plan = task_waypoints(2, p)
    assert all(not callable(w) for w in plan)
    grasp = plan[2]
    assert grasp[1] == GRIP_CLOSE and abs(grasp[0][2] - (0.899 + 0.115)) < 1e-9
    carried = [w[0] for w in plan[3:] if w[1] == GRIP_CLOSE]
    steps = np.linalg.norm(np.diff(np.array(carried[:-1]), axis=0), axis=1)
    assert len(carried) > 5 and steps.max() <= 0.03 + 1e-9
    np.testing.assert_allclose(carried[-1][:2], [0.027, -0.264])  # set down over the site
    assert carried[-1][2] - 0.115 > 1.127  # the base above the cabinet's top


def test_a_bowl_pinch_that_slips_is_tried_again_and_the_drawer_is_cleared():
    """The bowl's rim pinch (T1, T3, T4, T8; SCRIPT_VERSION 5; no simulator): after the lift the
    plan goes on with the same waypoints as a plain pick-and-place if the bowl came up, else
    lets go and grasps again from the bowl's pose then, 3 tries in all; T3 carries the bowl
    16 cm above the open drawer's region (at 10 cm the hanging bowl pushed the drawer shut:
    init states 16, 20 and 23 failed without noise)."""
    import numpy as np

    from envs.libero import GRIP_CLOSE, GRIP_OPEN
    from envs.libero_scripted import BOWL, LIFTED, _pick_place, task_waypoints

    p = _plate_poses()
    p["site:wooden_cabinet_1_top_side"] = np.array([0.027, -0.264, 1.127])
    bowl = p[f"body:{BOWL}_main"]

    def at(z: float) -> dict:
        return {**p, f"body:{BOWL}_main": bowl + np.array([0.0, 0.0, z]),
                "eef": np.array([-0.075, 0.034, 1.25])}

    plan = task_waypoints(4, p)
    plain = _pick_place(bowl, p["site:wooden_cabinet_1_top_side"], grasp_dz=0.01,
                        grasp_dxy=(0.0, 0.045), place_dz=0.08, lift=0.12)
    assert [w[1] for w in plan[:4]] == [GRIP_OPEN, GRIP_OPEN, GRIP_CLOSE, GRIP_CLOSE]
    assert callable(plan[4]) and len(plan) == 5
    for w, v in zip(plan[:4], plain[:4]):
        np.testing.assert_allclose(w[0], v[0])
    rest = plan[4](at(LIFTED + 0.01))  # came up: the plain plan's carry and place
    assert len(rest) == len(plain) - 4
    for w, v in zip(rest, plain[4:]):
        np.testing.assert_allclose(w[0], v[0])
        assert w[1:] == v[1:]
    n, stage = 1, plan[4]
    while True:
        out = stage(at(0.0))  # slipped: the bowl still on the table
        if all(not callable(w) for w in out):
            break
        assert out[0][1] == GRIP_OPEN and out[0][2] > 0 and callable(out[-1])
        np.testing.assert_allclose(out[0][0], at(0.0)["eef"])  # let go where the arm is
        stage = out[-1](at(0.0))[-1]
        n += 1
    assert n == 3

    p["site:wooden_cabinet_1_top_region"] = np.array([0.036, -0.085, 1.091])
    p["body:wooden_cabinet_1_main"] = np.array([0.04, -0.234, 0.905])
    p["body:wooden_cabinet_1_cabinet_top"] = np.array([0.04, -0.2, 1.0])
    last = task_waypoints(3, p)[-1]  # the pick into the drawer, planned once it is open
    assert callable(last)
    into = last(at(0.0))
    carried = [w[0] for w in into[:4]] + [w[0] for w in into[4](at(0.1))]
    over = [c for c in carried if abs(c[1] - (-0.085 + 0.045)) < 1e-9]  # the grip over it
    assert len(over) >= 2 and min(c[2] for c in over) >= 1.091 + 0.03 - 1e-9
    assert max(c[2] for c in carried) >= 1.091 + 0.16 - 1e-9


@pytest.mark.slow
@needs_libero
@pytest.mark.parametrize("task, init", [(0, 0), (0, 1), (2, 2), (2, 16), (3, 0), (3, 16), (3, 20), (5, 0), (5, 1),
                                        (7, 0), (7, 1), (9, 0)])
def test_repaired_experts_succeed(task, init):
    """The repaired strategies (SCRIPT_VERSION 2: drawers with a pitched gripper, the bowl set
    aside before the top drawer opens, the stove knob grasped and turned; 3: the plate carried
    by its rim; 4: the bottle to the cabinet by its neck, slowly; T2 init 2 and 16 failed
    under version 3; 5: the bowl's pinch tried again if it slips, T3's bowl carried high over
    the open drawer, init 16 and 20 failed under version 4) from LIBERO's init states, without
    noise."""
    from envs.libero import LiberoGoal
    from envs.libero_demos import expert_episode

    env = LiberoGoal(resolution=16, task=task)
    try:
        ok, steps = expert_episode(env, task, init, noise=0.0, max_steps=600)
    finally:
        env.close()
    assert ok, f"T{task} init {init}: no success in {steps} steps"
