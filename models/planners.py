"""Planners behind one small Protocol, so every method (and an oracle) plugs into one evaluation.

The evaluator calls ``planner.plan(ctx)`` at each replan with a batch of episodes and executes the
returned actions (all of them, or until success or the budget ends) before calling it again.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from models.rwm import construct, idm_windows


@dataclass
class PlanContext:
    """What a planner may look at, for a batch of N episodes at a replan."""

    pixels: np.ndarray  # (N, H, W, 3) uint8 current observation
    history: np.ndarray  # (N, k-1, H, W, 3) uint8 frames k-1.. model steps back (clamped)
    goal: np.ndarray  # (N, H, W, 3) uint8 goal image
    steps_to_goal: np.ndarray  # (N,) env steps left to the goal's time index (may be <= 0)
    steps_left: np.ndarray  # (N,) env steps left in the budget
    state: np.ndarray  # (N, S) true simulator states (oracles and references only)
    goal_state: np.ndarray  # (N, S)
    probe: np.ndarray  # (N, P) probe states (configuration, no velocities) of the current frame
    probe_history: np.ndarray  # (N, k-1, P) probe states of the history frames
    goal_probe: np.ndarray  # (N, P) probe state of the goal
    action_low: np.ndarray  # (A,)
    action_high: np.ndarray  # (A,)
    noop: np.ndarray  # (A,) the action that holds still


class Planner(Protocol):
    name: str
    frame_skip: int
    history: int

    def plan(self, ctx: PlanContext) -> np.ndarray:
        """Actions to execute before the next replan: (N, T, A) raw env actions."""
        ...


class RandomPlanner:
    """Reference row: uniform random actions, one model step at a time."""

    name = "random"

    def __init__(self, seed: int = 0, frame_skip: int = 5, history: int = 1):
        self.rng = np.random.default_rng(seed)
        self.frame_skip, self.history = frame_skip, history

    def plan(self, ctx: PlanContext) -> np.ndarray:
        n, a = len(ctx.pixels), len(ctx.action_low)
        return self.rng.uniform(ctx.action_low, ctx.action_high,
                                (n, self.frame_skip, a)).astype(np.float32)


class NoopPlanner:
    """Reference row: the action that holds still."""

    name = "noop"

    def __init__(self, frame_skip: int = 5, history: int = 1):
        self.frame_skip, self.history = frame_skip, history

    def plan(self, ctx: PlanContext) -> np.ndarray:
        return np.broadcast_to(ctx.noop, (len(ctx.pixels), self.frame_skip,
                                          len(ctx.noop))).astype(np.float32).copy()


def path_horizon(steps_to_goal: np.ndarray, frame_skip: int, fixed: int = 0,
                 h: int = 1) -> np.ndarray:
    """H per episode: the paper's shrinking horizon ceil(remaining / frame_skip), or a fixed H
    when ``fixed`` > 0; never shorter than ceil(h / frame_skip), so that every replan yields the
    h actions that the closed-loop interval executes (after the goal's time index has passed,
    the path to the goal is then h env steps long rather than one model step)."""
    floor = max(1, -(-h // frame_skip))
    if fixed > 0:
        return np.full(len(steps_to_goal), max(fixed, floor), dtype=np.int64)
    return np.maximum(floor, -(-np.asarray(steps_to_goal) // frame_skip)).astype(np.int64)


class PathPlanner:
    """RWM's encode-construct-decode planner: no rollout, no search.

    ``encode(obs (M, ...)) -> (M, D)`` maps observations to latents: images for RWM
    (``source="pixels"``: the current frame, its history frames and the goal image) or probe
    states for the state oracle (``source="probe"``); ``decode(hist (N, H, k, D), nxt (N, H, D))
    -> (N, H, fs, A)`` raw action blocks (the IDM, unstandardised). The path to the goal has H
    model steps; its first ``h`` env steps are executed, then the planner is called again.
    """

    name = "rwm"

    def __init__(self, encode: Callable, decode: Callable, *, frame_skip: int, history: int,
                 h: int = 5, horizon: int = 0, source: str = "pixels"):
        if source not in ("pixels", "probe"):
            raise ValueError(f"source must be pixels or probe, not {source!r}")
        self.encode, self.decode, self.source = encode, decode, source
        self.frame_skip, self.history, self.h, self.horizon = frame_skip, history, h, horizon

    def _observations(self, ctx: PlanContext):
        if self.source == "probe":
            return ctx.probe, ctx.probe_history, ctx.goal_probe
        return ctx.pixels, ctx.history, ctx.goal

    @torch.no_grad()
    def plan(self, ctx: PlanContext) -> np.ndarray:
        n, k = len(ctx.pixels), self.history
        cur, history, goal = self._observations(ctx)
        z_t = self.encode(cur)  # (N, D)
        z_g = self.encode(goal)  # (N, D)
        if k > 1:
            hist = history.reshape(-1, *history.shape[2:])
            z_h = self.encode(hist).reshape(n, k - 1, -1)  # (N, k-1, D)
        else:
            z_h = z_t[:, :0]
        H = path_horizon(ctx.steps_to_goal, self.frame_skip, self.horizon, self.h)
        out = np.zeros((n, self.h, len(ctx.action_low)), np.float32)
        lengths = np.zeros(n, np.int64)
        for hval in np.unique(H):  # episodes of a batch usually share H
            sel = np.flatnonzero(H == hval)
            path = construct(z_t[sel], z_g[sel], int(hval))  # (n, H+1, D)
            seq = torch.cat([z_h[sel], path], 1)
            hist, nxt = idm_windows(seq, k)  # (n, H, k, D), (n, H, D)
            blocks = self.decode(hist, nxt)  # (n, H, fs, A)
            acts = np.asarray(blocks, np.float32).reshape(len(sel), -1, blocks.shape[-1])
            m = min(self.h, acts.shape[1])
            out[sel, :m] = acts[:, :m]
            lengths[sel] = m
        m = int(lengths.min())
        return np.clip(out[:, :m], ctx.action_low, ctx.action_high)


def reference_planner(name: str, *, frame_skip: int, seed: int = 0):
    """A reference row's planner (``models.methods.REFERENCES``); ``seed`` is the eval seed."""
    if name == "random":
        return RandomPlanner(seed=seed, frame_skip=frame_skip)
    if name == "noop":
        return NoopPlanner(frame_skip=frame_skip)
    raise ValueError(f"unknown reference {name!r}; choose from random, noop")


def rwm_planner(module, plan, *, seed: int = 0, device: str | torch.device = "cpu"
                ) -> PathPlanner:
    """The PathPlanner of a trained RWM module with ``plan.h`` and ``plan.horizon`` (the
    planner is deterministic: ``seed`` is not used)."""
    module = module.to(device).eval()

    def encode(pixels):
        return module.encode(torch.from_numpy(np.ascontiguousarray(pixels)).to(device)).float()

    def decode(hist, nxt):
        blocks = module.idm(hist, nxt)  # (N, H, fs*A) standardised
        return module.unstandardise_blocks(blocks).cpu().numpy()

    m = module.mcfg
    return PathPlanner(encode, decode, frame_skip=m.frame_skip, history=m.history, h=plan.h,
                       horizon=plan.horizon)
