"""The evaluation protocol (PROTOCOL.md), as one function of a frozen config.

An episode starts from a dataset row with at least ``goal_offset`` env steps left in its episode;
the simulator is set to that row's state, the goal is the same episode's state ``goal_offset``
steps later (rendered as the goal image). The planner acts for at most ``budget`` env steps;
success if the env's success test holds after any executed step. Episodes of a batch run in
parallel environments with the planner (and its encoder) batched across them.

The evaluator never shares mutable state with the planner: each call gets a fresh PlanContext,
which names its episodes (ids never reused in the process) and the env step of every frame it
carries, so that a planner can keep what it computed for an episode's frames between replans.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from envs import make_env
from harness.config import EvalConfig
from models.planners import PlanContext, new_episode_ids


def sample_starts(ds, ev: EvalConfig, eval_seed: int, episodes: np.ndarray | None = None
                  ) -> np.ndarray:
    """Start rows for one eval seed: uniform among rows with >= goal_offset steps left (and, if
    given, in ``episodes`` only)."""
    rows = ds.rows_with_future(ev.goal_offset)
    if episodes is not None:
        rows = rows[np.isin(ds.episode[rows], episodes)]
    if len(rows) == 0:
        raise ValueError("no dataset row has goal_offset steps left")
    rng = np.random.default_rng(eval_seed)
    return np.sort(rng.choice(rows, size=ev.episodes, replace=len(rows) < ev.episodes))


@dataclass
class EpisodeResult:
    success: bool
    steps_to_success: int  # -1 when not reached
    final_distance: float
    hard: bool
    wall_s: float
    plan_s: float = 0.0  # of wall_s, the time inside the planner (its share of the batch's calls)
    frames: list | None = None  # (H, W, 3) frames at replans, for strips
    parts: dict | None = None  # part of the success rule -> its error at the end (success or budget)
    parts0: dict | None = None  # the same at the start, before any action
    final_state: np.ndarray | None = None  # the env's state at the end (success or budget)


def run_episodes(env_name: str, planner, starts: np.ndarray, goals: np.ndarray, *,
                 resolution: int, budget: int, goal_offset: int, num_envs: int,
                 keep_frames: int = 0, progress=None, env_kwargs: dict | None = None,
                 envs: list | None = None) -> list[EpisodeResult]:
    """Run one episode per (start state, goal state) pair, ``num_envs`` at a time; the envs are
    built with ``env_kwargs`` (the dataset's rendering options), or are ``envs`` (the caller's,
    left open: an evaluation builds them once for all its eval seeds, see :func:`make_envs`)."""
    fs, k = planner.frame_skip, planner.history
    # a planner that reads probe states (or nothing) gets no frames: none is drawn, except for
    # the episodes kept for the strip
    draws = getattr(planner, "source", "pixels") == "pixels"
    owned = envs is None
    if owned:
        envs = make_envs(env_name, min(num_envs, len(starts)), resolution=resolution,
                         env_kwargs=env_kwargs)
    envs = envs[:min(len(envs), len(starts))]
    a_low, a_high = envs[0].action_space.low, envs[0].action_space.high
    noop = envs[0].noop_action()
    results: list[EpisodeResult] = []
    for b0 in range(0, len(starts), len(envs)):
        t0 = time.perf_counter()
        plan_wall = 0.0
        idx = list(range(b0, min(b0 + len(envs), len(starts))))
        n = len(idx)
        episode_ids = new_episode_ids(n)
        goal_imgs = []
        drawn = [draws or len(results) + j < keep_frames for j in range(n)]  # per slot
        blank = np.zeros((resolution, resolution, 3), np.uint8)

        def image(j: int, drawn=drawn, blank=blank) -> np.ndarray:
            return envs[j].render().copy() if drawn[j] else blank

        parts0 = []
        for j, (env, i) in enumerate(zip(envs, idx)):
            env.draw = drawn[j]
            env.reset(options={"state": starts[i], "goal_state": goals[i]})
            goal_imgs.append(env.goal_image.copy())
            parts0.append(env.success_parts())
        goal_imgs = np.stack(goal_imgs)
        frames = [{0: image(j)} for j in range(n)]  # env step -> frame
        probes = [{0: env.probe_state().copy()} for env in envs[:n]]  # env step -> probe state
        goal_probes = np.stack([env.goal_probe for env in envs[:n]])  # (n, P)
        success = np.zeros(n, bool)
        first = np.full(n, -1)
        t = 0
        while t < budget and not success.all():
            act = np.flatnonzero(~success)
            for j in act:
                if t not in frames[j]:
                    frames[j][t] = image(j)
                    probes[j][t] = envs[j].probe_state().copy()
            hist_t = [max(0, t - (k - 1 - m) * fs) for m in range(k - 1)]  # oldest first
            # the newest stored frame at or before each history step (step 0 is always stored)
            hist_steps = np.array([[max(s for s in frames[j] if s <= ht) for ht in hist_t]
                                   for j in act], np.int64).reshape(len(act), k - 1)
            empty = np.zeros((0, resolution, resolution, 3), np.uint8)
            history = np.stack([  # (n_active, k-1, H, W, 3)
                np.stack([frames[j][s] for s in row]) if k > 1 else empty
                for j, row in zip(act, hist_steps)
            ])
            p_dim = goal_probes.shape[1]
            probe_history = np.stack([  # (n_active, k-1, P)
                np.stack([probes[j][s] for s in row]) if k > 1 else np.zeros((0, p_dim))
                for j, row in zip(act, hist_steps)
            ])
            ctx = PlanContext(
                pixels=np.stack([frames[j][t] for j in act]),
                history=history,
                goal=goal_imgs[act],
                steps_to_goal=np.full(len(act), goal_offset - t),
                steps_left=np.full(len(act), budget - t),
                state=np.stack([envs[j].get_state() for j in act]),
                goal_state=np.stack([goals[idx[j]] for j in act]),
                probe=np.stack([probes[j][t] for j in act]),
                probe_history=probe_history,
                goal_probe=goal_probes[act],
                action_low=a_low, action_high=a_high, noop=noop,
                episode=episode_ids[act], step=np.full(len(act), t), history_steps=hist_steps,
            )
            tp = time.perf_counter()
            actions = np.asarray(planner.plan(ctx))  # (len(act), T, A)
            plan_wall += time.perf_counter() - tp
            steps = max(1, min(actions.shape[1], budget - t))
            for s in range(steps):
                for row, j in enumerate(act):
                    if success[j]:
                        continue
                    if envs[j].advance(actions[row, s]):
                        success[j] = True
                        first[j] = t + s + 1
                ts = t + s + 1
                if ts % fs == 0 and ts < budget:
                    for j in act:
                        if not success[j]:
                            frames[j][ts] = image(j)
                            probes[j][ts] = envs[j].probe_state().copy()
            t += steps
        wall = (time.perf_counter() - t0) / n
        plan_s = plan_wall / n
        for j, i in enumerate(idx):
            env = envs[j]
            hard = bool(env.is_hard_goal(starts[i], goals[i]))
            keep = None
            if len(results) < keep_frames:
                keep = [frames[j][s] for s in sorted(frames[j])][:10] + [goal_imgs[j]]
            results.append(EpisodeResult(bool(success[j]), int(first[j]),
                                         float(env.goal_distance()), hard, wall, plan_s,
                                         keep, env.success_parts(), parts0[j],
                                         env.get_state().copy()))
        if progress:
            progress(len(results))
    if owned:
        close_envs(envs)
    return results


def make_envs(env_name: str, n: int, *, resolution: int, env_kwargs: dict | None = None
              ) -> list:
    """``n`` envs for :func:`run_episodes`. Building one costs about 2 s for Cube (OGBench
    compiles its model) and 0.6 s for Reacher, so an evaluation builds its ``num_envs`` once and
    resets them for every episode of every eval seed (a reset sets the whole simulator state)."""
    return [make_env(env_name, resolution=resolution, **(env_kwargs or {})) for _ in range(n)]


def close_envs(envs: list) -> None:
    """Close ``envs`` and hand their memory back (:func:`release_memory`)."""
    for env in envs:
        env.close()
    envs.clear()  # the last references: collected now, not at the next cyclic collection
    release_memory()


def release_memory() -> None:
    """Collect the envs just closed and hand the freed heap back to the OS. A MuJoCo Cube env
    holds about 420 MB (OGBench's compiled model and two GL contexts); without this, glibc kept
    what the previous eval seed's 20 envs had freed, and an evaluation process grew by several
    GB per eval seed (measured: 5 envs, three seeds, 2.9 -> 3.5 -> 3.9 GB; 2.5 GB after each
    trim)."""
    import ctypes
    import gc

    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: nothing to trim
        pass


def typical_failures(results: list[EpisodeResult], k: int) -> list[int]:
    """Up to ``k`` failed episodes, typical of the failures: those at evenly spaced quantiles of
    their final distance to the goal (the (i + 1/2) / k-th), nearest the goal first."""
    failed = sorted((r.final_distance, i) for i, r in enumerate(results) if not r.success)
    if not failed or k <= 0:
        return []
    picks = sorted({min(len(failed) - 1, int((i + 0.5) / k * len(failed))) for i in range(k)})
    return [failed[p][1] for p in picks]


def failure_frames(env_name: str, results: list[EpisodeResult], picks: list[int],
                   starts: np.ndarray, goals: np.ndarray, *, resolution: int,
                   env_kwargs: dict | None = None) -> list[list[np.ndarray]]:
    """For each picked episode, its start, its end and its goal, drawn from the recorded
    states (so a planner that read no frames gets its failures drawn too)."""
    env = make_env(env_name, resolution=resolution, **(env_kwargs or {}))
    env.draw = True
    rows = []
    try:
        for i in picks:
            env.reset(options={"state": starts[i], "goal_state": goals[i]})
            start, goal = env.render().copy(), env.goal_image.copy()
            env.set_state(results[i].final_state)
            rows.append([start, env.render().copy(), goal])
    finally:
        env.close()
        del env
        release_memory()
    return rows


def write_strip(path: Path, episodes: list[list[np.ndarray]], successes: list[bool]) -> None:
    """A strip image: one row per episode, frames at replans then the goal (blue border);
    the row's last frame border is green on success, red on failure."""
    from PIL import Image

    if not episodes:
        return
    res = episodes[0][0].shape[0]
    pad = max(2, res // 16)
    cols = max(len(e) for e in episodes)
    canvas = np.full(((res + 2 * pad) * len(episodes), (res + 2 * pad) * cols, 3), 255, np.uint8)
    for r, (frames, ok) in enumerate(zip(episodes, successes)):
        for c, fr in enumerate(frames):
            colour = (40, 90, 220) if c == len(frames) - 1 else (
                (40, 170, 60) if ok else (200, 50, 50)) if c == len(frames) - 2 else (60, 60, 60)
            y, x = r * (res + 2 * pad), c * (res + 2 * pad)
            canvas[y: y + res + 2 * pad, x: x + res + 2 * pad] = colour
            canvas[y + pad: y + pad + res, x + pad: x + pad + res] = fr
    scale = max(1, 96 // res)
    img = Image.fromarray(canvas)
    if scale > 1:
        img = img.resize((img.width * scale, img.height * scale), Image.NEAREST)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    img.save(tmp)
    tmp.replace(path)
