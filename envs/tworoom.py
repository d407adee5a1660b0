"""TwoRoom: a point agent navigates between two rooms through one door (pure numpy).

The facts below are those of stable-worldmodel 0.1.1 ``envs/two_room`` (``TwoRoomEnv`` with its
default variation values: one vertical wall, one door); the code is our own.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from envs.base import CollectPolicy, EnvSpec, GoalEnv
from envs.raster import Canvas

Array = np.ndarray

# --- geometry (stable-worldmodel 0.1.1 envs/two_room, default variation values) ----------------
WORLD = 224.0
"""World side in px (the reference renders at 224 px, one pixel per unit)."""
BORDER = 14.0
"""Agent centres are clamped to ``[BORDER + radius, WORLD - BORDER - radius]``."""
BORDER_LINE = 4
"""Thickness (px) of the drawn border lines, pixels ``[BORDER - 4, BORDER)`` from each edge."""
AGENT_RADIUS = 7.0
SPEED = 5.0
"""px per step at ``|action_i| = 1``."""
WALL_X = 112.0
"""Centre of the vertical wall (``wall.axis = 1``)."""
WALL_THICKNESS = 10
"""The wall spans ``WALL_X +- WALL_THICKNESS // 2``."""
DOOR_CENTER = 49.0
"""Door centre along the wall (y)."""
DOOR_HALF_EXTENT = 14.0
"""Door half-extent along the wall; the reference samples it in 1..21 px, default 14."""
DOOR_MARGIN = 1.75
"""Tolerance of the door test on the agent centre (0.5 * scale 3.5)."""
WALL_PUSHBACK = 0.5
"""A blocked agent is put this far outside the wall's collision band."""
SUCCESS_RADIUS = 16.0

BACKGROUND = (255, 255, 255)
WALL_COLOR = (0, 0, 0)
AGENT_COLOR = (255, 0, 0)


