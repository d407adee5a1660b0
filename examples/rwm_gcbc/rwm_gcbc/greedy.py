"""An outside policy for ``harness eval --policy rwm_gcbc.greedy:toward_goal`` (TwoRoom): move in
a straight line toward the goal's agent position, ignoring the wall. It needs no training and
shows what a policy without any model of the wall reaches (the goals in the same room)."""

from __future__ import annotations

import numpy as np


class TowardGoal:
    """A planner (``models.planners.Planner``): reads the probe state, acts every env step."""

    name = "toward_goal"
    source = "probe"  # the agent's (x, y), not pixels
    history = 1

    def __init__(self, frame_skip: int, speed: float):
        self.frame_skip, self.speed = frame_skip, speed

    def plan(self, ctx) -> np.ndarray:
        step = (ctx.goal_probe[:, :2] - ctx.probe[:, :2]) / self.speed  # (N, 2)
        step /= np.maximum(1.0, np.hypot(step[:, 0], step[:, 1]))[:, None]
        return step[:, None].astype(np.float32)  # (N, 1, 2): one action, then replan


def toward_goal(env: str, *, seed: int, frame_skip: int) -> TowardGoal:
    """The factory ``harness eval --policy`` calls (deterministic: ``seed`` is not used)."""
    if env != "tworoom":
        raise ValueError(f"toward_goal steers TwoRoom's agent; not {env}")
    from envs.tworoom import TwoRoom

    return TowardGoal(frame_skip, float(TwoRoom().speed))
