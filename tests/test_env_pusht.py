"""PushT: gymnasium contract, exact state restore, success test, data policy moves the block."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from envs import make_env, make_policy
from envs.pusht import (
    ANGLE_TOL,
    INNER,
    STATE_DIM,
    T_BAR,
    T_COG,
    T_STEM,
    PushT,
    PushTExpertPolicy,
    PushTWeakPolicy,
    angle_error,
    block_motion_stats,
    t_block_corners,
)

R = 32  # default resolution of these tests (small: fast)
N_STEPS = 20


def _goal(**kw) -> np.ndarray:
    """A full state with the block in the middle of the arena, overridable by name."""
    s = dict(agent_x=150.0, agent_y=400.0, block_x=256.0, block_y=200.0, block_angle=1.0)
    s.update(kw)
    return np.array([*s.values(), 0, 0, 0, 0, 0], np.float64)  # (10,)


def _rollout(env: PushT, seed: int, n: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """States and pixel observations of ``n`` steps under seeded uniform actions."""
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
        check_env(PushT(resolution=R), skip_render_check=True)


@pytest.mark.parametrize("res", [64, 32])
def test_observation_shapes(res):
    env = PushT(resolution=res)
    obs, info = env.reset(seed=0)
    obs2, reward, terminated, truncated, info2 = env.step(env.action_space.sample())
    for o in (obs, obs2):
        assert o["pixels"].shape == o["goal"].shape == (res, res, 3)
        assert o["pixels"].dtype == o["goal"].dtype == np.uint8
        assert o["proprio"].shape == (4,) and o["proprio"].dtype == np.float32
        assert env.observation_space.contains(o)
    assert info2["state"].shape == (STATE_DIM,) and isinstance(info2["success"], bool)
    assert env.probe_state().shape == (PushT.spec_info.probe_state_dim,)


def test_registry_builds_env_and_policy():
    env = make_env("rwm/PushT-v0", resolution=R)
    assert isinstance(env, PushT) and env.resolution == R
    assert isinstance(make_policy("pusht"), PushTExpertPolicy)  # the default: expert pushes
    pol = make_policy("pusht", "weak", action_scale=0.5)
    assert isinstance(pol, PushTWeakPolicy) and pol.name == "pusht_weak"
    assert (pol.action_scale, pol.box) == (0.5, 100.0)
    with pytest.raises(ValueError, match="choose from expert, weak"):
        make_policy("pusht", "human")


def test_determinism():
    s1, i1 = _rollout(PushT(resolution=R), seed=3, n=N_STEPS)
    s2, i2 = _rollout(PushT(resolution=R), seed=3, n=N_STEPS)
    for a, b in zip(s1, s2, strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(i1, i2, strict=True):
        np.testing.assert_array_equal(a, b)


def test_set_state_then_replay_is_exact():
    # Start with the agent touching the block so that contacts are part of the trajectory.
    env = PushT(resolution=R)
    start = _goal(agent_x=256.0, agent_y=170.0, block_angle=0.3)
    env.reset(options={"state": start})
    rng = np.random.default_rng(0)
    actions = [np.clip(np.array([0.0, 0.6]) + rng.normal(0, 0.3, 2), -1, 1) for _ in range(30)]
    states = []
    for a in actions:
        env.step(a.astype(np.float32))
        states.append(env.get_state())
    assert np.linalg.norm(states[-1][2:4] - start[2:4]) > 5.0  # the block was pushed

    k = 5  # the agent is still in contact with the block here
    replays = []
    for seed in (1, 2):
        other = PushT(resolution=R)
        other.reset(seed=seed)  # a different episode first: nothing of it may leak
        other.set_state(states[k])
        np.testing.assert_array_equal(other.get_state(), states[k])
        env.set_state(states[k])
        np.testing.assert_array_equal(other.render(), env.render())
        out = []
        for a in actions[k + 1 :]:
            other.step(a.astype(np.float32))
            out.append(other.get_state())
        replays.append(np.array(out))
    np.testing.assert_array_equal(replays[0], replays[1])
    # the original run had a warm contact cache at step k: its continuation differs slightly
    assert 0 < np.abs(replays[0] - np.array(states[k + 1 :])).max() < 1.0


def test_t_block_is_the_reference_scale_30_tee():
    # stable-worldmodel 0.1.1's add_tee overrides its scale argument with 30.
    assert T_BAR == (-60.0, 0.0, 60.0, 30.0)  # bar 120 x 30
    assert T_STEM == (-15.0, 30.0, 15.0, 120.0)  # stem 30 x 90
    assert T_COG == (0.0, 45.0)
    space, _agent, block = PushT(resolution=R)._build_space(_goal())
    assert block.moment == pytest.approx(3000.0)
    assert block.mass == pytest.approx(1.0)
    assert tuple(block.center_of_gravity) == pytest.approx((0.0, 45.0))
    area = sum(sh.area for sh in block.shapes)
    assert area == pytest.approx(120 * 30 + 30 * 90)
    # the rendered block covers that area (in world px^2, up to antialiasing at the edges)
    env = PushT(resolution=256)
    env.set_state(_goal(agent_x=20.0, agent_y=20.0))
    img = env.render().astype(int)
    block_px = np.all(np.abs(img - np.array([119, 136, 153])) < 30, axis=-1).sum()
    assert block_px * (512 / 256) ** 2 == pytest.approx(area, rel=0.08)


def _push_trajectory(env: PushT, rebuild_every_step: bool) -> np.ndarray:
    start = _goal(agent_x=256.0, agent_y=170.0, block_angle=0.3)
    env.reset(options={"state": start})
    rng = np.random.default_rng(0)
    out = []
    for _ in range(40):
        a = np.clip(np.array([0.0, 0.6]) + rng.normal(0, 0.3, 2), -1, 1).astype(np.float32)
        if rebuild_every_step:
            env.set_state(env.get_state())  # drops the contact cache
        env.step(a)
        out.append(env.get_state())
    return np.array(out)


def test_one_space_per_episode_warm_starts_contacts():
    # The reference keeps one pymunk space for the episode: its contact solver is warm-started
    # across env steps. Rebuilding the space every step (our old behaviour) changes the pushes.
    kept = _push_trajectory(PushT(resolution=R), rebuild_every_step=False)
    rebuilt = _push_trajectory(PushT(resolution=R), rebuild_every_step=True)
    assert np.linalg.norm(kept[-1][2:4] - kept[0][2:4]) > 20.0  # the block was pushed
    assert np.abs(kept[:, 2:5] - rebuilt[:, 2:5]).max() > 1e-3
    again = _push_trajectory(PushT(resolution=R), rebuild_every_step=False)
    np.testing.assert_array_equal(kept, again)


def test_goal_image_is_render_of_goal_state():
    env = PushT(resolution=R)
    start, goal = _goal(), _goal(block_x=300.0, block_angle=2.0)
    obs, _ = env.reset(options={"state": start, "goal_state": goal})
    np.testing.assert_array_equal(env.get_state(), start)  # set_goal restored the state
    ref = PushT(resolution=R)
    ref.set_state(goal)
    np.testing.assert_array_equal(obs["goal"], ref.render())
    assert not np.array_equal(obs["goal"], obs["pixels"])


@pytest.mark.parametrize(
    ("offset", "expected"),
    [
        (dict(), True),
        (dict(block_x=256.0 + 19.9), True),
        (dict(block_x=256.0 + 20.1), False),
        (dict(agent_x=150.0 + 12.0, block_y=200.0 + 15.0), True),  # norm 19.2 over agent+block
        (dict(agent_x=150.0 + 12.0, block_y=200.0 + 17.0), False),  # norm 20.8
        (dict(block_angle=1.0 + ANGLE_TOL - 1e-3), True),
        (dict(block_angle=1.0 - ANGLE_TOL - 1e-3), False),
    ],
)
def test_success_test(offset, expected):
    env = PushT(resolution=R)
    goal = _goal()
    env.reset(options={"state": _goal(**offset), "goal_state": goal})
    assert env.is_success() is expected
    assert env._info()["success"] is expected
    cur = env.get_state()
    assert env.goal_distance() == pytest.approx(np.linalg.norm(cur[:4] - goal[:4]))


def test_success_angle_wraps():
    env = PushT(resolution=R)
    start, goal = _goal(block_angle=2 * np.pi - 0.1), _goal(block_angle=0.1)
    env.reset(options={"state": start, "goal_state": goal})
    assert env.is_success()  # 0.2 rad apart across 0
    assert 0.0 <= env.get_state()[4] < 2 * np.pi


@pytest.mark.parametrize(
    ("goal_kw", "hard"),
    [
        (dict(agent_x=400.0, agent_y=100.0), False),  # only the agent must move
        (dict(block_x=256.0 + 10.0, block_angle=1.1), False),  # already within tolerance
        (dict(block_x=256.0 + 25.0), True),
        (dict(block_angle=1.0 + np.pi / 6), True),
    ],
)
def test_is_hard_goal(goal_kw, hard):
    env = PushT(resolution=R)
    assert env.is_hard_goal(_goal(), _goal(**goal_kw)) is hard


@pytest.mark.parametrize(
    ("agent", "block", "action"),
    [
        ((130.0, 130.0), (90.0, 8.0, 0.0), (-1.0, -1.0)),  # into the top-left corner
        ((256.0, 100.0), (256.0, 8.0, 0.0), (0.0, -1.0)),  # straight into the top wall
        ((200.0, 60.0), (30.0, 200.0, np.pi / 2), (-1.0, 0.0)),  # into the left wall
    ],
)
def test_block_cannot_be_squeezed_out_of_the_arena(agent, block, action):
    # The kinematic agent drives the block into a wall and then passes through it.
    env = PushT(resolution=R)
    bx, by, ba = block
    start = _goal(agent_x=agent[0], agent_y=agent[1], block_x=bx, block_y=by, block_angle=ba)
    env.reset(options={"state": start})
    for _ in range(40):
        env.step(np.array(action, np.float32))
        corners = t_block_corners(*env.get_state()[2:5])  # (8, 2)
        assert corners.min() >= INNER[0] - 1e-6 and corners.max() <= INNER[1] + 1e-6


def test_sampled_poses_are_valid():
    env = PushT(resolution=R)
    for seed in range(10):
        env.reset(seed=seed)
        for s in (env.get_state(), env.goal_state):
            corners = t_block_corners(*s[2:5])
            assert corners.min() > INNER[0] and corners.max() < INNER[1]
            assert 50 <= s[0] <= 450 and 50 <= s[1] <= 450


def test_policy_actions_in_box_and_block_moves():
    env, pol = PushT(resolution=R), PushTWeakPolicy()
    rng = np.random.default_rng(0)
    states, episode = [], []
    for ep in range(2):
        env.reset(seed=ep)
        pol.reset(env, rng)
        for _ in range(150):
            states.append(env.get_state())
            episode.append(ep)
            a = pol(env, rng)
            assert a.shape == (2,) and a.dtype == np.float32
            assert np.all(a >= -1.0) and np.all(a <= 1.0)
            env.step(a)
    stats = block_motion_stats(np.array(states), np.array(episode))
    assert stats["moving_fraction"] >= 0.3, stats
    assert 5.0 < stats["mean_disp_px_25"] < 150.0, stats
    assert stats["mean_rot_rad_25"] > 0.02, stats


def test_block_motion_stats_on_synthetic_states():
    # Episode 0: the block moves 1 px per step; episode 1: it turns by 0.02 rad per step.
    n = 30
    s0 = np.zeros((n, STATE_DIM))
    s0[:, 2] = np.arange(n)
    s1 = np.zeros((n, STATE_DIM))
    s1[:, 2] = 1000.0  # a jump across the boundary must not count
    s1[:, 4] = (2 * np.pi - 0.2 + 0.02 * np.arange(n)) % (2 * np.pi)  # wraps through 0
    stats = block_motion_stats(np.concatenate([s0, s1]), np.repeat([0, 1], n), offset=25)
    assert stats["moving_fraction"] == pytest.approx(1.0)
    assert stats["mean_disp_px_25"] == pytest.approx(12.5)  # 5 pairs of 25 px, 5 pairs of 0 px
    assert stats["mean_rot_rad_25"] == pytest.approx(0.25)


def test_expert_pushes_the_block_toward_its_targets_with_anchor_sized_actions():
    env, pol = PushT(resolution=R), PushTExpertPolicy()
    k = pol.k
    states, episode, actions, progress = [], [], [], []
    for ep in range(4):
        rng = np.random.default_rng(ep)
        env.reset(seed=ep)
        pol.reset(env, rng)
        start_err, best = None, None
        for _t in range(200):
            s = env.get_state()
            a = pol(env, rng)
            assert a.shape == (2,) and a.dtype == np.float32 and np.all(np.abs(a) <= 1.0)
            if pol._phase_t == 1:  # a new target was drawn at this step
                if start_err is not None:
                    progress.append(best / start_err)
                tgt = pol._target.copy()
                start_err, best = None, None
            err = np.linalg.norm(tgt[:2] - s[2:4]) + k * angle_error(tgt[2], s[4])
            start_err = err if start_err is None else start_err
            best = err if best is None else min(best, err)
            states.append(s)
            episode.append(ep)
            actions.append(a)
            env.step(a)
        progress.append(best / start_err)
    actions, episode = np.array(actions), np.array(episode)
    # PROTOCOL.md: the anchors' PushT actions have std ~0.2 per axis and are correlated in time
    assert np.all((actions.std(0) > 0.12) & (actions.std(0) < 0.3)), actions.std(0)
    same = episode[1:] == episode[:-1]
    for i in range(2):
        assert np.corrcoef(actions[1:, i][same], actions[:-1, i][same])[0, 1] > 0.5
    stats = block_motion_stats(np.array(states), episode)
    assert stats["moving_fraction"] > 0.35, stats
    assert stats["mean_disp_px_25"] > 10.0 and stats["mean_rot_rad_25"] > 0.15, stats
    # purposeful: on average the pose error to a target at least halves during its phase
    assert np.mean(progress) < 0.5, progress


def _parts_pairs(env: PushT, n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(state, goal) pairs: states of short random rollouts from sampled starts, goals each a
    state perturbed by about the tolerances (so every part is in and out often) or a sampled one."""
    rng = np.random.default_rng(seed)
    states = []
    for k in range(5):
        env.reset(seed=seed + k)
        for _ in range(12):
            env.advance(rng.uniform(-1, 1, 2))
            states.append(env.get_state())
    pairs = []
    for i in range(n):
        s = states[i % len(states)]
        g = s.copy()
        if i % 10 == 0:
            g = env._sample_pose(rng)
        else:
            g[:4] += rng.normal(0.0, 10.0, 4)
            g[4] = (g[4] + rng.normal(0.0, 0.35)) % (2 * np.pi)
        pairs.append((s, g))
    return pairs


