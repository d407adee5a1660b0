"""PushT: push a T-shaped block to a goal pose with a disc agent (pymunk physics, numpy render).

The facts below are those of stable-worldmodel 0.1.1 ``envs/pusht`` (``PushT`` with its default
variation values); the code is our own.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pymunk

from envs.base import CollectPolicy, EnvSpec, GoalEnv
from envs.raster import Canvas

Array = np.ndarray
TWO_PI = 2.0 * np.pi

# --- geometry (stable-worldmodel 0.1.1 envs/pusht, default variation values) -------------------
WORLD = 512.0
"""World side in px (the reference's pygame window)."""
WALLS = (((5.0, 506.0), (5.0, 5.0)), ((5.0, 5.0), (506.0, 5.0)),
         ((506.0, 5.0), (506.0, 506.0)), ((5.0, 506.0), (506.0, 506.0)))  # fmt: skip
WALL_RADIUS = 2.0
AGENT_RADIUS = 15.0
"""0.375 * agent scale 40."""
T_SCALE = 30.0
"""Block scale; the T is ``4 * scale`` wide and ``4 * scale`` tall with bars ``scale`` thick.
The reference's ``add_tee`` ignores its scale argument and always builds the T at scale 30
(bar 120 x 30 px, stem 30 x 90 px), whatever its variation space says."""
T_BAR = (-2.0 * T_SCALE, 0.0, 2.0 * T_SCALE, T_SCALE)  # (x0, y0, x1, y1) in the body frame
T_STEM = (-0.5 * T_SCALE, T_SCALE, 0.5 * T_SCALE, 4.0 * T_SCALE)
T_COG = (0.0, 0.5 * (0.5 * T_SCALE + 2.5 * T_SCALE))
"""Mean of the two rectangles' centroids, (0, 45): the reference's choice (not area-weighted)."""
T_MOMENT = 2.0 * pymunk.moment_for_poly(1.0, [(-2.0 * T_SCALE, T_SCALE), (2.0 * T_SCALE, T_SCALE),
                                              (2.0 * T_SCALE, 0.0), (-2.0 * T_SCALE, 0.0)])
"""Moment of inertia, 3000: the reference adds ``moment_for_poly(1, bar)`` twice (about the body
origin, not the centre of gravity)."""

INNER = (5.0 + WALL_RADIUS, 506.0 - WALL_RADIUS)
"""Inner faces of the walls (the free area is ``[7, 504]^2``)."""
_FAR = 200.0
WALL_SLABS = (
    (-_FAR, -_FAR, INNER[0], WORLD + _FAR),
    (INNER[1], -_FAR, WORLD + _FAR, WORLD + _FAR),
    (-_FAR, -_FAR, WORLD + _FAR, INNER[0]),
    (-_FAR, INNER[1], WORLD + _FAR, WORLD + _FAR),
)
"""Collision shapes of the walls: thick static slabs whose inner faces are the faces of the
reference's wall segments, so a block squeezed into a corner cannot tunnel out of the arena."""
ARENA = (5.0 + WALL_RADIUS + AGENT_RADIUS, 506.0 - WALL_RADIUS - AGENT_RADIUS)
"""Range of agent centres that keep the disc inside the walls."""

# --- control -----------------------------------------------------------------------------------
K_P, K_V = 100.0, 20.0
DT = 0.01
N_SUBSTEPS = 10
"""1 / (dt * control_hz) with control_hz = 10."""
ACTION_SCALE = 100.0
"""Relative action: PD target = agent position + 100 px * action."""

# --- success -----------------------------------------------------------------------------------
POS_TOL = 20.0
ANGLE_TOL = np.pi / 9

# --- colours (pygame names used by the reference) ----------------------------------------------
BACKGROUND = (255, 255, 255)
WALL_COLOR = (211, 211, 211)  # LightGray
BLOCK_COLOR = (119, 136, 153)  # LightSlateGray
AGENT_COLOR = (65, 105, 225)  # RoyalBlue
GOAL_COLOR = (144, 238, 144)  # LightGreen
GOAL_MARKER_POSE = (256.0, 256.0, np.pi / 4)
"""The reference's fixed goal marker (variation ``goal.position`` / ``goal.angle``)."""

# --- state layout ------------------------------------------------------------------------------
STATE_NAMES = (
    "agent_x", "agent_y", "block_x", "block_y", "block_angle",
    "agent_vx", "agent_vy", "block_vx", "block_vy", "block_omega",
)  # fmt: skip
STATE_DIM = len(STATE_NAMES)


def wrap_angle(a: float) -> float:
    """``a`` modulo 2 pi, in ``[0, 2 pi)``."""
    w = float(a) % TWO_PI
    return 0.0 if w >= TWO_PI else w


def angle_error(a: Array | float, b: Array | float) -> Array | float:
    """Absolute angle difference wrapped to ``[0, pi]``."""
    d = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)) % TWO_PI
    return np.minimum(d, TWO_PI - d)


