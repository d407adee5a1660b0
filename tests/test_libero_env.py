"""LIBERO-Goal's env: the worker protocol, the env without its simulator, the scripted policy
on a stand-in arm; with the simulator (``harness libero setup``), the env contract and LIBERO's
checker. Tests that need the simulator skip when it is not built."""

from __future__ import annotations

import io

import numpy as np
import pytest

from envs import libero_worker as proto
from envs.libero import GRIP_CLOSE, N_TASKS, LiberoGoal
from envs.libero_scripted import LiberoScripted, task_waypoints
from envs.libero_venv import LiberoUnavailable, available, unavailable_reason

needs_libero = pytest.mark.skipif(not available(), reason=f"LIBERO unavailable: "
                                  f"{unavailable_reason()}")
R = 16


# --- the worker protocol and the env without a simulator ---------------------------------------
def test_protocol_round_trip_keeps_arrays_and_types():
    msg = ("step", {"action": np.arange(7, dtype=np.float64), "nested": [np.zeros((2, 3),
                                                                                 np.uint8)],
                    "flag": True, "n": np.int64(3)})
    f = io.BytesIO()
    proto.send(f, msg)
    proto.send(f, ("ok", None))
    f.seek(0)
    cmd, kw = proto.receive(f)
    assert cmd == "step" and kw["flag"] is True and kw["n"] == 3
    assert kw["action"].dtype == np.float64 and np.array_equal(kw["action"], np.arange(7))
    assert kw["nested"][0].shape == (2, 3) and kw["nested"][0].dtype == np.uint8
    assert proto.receive(f) == ("ok", None)
    with pytest.raises(EOFError):
        proto.receive(f)


def test_missing_libero_is_a_clear_error(monkeypatch, tmp_path):
    from envs import libero_venv as libero

    monkeypatch.setenv("RWM_LIBERO_PYTHON", str(tmp_path / "nope" / "python"))
    libero._check.cache_clear()
    try:
        why = unavailable_reason()
        assert "no LIBERO interpreter" in why and "harness libero setup" in why
        env = LiberoGoal(resolution=R, task=3)  # no simulator needed to build the object
        assert env.task == 3 and env.observation_space["pixels"].shape == (R, R, 3)
        with pytest.raises(LiberoUnavailable, match="harness libero setup"):
            env.reset(options={"init": 0})
        with pytest.raises(ValueError, match="out of range"):
            LiberoGoal(task=N_TASKS)
    finally:
        libero._check.cache_clear()


def test_registered_apart_from_the_goal_image_envs():
    import gymnasium as gym

    from envs import ENVS, TASK_ENVS

    assert TASK_ENVS == {"libero_goal": "rwm/LiberoGoal-v0"}
    assert "rwm/LiberoGoal-v0" in gym.registry and "libero_goal" not in ENVS
    spec = LiberoGoal.spec_info
    assert (spec.action_dim, spec.proprio_dim, spec.state_dim) == (7, 8, 79)


# --- the scripted policy on a stand-in arm -----------------------------------------------------
def _poses(rng) -> dict:
    p = {"eef": np.array([-0.2, 0.0, 1.17]), "gripper": np.zeros(2)}
    for name in ("akita_black_bowl_1", "cream_cheese_1", "wine_bottle_1", "plate_1",
                 "flat_stove_1", "wooden_cabinet_1", "wine_rack_1"):
        p[f"body:{name}_main"] = np.array([*rng.uniform(-0.2, 0.1, 2), 0.9])
    p["body:flat_stove_1_button"] = p["body:flat_stove_1_main"]
    for level in ("top", "middle", "bottom"):  # the drawers' bodies (at the cabinet, closed)
        p[f"body:wooden_cabinet_1_cabinet_{level}"] = p["body:wooden_cabinet_1_main"]
    for site in ("flat_stove_1_cook_region", "wooden_cabinet_1_top_side",
                 "wine_rack_1_top_region", "main_table_stove_front_region",
                 "wooden_cabinet_1_top_region", "wooden_cabinet_1_middle_region"):
        p[f"site:{site}"] = np.array([*rng.uniform(-0.2, 0.1, 2), 1.0])
    return p


