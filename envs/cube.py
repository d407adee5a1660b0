"""Cube: OGBench ``cube-single`` (UR5e arm + Robotiq 2F-85 gripper, one cube) as a ``GoalEnv``.

The simulator is OGBench's own ``ogbench.manipspace.envs.cube_env.CubeEnv`` built from the
package's own MJCF assets, instantiated directly (never through ``ogbench.make_env_and_datasets``,
which downloads datasets) with the options of OGBench's pixel task ``visual-cube-single-v0``
(``env_type='single'``, ``ob_type='pixels'``, ``visualize_info=False``; see
``ogbench/manipspace/__init__.py``) and in OGBench's ``mode='data_collection'`` with
``terminate_at_goal=False``, as OGBench's data-generation script
(``data_gen_scripts/generate_manipspace.py``) builds it. Facts taken from OGBench
(``ogbench/manipspace/envs/manipspace_env.py``, ``cube_env.py``):

- action: 5-D in ``Box(-1, 1)``: relative end-effector x, y, z, yaw and gripper opening, scaled by
  ``(0.05 m, 0.05 m, 0.05 m, 0.3 rad, 1.0)``; each action is turned into arm joint targets by
  OGBench's differential IK and tracked by the arm's PD position actuators;
- control timestep 0.05 s = 25 physics steps of 0.002 s (one env step = one OGBench step);
- reset (data-collection mode): end effector uniform in ``[0.25, 0.6] x [-0.35, 0.35] x
  [0.20, 0.35]`` m pointing down with uniform yaw (IK from the home pose), cube uniform in
  ``[0.3, 0.55] x [-0.3, 0.3]`` m at z = 0.02 m with uniform yaw;
- success: cube within 0.04 m of its target position (``norm(obj - target) <= 0.04``);
- pixels: the ``front_pixels`` camera, purple gripper, translucent arm (OGBench's pixel task).

Our goal is a full simulator state: the target cube position is the cube position of the goal
state. Deviations from OGBench, all documented here:

- one env step runs ``set_control``, 25 ``mj_step`` and then one ``mj_forward`` (plus
  ``mj_rnePostConstraint`` for the contact forces OGBench's oracle reads). OGBench skips the
  ``mj_forward``, so its next IK step reads site positions that are one physics step (2 ms) stale,
  i.e. its step depends on more than the simulator state. With the forward pass the step is a
  function of the state vector (``qpos``, ``qvel``, solver warm start) and the action only, so
  ``set_state`` reproduces a trajectory exactly.
- the state carries MuJoCo's constraint-solver warm start (``qacc_warmstart``) beside ``qpos``
  and ``qvel`` (see ``Cube``), so a resumed trajectory is bitwise identical;
- frames come from our own ``mujoco.Renderer`` (shadows and multisampling off) instead of
  OGBench's (default quality), and OGBench's goal-cube marker is never drawn;
- a plain ``reset()`` draws the goal as a second reset-like random scene (OGBench instead moves
  only its invisible mocap target); the probe's cube quaternion has its sign fixed to ``w >= 0``.
"""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np

from envs.base import Array, CollectPolicy, EnvSpec, GoalEnv
from envs.mujoco_render import MujocoRenderer

try:
    from ogbench.manipspace import lie
    from ogbench.manipspace.envs.cube_env import CubeEnv
    from ogbench.manipspace.oracles.markov.cube_markov import CubeMarkovOracle
except ImportError as e:  # pragma: no cover - depends on the installation
    raise ImportError(
        "envs.cube needs the 'ogbench' package (pip install ogbench), which provides the "
        "cube-single MuJoCo assets and its scripted oracle"
    ) from e

NQ, NV = 21, 20
"""qpos / qvel sizes of OGBench's cube-single model (6 arm + 8 gripper hinges + 1 free joint)."""
STATE_DIM = NQ + 2 * NV
"""qpos, qvel and qacc_warmstart (see ``Cube``)."""
SUCCESS_TOL = 0.04
"""Cube-to-target distance (m) under which OGBench counts a cube as placed."""
CAMERA = "front_pixels"
"""OGBench's camera for pixel observations (``ManipSpaceEnv.render`` with ``ob_type='pixels'``)."""
ARM_JOINTS = (
    "shoulder_pan",
    "shoulder_lift",
    "elbow",
    "wrist_1",
    "wrist_2",
    "wrist_3",
)
PROBE_NAMES = (
    *ARM_JOINTS,
    "gripper",
    "cube_x",
    "cube_y",
    "cube_z",
    "cube_qw",
    "cube_qx",
    "cube_qy",
    "cube_qz",
)


