"""TwoRoom: gymnasium contract, state restore, success test, wall and door, data policy."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from envs import make_env, make_policy
from envs.tworoom import SPEED, SUCCESS_RADIUS, TwoRoom, TwoRoomNoisyExpert

R = 32  # default resolution of these tests (small: fast)
N_STEPS = 30
LEFT, RIGHT = (60.0, 150.0), (170.0, 150.0)  # free positions far below the door (y = 49)


def _rollout(env: TwoRoom, seed: int, n: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    states, images = [env.get_state()], [obs["pixels"]]
    for _ in range(n):
        obs, *_ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        states.append(env.get_state())
        images.append(obs["pixels"])
    return states, images


def test_check_env():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # The base class declares proprio as an unbounded Box on purpose.
        warnings.filterwarnings("ignore", message=".*infinity.*")
        check_env(TwoRoom(resolution=R), skip_render_check=True)


@pytest.mark.parametrize("res", [64, 32])
def test_observation_shapes(res):
    env = TwoRoom(resolution=res)
    obs, _ = env.reset(seed=0)
    obs2, reward, terminated, truncated, info = env.step(env.action_space.sample())
    for o in (obs, obs2):
        assert o["pixels"].shape == o["goal"].shape == (res, res, 3)
        assert o["pixels"].dtype == o["goal"].dtype == np.uint8
        assert o["proprio"].shape == (2,) and o["proprio"].dtype == np.float32
        assert env.observation_space.contains(o)
    assert info["state"].shape == (2,) and isinstance(info["success"], bool)


def test_registry_builds_env_and_policy():
    env = make_env("tworoom", resolution=R)
    assert isinstance(env, TwoRoom) and env.resolution == R
    pol = make_policy("rwm/TwoRoom-v0")
    assert isinstance(pol, TwoRoomNoisyExpert) and pol.name == "tworoom_noisy_expert"


def test_determinism():
    s1, i1 = _rollout(TwoRoom(resolution=R), seed=5, n=N_STEPS)
    s2, i2 = _rollout(TwoRoom(resolution=R), seed=5, n=N_STEPS)
    for a, b in zip(s1, s2, strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(i1, i2, strict=True):
        np.testing.assert_array_equal(a, b)


def test_set_state_round_trip_and_render():
    states, images = _rollout(TwoRoom(resolution=R), seed=2, n=N_STEPS)
    other = TwoRoom(resolution=R)
    other.reset(seed=9)
    for s, img in zip(states, images, strict=True):
        other.set_state(s)
        np.testing.assert_array_equal(other.get_state(), s)
        np.testing.assert_array_equal(other.render(), img)


def test_goal_image_is_render_of_goal_state():
    env = TwoRoom(resolution=R)
    obs, _ = env.reset(options={"state": np.array(LEFT), "goal_state": np.array(RIGHT)})
    np.testing.assert_array_equal(env.get_state(), LEFT)
    ref = TwoRoom(resolution=R)
    ref.set_state(np.array(RIGHT))
    np.testing.assert_array_equal(obs["goal"], ref.render())


@pytest.mark.parametrize(
    ("offset", "expected"),
    [
        ((0.0, 0.0), True),
        ((SUCCESS_RADIUS - 0.1, 0.0), True),
        ((0.0, SUCCESS_RADIUS + 0.1), False),
        ((12.0, 11.0), False),
    ],
)
def test_success_test(offset, expected):
    env = TwoRoom(resolution=R)
    goal = np.array(LEFT)
    env.reset(options={"state": goal + np.array(offset), "goal_state": goal})
    assert env.is_success() is expected
    assert env.goal_distance() == pytest.approx(np.hypot(*offset))


def test_is_hard_goal():
    env = TwoRoom(resolution=R)
    assert not env.is_hard_goal(np.array(LEFT), np.array([30.0, 30.0]))
    assert not env.is_hard_goal(np.array(RIGHT), np.array([200.0, 30.0]))
    assert env.is_hard_goal(np.array(LEFT), np.array(RIGHT))
    assert env.is_hard_goal(np.array(RIGHT), np.array(LEFT))


@pytest.mark.parametrize(("start", "direction"), [(LEFT, 1.0), (RIGHT, -1.0)])
def test_wall_blocks_away_from_the_door(start, direction):
    env = TwoRoom(resolution=R)
    env.reset(options={"state": np.array(start)})
    room = env.room(env.get_state())
    for _ in range(40):
        env.step(np.array([direction, 0.0], np.float32))
        x = env.get_state()[0]
        assert env.room(env.get_state()) == room
        assert not env.wall_band[0] < x < env.wall_band[1]  # never inside the wall's band
    assert env.get_state()[1] == start[1]


def test_door_lets_the_agent_through():
    env = TwoRoom(resolution=R)
    env.reset(options={"state": np.array([60.0, env.door_center])})
    for _ in range(30):
        env.step(np.array([1.0, 0.0], np.float32))
    assert env.room(env.get_state()) == 1


def test_borders_clamp_the_agent():
    env = TwoRoom(resolution=R)
    env.reset(options={"state": np.array([30.0, 30.0])})
    for _ in range(10):
        env.step(np.array([-1.0, -1.0], np.float32))
    np.testing.assert_allclose(env.get_state(), env.bounds[0])


def test_action_clipping():
    box, disc = TwoRoom(resolution=R), TwoRoom(resolution=R, norm_clip=True)
    for env in (box, disc):
        env.reset(options={"state": np.array(LEFT)})
        env.step(np.array([1.0, 1.0], np.float32))
    # Per-component clipping (the reference) moves sqrt(2) * speed on a diagonal.
    assert np.linalg.norm(box.get_state() - LEFT) == pytest.approx(SPEED * np.sqrt(2))
    assert np.linalg.norm(disc.get_state() - LEFT) == pytest.approx(SPEED)


def test_door_half_extent_is_validated():
    with pytest.raises(ValueError):
        TwoRoom(resolution=R, door_half_extent=30.0)


def test_policy_actions_in_box_and_crosses_only_through_the_door():
    env, pol = TwoRoom(resolution=R), TwoRoomNoisyExpert()
    rng = np.random.default_rng(0)
    crossings = 0
    for ep in range(3):
        env.reset(seed=ep)
        pol.reset(env, rng)
        for _ in range(200):
            before = env.get_state()
            a = pol(env, rng)
            assert a.shape == (2,) and a.dtype == np.float32
            assert np.all(a >= -1.0) and np.all(a <= 1.0)
            env.step(a)
            after = env.get_state()
            if env.room(before) != env.room(after):
                crossings += 1
                assert env.in_door(after[1])
    assert crossings >= 3


def test_success_parts_match_the_success_test():
    """is_success() holds iff the distance part is within 16 px, on 400 states and goals from
    random rollouts (goals near and far)."""
    env = TwoRoom(resolution=R)
    assert env.SUCCESS_PARTS == {"dist": SUCCESS_RADIUS} and env.SUCCESS_RULE == ("dist",)
    assert not env.SUCCESS_INCLUSIVE
    rng = np.random.default_rng(0)
    states = []
    for k in range(4):
        states += _rollout(env, k, 25)[0]
    n_ok = 0
    for i in range(400):
        s = states[i % len(states)]
        g = env.sample_free_position(rng) if i % 10 == 0 else s + rng.normal(0.0, 12.0, 2)
        parts = env.parts_between(s, g)
        ok = env.success_between(s, g)
        assert list(parts) == ["dist"]
        assert ok == env.rule_holds(parts) == (parts["dist"] < SUCCESS_RADIUS)
        n_ok += ok
    assert 40 <= n_ok <= 360, n_ok
    env.reset(options={"state": states[3], "goal_state": states[9]})
    assert env.success_parts() == {"dist": env.goal_distance()}
    assert env.is_success() == env.rule_holds(env.success_parts())
