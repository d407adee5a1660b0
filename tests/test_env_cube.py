"""Tests of the OGBench cube-single env (envs/cube.py) and its noisy scripted oracle.

One env is built per module (building OGBench's MJCF takes a few seconds); physics-only checks
step with ``_apply_action`` to skip the ~60 ms software rendering of each frame.
"""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from envs import env_spec, make_policy
from envs.cube import NQ, SUCCESS_TOL, Cube, CubeNoisyOracle
from envs.mujoco_render import HIDDEN_GROUP

RES = 64
A = 5


@pytest.fixture(scope="module")
def env():
    e = Cube(resolution=RES)
    yield e
    e.close()


def _actions(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (n, A)).astype(np.float32)


def _with_cube_at(env: Cube, state: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """``state`` with the cube moved to ``pos`` (velocities and solver warm start zeroed)."""
    s = np.array(state, np.float64)
    a = env._cube_qadr
    s[a : a + 3] = pos
    s[NQ:] = 0.0
    return s


def test_check_env(env):
    check_env(env.unwrapped, skip_render_check=True)


def test_spec_and_obs_shapes(env):
    spec = Cube.spec_info
    assert env_spec("cube") is spec
    assert spec.action_dim == A and env.action_space.shape == (A,)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    obs, info = env.reset(seed=0)
    assert obs["pixels"].shape == (RES, RES, 3) and obs["pixels"].dtype == np.uint8
    assert obs["goal"].shape == (RES, RES, 3) and obs["goal"].dtype == np.uint8
    assert obs["proprio"].shape == (spec.proprio_dim,) and obs["proprio"].dtype == np.float32
    assert obs in env.observation_space
    assert env.get_state().shape == (spec.state_dim,) == (env.model.nq + 2 * env.model.nv,)
    assert env.probe_state().shape == (spec.probe_state_dim,) == (len(spec.probe_state_names),)
    assert not np.array_equal(obs["pixels"], obs["goal"])  # a plain reset draws a new cube pose
    assert isinstance(info["success"], bool)


def test_renderer_settings_and_hidden_goal_marker(env):
    m = env.model
    assert m.vis.quality.shadowsize == 0 and m.vis.quality.offsamples == 0
    for gid in env.ogbench_env._cube_target_geom_ids_list[0]:
        assert m.geom_group[gid] == HIDDEN_GROUP
        assert m.geom_rgba[gid, 3] == 0.0


def test_determinism(env):
    acts = _actions(4, seed=1)
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=11)
        traj = [env.get_state()]
        for a in acts:
            obs, *_ = env.step(a)
            traj.append(env.get_state())
        runs.append((np.stack(traj), obs["pixels"]))
    assert np.array_equal(runs[0][0], runs[1][0])
    assert np.array_equal(runs[0][1], runs[1][1])


def test_set_state_round_trip_and_replay(env):
    env.reset(seed=3)
    policy, rng = CubeNoisyOracle(), np.random.default_rng(3)
    policy.reset(env, rng)
    for _ in range(40):  # bring the gripper to the cube: contacts make the solver state matter
        env._apply_action(policy(env, rng))
    saved = env.get_state()
    saved_img = env.render()
    acts, traj = [], []
    for _ in range(30):
        acts.append(policy(env, rng))
        env._apply_action(acts[-1])
        traj.append(env.get_state())
    end_img = env.render()

    env.set_state(saved)
    assert np.array_equal(env.get_state(), saved)
    assert np.array_equal(env.render(), saved_img)
    for a, s in zip(acts, traj, strict=True):
        env._apply_action(a)
        assert np.array_equal(env.get_state(), s)
    assert np.array_equal(env.render(), end_img)
    env.set_state(saved)  # again, from a different current state
    assert np.array_equal(env.get_state(), saved)
    assert np.array_equal(env.render(), saved_img)