class TwoRoom(GoalEnv):
    """Two rooms split by a vertical wall with one door (stable-worldmodel 0.1.1 envs/two_room).

    Facts kept from the reference (default variation values):

    - 224 x 224 px world; agent disc of radius 7; agent centres clamped to ``[21, 203]`` (border
      14 px plus the radius); border lines drawn 4 px thick just outside the border;
    - one vertical wall at ``x = 112``, thickness 10 (``x in [107, 117]``), with one door centred
      at ``y = 49`` of half-extent 14 (the reference samples 1..21);
    - action ``Box(-1, 1, (2,))``: a velocity direction clipped per component to ``[-1, 1]``
      (``torch.clamp`` in the reference: no norm clipping, so a diagonal moves ``sqrt 2`` times
      faster) times the speed 5 px/step;
    - collision: after the border clamp, an agent that started left of the wall centre and
      whose next centre enters the band ``[107 - 7, 117 + 7]`` outside the door (agent centre
      ``y`` not within the door's half-extent + 1.75 px) is put at ``100 - 0.5``; mirror rule for
      the right side;
    - success: distance to the goal position ``< 16`` px (checked every step);
    - colours: white background and door, black wall and border, red agent.

    Our choices: the state is float64 (the reference keeps float32 torch tensors); the agent is
    an antialiased disc (the reference draws a Gaussian dot of std 7 normalised to peak 1); the
    start and goal of a plain ``reset()`` are independent uniform free positions (centre not in
    the wall band), where the reference puts the target in the other room at least 25 steps
    away; ``norm_clip=True`` clips the action's norm to 1 instead of its components.

    State = probe state = proprio: agent xy (2,), float64.
    """

    spec_info = EnvSpec(
        name="tworoom",
        env_id="rwm/TwoRoom-v0",
        action_dim=2,
        proprio_dim=2,
        state_dim=2,
        probe_state_dim=2,
        probe_state_names=("agent_x", "agent_y"),
        max_episode_steps=200,
    )

    SUCCESS_PARTS = {"dist": SUCCESS_RADIUS}
    """``dist``: distance (px) from the agent to the goal position, ``< 16``."""
    SUCCESS_RULE = ("dist",)

    def __init__(
        self,
        resolution: int = 64,
        render_mode: str | None = "rgb_array",
        door_half_extent: float = DOOR_HALF_EXTENT,
        door_center: float = DOOR_CENTER,
        speed: float = SPEED,
        norm_clip: bool = False,
    ):
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        super().__init__(resolution, render_mode)
        if not 1.0 <= float(door_half_extent) <= 21.0:
            raise ValueError(f"door_half_extent must be in [1, 21] px, got {door_half_extent}")
        self.door_half_extent = float(door_half_extent)
        self.door_center = float(door_center)
        self.speed = float(speed)
        self.norm_clip = bool(norm_clip)
        self.agent_radius = AGENT_RADIUS
        self.wall_x = WALL_X
        half = WALL_THICKNESS // 2
        self.wall_band = (WALL_X - half - AGENT_RADIUS, WALL_X + half + AGENT_RADIUS)
        """Agent centres in this x range touch the wall (outside the door): (100, 124)."""
        self.bounds = (BORDER + AGENT_RADIUS, WORLD - BORDER - AGENT_RADIUS)
        """Range of agent centre coordinates: (21, 203)."""
        self._pos = np.array([60.0, 112.0])  # (2,) the reference's initial agent position
        self._canvas = Canvas(self.resolution, WORLD, origin=-0.5)
        self._background = self._draw_background()  # (R, R, 3) uint8, static

    # --- state ----------------------------------------------------------------------------------
    def get_state(self) -> Array:
        return self._pos.copy()  # (2,)

    def set_state(self, state: Array) -> None:
        s = np.asarray(state, np.float64).reshape(-1)
        if s.shape[0] != 2:
            raise ValueError(f"TwoRoom state must have 2 entries, got {s.shape}")
        self._pos = s.copy()

    def probe_state(self) -> Array:
        return self._pos.copy()

    def proprio(self) -> Array:
        return self._pos.copy()

    # --- dynamics -------------------------------------------------------------------------------
    def in_door(self, y: float) -> bool:
        """Whether an agent centre at height ``y`` may cross the wall."""
        h = self.door_half_extent + DOOR_MARGIN
        return self.door_center - h <= y <= self.door_center + h

    def room(self, pos: Array) -> int:
        """0 for the left room, 1 for the right room (by the wall centre, as the reference)."""
        return int(pos[0] >= self.wall_x)

    def move(self, pos: Array, action: Array) -> Array:
        """Next agent position from ``pos`` under ``action`` (collisions included): (2,)."""
        a = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        if self.norm_clip:
            n = float(np.hypot(a[0], a[1]))
            if n > 1.0:
                a = a / n
        lo, hi = self.bounds
        x = min(max(pos[0] + self.speed * a[0], lo), hi)
        y = min(max(pos[1] + self.speed * a[1], lo), hi)
        left, right = self.wall_band
        if pos[0] < self.wall_x:
            if x > left and not self.in_door(y):
                x = left - WALL_PUSHBACK
        elif x < right and not self.in_door(y):
            x = right + WALL_PUSHBACK
        return np.array([x, y], np.float64)

    def _apply_action(self, action: Array) -> None:
        self._pos = self.move(self._pos, action)

    # --- rendering ------------------------------------------------------------------------------
    def _draw_background(self) -> Array:
        """White image with the border lines and the wall (door cut out); the reference indexes
        pixels by integer world coordinates, so pixel ``i`` covers ``[i - 0.5, i + 0.5]``."""
        cv = self._canvas
        img = cv.blank(BACKGROUND)
        full = (-0.5, WORLD - 0.5)
        b0 = BORDER - BORDER_LINE - 0.5  # 9.5: pixels 10..13
        b1 = WORLD - BORDER - 0.5  # 209.5: pixels 210..213
        for lo in (b0, b1):
            cv.fill_rect(img, (lo, full[0], lo + BORDER_LINE, full[1]), WALL_COLOR)
            cv.fill_rect(img, (full[0], lo, full[1], lo + BORDER_LINE), WALL_COLOR)
        half = WALL_THICKNESS // 2
        x0, x1 = WALL_X - half - 0.5, WALL_X + half + 0.5
        d0 = self.door_center - self.door_half_extent - 0.5
        d1 = self.door_center + self.door_half_extent + 0.5
        cv.fill_rect(img, (x0, full[0], x1, d0), WALL_COLOR)
        cv.fill_rect(img, (x0, d1, x1, full[1]), WALL_COLOR)
        return img

    def render(self) -> Array:
        img = self._background.copy()  # (R, R, 3) uint8
        self._canvas.fill_disc(img, self._pos[0], self._pos[1], AGENT_RADIUS, AGENT_COLOR)
        return img

    # --- goals ----------------------------------------------------------------------------------
    def is_success(self) -> bool:
        return self._goal_state is not None and self.goal_distance() < SUCCESS_RADIUS

    def goal_distance(self) -> float:
        """Euclidean distance (px) from the agent to the goal position."""
        if self._goal_state is None:
            return float("nan")
        return float(np.linalg.norm(self._goal_state[:2] - self._pos))

    def success_parts(self) -> dict[str, float]:
        return {"dist": self.goal_distance()}

    def is_hard_goal(self, start_state: Array, goal_state: Array) -> bool:
        """True when the goal lies in the other room than the start."""
        return self.room(np.asarray(start_state)) != self.room(np.asarray(goal_state))

    def sample_free_position(self, rng: np.random.Generator) -> Array:
        """A uniform agent position inside the border whose centre is not in the wall band: (2,)."""
        lo, hi = self.bounds
        left, right = self.wall_band
        while True:
            p = rng.uniform(lo, hi, 2)
            if not left <= p[0] <= right:
                return p

    def _sample_start_and_goal(self) -> tuple[Array, Array]:
        return self.sample_free_position(self.np_random), self.sample_free_position(self.np_random)