def t_block_sdf(px: Array, py: Array, bx: float, by: float, angle: float) -> Array:
    """Signed distance (px) of world points to the T posed at ``(bx, by, angle)``; <0 inside."""
    c, s = np.cos(angle), np.sin(angle)
    dx, dy = np.asarray(px) - bx, np.asarray(py) - by
    u, v = c * dx + s * dy, -s * dx + c * dy
    out = None
    for x0, y0, x1, y1 in (T_BAR, T_STEM):
        qx = np.abs(u - 0.5 * (x0 + x1)) - 0.5 * (x1 - x0)
        qy = np.abs(v - 0.5 * (y0 + y1)) - 0.5 * (y1 - y0)
        d = np.hypot(np.maximum(qx, 0), np.maximum(qy, 0)) + np.minimum(np.maximum(qx, qy), 0)
        out = d if out is None else np.minimum(out, d)
    return out


def t_block_corners(bx: float, by: float, angle: float) -> Array:
    """World corners of the two rectangles of the T posed at ``(bx, by, angle)``: (8, 2)."""
    c, s = np.cos(angle), np.sin(angle)
    uv = np.array(
        [(u, v) for (x0, y0, x1, y1) in (T_BAR, T_STEM) for u in (x0, x1) for v in (y0, y1)]
    )
    return np.stack([bx + c * uv[:, 0] - s * uv[:, 1], by + s * uv[:, 0] + c * uv[:, 1]], axis=1)