class PointArm:
    """A stand-in for LiberoGoal: the eef moves 1 cm per unit of action (no simulator)."""

    def __init__(self, task: int, rng):
        self.task, self.p = task, _poses(rng)
        self.eef = self.p["eef"].copy()

    def poses(self):
        return self.p

    def proprio(self):
        return np.concatenate([self.eef, np.zeros(5)]).astype(np.float32)

    def step(self, a):
        self.eef = self.eef + 0.01 * np.clip(a[:3], -1, 1)


@pytest.mark.parametrize("task", range(N_TASKS))
def test_scripted_policy_walks_its_waypoints(task):
    rng = np.random.default_rng(task)
    arm = PointArm(task, rng)
    plan = task_waypoints(task, arm.poses())
    fixed = [w for w in plan if not callable(w)]  # a callable: a stage planned when reached
    assert fixed and all(w[0].shape == (3,) and w[1] in (-1.0, 1.0) for w in fixed)
    assert all(len(w) == 3 or np.shape(w[3]) == (3,) for w in fixed)
    pol = LiberoScripted(noise=0.05)
    pol.reset(arm, rng)
    closes = 0
    for _ in range(2000):
        a = pol(arm, rng)
        assert a.shape == (7,) and np.all(np.abs(a) <= 1.0)
        closes += a[6] == GRIP_CLOSE
        arm.step(a)
        if pol.done:
            break
    assert pol.done, f"task {task}: stuck at waypoint {pol.k} of {len(pol.plan)}"
    assert closes > 0  # every script grasps or pushes with a closed gripper at some point


# --- with the simulator ------------------------------------------------------------------------
@needs_libero
def test_worker_reports_libero_versions():
    from envs.libero_venv import Worker

    w = Worker()
    try:
        info = w.call("info")
        assert len(info["tasks"]) == N_TASKS and info["tasks"][8] == "put_the_bowl_on_the_plate"
        assert info["versions"]["mujoco"].startswith("2.3") and info["versions"]["robosuite"] \
            == "1.4.0"
        with pytest.raises(RuntimeError, match="no_such_command"):
            w.call("no_such_command")
    finally:
        w.close()
    assert w.proc is None


@pytest.mark.slow
@needs_libero
def test_env_contract_and_the_checker():
    env = LiberoGoal(resolution=32, task=8)
    try:
        obs, info = env.reset(options={"init": 0})
        assert obs["pixels"].shape == (32, 32, 3) and obs["proprio"].shape == (8,)
        assert not info["success"] and env.get_state().shape == (79,)
        s0 = env.get_state().copy()
        for _ in range(5):
            _, _, term, trunc, info = env.step(np.array([0.5, 0, 0, 0, 0, 0, -1], np.float32))
        assert not trunc and not term
        assert not np.allclose(env.get_state()[1:8], s0[1:8])  # the arm moved
        env.set_state(s0)
        assert np.allclose(env.get_state()[1:], s0[1:])
        assert len(env.render_cameras()) == 2 and "bowl" in env.language.lower()
        pol = LiberoScripted(noise=0.0)
        pol.reset(env, np.random.default_rng(0))
        ok = False
        for _ in range(300):
            ok = env.advance(pol(env, np.random.default_rng(0)))
            if ok:
                break
        assert ok and env.is_success()  # LIBERO's own checker of the BDDL goal
    finally:
        env.close()


@pytest.mark.slow
@needs_libero
def test_an_episode_does_not_depend_on_the_ones_before_it():
    """The same init state and actions give the same episode on a fresh simulator and on one
    that ran another episode first (before: the fixtures moved by up to 9 mm per reset and a
    closed gripper carried over, so outcomes depended on the order of the episodes)."""
    push = np.array([0.5, 0.3, -0.2, 0, 0, 0, GRIP_CLOSE], np.float32)

    def episode(env):
        env.reset(options={"init": 4})
        p = env.poses()
        for _ in range(15):
            env.advance(push)
        return p, env.get_state().copy()

    fresh = LiberoGoal(resolution=16, task=0)
    try:
        p1, s1 = episode(fresh)
    finally:
        fresh.close()
    used = LiberoGoal(resolution=16, task=0)
    try:
        used.reset(options={"init": 3})
        for _ in range(40):  # ends with the gripper closed, the arm elsewhere
            used.advance(np.array([0.2, 0.2, -0.5, 0, 0, 0, GRIP_CLOSE], np.float32))
        p2, s2 = episode(used)
    finally:
        used.close()
    assert all(np.array_equal(np.asarray(p1[k]), np.asarray(p2[k])) for k in p1)
    assert np.array_equal(s1, s2)
