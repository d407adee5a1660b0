"""Reacher: dm_control's two-link planar reacher with the ``qpos_match`` goal, as a ``GoalEnv``.

The physics is dm_control's own suite model (``dm_control/suite/reacher.xml``) loaded into the
suite's ``reacher.Physics``; the dm_control ``Task`` (reach a target sphere) is not used. Facts
from ``dm_control/suite/reacher.py`` and ``reacher.xml``:

- two hinge joints, ``shoulder`` (unlimited) and ``wrist`` (limited to +-160 deg), damping 0.01;
  contacts disabled; two motors with gear 0.05 and ``ctrlrange [-1, 1]``;
- physics timestep 0.02 s and no ``control_timestep`` in the suite's ``control.Environment``, so
  one suite control step is one physics step of 0.02 s, stepped with dm_control's
  ``Physics.step`` (``mj_step2`` then ``mj_step1``);
- stable-worldmodel 0.1.1's DMControl wrapper (``envs/dmcontrol/dmcontrol.py``,
  ``action_repeat = 2``) repeats every action for two suite steps, so one env step of the
  reference (and here) is 2 physics steps, 0.04 s: the arm moves twice as far per env step and
  per goal offset as the suite alone would move it;
- the suite's episode start draws every hinge uniformly in its range, or in [-pi, pi] if
  unlimited (``randomizers.randomize_limited_and_rotational_joints``).

The ``qpos_match`` task follows stable-worldmodel 0.1.1
(``stable_worldmodel/envs/dmcontrol/custom_tasks/reacher.py``, ``ReacherQPosMatchTask``): the goal
is a target joint configuration and the episode succeeds when every joint is within 0.05 rad of
it (``abs(qpos - target) < 0.05``). Deviation: the joint error is wrapped to [-pi, pi] here
(stable-worldmodel compares raw angles, so a shoulder that has turned a full circle would not
count); for the limited wrist the two agree.

Deviation for exact ``set_state``: the state is ``(qpos, qvel)`` only, so the warm start of
MuJoCo's constraint solver (which dm_control carries from step to step) is zeroed before every
step. The only constraint is the wrist limit; with the warm start carried, a trajectory resumed
from ``(qpos, qvel)`` while the wrist rests on its limit differs at round-off level (~1e-16),
with it zeroed it is bitwise identical.

Rendering: the task's ``fixed`` camera (top-down at 0.75 m), through ``envs.mujoco_render`` with
shadows and multisampling off; the dm_control target sphere belongs to the original task, not to
``qpos_match``, and is never drawn.
"""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np

from envs.base import Array, EnvSpec, GoalEnv
from envs.mujoco_render import MujocoRenderer

try:
    from dm_control.suite import reacher as dmc_reacher
except ImportError as e:  # pragma: no cover - depends on the installation
    raise ImportError(
        "envs.reacher needs the 'dm-control' package (pip install dm-control), which provides "
        "the reacher MuJoCo model"
    ) from e

QPOS_TOL = 0.05
"""Per-joint tolerance (rad) of the qpos_match success test (stable-worldmodel 0.1.1)."""
ACTION_REPEAT = 2
"""Physics steps per env step (stable-worldmodel 0.1.1's DMControl ``action_repeat``)."""
CONTROL_TIMESTEP = 0.02 * ACTION_REPEAT
"""Seconds per env step: ``ACTION_REPEAT`` suite control steps of 0.02 s."""
CAMERA = "fixed"
JOINTS = ("shoulder", "wrist")


def wrap_angle(x: Array) -> Array:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(x, np.float64) + np.pi) % (2 * np.pi) - np.pi