class PushT(GoalEnv):
    """Push a T-shaped block with a kinematic disc agent (stable-worldmodel 0.1.1 envs/pusht).

    Facts kept from the reference (default variation values):

    - 512 x 512 px world with four static wall segments (5..506 px, radius 2; drawn LightGray);
    - agent: kinematic pymunk disc of radius 15 (0.375 * scale 40; it does not collide with the
      walls and can leave the arena), driven by a PD controller
      ``a = k_p (target - p) + k_v (0 - v)`` with ``k_p = 100, k_v = 20``; the target is
      ``agent position + 100 px * action`` (relative actions, ``Box(-1, 1, (2,))``), fixed for
      the env step; ``dt = 0.01`` with 10 physics substeps per env step (10 Hz control);
    - block: a T of two rectangles at scale 30 (the reference's ``add_tee`` overrides its scale
      argument with 30), bar ``120 x 30`` (body frame ``x in [-60, 60], y in [0, 30]``) and stem
      ``30 x 90`` (``x in [-15, 15], y in [30, 120]``), mass 1, moment of inertia 3000 (twice
      ``moment_for_poly(1, bar)`` about the body origin) and centre of gravity (0, 45), as the
      reference sets them; the block position in the state is the body origin (top middle of
      the bar);
    - one pymunk space per episode, so the contact solver is warm-started across env steps as
      in the reference (it keeps one space from ``reset`` on);
    - space: no gravity, ``damping = 0`` (bodies keep no velocity of their own between substeps:
      quasi-static pushing); contact friction 0 (the reference sets ``friction`` on the bodies,
      which pymunk ignores, so its shapes keep pymunk's default of 0);
    - success: ``norm(goal[:4] - cur[:4]) < 20`` px (agent xy and block xy together) and the
      block angle error (modulo 2 pi) ``< pi / 9``;
    - start distribution: agent uniform in ``[50, 450]^2``, block in ``[100, 400]^2``, angle
      uniform; colours white background, LightSlateGray block, RoyalBlue agent.

    Our choices (deviations from the reference):

    - ``set_state`` (and so ``reset``) rebuilds the space from the 10-d state vector, without
      cached contacts: a trajectory is a pure function of the state it was started from and the
      actions (replay from a ``set_state`` is bit-exact), but restoring a mid-episode state
      drops the contact cache the original run had at that step;
    - ``set_state`` does not run an extra physics substep (the reference's ``_set_state`` does);
    - the block cannot leave the arena: the walls collide as thick slabs with the segments'
      inner faces (x, y in ``[7, 504]``), and after every substep a block that the kinematic
      agent squeezed into a wall is translated back inside (``_keep_block_inside``). In the
      reference a pushed block sinks through the 4 px wall segments and leaves the arena
      (without the projection, 26 % of the weak policy's steps had the block > 1 px in a wall);
    - sampled poses never put the T across a wall (the reference's ranges allow it) nor the
      agent on the T (a TODO there);
    - rendering is our own antialiased numpy rasteriser drawn directly at ``resolution`` (the
      reference draws with pygame at 512 px and resizes with cv2); the agent is drawn over the
      block; the reference's fixed green goal marker is off by default (``render_goal_marker``).

    State (float64, ``STATE_NAMES``): agent xy, block xy, block angle in ``[0, 2 pi)``, agent
    velocity xy, block velocity xy, block angular velocity. Probe state: the first five.
    Proprio: agent xy and agent velocity xy (as the reference).
    """

    spec_info = EnvSpec(
        name="pusht",
        env_id="rwm/PushT-v0",
        action_dim=2,
        proprio_dim=4,
        state_dim=STATE_DIM,
        probe_state_dim=5,
        probe_state_names=("agent_x", "agent_y", "block_x", "block_y", "block_angle"),
        max_episode_steps=200,
        probe_angles=(4,),
    )

    SUCCESS_PARTS = {"pos": POS_TOL, "agent": POS_TOL, "block": POS_TOL, "angle": ANGLE_TOL}
    """``pos``: ``norm(goal[:4] - cur[:4])`` (px), agent and block position jointly, the test's
    position term; ``angle``: the block angle error (rad, wrapped to [0, pi]); informative:
    ``agent`` and ``block``, the agent-only and block-only position errors (px), shown against
    the joint term's 20 px (either over 20 px fails ``pos``; both under it need not pass it)."""
    SUCCESS_RULE = ("pos", "angle")

    def __init__(
        self,
        resolution: int = 64,
        render_mode: str | None = "rgb_array",
        render_goal_marker: bool = False,
    ):
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        super().__init__(resolution, render_mode)
        self.render_goal_marker = bool(render_goal_marker)
        self._state = np.zeros(STATE_DIM, np.float64)  # (10,)
        self._state[[0, 1, 2, 3]] = (256.0, 400.0, 400.0, 100.0)  # the reference's initial pose
        self._space: tuple[pymunk.Space, pymunk.Body, pymunk.Body] | None = None
        self._canvas = Canvas(self.resolution, WORLD)
        self._background = self._draw_background()  # (R, R, 3) uint8, static

    # --- state ----------------------------------------------------------------------------------
    def get_state(self) -> Array:
        return self._state.copy()  # (10,)

    def set_state(self, state: Array) -> None:
        """Set the full state; a 5-d (probe) or 7-d (reference: + agent velocity) vector is
        accepted too, missing velocities being zero."""
        s = np.asarray(state, np.float64).reshape(-1)
        if s.shape[0] not in (5, 7, STATE_DIM):
            raise ValueError(f"PushT state must have 5, 7 or {STATE_DIM} entries, got {s.shape}")
        full = np.zeros(STATE_DIM, np.float64)
        full[: s.shape[0]] = s
        full[4] = wrap_angle(full[4])
        self._state = full
        self._space = None  # rebuilt from the state at the next step (no cached contacts)

    def set_goal(self, goal_state: Array) -> Array:
        """As ``GoalEnv.set_goal``; the episode's space (and its contact cache) is kept."""
        space = self._space
        img = super().set_goal(goal_state)
        self._space = space
        return img

    def probe_state(self) -> Array:
        return self._state[:5].copy()  # (5,)

    def proprio(self) -> Array:
        return self._state[[0, 1, 5, 6]].copy()  # (4,) agent xy, agent velocity xy

    # --- physics --------------------------------------------------------------------------------
    def _build_space(self, s: Array) -> tuple[pymunk.Space, pymunk.Body, pymunk.Body]:
        """A fresh pymunk space holding the state ``s`` (no cached contacts)."""
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.damping = 0.0
        for rect in WALL_SLABS:
            space.add(pymunk.Poly(space.static_body, _rect_vertices(rect)))

        agent = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        space.add(agent, pymunk.Circle(agent, AGENT_RADIUS))
        agent.position = (s[0], s[1])
        agent.velocity = (s[5], s[6])

        block = pymunk.Body(1.0, T_MOMENT)
        space.add(block, pymunk.Poly(block, _rect_vertices(T_BAR)),
                  pymunk.Poly(block, _rect_vertices(T_STEM)))
        block.center_of_gravity = T_COG
        block.angle = s[4]  # angle first, then position: the origin lands exactly on (x, y)
        block.position = (s[2], s[3])
        block.velocity = (s[7], s[8])
        block.angular_velocity = s[9]
        return space, agent, block

    def _sim(self) -> tuple[pymunk.Space, pymunk.Body, pymunk.Body]:
        """The episode's space, built from the state vector on first use after ``set_state``."""
        if self._space is None:
            self._space = self._build_space(self._state)
        return self._space

    def _apply_action(self, action: Array) -> None:
        space, agent, block = self._sim()
        a = np.asarray(action, np.float64)
        target = pymunk.Vec2d(*agent.position) + pymunk.Vec2d(a[0], a[1]) * ACTION_SCALE
        for _ in range(N_SUBSTEPS):
            acc = K_P * (target - agent.position) - K_V * agent.velocity
            agent.velocity = agent.velocity + acc * DT
            space.step(DT)
            _keep_block_inside(block)
        self._state = np.array(
            [
                *agent.position,
                *block.position,
                wrap_angle(block.angle),
                *agent.velocity,
                *block.velocity,
                block.angular_velocity,
            ],
            np.float64,
        )

    # --- rendering ------------------------------------------------------------------------------
    def _draw_background(self) -> Array:
        cv = self._canvas
        img = cv.blank(BACKGROUND)
        if self.render_goal_marker:
            x, y, a = GOAL_MARKER_POSE
            cv.fill_rotated_rects(img, (T_BAR, T_STEM), x, y, a, GOAL_COLOR)
        for a, b in WALLS:
            cv.stroke_segment(img, a, b, WALL_RADIUS, WALL_COLOR)
        return img

    def render(self) -> Array:
        s = self._state
        img = self._background.copy()  # (R, R, 3) uint8
        self._canvas.fill_rotated_rects(img, (T_BAR, T_STEM), s[2], s[3], s[4], BLOCK_COLOR)
        self._canvas.fill_disc(img, s[0], s[1], AGENT_RADIUS, AGENT_COLOR)
        return img

    # --- goals ----------------------------------------------------------------------------------
    def is_success(self) -> bool:
        g, s = self._goal_state, self._state
        if g is None:
            return False
        pos_ok = np.linalg.norm(g[:4] - s[:4]) < POS_TOL
        return bool(pos_ok and angle_error(g[4], s[4]) < ANGLE_TOL)

    def success_parts(self) -> dict[str, float]:
        g, s = self._goal_state, self._state
        if g is None:
            return dict.fromkeys(self.SUCCESS_PARTS, float("nan"))
        return {
            "pos": float(np.linalg.norm(g[:4] - s[:4])),
            "agent": float(np.linalg.norm(g[:2] - s[:2])),
            "block": float(np.linalg.norm(g[2:4] - s[2:4])),
            "angle": float(angle_error(g[4], s[4])),
        }

    def goal_distance(self) -> float:
        """``norm(goal[:4] - cur[:4])`` in px (agent xy and block xy)."""
        if self._goal_state is None:
            return float("nan")
        return float(np.linalg.norm(self._goal_state[:4] - self._state[:4]))

    def is_hard_goal(self, start_state: Array, goal_state: Array) -> bool:
        """True when the block itself must move: the start block pose is not already within
        the success tolerances (20 px, pi / 9) of the goal block pose."""
        s, g = np.asarray(start_state, np.float64), np.asarray(goal_state, np.float64)
        close = np.linalg.norm(g[2:4] - s[2:4]) < POS_TOL and angle_error(g[4], s[4]) < ANGLE_TOL
        return not bool(close)

    def _sample_pose(self, rng: np.random.Generator) -> Array:
        """Agent in [50, 450]^2, block in [100, 400]^2, uniform angle (the reference's ranges),
        rejecting poses where the T crosses a wall or the agent touches the T: (10,)."""
        while True:
            agent = rng.uniform(50.0, 450.0, 2)
            block = rng.uniform(100.0, 400.0, 2)
            angle = rng.uniform(0.0, TWO_PI)
            corners = t_block_corners(block[0], block[1], angle)  # (8, 2)
            inside = corners.min() > INNER[0] + 1.0 and corners.max() < INNER[1] - 1.0
            gap = t_block_sdf(agent[0], agent[1], block[0], block[1], angle) - AGENT_RADIUS
            if inside and gap > 2.0:
                return np.array([*agent, *block, angle, 0, 0, 0, 0, 0], np.float64)

    def _sample_start_and_goal(self) -> tuple[Array, Array]:
        return self._sample_pose(self.np_random), self._sample_pose(self.np_random)


