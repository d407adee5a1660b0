"""RWM's planner encodes every frame once: cached latents give the actions (and the evaluation)
of encoding everything at every replan, to float tolerance; a replan encodes its new frames only."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from harness.config import make_config, to_dict
from models.planners import PathPlanner, planning_encoder, rwm_planner

N, REPLANS = 3, 6


@pytest.fixture(scope="module")
def rwm():
    """An untrained RWM module of the smoke preset (the planner's numbers do not need training)
    and its config."""
    from models.lit import RWMModule

    cfg = make_config("smoke", "tworoom")
    torch.manual_seed(0)
    mod = RWMModule(model=to_dict(cfg.model), rwm=to_dict(cfg.rwm), train=to_dict(cfg.train),
                    resolution=cfg.data.resolution, action_dim=2, total_steps=1).eval()
    with torch.no_grad():  # a latent norm with non-trivial running statistics
        mod.encoder.norm.norm.running_mean.uniform_(-1, 1)
        mod.encoder.norm.norm.running_var.uniform_(0.5, 2)
    return mod, cfg


def _replans(cfg, n=N, count=REPLANS, seed=0):
    from harness.bench_plan import _replans as replans

    low, high = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    return replans(cfg, n, cfg.model.history, count, low, high, np.zeros(2),
                   np.random.default_rng(seed))


def _counting(planner: PathPlanner) -> list[int]:
    """Record how many observations each encoder call receives."""
    calls, encode = [], planner.encode

    def counted(obs):
        calls.append(len(obs))
        return encode(obs)

    planner.encode = counted
    return calls


def test_cached_latents_give_the_same_actions(rwm):
    mod, cfg = rwm
    cached, plain = rwm_planner(mod, cfg.plan), rwm_planner(mod, cfg.plan)
    plain.cache = False
    calls = _counting(cached)
    k = cached.history
    for ctx in _replans(cfg):
        a, b = cached.plan(ctx), plain.plan(ctx)
        assert a.shape == b.shape == (N, cfg.plan.h, 2)
        np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-5)
    # the first replan encodes the current frame and the goal (history frames at step 0 are the
    # current frame); each later one only its new frame (h = frame_skip: the history frames
    # were current frames before)
    assert cfg.plan.h == cfg.model.frame_skip and k == 3
    assert calls == [2 * N] + [N] * (REPLANS - 1)
    # a new batch of episodes: the old ones are forgotten
    new = _replans(cfg, n=2, count=1, seed=1)[0]
    cached.plan(new)
    assert {e for e, _ in cached._latent} == set(new.episode.tolist())


def test_shrinking_batch_and_unnamed_episodes(rwm):
    mod, cfg = rwm
    cached, plain = rwm_planner(mod, cfg.plan), rwm_planner(mod, cfg.plan)
    plain.cache = False
    ctxs = _replans(cfg)
    for i, ctx in enumerate(ctxs):
        if i >= 2:  # episode 1 succeeded: the evaluator passes the others only
            keep = np.array([0, 2])
            for f in ("pixels", "history", "goal", "steps_to_goal", "steps_left", "state",
                      "goal_state", "probe", "probe_history", "goal_probe", "episode", "step",
                      "history_steps"):
                setattr(ctx, f, getattr(ctx, f)[keep])
        np.testing.assert_allclose(cached.plan(ctx), plain.plan(ctx), atol=1e-5, rtol=1e-5)
    assert len({e for e, _ in cached._latent}) == 2
    ctx = ctxs[0]
    ctx.episode = None  # a caller that names no episodes: nothing is kept or read
    before = dict(cached._latent)
    np.testing.assert_allclose(cached.plan(ctx), plain.plan(ctx), atol=1e-5, rtol=1e-5)
    assert cached._latent == before


def test_planning_encoder_is_a_faithful_copy(rwm):
    mod, cfg = rwm
    enc = planning_encoder(mod.encoder)
    frames = torch.from_numpy(np.random.default_rng(0).integers(
        0, 256, (5, cfg.data.resolution, cfg.data.resolution, 3), dtype=np.uint8))
    with torch.no_grad():
        torch.testing.assert_close(enc(frames), mod.encoder(frames), atol=1e-5, rtol=1e-5)
    conv = next(m for m in mod.encoder.modules() if isinstance(m, torch.nn.Conv2d))
    assert conv.weight.is_contiguous()  # the module itself is left as it was


def test_evaluation_is_unchanged_by_the_cache(rwm):
    from harness.evaluate import run_episodes

    mod, cfg = rwm
    rng = np.random.default_rng(0)
    starts = np.stack([rng.uniform([20, 20], [90, 200]) for _ in range(4)])
    goals = np.clip(starts + rng.uniform(-40, 40, starts.shape), 20, [95, 200])
    out = []
    for cache in (True, False):
        planner = rwm_planner(mod, cfg.plan.model_copy(update={"h": 3}))  # replans off the grid
        planner.cache = cache
        out.append(run_episodes("tworoom", planner, starts, goals, resolution=32, budget=30,
                                goal_offset=25, num_envs=2))
    for a, b in zip(*out):
        assert (a.success, a.steps_to_success) == (b.success, b.steps_to_success)
        assert a.final_distance == pytest.approx(b.final_distance, abs=1e-3)


def test_episodes_with_different_horizons(rwm):
    """A batch whose episodes need paths of different lengths gets, per episode, the actions of
    planning it alone (cut to the shortest plan)."""
    mod, cfg = rwm
    planner = rwm_planner(mod, cfg.plan)
    ctx = _replans(cfg, count=1)[0]
    ctx.steps_to_goal = np.array([25, 10, 3])
    both = planner.plan(ctx)
    for i in range(N):
        alone = _replans(cfg, count=1)[0]
        for f in ("pixels", "history", "goal", "steps_to_goal", "episode", "step",
                  "history_steps"):
            setattr(alone, f, getattr(ctx, f)[i:i + 1])
        one = planner.plan(alone)
        np.testing.assert_allclose(both[i], one[0, :both.shape[1]], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("cin, cout, k, stride, pad, bias, n, side", [
    (3, 8, 4, 2, 1, True, 1, 16), (8, 16, 3, 1, 1, False, 2, 8), (4, 4, 2, 2, 0, True, 3, 6),
    (16, 32, 4, 2, 1, True, 10, 32),  # many output positions: the convolution itself
])
def test_patch_conv_is_the_convolution(cin, cout, k, stride, pad, bias, n, side):
    from models.planners import PatchConv2d

    torch.manual_seed(0)
    conv = torch.nn.Conv2d(cin, cout, k, stride=stride, padding=pad, bias=bias).eval()
    x = torch.randn(n, side, side, cin).permute(0, 3, 1, 2)  # channels-last, as the frames
    assert PatchConv2d.fits(conv)
    with torch.no_grad():
        torch.testing.assert_close(PatchConv2d(conv)(x), conv(x), atol=1e-5, rtol=1e-5)
        xc = x.contiguous()  # and a plain NCHW input
        torch.testing.assert_close(PatchConv2d(conv)(xc), conv(xc), atol=1e-5, rtol=1e-5)
    assert not PatchConv2d.fits(torch.nn.Conv2d(4, 4, 3, groups=2))
    assert not PatchConv2d.fits(torch.nn.Conv2d(4, 4, 3, padding="same"))


def test_bench_plan_measures_a_state_encoder(tmp_path):
    """`harness bench plan --preset state`: the modules get the env's probe-state size and the
    contexts carry probe states of that size (the planners read them, not the frames)."""
    from envs import env_spec
    from harness.bench_plan import _replans as replans
    from harness.bench_plan import bench_plan
    from harness.config import apply_overrides

    cfg = apply_overrides(make_config("state", "tworoom"),
                          ["plan.cem_samples=8", "plan.cem_iters=1", "plan.cem_topk=2"])
    ctx = replans(cfg, 2, 3, 2, np.array([-1.0, -1.0]), np.array([1.0, 1.0]), np.zeros(2),
                  np.random.default_rng(0), env_spec("tworoom").probe_state_dim)[1]
    assert ctx.probe.shape == (2, env_spec("tworoom").probe_state_dim)
    assert ctx.probe_history.shape[:2] == (2, 2)
    rows = bench_plan(cfg, episodes_batch=2, repeats=1, runs=tmp_path)
    assert {r["batch"] for r in rows} == {1, 2} and all(r["replan_ms"] > 0 for r in rows)
    assert (tmp_path / "bench" / "plan-tworoom-state.json").exists()