class TwoRoomNoisyExpert(CollectPolicy):
    """Noisy goal-reaching data policy for TwoRoom (stable-worldmodel 0.1.1 envs/two_room
    ``ExpertPolicy``, plus random targets and random actions of ours).

    At reset, and whenever the current target is reached (within ``reach_tol`` px) or pursued
    for ``patience`` steps, a new target is drawn uniformly among the free positions of either
    room. The waypoint is the reference expert's: if the target is in the other room, the door
    centre until the agent is within ``door_tol`` px of it (3 * scale 3.5 in the reference), then
    the target; otherwise the target. The action is the unit vector toward the waypoint plus
    ``N(0, noise^2)`` per component (the reference's ``action_noise``); with probability
    ``random_prob`` it is replaced by a uniform random action instead; it is clipped to
    ``[-1, 1]``.
    """

    name = "tworoom_noisy_expert"

    def __init__(
        self,
        noise: float = 0.5,
        random_prob: float = 0.1,
        reach_tol: float = 8.0,
        patience: int = 150,
        door_tol: float = 10.5,
    ):
        self.noise = float(noise)
        self.random_prob = float(random_prob)
        self.reach_tol = float(reach_tol)
        self.patience = int(patience)
        self.door_tol = float(door_tol)
        self._target: Array | None = None
        self._age = 0

    def reset(self, env: GoalEnv, rng: np.random.Generator) -> None:
        self._target = env.sample_free_position(rng)
        self._age = 0

    def waypoint(self, env: TwoRoom, pos: Array, target: Array) -> Array:
        """Where to head next from ``pos`` to reach ``target``: (2,)."""
        if env.room(pos) == env.room(target):
            return target
        door = np.array([env.wall_x, env.door_center])
        return door if np.linalg.norm(door - pos) > self.door_tol else target

    def __call__(self, env: GoalEnv, rng: np.random.Generator) -> Array:
        pos = env.get_state()  # (2,)
        if self._target is None or self._age >= self.patience:
            self.reset(env, rng)
        elif np.linalg.norm(self._target - pos) < self.reach_tol:
            self.reset(env, rng)
        self._age += 1
        delta = self.waypoint(env, pos, self._target) - pos
        n = float(np.linalg.norm(delta))
        direction = delta / n if n > 1e-8 else np.zeros(2)
        action = direction + self.noise * rng.standard_normal(2)
        if rng.uniform() < self.random_prob:
            action = rng.uniform(-1.0, 1.0, 2)
        return np.clip(action, -1.0, 1.0).astype(np.float32)