def _keep_block_inside(block: pymunk.Body) -> None:
    """Translate the block back inside the walls if it was squeezed into one.

    A kinematic agent pushing the block against a wall asks the contact solver for the
    impossible (both bodies have infinite mass), and pymunk resolves it by letting the block
    sink into the wall, a few px per step, until it leaves the arena. This projection removes
    the penetration (and the velocity into the wall) after every substep; contacts that pymunk
    resolves on its own (penetration within the slop) are left untouched.
    """
    c, s = block.rotation_vector
    px, py = block.position
    xs = [px + c * u - s * v for u, v in _HULL]
    ys = [py + s * u + c * v for u, v in _HULL]
    dx = max(0.0, INNER[0] - min(xs)) - max(0.0, max(xs) - INNER[1])
    dy = max(0.0, INNER[0] - min(ys)) - max(0.0, max(ys) - INNER[1])
    if dx == 0.0 and dy == 0.0:
        return
    block.position = (px + dx, py + dy)
    vx, vy = block.velocity
    block.velocity = (0.0 if dx else vx, 0.0 if dy else vy)


_HULL = ((T_BAR[0], T_BAR[1]), (T_BAR[2], T_BAR[1]), (T_BAR[2], T_BAR[3]), (T_STEM[2], T_STEM[3]),
         (T_STEM[0], T_STEM[3]), (T_BAR[0], T_BAR[3]))  # fmt: skip