def test_success_on_hand_built_goals(env):
    env.reset(seed=5)
    start = env.get_state()
    cube = env.cube_pos(start)
    obs, info = env.reset(options={"state": start, "goal_state": start})
    assert info["success"] and env.is_success() and env.goal_distance() == pytest.approx(0.0)
    inside = _with_cube_at(env, start, cube + [SUCCESS_TOL - 1e-3, 0, 0])
    _, info = env.reset(options={"state": start, "goal_state": inside})
    assert info["success"] and env.goal_distance() == pytest.approx(SUCCESS_TOL - 1e-3)
    outside = _with_cube_at(env, start, cube + [0, SUCCESS_TOL + 1e-3, 0])
    _, info = env.reset(options={"state": start, "goal_state": outside})
    assert not info["success"] and not env.is_success()
    assert env.goal_distance() == pytest.approx(SUCCESS_TOL + 1e-3)
    # the success test reads the cube only: the arm pose of the goal does not matter
    arm_moved = np.array(inside)
    arm_moved[env._arm_qadr] += 0.3
    _, info = env.reset(options={"state": start, "goal_state": arm_moved})
    assert info["success"]


def test_is_hard_goal(env):
    env.reset(seed=6)
    start = env.get_state()
    cube = env.cube_pos(start)
    near = _with_cube_at(env, start, cube + [0.03, 0, 0])
    near[env._arm_qadr] += 0.5  # arm moves a lot, the cube does not need to
    far = _with_cube_at(env, start, cube + [0.03, 0.03, 0])  # 4.2 cm
    assert not env.is_hard_goal(start, start)
    assert not env.is_hard_goal(start, near)
    assert env.is_hard_goal(start, far)


def test_set_state_rejects_wrong_shape(env):
    with pytest.raises(ValueError):
        env.set_state(np.zeros(NQ))


def test_oracle_moves_and_lifts_the_cube(env):
    policy = make_policy("cube")
    assert isinstance(policy, CubeNoisyOracle) and policy.name == "cube_noisy_oracle"
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    policy.reset(env, rng)
    c0 = env.cube_pos().copy()
    moved, max_z = 0.0, 0.0
    for _ in range(200):
        a = policy(env, rng)
        assert a.shape == (A,) and a.dtype == np.float32 and np.all(np.abs(a) <= 1)
        env._apply_action(a)
        moved = max(moved, float(np.linalg.norm(env.cube_pos() - c0)))
        max_z = max(max_z, float(env.cube_pos()[2]))
    assert moved > 0.05
    assert max_z > 0.05  # picked up, not just pushed


def test_oracle_is_deterministic_under_rng(env):
    runs = []
    for _ in range(2):
        env.reset(seed=4)
        policy, rng = CubeNoisyOracle(), np.random.default_rng(9)
        policy.reset(env, rng)
        acts = []
        for _ in range(20):
            acts.append(policy(env, rng))
            env._apply_action(acts[-1])
        runs.append(np.stack(acts))
    assert np.array_equal(runs[0], runs[1])


def test_success_parts_match_the_success_test(env):
    """is_success() holds iff the cube is within 0.04 m of its goal position (inclusive, as
    OGBench's test), on 300 pairs of states of a random rollout and goals with the cube moved about 4 cm."""
    assert env.SUCCESS_PARTS == {"cube": SUCCESS_TOL} and env.SUCCESS_RULE == ("cube",)
    assert env.SUCCESS_INCLUSIVE
    rng = np.random.default_rng(0)
    states = []
    env.reset(seed=0)  # one reset (~1 s): the pairs vary by the rollout and the goals
    for a in _actions(30, 0):
        env._apply_action(a)
        states.append(env.get_state())
    n_ok = 0
    for i in range(300):
        s = states[i % len(states)]
        g = _with_cube_at(env, s, env.cube_pos(s) + rng.normal(0.0, 0.025, 3))
        parts = env.parts_between(s, g)
        ok = env.success_between(s, g)
        assert list(parts) == ["cube"]
        assert ok == env.rule_holds(parts) == (parts["cube"] <= SUCCESS_TOL)
        n_ok += ok
    assert 30 <= n_ok <= 270, n_ok
    g = _with_cube_at(env, states[0], env.cube_pos(states[0]) + [SUCCESS_TOL, 0.0, 0.0])
    env.reset(options={"state": states[0], "goal_state": g})
    assert env.success_parts() == {"cube": env.goal_distance()}
    assert env.is_success() == env.rule_holds(env.success_parts())
    assert env.part_within("cube", SUCCESS_TOL) and not env.part_within("cube", SUCCESS_TOL + 1e-9)