class Cube(GoalEnv):
    """OGBench cube-single with full-state goals.

    - ``state`` (61): MuJoCo ``qpos`` (21), ``qvel`` (20) and ``qacc_warmstart`` (20). The
      warm start of MuJoCo's constraint solver is carried because without it a trajectory
      resumed from ``(qpos, qvel)`` drifts by up to ~1e-5 while the gripper holds the cube;
      with it, a resumed trajectory is bitwise identical. Hand-built states may leave it at zero
      (a cold solver start). Mocap (OGBench's invisible, non-colliding target marker) and
      ``ctrl`` (rewritten from the action by every step) do not influence the simulation, so
      they are not part of the state.
    - ``proprio`` (6): end-effector (pinch site) position in m (3), cos and sin of its yaw (2),
      gripper opening in [0, 1] (1) — OGBench's ``proprio/effector_pos``, ``effector_yaw`` and
      ``gripper_opening``, unscaled.
    - ``probe_state`` (14): the 6 arm joint angles, the gripper driver joint angle (rad, 0 = open,
      0.8 = closed), the cube position (3, m) and orientation quaternion (w, x, y, z), its sign
      fixed to ``w >= 0`` (q and -q are the same orientation).
    """

    spec_info = EnvSpec(
        name="cube",
        env_id="rwm/Cube-v0",
        action_dim=5,
        proprio_dim=6,
        state_dim=STATE_DIM,
        probe_state_dim=len(PROBE_NAMES),
        probe_state_names=PROBE_NAMES,
        max_episode_steps=200,
    )

    SUCCESS_PARTS = {"cube": SUCCESS_TOL}
    """``cube``: distance (m) of the cube to its goal position, ``<= 0.04`` (OGBench's test)."""
    SUCCESS_RULE = ("cube",)
    SUCCESS_INCLUSIVE = True

    def __init__(self, resolution: int = 64, render_mode: str | None = "rgb_array",
                 supersample: int = 1):
        self.action_space = gym.spaces.Box(-1.0, 1.0, (5,), np.float32)
        super().__init__(resolution, render_mode)
        self._ogb = CubeEnv(
            env_type="single",
            ob_type="pixels",
            mode="data_collection",
            terminate_at_goal=False,
            visualize_info=False,
            width=self.resolution,
            height=self.resolution,
        )
        self._ogb.reset(seed=0)  # builds and compiles the MJCF model
        self.model: mujoco.MjModel = self._ogb._model
        self.data: mujoco.MjData = self._ogb._data
        if (self.model.nq, self.model.nv) != (NQ, NV):
            raise RuntimeError(
                f"unexpected cube-single model size nq={self.model.nq}, nv={self.model.nv}"
            )
        m = self.model
        self._arm_qadr = m.jnt_qposadr[self._ogb._arm_joint_ids].copy()
        self._grip_qadr = int(m.jnt_qposadr[self._ogb._gripper_opening_joint_id])
        cube_jnt = m.joint("object_joint_0").id
        self._cube_qadr = int(m.jnt_qposadr[cube_jnt])
        self._pinch = self._ogb._pinch_site_id
        target_geoms = [int(g) for g in self._ogb._cube_target_geom_ids_list[0]]
        for gid in target_geoms:  # OGBench's goal-cube marker: never visible
            m.geom_rgba[gid, 3] = 0.0
        self._renderer = MujocoRenderer(m, self.resolution, CAMERA, hidden_geoms=target_geoms,
                                        supersample=supersample)

    # --- state --------------------------------------------------------------------------------
    def get_state(self) -> Array:
        d = self.data
        return np.concatenate([d.qpos, d.qvel, d.qacc_warmstart]).astype(np.float64)

    def set_state(self, state: Array) -> None:
        state = np.asarray(state, np.float64)
        if state.shape != (STATE_DIM,):
            raise ValueError(f"cube state must have shape ({STATE_DIM},), got {state.shape}")
        self.data.qpos[:] = state[:NQ]
        self.data.qvel[:] = state[NQ : NQ + NV]
        self.data.qacc_warmstart[:] = state[NQ + NV :]
        mujoco.mj_forward(self.model, self.data)
        mujoco.mj_rnePostConstraint(self.model, self.data)  # contact forces (gripper contact)

    def cube_pos(self, state: Array | None = None) -> Array:
        """Cube position (m) of ``state`` (default: the current one)."""
        q = self.data.qpos if state is None else np.asarray(state)[:NQ]
        return np.array(q[self._cube_qadr : self._cube_qadr + 3], np.float64)

    def probe_state(self) -> Array:
        q = self.data.qpos
        quat = np.array(q[self._cube_qadr + 3 : self._cube_qadr + 7], np.float64)
        if quat[0] < 0:
            quat = -quat
        return np.concatenate(
            [q[self._arm_qadr], [q[self._grip_qadr]], self.cube_pos(), quat]
        ).astype(np.float64)

    def effector_yaw(self) -> float:
        """End-effector yaw (rad), as OGBench computes it from the pinch site frame."""
        xmat = self.data.site_xmat[self._pinch].reshape(3, 3)
        return float(lie.SO3.from_matrix(xmat.copy()).compute_yaw_radians())

    def proprio(self) -> Array:
        yaw = self.effector_yaw()
        opening = np.clip(self.data.qpos[self._grip_qadr] / 0.8, 0.0, 1.0)
        return np.array(
            [*self.data.site_xpos[self._pinch], np.cos(yaw), np.sin(yaw), opening], np.float32
        )

    def render(self) -> Array:
        return self._renderer.render(self.data)

    # --- goal ---------------------------------------------------------------------------------
    def goal_distance(self) -> float:
        if self._goal_state is None:
            return float("nan")
        return float(np.linalg.norm(self.cube_pos() - self.cube_pos(self._goal_state)))

    def is_success(self) -> bool:
        return self._goal_state is not None and self.goal_distance() <= SUCCESS_TOL

    def success_parts(self) -> dict[str, float]:
        return {"cube": self.goal_distance()}

    def is_hard_goal(self, start_state: Array, goal_state: Array) -> bool:
        """The cube itself must move: start and goal cube positions differ by more than 4 cm."""
        d = np.linalg.norm(self.cube_pos(start_state) - self.cube_pos(goal_state))
        return bool(d > SUCCESS_TOL)

    def _sample_start_and_goal(self) -> tuple[Array, Array]:
        """Start: OGBench's own data-collection reset (random arm pose, random cube pose).

        Goal: a second, reset-like random scene drawn with OGBench's samplers: a new arm pose
        (``initialize_arm``), the cube uniform in OGBench's target sampling bounds at z = 0.02 m
        with uniform yaw, all velocities zero. The gripper keeps its reset (open) configuration.
        """
        ogb = self._ogb
        ob_type = ogb._ob_type
        if not self.draw:  # OGBench's reset renders its pixel observation: not when drawing is off
            ogb._ob_type = "states"
        try:
            ogb.reset(seed=int(self.np_random.integers(2**31 - 1)))
        finally:
            ogb._ob_type = ob_type
        mujoco.mj_forward(self.model, self.data)
        start = self.get_state()
        ogb.initialize_arm()
        xy = ogb.np_random.uniform(*ogb._target_sampling_bounds)
        yaw = ogb.np_random.uniform(0.0, 2 * np.pi)
        a = self._cube_qadr
        self.data.qpos[a : a + 3] = (*xy, 0.02)
        self.data.qpos[a + 3 : a + 7] = lie.SO3.from_z_radians(yaw).wxyz
        self.data.qvel[:] = 0.0
        self.data.qacc_warmstart[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        goal = self.get_state()
        self.set_state(start)
        return start, goal

    # --- dynamics -----------------------------------------------------------------------------
    def _apply_action(self, action: Array) -> None:
        """One OGBench control step (IK targets, 25 physics steps), then a forward pass."""
        ogb = self._ogb
        ogb.set_control(np.asarray(action, np.float64))
        mujoco.mj_step(self.model, self.data, nstep=ogb._n_steps)
        mujoco.mj_forward(self.model, self.data)
        mujoco.mj_rnePostConstraint(self.model, self.data)

    def close(self) -> None:
        self._renderer.close()
        super().close()

    # --- for the scripted oracle --------------------------------------------------------------
    def oracle_info(self, target_pos: Array, target_yaw: float) -> dict:
        """OGBench's info dict (``compute_ob_info``) with our own cube target.

        ``CubeMarkovOracle.select_action`` reads the effector pose, gripper opening and contact,
        the cube pose and ``privileged/target_block_{pos,yaw}``; the target is the policy's, not
        OGBench's mocap marker (which is left untouched, so the env state stays independent of
        the policy).
        """
        info = self._ogb.compute_ob_info()
        info["privileged/target_block"] = 0
        info["privileged/target_block_pos"] = np.asarray(target_pos, np.float64).copy()
        info["privileged/target_block_yaw"] = np.array([float(target_yaw)])
        return info

    @property
    def ogbench_env(self) -> CubeEnv:
        """The wrapped OGBench env (its ``_model`` / ``_data`` are this env's sim)."""
        return self._ogb


class CubeNoisyOracle(CollectPolicy):
    """OGBench's noisy Markov oracle for cube (``cube-single-noisy`` data), toward random targets.

    The actions are those of OGBench's ``CubeMarkovOracle`` (``ogbench/manipspace/oracles/
    markov/cube_markov.py``, ``min_norm=0.4``): move above the cube, descend, grasp, lift, carry
    above the target, lower, release, lift off and go to a random final pose. As in OGBench's
    ``generate_manipspace.py`` (``--dataset_type=noisy``): an episode noise level
    ``xi ~ U(0, noise)`` with ``noise = 0.1``, Gaussian action noise of std
    ``(xi, xi, xi, 3 xi, 10 xi)``, actions clipped to [-1, 1]; when the oracle is done (the cube
    is placed and the arm at its final pose, or 200 oracle steps) a new random target is drawn.

    Target placements follow OGBench's ``set_new_target`` for one cube (no stacking): xy uniform
    in ``[0.3, 0.55] x [-0.3, 0.3]`` m, z = 0.02 m, yaw uniform in [0, 2 pi). All randomness
    (targets, the oracle's final pose, the noise) is drawn from the ``rng`` passed in; OGBench's
    oracle draws its final pose from the global ``np.random``, so we overwrite it after reset.
    """

    name = "cube_noisy_oracle"

    def __init__(self, noise: float = 0.1, min_norm: float = 0.4):
        self.noise = float(noise)
        self.min_norm = float(min_norm)
        self._oracle: CubeMarkovOracle | None = None
        self._oracle_env: CubeEnv | None = None
        self.target_pos = np.zeros(3)
        self.target_yaw = 0.0
        self._xi = 0.0
        self.targets_set = 0

    def _new_target(self, env: Cube, rng: np.random.Generator) -> None:
        ogb = env.ogbench_env
        xy = rng.uniform(*ogb._target_sampling_bounds)
        self.target_pos = np.array([xy[0], xy[1], 0.02])
        self.target_yaw = float(rng.uniform(0.0, 2 * np.pi))
        info = env.oracle_info(self.target_pos, self.target_yaw)
        self._oracle.reset(None, info)
        # Replace the draws OGBench's oracle made from the global RNG by draws from ``rng``.
        self._oracle._final_pos = rng.uniform(*ogb._arm_sampling_bounds)
        self._oracle._final_yaw = float(rng.uniform(-np.pi, np.pi))
        self.targets_set += 1

    def reset(self, env: Cube, rng: np.random.Generator) -> None:
        ogb = env.ogbench_env
        if self._oracle is None or self._oracle_env is not ogb:
            self._oracle = CubeMarkovOracle(env=ogb, min_norm=self.min_norm)
            self._oracle_env = ogb
        self.targets_set = 0
        self._xi = float(rng.uniform(0.0, self.noise))
        self._new_target(env, rng)

    def __call__(self, env: Cube, rng: np.random.Generator) -> Array:
        if self._oracle is None:
            raise RuntimeError("CubeNoisyOracle.reset(env, rng) must be called first")
        if self._oracle.done:
            self._new_target(env, rng)
        info = env.oracle_info(self.target_pos, self.target_yaw)
        action = np.asarray(self._oracle.select_action(None, info), np.float64)
        xi = self._xi
        action = action + rng.normal(0.0, [xi, xi, xi, 3 * xi, 10 * xi])
        return np.clip(action, -1.0, 1.0).astype(np.float32)