"""Body-frame vertices of the T's convex hull (where it can touch a wall)."""


def _rect_vertices(rect: tuple[float, float, float, float]) -> list[tuple[float, float]]:
    x0, y0, x1, y1 = rect
    return [(x0, y1), (x1, y1), (x1, y0), (x0, y0)]


class PushTWeakPolicy(CollectPolicy):
    """The weak random data policy of stable-worldmodel 0.1.1 envs/pusht (``WeakPolicy``), with
    an approach term of ours so that the data actually moves the block.

    Reference part: each step samples a relative move ``u ~ U[-1, 1]^2 * action_scale``, turns it
    into the PD target ``agent + 100 px * u``, clips that target to ``block position +- box`` px
    (the block's body origin, as the reference) and returns the action that reaches the clipped
    target, clipped to ``[-1, 1]``. The reference samples at full scale (``action_scale = 1``);
    PROTOCOL.md measured that 0.5 keeps the block's motion per 25 steps learnable.

    Our additions (``aim_gain = 0`` and ``keep_in_arena = False`` give the reference policy):

    - approach: every ``aim_every`` steps an aim point is drawn uniformly inside the T (then held
      fixed in the world); while the agent's disc is more than ``contact_gap`` px away from the
      block, the sampled move gets a pull ``aim_gain * (aim - agent) / 100 px`` toward it. In
      contact the moves are the plain random ones, so the agent jiggles against the block at
      varied contact points instead of pushing it far in one direction. Without it the agent
      spends most steps wandering the 200 px box without touching the block (a moving fraction
      of 9-43 % across six rollouts of 4 x 200 steps, against 31-53 % with the defaults);
    - ``keep_in_arena``: the target is also clipped to the agent centres inside the walls, since
      the kinematic agent can otherwise squeeze the block through a wall out of the arena.
    """

    name = "pusht_weak"

    def __init__(
        self,
        action_scale: float = 0.5,
        box: float = 100.0,
        aim_every: int = 10,
        aim_gain: float = 0.1,
        contact_gap: float = 2.0,
        keep_in_arena: bool = True,
    ):
        self.action_scale = float(action_scale)
        self.box = float(box)
        self.aim_every = max(int(aim_every), 1)
        self.aim_gain = float(aim_gain)
        self.contact_gap = float(contact_gap)
        self.keep_in_arena = bool(keep_in_arena)
        self._t = 0
        self._aim: Array | None = None

    def reset(self, env: GoalEnv, rng: np.random.Generator) -> None:
        self._t = 0
        self._aim = None

    @staticmethod
    def _sample_aim(s: Array, rng: np.random.Generator) -> Array:
        """A uniform point inside the T posed at ``s[2:5]``, in world coordinates: (2,)."""
        areas = np.array([(r[2] - r[0]) * (r[3] - r[1]) for r in (T_BAR, T_STEM)])
        x0, y0, x1, y1 = (T_BAR, T_STEM)[int(rng.choice(2, p=areas / areas.sum()))]
        u, v = rng.uniform(x0, x1), rng.uniform(y0, y1)
        c, si = np.cos(s[4]), np.sin(s[4])
        return s[2:4] + np.array([c * u - si * v, si * u + c * v])

    def __call__(self, env: GoalEnv, rng: np.random.Generator) -> Array:
        s = env.get_state()  # (10,)
        agent, block = s[0:2], s[2:4]
        move = rng.uniform(-1.0, 1.0, 2) * self.action_scale  # (2,)
        if self.aim_gain > 0:
            if self._aim is None or self._t % self.aim_every == 0:
                self._aim = self._sample_aim(s, rng)
            gap = float(t_block_sdf(agent[0], agent[1], s[2], s[3], s[4])) - AGENT_RADIUS
            if gap > self.contact_gap:
                move = move + self.aim_gain * (self._aim - agent) / ACTION_SCALE
        self._t += 1
        target = np.clip(agent + ACTION_SCALE * move, block - self.box, block + self.box)
        if self.keep_in_arena:
            target = np.clip(target, ARENA[0], ARENA[1])
        return np.clip((target - agent) / ACTION_SCALE, -1.0, 1.0).astype(np.float32)