def test_success_parts_match_the_success_test():
    """is_success() holds iff every rule part is within its tolerance, on 400 states and goals;
    the informative parts are the agent-only and block-only position errors."""
    env = PushT(resolution=R)
    assert set(env.SUCCESS_RULE) <= set(env.SUCCESS_PARTS)
    assert env.SUCCESS_PARTS == {"pos": 20.0, "agent": 20.0, "block": 20.0, "angle": ANGLE_TOL}
    assert env.SUCCESS_RULE == ("pos", "angle") and not env.SUCCESS_INCLUSIVE
    seen = {"ok": 0, "pos_only": 0, "angle_only": 0}
    for s, g in _parts_pairs(env, 400, 0):
        parts = env.parts_between(s, g)
        assert list(parts) == list(env.SUCCESS_PARTS)
        ok = env.success_between(s, g)
        assert ok == env.rule_holds(parts) == (parts["pos"] < 20.0 and parts["angle"] < ANGLE_TOL)
        assert parts["pos"] == pytest.approx(np.hypot(parts["agent"], parts["block"]))
        assert parts["angle"] == pytest.approx(angle_error(g[4], s[4]))
        seen["ok"] += ok
        seen["pos_only"] += (not env.part_within("pos", parts["pos"])
                             and env.part_within("angle", parts["angle"]))
        seen["angle_only"] += (env.part_within("pos", parts["pos"])
                               and not env.part_within("angle", parts["angle"]))
    assert min(seen.values()) >= 20, seen  # each outcome occurs often: the test discriminates
    # the same on the env's own state and goal, after a reset with options
    for s, g in _parts_pairs(env, 20, 1):
        env.reset(options={"state": s, "goal_state": g})
        parts = env.success_parts()
        assert env.is_success() == env.rule_holds(parts)
        assert parts["pos"] == env.goal_distance()


def test_success_parts_without_goal_are_nan():
    env = PushT(resolution=R)
    assert env.goal_state is None
    assert all(np.isnan(v) for v in env.success_parts().values())
    assert not env.rule_holds(env.success_parts())
