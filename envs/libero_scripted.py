"""The scripted LIBERO-Goal demonstrations: per task, waypoints from the simulator's object poses
(approach, grasp, carry, place; pull a drawer; push a plate; press the stove knob) tracked by a
proportional controller with AR(1) noise on the translation (:class:`LiberoScripted`)."""

from __future__ import annotations

import numpy as np

from envs.base import CollectPolicy
from envs.libero import GRIP_CLOSE, GRIP_OPEN, LiberoGoal

SCRIPT_VERSION = 1
"""Version of :class:`LiberoScripted`'s plans (part of the demonstration dataset's key: a
changed script collects anew)."""


def _body(p: dict, name: str) -> np.ndarray:
    return np.asarray(p[f"body:{name}_main"], np.float64)


def _site(p: dict, name: str) -> np.ndarray:
    return np.asarray(p[f"site:{name}"], np.float64)


def _handle(p: dict, level: str) -> np.ndarray:
    """The cabinet drawer handle of ``level`` (top, middle, bottom)."""
    hits = [np.asarray(v) for k, v in p.items() if k.startswith("geom:") and "cabinet" in k
            and level in k]
    if hits:
        return np.mean(hits, 0)
    # no handle geom: the drawer's region site, moved to the cabinet's front face
    return _site(p, f"wooden_cabinet_1_{level}_region") + np.array([0.0, 0.1, 0.0])


Waypoint = tuple[np.ndarray, float, int]
"""(eef target position, gripper command, steps to hold it at least)."""


def _pick_place(obj: np.ndarray, target: np.ndarray, *, grasp_dz: float, grasp_dxy=(0.0, 0.0),
                place_dz: float = 0.08, lift: float = 0.22, approach: float = 0.12
                ) -> list[Waypoint]:
    above = obj + np.array([grasp_dxy[0], grasp_dxy[1], approach])
    grasp = obj + np.array([grasp_dxy[0], grasp_dxy[1], grasp_dz])
    high = max(obj[2] + 0.15, target[2] + lift)
    carry = np.array([grasp[0], grasp[1], high])
    over = np.array([target[0] + grasp_dxy[0], target[1] + grasp_dxy[1], high])
    down = np.array([over[0], over[1], target[2] + place_dz])
    return [(above, GRIP_OPEN, 0), (grasp, GRIP_OPEN, 0), (grasp, GRIP_CLOSE, 12),
            (carry, GRIP_CLOSE, 0), (over, GRIP_CLOSE, 0), (down, GRIP_CLOSE, 0),
            (down, GRIP_OPEN, 10), (down + np.array([0, 0, 0.12]), GRIP_OPEN, 0)]