T_OUTLINE = np.array([
    (T_BAR[0], T_BAR[1]), (T_BAR[2], T_BAR[1]), (T_BAR[2], T_BAR[3]), (T_STEM[2], T_STEM[1]),
    (T_STEM[2], T_STEM[3]), (T_STEM[0], T_STEM[3]), (T_STEM[0], T_STEM[1]), (T_BAR[0], T_BAR[3]),
])  # fmt: skip
"""The T's outline (8 vertices, body frame), in order around the shape."""


def _rotation(angle: float) -> Array:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def _contact_candidates(spacing: float = 6.0) -> tuple[Array, Array]:
    """Points every ~``spacing`` px along the T's outline with their outward normals, in the
    body frame, keeping only those a disc of the agent's radius can touch (not the concave
    corners under the bar): ``(K, 2), (K, 2)``."""
    pts, nrm = [], []
    for i in range(len(T_OUTLINE)):
        a, b = T_OUTLINE[i], T_OUTLINE[(i + 1) % len(T_OUTLINE)]
        edge = b - a
        length = float(np.hypot(*edge))
        out = np.array([edge[1], -edge[0]]) / length
        mid = 0.5 * (a + b)
        if t_block_sdf(*(mid + out), 0.0, 0.0, 0.0) < 0:
            out = -out
        k = max(1, int(length // spacing))
        for j in range(k):
            p = a + edge * (j + 0.5) / k
            centre = p + out * (AGENT_RADIUS + 1.0)
            if t_block_sdf(centre[0], centre[1], 0.0, 0.0, 0.0) > AGENT_RADIUS - 0.5:
                pts.append(p)
                nrm.append(out)
    return np.array(pts), np.array(nrm)


class PushTExpertPolicy(CollectPolicy):
    """A scripted expert that pushes the T toward target poses, with time-correlated noise: our
    stand-in for DINO-WM's PushT demonstrations (PROTOCOL.md), which cannot be downloaded.

    The anchors (LeWM, INTACT, and so the paper) train PushT on noisy replays of expert pushes:
    actions with std about 0.2 per axis (in units of 100 px, about 20 px of PD target offset
    per step), correlated in time. This policy produces data of that kind:

    - a target block pose is drawn at the start and whenever the block reaches it (within 8 px
      and 0.1 rad) or after ``target_steps`` steps: a position ``U[0.3, 1] * target_radius`` px
      away in a uniform direction, an angle within ``+- pi / 2`` of the current one, the T fully
      inside the arena with a 25 px margin;
    - every ``replan_every`` steps it picks a contact point on the T's outline (candidates every
      6 px) whose push, a force along the inward normal (contacts are frictionless here), moves
      the block most directly toward the target pose: the score is the cosine between the
      push's quasi-static motion ``(n, (r x n) / k)`` and the wanted motion
      ``(d_cog, rot_weight * d_angle * k)`` (``k = sqrt(3000)`` px, the T's radius of gyration),
      minus ``dist_cost`` per 100 px of repositioning, plus a small bonus for keeping the
      current contact;
    - at the contact (within ``push_tol`` px of the pre-contact point, one agent radius + 2 px
      out along the normal) it pushes along the inward normal at ``push_speed`` (slowing down to
      ``slow_min`` of it within ``slow_radius`` of pose error from the target, as a person
      does), steering back onto the contact as the agent slides along the frictionless edge;
      elsewhere it moves there at up to ``max_move``, going around the block on a circle of
      ``around_radius`` px about its centre of gravity when the straight way would touch it;
    - AR(1) noise ``n_t = rho n_{t-1} + sqrt(1 - rho^2) sigma eps_t`` (``noise_std`` sigma,
      ``noise_corr`` rho) is added to every action; the PD target is kept inside the arena.

    The defaults were chosen by measurement (the state oracle's SR on 25-step goals, see
    PROTOCOL.md and the fidelity notes): a person pushes carefully, so pushes are slow and
    contacts are kept for a while; faster, twitchier pushing makes the 25-step goals far and
    curved (the oracle fell from ~55 % to 11 % at 2.5x the push speed and 3x the contact
    switching). With the defaults, 200 episodes x 200 steps give actions with std 0.16 per axis
    and lag-1 autocorrelation 0.8, and the block moves about 32 px and 0.42 rad per 25 steps
    (a human PushT demonstration moves the T ~110 px and ~pi/2 rad in ~125 steps, i.e. ~22 px
    and 0.3 rad per 25 steps).
    """

    name = "pusht_expert"

    def __init__(
        self,
        noise_std: float = 0.1,
        noise_corr: float = 0.8,
        max_move: float = 0.4,
        push_speed: float = 0.1,
        push_tol: float = 12.0,
        replan_every: int = 12,
        target_radius: float = 120.0,
        target_steps: int = 150,
        rot_weight: float = 1.0,
        dist_cost: float = 0.8,
        around_radius: float = 95.0,
        slow_radius: float = 80.0,
        slow_min: float = 0.3,
    ):
        self.noise_std, self.noise_corr = float(noise_std), float(noise_corr)
        self.max_move, self.push_speed, self.push_tol = float(max_move), float(push_speed), \
            float(push_tol)
        self.replan_every = max(1, int(replan_every))
        self.target_radius, self.target_steps = float(target_radius), int(target_steps)
        self.rot_weight, self.dist_cost = float(rot_weight), float(dist_cost)
        self.around_radius = float(around_radius)
        self.slow_radius, self.slow_min = float(slow_radius), float(slow_min)
        self.k = float(np.sqrt(T_MOMENT))  # radius of gyration (mass 1)
        self.contacts, self.normals = _contact_candidates()  # (K, 2), (K, 2) body frame
        self._t = self._phase_t = 0
        self._target: Array | None = None  # (3,) block x, y, angle
        self._contact: int | None = None
        self._noise = np.zeros(2)

    def reset(self, env: GoalEnv, rng: np.random.Generator) -> None:
        self._t = self._phase_t = 0
        self._target, self._contact = None, None
        self._noise = np.zeros(2)

    # --- pieces ---------------------------------------------------------------------------------
    def _sample_target(self, s: Array, rng: np.random.Generator) -> Array:
        for _ in range(100):
            d = rng.uniform(0.3, 1.0) * self.target_radius
            phi = rng.uniform(0.0, TWO_PI)
            pos = s[2:4] + d * np.array([np.cos(phi), np.sin(phi)])
            ang = wrap_angle(s[4] + rng.uniform(-np.pi / 2, np.pi / 2))
            corners = t_block_corners(pos[0], pos[1], ang)
            if corners.min() > INNER[0] + 25.0 and corners.max() < INNER[1] - 25.0:
                return np.array([*pos, ang])
        return np.array([WORLD / 2, WORLD / 2, s[4]])

    @staticmethod
    def _cog(x: float, y: float, angle: float) -> Array:
        return np.array([x, y]) + _rotation(angle) @ np.array(T_COG)

    def _choose_contact(self, s: Array) -> int:
        rot = _rotation(s[4])
        cog, tcog = self._cog(*s[2:5]), self._cog(*self._target)
        d_ang = (self._target[2] - s[4] + np.pi) % TWO_PI - np.pi
        want = np.array([*(tcog - cog), self.rot_weight * d_ang * self.k])  # (3,)
        pts = s[2:4] + self.contacts @ rot.T  # (K, 2) world contact points
        push = -(self.normals @ rot.T)  # (K, 2) inward normals: the push directions
        r = pts - cog
        torque = r[:, 0] * push[:, 1] - r[:, 1] * push[:, 0]
        motion = np.concatenate([push, (torque / self.k)[:, None]], 1)  # (K, 3)
        score = motion @ want / (np.linalg.norm(motion, axis=1) * max(np.linalg.norm(want), 1e-6))
        pre = pts - push * (AGENT_RADIUS + 2.0)
        reachable = np.all((pre > ARENA[0]) & (pre < ARENA[1]), axis=1)
        score = np.where(reachable, score, -np.inf)
        score -= self.dist_cost * np.linalg.norm(pre - s[0:2], axis=1) / ACTION_SCALE
        if self._contact is not None:
            score[self._contact] += 0.05
        return int(np.argmax(score))

    @staticmethod
    def _clear(a: Array, b: Array, s: Array) -> bool:
        """Whether the agent's disc can move straight from ``a`` to ``b`` without touching the T
        (grazing at the start allowed)."""
        for t in np.linspace(0.1, 1.0, 10):
            p = a + t * (b - a)
            if t_block_sdf(p[0], p[1], s[2], s[3], s[4]) < AGENT_RADIUS - 0.5:
                return False
        return True

    def __call__(self, env: GoalEnv, rng: np.random.Generator) -> Array:
        s = env.get_state()  # (10,)
        agent = s[0:2]
        reached = self._target is not None and (
            np.linalg.norm(self._target[:2] - s[2:4]) < 8.0
            and angle_error(self._target[2], s[4]) < 0.1)
        if self._target is None or reached or self._phase_t >= self.target_steps:
            self._target = self._sample_target(s, rng)
            self._phase_t = 0
        if self._contact is None or self._t % self.replan_every == 0:
            self._contact = self._choose_contact(s)
        rot = _rotation(s[4])
        normal = rot @ self.normals[self._contact]
        pre = s[2:4] + rot @ self.contacts[self._contact] + normal * (AGENT_RADIUS + 2.0)
        if np.linalg.norm(pre - agent) < self.push_tol:  # push, steering back onto the contact
            speed = self.push_speed
            if self.slow_radius > 0:  # slow down near the target pose, as a person does
                err = np.linalg.norm(self._target[:2] - s[2:4]) + self.k * angle_error(
                    self._target[2], s[4])
                speed *= float(np.clip(err / self.slow_radius, self.slow_min, 1.0))
            move = (pre - normal * speed * ACTION_SCALE - agent) / ACTION_SCALE
        else:  # go to the contact, around the block if the straight way touches it
            way = pre
            if not self._clear(agent, pre, s):
                cog = self._cog(*s[2:5])
                ra, rp = agent - cog, pre - cog
                radius = max(float(np.linalg.norm(ra)), self.around_radius)
                pa = np.arctan2(ra[1], ra[0])
                dphi = (np.arctan2(rp[1], rp[0]) - pa + np.pi) % TWO_PI - np.pi
                pa += float(np.clip(dphi, -0.6, 0.6))
                way = cog + radius * np.array([np.cos(pa), np.sin(pa)])
            move = (way - agent) / ACTION_SCALE
            norm = float(np.linalg.norm(move))
            if norm > self.max_move:
                move *= self.max_move / norm
        rho = self.noise_corr
        self._noise = rho * self._noise + np.sqrt(1 - rho * rho) * self.noise_std * \
            rng.standard_normal(2)
        self._t += 1
        self._phase_t += 1
        target = np.clip(agent + ACTION_SCALE * (move + self._noise), ARENA[0], ARENA[1])
        return np.clip((target - agent) / ACTION_SCALE, -1.0, 1.0).astype(np.float32)


def block_motion_stats(states: Array, episode: Array, offset: int = 25) -> dict[str, float]:
    """Block-motion statistics of a PushT dataset (PROTOCOL.md: report them for every dataset).

    Args:
        states: (N, state_dim) full states in time order (block xy at 2:4, angle at 4).
        episode: (N,) episode id of each row; rows of an episode are contiguous.
        offset: horizon (env steps) of the displacement / rotation statistics.

    Returns:
        ``moving_fraction``: fraction of within-episode steps whose block position changes by
        more than 0.5 px or angle by more than 0.01 rad; ``mean_disp_px_25``: mean block
        displacement (px) between rows ``offset`` steps apart in the same episode;
        ``mean_rot_rad_25``: mean absolute wrapped rotation (rad) over the same pairs. NaN where
        no pair exists.
    """
    states = np.asarray(states, np.float64)
    episode = np.asarray(episode)
    pos, ang = states[:, 2:4], states[:, 4]  # (N, 2), (N,)

    def pairs(k: int) -> tuple[Array, Array]:
        if k <= 0 or len(states) <= k:
            return np.zeros(0), np.zeros(0)
        same = episode[k:] == episode[:-k]  # (N - k,)
        disp = np.linalg.norm(pos[k:] - pos[:-k], axis=1)[same]
        rot = angle_error(ang[k:], ang[:-k])[same]
        return disp, rot

    d1, r1 = pairs(1)
    dk, rk = pairs(int(offset))
    moving = (d1 > 0.5) | (r1 > 0.01)
    return {
        "moving_fraction": float(moving.mean()) if moving.size else float("nan"),
        "mean_disp_px_25": float(dk.mean()) if dk.size else float("nan"),
        "mean_rot_rad_25": float(rk.mean()) if rk.size else float("nan"),
    }