class Reacher(GoalEnv):
    """dm_control reacher, goal = a joint configuration.

    - ``state`` (4): ``qpos`` (shoulder, wrist; raw, the shoulder may wind past pi) and ``qvel``.
    - ``proprio`` (4): joint angles wrapped to [-pi, pi) and joint velocities (rad/s) — dm_control's
      own ``position`` and ``velocity`` observations, with the angles wrapped.
    - ``probe_state`` (2): the joint angles wrapped to [-pi, pi).
    - action: the two motor controls in [-1, 1] (torque = 0.05 * action).
    """

    spec_info = EnvSpec(
        name="reacher",
        env_id="rwm/Reacher-v0",
        action_dim=2,
        proprio_dim=4,
        state_dim=4,
        probe_state_dim=2,
        probe_state_names=JOINTS,
        max_episode_steps=200,
        probe_angles=(0, 1),
    )

    SUCCESS_PARTS = {"shoulder": QPOS_TOL, "wrist": QPOS_TOL, "max_joint": QPOS_TOL}
    """``shoulder``, ``wrist``: the absolute wrapped error (rad) of each joint, the test's terms
    (each ``< 0.05``); informative: ``max_joint``, the larger of the two (``goal_distance``),
    within the tolerance iff both joints are."""
    SUCCESS_RULE = JOINTS

    def __init__(self, resolution: int = 64, render_mode: str | None = "rgb_array",
                 supersample: int = 1):
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        super().__init__(resolution, render_mode)
        self.physics = dmc_reacher.Physics.from_xml_string(*dmc_reacher.get_model_and_assets())
        self.model: mujoco.MjModel = self.physics.model.ptr
        self.data: mujoco.MjData = self.physics.data.ptr
        if (self.model.nq, self.model.nv, self.model.nu) != (2, 2, 2):
            raise RuntimeError("unexpected dm_control reacher model")
        self._n_sub_steps = int(round(CONTROL_TIMESTEP / self.model.opt.timestep))
        jid = [self.model.joint(n).id for n in JOINTS]
        limited = self.model.jnt_limited[jid].astype(bool)
        rng = self.model.jnt_range[jid]
        self._q_low = np.where(limited, rng[:, 0], -np.pi)
        self._q_high = np.where(limited, rng[:, 1], np.pi)
        target = self.model.geom("target").id
        self._renderer = MujocoRenderer(self.model, self.resolution, CAMERA, hidden_geoms=[target],
                                        supersample=supersample)

    # --- state --------------------------------------------------------------------------------
    def get_state(self) -> Array:
        return np.concatenate([self.data.qpos, self.data.qvel]).astype(np.float64)

    def set_state(self, state: Array) -> None:
        state = np.asarray(state, np.float64)
        if state.shape != (4,):
            raise ValueError(f"reacher state must have shape (4,), got {state.shape}")
        self.data.qpos[:] = state[:2]
        self.data.qvel[:] = state[2:]
        self.data.qacc_warmstart[:] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def probe_state(self) -> Array:
        return wrap_angle(self.data.qpos)

    def proprio(self) -> Array:
        return np.concatenate([wrap_angle(self.data.qpos), self.data.qvel]).astype(np.float32)

    def render(self) -> Array:
        return self._renderer.render(self.data)

    # --- goal ---------------------------------------------------------------------------------
    def joint_error(self, state: Array | None = None, goal: Array | None = None) -> Array:
        """Wrapped joint-angle error ``goal - state`` (rad); defaults: current state, env goal."""
        q = self.data.qpos if state is None else np.asarray(state)[:2]
        g = self._goal_state if goal is None else goal
        return wrap_angle(np.asarray(g)[:2] - q)

    def goal_distance(self) -> float:
        if self._goal_state is None:
            return float("nan")
        return float(np.max(np.abs(self.joint_error())))

    def is_success(self) -> bool:
        return self._goal_state is not None and bool(np.all(np.abs(self.joint_error()) < QPOS_TOL))

    def success_parts(self) -> dict[str, float]:
        if self._goal_state is None:
            return dict.fromkeys(self.SUCCESS_PARTS, float("nan"))
        err = np.abs(self.joint_error())
        parts = {name: float(e) for name, e in zip(JOINTS, err)}
        parts["max_joint"] = float(np.max(err))
        return parts

    def is_hard_goal(self, start_state: Array, goal_state: Array) -> bool:
        """Some joint must move by more than the tolerance."""
        err = self.joint_error(start_state, goal_state)
        return bool(np.any(np.abs(err) > QPOS_TOL))

    def _sample_start_and_goal(self) -> tuple[Array, Array]:
        """Start and goal: joints uniform in their ranges (shoulder in [-pi, pi]), zero velocity."""
        start = np.zeros(4)
        goal = np.zeros(4)
        start[:2] = self.np_random.uniform(self._q_low, self._q_high)
        goal[:2] = self.np_random.uniform(self._q_low, self._q_high)
        return start, goal

    # --- dynamics -----------------------------------------------------------------------------
    def _apply_action(self, action: Array) -> None:
        """One env step: ``ACTION_REPEAT`` physics steps of the same control, the constraint
        solver started cold at the beginning of the env step (see module)."""
        self.physics.set_control(np.asarray(action, np.float64))
        self.data.qacc_warmstart[:] = 0.0
        self.physics.step(self._n_sub_steps)

    def close(self) -> None:
        self._renderer.close()
        super().close()