def task_waypoints(task: int, p: dict) -> list[Waypoint]:
    """The scripted plan of one task from the current poses (empty: no script)."""
    bowl, cheese = _body(p, "akita_black_bowl_1"), _body(p, "cream_cheese_1")
    bottle, plate = _body(p, "wine_bottle_1"), _body(p, "plate_1")
    rim = (0.0, 0.045)  # grasp the bowl by its rim, on the robot's side of it
    if task in (0, 3):
        level = "middle" if task == 0 else "top"
        h = _handle(p, level)
        pre, grip = h + np.array([0.0, 0.08, 0.0]), h + np.array([0.0, 0.01, 0.0])
        pulled = grip + np.array([0.0, 0.17, 0.0])
        wps = [(pre, GRIP_OPEN, 0), (grip, GRIP_OPEN, 0), (grip, GRIP_CLOSE, 10),
               (pulled, GRIP_CLOSE, 0), (pulled, GRIP_OPEN, 8),
               (pulled + np.array([0.0, 0.06, 0.08]), GRIP_OPEN, 0)]
        if task == 3:
            inside = _site(p, "wooden_cabinet_1_top_region") + np.array([0.0, 0.17, 0.0])
            wps += _pick_place(bowl, inside, grasp_dz=0.01, grasp_dxy=rim, place_dz=0.1,
                               lift=0.3)
        return wps
    if task == 1:
        return _pick_place(bowl, _site(p, "flat_stove_1_cook_region"), grasp_dz=0.01,
                           grasp_dxy=rim, place_dz=0.1)
    if task == 2:
        return _pick_place(bottle, _site(p, "wooden_cabinet_1_top_side"), grasp_dz=0.05,
                           place_dz=0.12, lift=0.14, approach=0.2)
    if task == 4:
        return _pick_place(bowl, _site(p, "wooden_cabinet_1_top_side"), grasp_dz=0.01,
                           grasp_dxy=rim, place_dz=0.08, lift=0.12)
    if task == 5:
        goal = _site(p, "main_table_stove_front_region")
        d = goal[:2] - plate[:2]
        d = d / max(np.linalg.norm(d), 1e-6)
        behind = plate + np.array([-d[0] * 0.085, -d[1] * 0.085, 0.025])
        end = np.array([goal[0] - d[0] * 0.09, goal[1] - d[1] * 0.09, behind[2]])
        return [(behind + np.array([0, 0, 0.1]), GRIP_CLOSE, 0), (behind, GRIP_CLOSE, 0),
                (end, GRIP_CLOSE, 0), (end + np.array([0, 0, 0.1]), GRIP_CLOSE, 0)]
    if task == 6:
        return _pick_place(cheese, bowl, grasp_dz=0.0, place_dz=0.09)
    if task == 7:
        # the knob turns about z; push its fin (2.5 cm on +x of the axis) towards +y
        knob = np.asarray(p.get("body:flat_stove_1_button", _body(p, "flat_stove_1")),
                          np.float64)
        start = knob + np.array([0.03, -0.045, 0.03])
        end = knob + np.array([0.0, 0.05, 0.03])
        return [(start + np.array([0, 0, 0.1]), GRIP_CLOSE, 0), (start, GRIP_CLOSE, 0),
                (end, GRIP_CLOSE, 0), (end + np.array([0, 0, 0.1]), GRIP_CLOSE, 0)]
    if task == 8:
        return _pick_place(bowl, plate, grasp_dz=0.01, grasp_dxy=rim, place_dz=0.08)
    if task == 9:
        return _pick_place(bottle, _site(p, "wine_rack_1_top_region"), grasp_dz=0.05,
                           place_dz=0.05, lift=0.12, approach=0.2)
    return []


class LiberoScripted(CollectPolicy):
    """Waypoints from the object poses at the episode's start, a proportional controller on the
    eef position, AR(1) noise (``noise`` in action units, correlation ``rho``) on the translation,
    and a gripper command per waypoint. ``done`` after the last waypoint (then it holds still)."""

    name = "scripted"

    def __init__(self, noise: float = 0.1, rho: float = 0.8, gain: float = 12.0,
                 tolerance: float = 0.012, patience: int = 60):
        self.noise, self.rho, self.gain, self.tol = noise, rho, gain, tolerance
        self.patience = patience
        """Steps after which a waypoint that cannot be reached (a push blocked by its object,
        the arm at its reach) is given up for the next one."""

    def reset(self, env: LiberoGoal, rng: np.random.Generator) -> None:
        p = env.poses()
        self.plan = task_waypoints(env.task, p)
        self.k, self.held, self.eps, self.spent = 0, 0, np.zeros(3), 0
        self.eef = np.asarray(p["eef"])

    @property
    def done(self) -> bool:
        return self.k >= len(self.plan)

    def __call__(self, env: LiberoGoal, rng: np.random.Generator) -> np.ndarray:
        a = np.zeros(7, np.float32)
        if self.done:
            a[6] = self.plan[-1][1] if self.plan else GRIP_OPEN
            return a
        eef = env.proprio()[:3].astype(np.float64)
        target, grip, hold = self.plan[self.k]
        err = target - eef
        self.spent += 1
        if self.spent > self.patience + hold:
            self.k, self.held, self.spent = self.k + 1, 0, 0
        elif np.linalg.norm(err) < self.tol:
            self.held += 1
            if self.held >= max(1, hold):
                self.k, self.held, self.spent = self.k + 1, 0, 0
        elif hold and self.held:
            self.held += 1  # a gripper wait counts even if the arm drifts a little
            if self.held >= hold:
                self.k, self.held, self.spent = self.k + 1, 0, 0
        self.eps = self.rho * self.eps + np.sqrt(1 - self.rho ** 2) * rng.normal(0, self.noise, 3)
        a[:3] = np.clip(self.gain * err + self.eps, -1.0, 1.0)
        a[6] = grip
        return a
