"""Tests of the dm_control reacher env with the qpos_match goal (envs/reacher.py)."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from envs import env_spec, make_policy
from envs.base import RandomPolicy
from envs.mujoco_render import HIDDEN_GROUP
from envs.reacher import CONTROL_TIMESTEP, QPOS_TOL, Reacher, dmc_reacher, wrap_angle

RES = 64
A = 2


@pytest.fixture(scope="module")
def env():
    e = Reacher(resolution=RES)
    yield e
    e.close()


def _actions(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (n, A)).astype(np.float32)


def test_check_env(env):
    check_env(env.unwrapped, skip_render_check=True)


def test_spec_and_obs_shapes(env):
    spec = Reacher.spec_info
    assert env_spec("reacher") is spec
    assert (spec.action_dim, spec.proprio_dim, spec.state_dim, spec.probe_state_dim) == (2, 4, 4, 2)
    assert spec.probe_state_names == ("shoulder", "wrist")
    obs, info = env.reset(seed=0)
    assert obs["pixels"].shape == (RES, RES, 3) and obs["pixels"].dtype == np.uint8
    assert obs["goal"].shape == (RES, RES, 3) and obs["goal"].dtype == np.uint8
    assert obs["proprio"].shape == (4,) and obs["proprio"].dtype == np.float32
    assert obs in env.observation_space
    assert env.get_state().shape == (4,) and env.probe_state().shape == (2,)
    assert not np.array_equal(obs["pixels"], obs["goal"])
    assert isinstance(info["success"], bool)
    assert isinstance(make_policy("reacher"), RandomPolicy)


def test_renderer_settings_and_hidden_target(env):
    m = env.model
    assert m.vis.quality.shadowsize == 0 and m.vis.quality.offsamples == 0
    assert m.geom_group[m.geom("target").id] == HIDDEN_GROUP
    # the hidden target sphere leaves no trace: moving it does not change the frame
    env.reset(seed=1)
    before = env.render()
    m.geom_pos[m.geom("target").id, :2] = [0.0, 0.0]
    env.set_state(env.get_state())
    assert np.array_equal(env.render(), before)


def test_one_step_is_two_physics_steps(env):
    # stable-worldmodel 0.1.1 repeats each action for 2 physics steps of 0.02 s.
    assert CONTROL_TIMESTEP == pytest.approx(0.04)
    assert env.model.opt.timestep == pytest.approx(0.02)
    env.reset(seed=2)
    t0 = env.data.time
    env.step(np.zeros(A, np.float32))
    assert env.data.time - t0 == pytest.approx(0.04)
    # the same as two suite steps of the same control
    env.reset(options={"state": np.array([0.1, 0.2, 0.0, 0.0])})
    env.step(np.array([1.0, -1.0], np.float32))
    ours = env.get_state()
    phys = dmc_reacher.Physics.from_xml_string(*dmc_reacher.get_model_and_assets())
    phys.data.qpos[:] = [0.1, 0.2]
    phys.data.qvel[:] = 0.0
    phys.forward()
    with phys.reset_context():
        phys.data.qpos[:] = [0.1, 0.2]
    for _ in range(2):
        phys.set_control(np.array([1.0, -1.0]))
        phys.step()
    np.testing.assert_allclose(ours, np.concatenate([phys.data.qpos, phys.data.qvel]), atol=1e-12)


def test_determinism(env):
    acts = _actions(20, seed=1)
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
    for a in _actions(30, seed=2):
        env.step(a)
    saved, saved_img = env.get_state(), env.render()
    acts = _actions(50, seed=3)
    traj = []
    for a in acts:
        env.step(a)
        traj.append(env.get_state())
    end_img = env.render()
    env.set_state(saved)
    assert np.array_equal(env.get_state(), saved)
    assert np.array_equal(env.render(), saved_img)
    for a, s in zip(acts, traj, strict=True):
        env.step(a)
        assert np.array_equal(env.get_state(), s)
    assert np.array_equal(env.render(), end_img)


def test_replay_through_the_wrist_limit(env):
    """Exact replay also while the wrist sits on its joint limit (the only constraint)."""
    env.reset(options={"state": np.array([0.0, 2.6, 0.0, 0.0])})
    acts = np.tile(np.array([[0.0, 1.0]], np.float32), (40, 1))
    states = []
    for a in acts:
        states.append(env.get_state())
        env._apply_action(a)
    end = env.get_state()
    assert env.data.nefc > 0  # limit active
    env.set_state(states[20])
    for a in acts[20:]:
        env._apply_action(a)
    assert np.array_equal(env.get_state(), end)


def test_success_on_hand_built_goals(env):
    start = np.array([0.3, -0.4, 0.0, 0.0])
    _, info = env.reset(options={"state": start, "goal_state": start})
    assert info["success"] and env.goal_distance() == pytest.approx(0.0)
    inside = start + [QPOS_TOL - 1e-3, -(QPOS_TOL - 1e-3), 0.0, 0.0]
    _, info = env.reset(options={"state": start, "goal_state": inside})
    assert info["success"]
    for j in range(2):  # one joint just outside the tolerance is enough to fail
        outside = start.copy()
        outside[j] += QPOS_TOL + 1e-3
        _, info = env.reset(options={"state": start, "goal_state": outside})
        assert not info["success"] and not env.is_success()
        assert env.goal_distance() == pytest.approx(QPOS_TOL + 1e-3)
    # angles are compared wrapped: a full shoulder turn is the same configuration
    turned = start + [2 * np.pi, 0.0, 0.0, 0.0]
    _, info = env.reset(options={"state": start, "goal_state": turned})
    assert info["success"]
    # velocities do not enter the test
    moving = start + [0.0, 0.0, 3.0, -3.0]
    _, info = env.reset(options={"state": start, "goal_state": moving})
    assert info["success"]
    # the success flag comes with every step
    _, _, terminated, _, info = env.step(np.zeros(A, np.float32))
    assert info["success"] and terminated


def test_is_hard_goal(env):
    start = np.array([3.1, 0.2, 0.0, 0.0])
    assert not env.is_hard_goal(start, start)
    assert not env.is_hard_goal(start, start + [0.04, -0.04, 5.0, 5.0])
    assert env.is_hard_goal(start, start + [0.0, 0.06, 0.0, 0.0])
    assert not env.is_hard_goal(start, np.array([3.1 - 2 * np.pi, 0.2, 0.0, 0.0]))
    assert env.is_hard_goal(start, np.array([-3.1, 0.2, 0.0, 0.0]))  # 0.083 rad across pi


def test_sampled_starts_and_probe(env):
    lo, hi = np.deg2rad(-160), np.deg2rad(160)
    for seed in range(5):
        env.reset(seed=seed)
        s, g = env.get_state(), env.goal_state
        assert np.all(s[2:] == 0) and np.all(g[2:] == 0)
        assert lo <= s[1] <= hi and lo <= g[1] <= hi
        assert np.array_equal(env.probe_state(), wrap_angle(s[:2]))
    with pytest.raises(ValueError):
        env.set_state(np.zeros(3))


def test_supersampled_frames_are_block_means_of_a_larger_render():
    big = Reacher(resolution=4 * RES)
    small = Reacher(resolution=RES, supersample=4)
    state = np.array([0.4, -1.1, 0.0, 0.0])
    big.set_state(state)
    small.set_state(state)
    hi = big.render().astype(np.float32)  # (4R, 4R, 3)
    want = np.round(hi.reshape(RES, 4, RES, 4, 3).mean(axis=(1, 3))).astype(np.uint8)
    got = small.render()
    assert got.shape == (RES, RES, 3)
    assert np.abs(got.astype(int) - want.astype(int)).max() <= 1
    # antialiased: the thin arm leaves intermediate values, not just arm and background
    plain = Reacher(resolution=RES)
    plain.set_state(state)
    assert len(np.unique(got.reshape(-1, 3), axis=0)) > len(np.unique(plain.render().reshape(-1, 3), axis=0))
    for e in (big, small, plain):
        e.close()


def test_success_parts_match_the_success_test(env):
    """is_success() holds iff both joints are within 0.05 rad (the rule parts; ``max_joint`` is
    informative), on 400 states of random rollouts and goals near them, some a full turn away."""
    assert env.SUCCESS_PARTS == {"shoulder": QPOS_TOL, "wrist": QPOS_TOL, "max_joint": QPOS_TOL}
    assert env.SUCCESS_RULE == ("shoulder", "wrist") and not env.SUCCESS_INCLUSIVE
    rng = np.random.default_rng(0)
    states = []
    for k in range(4):
        env.reset(seed=k)
        for a in _actions(25, k):
            env.advance(a)
            states.append(env.get_state())
    seen = {"ok": 0, "shoulder_only": 0, "wrist_only": 0}
    for i in range(400):
        s = states[i % len(states)]
        g = s.copy()
        g[:2] += rng.normal(0.0, 0.05, 2) + 2 * np.pi * rng.integers(-1, 2, 2) * (i % 4 == 0)
        g[2:] = 0.0
        parts = env.parts_between(s, g)
        ok = env.success_between(s, g)
        assert list(parts) == list(env.SUCCESS_PARTS)
        assert ok == env.rule_holds(parts) == (parts["max_joint"] < QPOS_TOL)
        assert parts["max_joint"] == max(parts["shoulder"], parts["wrist"])
        seen["ok"] += ok
        inside = {j: env.part_within(j, parts[j]) for j in ("shoulder", "wrist")}
        seen["shoulder_only"] += not inside["shoulder"] and inside["wrist"]
        seen["wrist_only"] += inside["shoulder"] and not inside["wrist"]
    assert min(seen.values()) >= 20, seen
    env.reset(options={"state": states[5], "goal_state": states[5] + [0.03, -0.2, 0, 0]})
    parts = env.success_parts()
    assert parts["max_joint"] == pytest.approx(env.goal_distance())
    assert parts["wrist"] == pytest.approx(0.2) and parts["shoulder"] == pytest.approx(0.03)
    assert env.is_success() is env.rule_holds(parts) is False
