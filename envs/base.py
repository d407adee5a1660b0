"""The contract every goal-conditioned environment of the harness keeps.

An environment is a gymnasium ``Env`` with a dict observation::

    {"pixels": uint8 (H, W, 3), "proprio": float32 (P,), "goal": uint8 (H, W, 3)}

and, beyond gymnasium, the methods the pipeline needs:

- ``get_state()`` / ``set_state(state)``: the full simulator state as a float64 vector
  (positions *and* velocities, whatever is needed to continue the simulation exactly);
- ``probe_state()``: the configuration without velocities (the state probe's target);
- ``set_goal(state)``: make ``state`` the goal; returns the goal image rendered from it;
- ``is_success()``: the env's success test against the current goal (checked every step);
- ``goal_distance()``: a scalar distance to the goal in the env's own units (for results);
- ``success_parts()``: the current error of each part of the success test (``SUCCESS_PARTS``
  names the parts and their tolerances, ``SUCCESS_RULE`` those the test is made of), so results
  can say which part of the test an episode misses;
- ``is_hard_goal(start_state, goal_state)``: whether reaching the goal needs the object (or the
  other room, or a real joint move), so tables can report SR on hard goals;
- ``noop_action()``: the action that holds still.

``reset(seed=..., options={"state": s, "goal_state": g})`` sets the start and goal states exactly
(the evaluation protocol uses this); without options it samples both from the env's own
distribution. ``step`` returns the gymnasium 5-tuple and ``info["success"]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

Array = np.ndarray


@dataclass(frozen=True)
class EnvSpec:
    """Static facts about an env, used by datasets, models and reports."""

    name: str
    """Short CLI name (pusht, tworoom, cube, reacher)."""
    env_id: str
    """Namespaced gymnasium id, e.g. ``rwm/PushT-v0``."""
    action_dim: int
    proprio_dim: int
    state_dim: int
    probe_state_dim: int
    probe_state_names: tuple[str, ...]
    max_episode_steps: int
    """Episode length used by data collection."""
    probe_angles: tuple[int, ...] = ()
    """Indices of the probe state that are angles (they wrap; the state oracle uses cos/sin)."""


class GoalEnv(gym.Env):
    """Base class: dict observations built from ``render()``, ``proprio()`` and the goal image."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    spec_info: EnvSpec

    SUCCESS_PARTS: dict[str, float] = {}
    """Part name -> tolerance, in the env's units: the parts of the success test and the threshold
    of each. A name is a short snake_case identifier (result columns are ``err_<part>`` and
    ``err0_<part>``). A part of ``SUCCESS_RULE`` is one term of the test; any other part is
    informative (a finer breakdown of a rule part, e.g. PushT's agent-only and block-only
    position errors inside its joint position term), reported with the tolerance of the term it
    breaks down."""
    SUCCESS_RULE: tuple[str, ...] = ()
    """The parts the success test is made of: ``is_success()`` holds iff every one of them is
    within its tolerance (see ``part_within``)."""
    SUCCESS_INCLUSIVE: bool = False
    """How a part's error compares with its tolerance in the env's own test: ``err <= tol`` when
    True (Cube, OGBench's test), ``err < tol`` when False."""

    def __init__(self, resolution: int = 64, render_mode: str | None = "rgb_array"):
        self.resolution = int(resolution)
        self.render_mode = render_mode
        self._goal_state: Array | None = None
        self._goal_image = np.zeros((self.resolution, self.resolution, 3), np.uint8)
        self.draw = True
        """Render the observation and goal images (``reset``, ``step``, ``set_goal``). False: no
        image is drawn and those images are blank (render-free collection, and evaluation of
        methods that read the probe state); ``render()`` itself always draws."""
        si = self.spec_info
        img = gym.spaces.Box(0, 255, (self.resolution, self.resolution, 3), np.uint8)
        self.observation_space = gym.spaces.Dict(
            {
                "pixels": img,
                "proprio": gym.spaces.Box(-np.inf, np.inf, (si.proprio_dim,), np.float32),
                "goal": img,
            }
        )

    # --- to implement -------------------------------------------------------------------------
    def get_state(self) -> Array:
        raise NotImplementedError

    def set_state(self, state: Array) -> None:
        raise NotImplementedError

    def probe_state(self) -> Array:
        raise NotImplementedError

    def proprio(self) -> Array:
        raise NotImplementedError

    def render(self) -> Array:
        raise NotImplementedError

    def is_success(self) -> bool:
        raise NotImplementedError

    def goal_distance(self) -> float:
        raise NotImplementedError

    def is_hard_goal(self, start_state: Array, goal_state: Array) -> bool:
        raise NotImplementedError

    def success_parts(self) -> dict[str, float]:
        """The current error of every part of ``SUCCESS_PARTS`` against the current goal, in the
        env's units, computed as ``is_success`` computes it (NaN for every part without a goal).
        """
        raise NotImplementedError

    def noop_action(self) -> Array:
        return np.zeros(self.action_space.shape, np.float32)

    def _sample_start_and_goal(self) -> tuple[Array, Array]:
        """States for a plain ``reset()`` (no options): the env's own start/goal distribution."""
        raise NotImplementedError

    def _apply_action(self, action: Array) -> None:
        """Advance the simulator by one env step."""
        raise NotImplementedError

    # --- shared machinery ---------------------------------------------------------------------
    def set_goal(self, goal_state: Array) -> Array:
        """Make ``goal_state`` the goal and return its image (the current state is restored)."""
        current = self.get_state()
        self.set_state(np.asarray(goal_state, np.float64))
        self._goal_image = self.render().copy() if self.draw else self._blank()
        self._goal_probe = self.probe_state().copy()
        self._goal_state = np.asarray(goal_state, np.float64).copy()
        self.set_state(current)
        return self._goal_image

    def success_between(self, state: Array, goal_state: Array) -> bool:
        """The env's success test of ``state`` against the goal ``goal_state``, without rendering
        (the current state and goal are restored)."""
        keep_state, keep_goal = self.get_state(), self._goal_state
        try:
            self.set_state(np.asarray(state, np.float64))
            self._goal_state = np.asarray(goal_state, np.float64)
            return bool(self.is_success())
        finally:
            self._goal_state = keep_goal
            self.set_state(keep_state)

    def parts_between(self, state: Array, goal_state: Array) -> dict[str, float]:
        """``success_parts()`` of ``state`` against the goal ``goal_state``, without rendering
        (the current state and goal are restored)."""
        keep_state, keep_goal = self.get_state(), self._goal_state
        try:
            self.set_state(np.asarray(state, np.float64))
            self._goal_state = np.asarray(goal_state, np.float64)
            return self.success_parts()
        finally:
            self._goal_state = keep_goal
            self.set_state(keep_state)

    @classmethod
    def part_within(cls, part: str, error: float) -> bool:
        """Whether ``error`` of ``part`` is within the part's tolerance, compared as the env's
        success test compares (``SUCCESS_INCLUSIVE``); NaN is never within."""
        tol = cls.SUCCESS_PARTS[part]
        return bool(error <= tol) if cls.SUCCESS_INCLUSIVE else bool(error < tol)

    @classmethod
    def rule_holds(cls, parts: dict[str, float]) -> bool:
        """Whether errors ``parts`` (as ``success_parts`` returns them) pass the success test:
        every part of ``SUCCESS_RULE`` within its tolerance."""
        return all(cls.part_within(p, parts[p]) for p in cls.SUCCESS_RULE)

    @property
    def goal_state(self) -> Array | None:
        return self._goal_state

    @property
    def goal_probe(self) -> Array | None:
        """The probe state of the goal (set by ``set_goal``)."""
        return getattr(self, "_goal_probe", None)

    @property
    def goal_image(self) -> Array:
        return self._goal_image

    def _blank(self) -> Array:
        return np.zeros((self.resolution, self.resolution, 3), np.uint8)

    def _obs(self) -> dict[str, Array]:
        return {
            "pixels": self.render() if self.draw else self._blank(),
            "proprio": self.proprio().astype(np.float32),
            "goal": self._goal_image.copy(),
        }

    def _info(self) -> dict[str, Any]:
        ok = self._goal_state is not None and bool(self.is_success())
        return {"success": ok, "state": self.get_state().copy()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        if "state" in options:
            start = np.asarray(options["state"], np.float64)
            goal = options.get("goal_state")
            if goal is None:
                goal = start
        else:
            start, goal = self._sample_start_and_goal()
            if "goal_state" in options:
                goal = options["goal_state"]
        self.set_state(start)
        self.set_goal(goal)
        return self._obs(), self._info()

    def advance(self, action) -> bool:
        """Step the simulator without rendering; return the success test. The evaluator uses
        this between replans (rendering only when a planner needs an image)."""
        action = np.clip(np.asarray(action, np.float32), self.action_space.low, self.action_space.high)
        self._apply_action(action)
        return self._goal_state is not None and bool(self.is_success())

    def step(self, action):
        action = np.clip(np.asarray(action, np.float32), self.action_space.low, self.action_space.high)
        self._apply_action(action)
        info = self._info()
        reward = float(info["success"])
        return self._obs(), reward, bool(info["success"]), False, info


class CollectPolicy:
    """A data-collection policy. ``reset`` is called after each ``env.reset``; ``__call__`` once
    per env step. All randomness comes from the ``rng`` passed in (determinism under a seed)."""

    name = "policy"

    def reset(self, env: GoalEnv, rng: np.random.Generator) -> None:  # noqa: B027
        pass

    def __call__(self, env: GoalEnv, rng: np.random.Generator) -> Array:
        raise NotImplementedError


class RandomPolicy(CollectPolicy):
    """Uniform actions in the env's action box."""

    name = "random"

    def __call__(self, env: GoalEnv, rng: np.random.Generator) -> Array:
        lo, hi = env.action_space.low, env.action_space.high
        return rng.uniform(lo, hi).astype(np.float32)
