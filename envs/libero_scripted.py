"""The scripted LIBERO-Goal demonstrations: per task, waypoints from the simulator's object poses
(approach, grasp, carry, place; open a drawer by its handle with the gripper pitched at the
cabinet; set an object aside first; grasp and turn the stove knob; carry the plate by its rim,
grasping again if it slips) tracked by a proportional controller on the eef position and, where
a waypoint names one, its orientation, with AR(1) noise on the translation
(:class:`LiberoScripted`). docs/libero.md has each task's strategy and the measured success."""

from __future__ import annotations

import numpy as np

from envs.base import CollectPolicy
from envs.libero import GRIP_CLOSE, GRIP_OPEN, LiberoGoal

SCRIPT_VERSION = 5
"""Version of :class:`LiberoScripted`'s plans (part of the demonstration dataset's key: a
changed script collects anew)."""


def _body(p: dict, name: str) -> np.ndarray:
    return np.asarray(p[f"body:{name}_main"], np.float64)


def _site(p: dict, name: str) -> np.ndarray:
    return np.asarray(p[f"site:{name}"], np.float64)


Waypoint = tuple
"""(eef target position, gripper command, steps to hold it at least[, orientation]), or a
function of the poses that returns the next waypoints (planned when it is reached): the
optional fourth entry is a world-frame rotation vector applied to the eef's orientation at the
episode's start (the target orientation from then on; without one the orientation is left
alone)."""

DOWN = np.zeros(3)
"""The start orientation (gripper pointing down, fingers opening along y)."""
FACE_MINUS_Y = np.array([-np.pi / 2, 0.0, 0.0])
"""Pitched to point along -y (at the cabinet's drawers), the fingers opening along z."""


def _pick_place(obj: np.ndarray, target: np.ndarray, *, grasp_dz: float, grasp_dxy=(0.0, 0.0),
                place_dz: float = 0.08, lift: float = 0.22, approach: float = 0.12,
                carry_step: float = 0.0) -> list[Waypoint]:
    """Grasp ``obj`` from above, lift, carry over ``target`` and set it down. ``carry_step``
    (m) > 0: the carry over the table goes through waypoints this far apart, so the arm moves
    it slowly (a bottle held by its neck swings out of the fingers at full speed)."""
    above = obj + np.array([grasp_dxy[0], grasp_dxy[1], approach])
    grasp = obj + np.array([grasp_dxy[0], grasp_dxy[1], grasp_dz])
    high = max(obj[2] + 0.15, target[2] + lift)
    carry = np.array([grasp[0], grasp[1], high])
    over = np.array([target[0] + grasp_dxy[0], target[1] + grasp_dxy[1], high])
    down = np.array([over[0], over[1], target[2] + place_dz])
    path = [over]
    if carry_step > 0:
        n = max(1, int(np.ceil(np.linalg.norm(over - carry) / carry_step)))
        path = [carry + (over - carry) * (i / n) for i in range(1, n + 1)]
    return [(above, GRIP_OPEN, 0), (grasp, GRIP_OPEN, 0), (grasp, GRIP_CLOSE, 12),
            (carry, GRIP_CLOSE, 0), *[(w, GRIP_CLOSE, 0) for w in path], (down, GRIP_CLOSE, 0),
            (down, GRIP_OPEN, 10), (down + np.array([0, 0, 0.12]), GRIP_OPEN, 0)]


BOWL = "akita_black_bowl_1"

LIFTED = 0.03
"""An object is held after the lift if it rose at least this far (m) above where it stood."""


def _pick_place_retry(p: dict, name: str, target: np.ndarray, *, tries: int = 3,
                      **kw) -> list[Waypoint]:
    """:func:`_pick_place` of the body ``name`` that looks, once lifted, whether the object came
    up: a pinch that slipped (the bowl's rim out of the fingers during the lift, T3 and T4's
    failures without noise) is let go and tried again from the object's pose then, ``tries``
    times in all. A lift that holds goes on with the same waypoints as without the check."""

    def attempt(q: dict, n: int) -> list[Waypoint]:
        obj = _body(q, name)
        plan = _pick_place(obj, target, **kw)

        def check(r: dict) -> list[Waypoint]:
            if _body(r, name)[2] > obj[2] + LIFTED or n >= tries:
                return plan[4:]
            return [(np.asarray(r["eef"], np.float64), GRIP_OPEN, 8),
                    lambda s: attempt(s, n + 1)]
        return plan[:4] + [check]  # above, grasp, close, lifted: then the check
    return attempt(p, 1)


HANDLE_Z = {"top": 0.18393, "middle": 0.11041, "bottom": 0.04114}
"""The handle bars' heights above the cabinet's origin (wooden_cabinet.xml)."""


def _drawer_handle(p: dict, level: str) -> np.ndarray:
    """The centre of the ``level`` drawer's handle bar: at local (-0.003, -0.102, HANDLE_Z) of
    the drawer's body (wooden_cabinet.xml); the cabinet stands turned by pi, so its front and the
    pulling direction are +y."""
    body = np.asarray(p[f"body:wooden_cabinet_1_cabinet_{level}"], np.float64)
    base = _body(p, "wooden_cabinet_1")
    return np.array([body[0] + 0.0028, body[1] + 0.1016, base[2] + HANDLE_Z[level]])


def _open_drawer(p: dict, level: str) -> list[Waypoint]:
    """Pitch the gripper to point at the cabinet (fingers above and below the handle bar), come
    in along -y, close on the bar, pull it 16.5 cm along +y (LIBERO's Open: the slide joint below
    -0.14 of its -0.16 range), let go, back off and turn down again."""
    h = _drawer_handle(p, level)
    out = np.array([0.0, 0.11, 0.0])
    grip = h + np.array([0.0, 0.004, 0.0])
    pulled = grip + np.array([0.0, 0.19, 0.0])
    return [(h + out + np.array([0.0, 0.0, 0.06]), GRIP_OPEN, 0, FACE_MINUS_Y),
            (h + out, GRIP_OPEN, 0, FACE_MINUS_Y), (grip, GRIP_OPEN, 0, FACE_MINUS_Y),
            (grip, GRIP_CLOSE, 15, FACE_MINUS_Y), (pulled, GRIP_CLOSE, 0, FACE_MINUS_Y),
            (pulled, GRIP_OPEN, 8, FACE_MINUS_Y),
            (pulled + np.array([0.0, 0.05, 0.0]), GRIP_OPEN, 0, FACE_MINUS_Y),
            (pulled + np.array([0.0, 0.05, 0.08]), GRIP_OPEN, 0, DOWN)]


PLATE_RIM = 0.06
"""Where the fingers close on the plate's rim: this far from its centre along +y. The plate
(plate.xml's collision boxes) has a flat floor of radius about 3 cm and eight 5 mm panels
sloping up at about 19 deg from there to its edge at 6.6 cm, 1.1-1.6 cm above the table."""


def _plate_by_rim(p: dict, tries: int = 3) -> list[Waypoint]:
    """T5, On(plate, stove_front_region): the plate's centre within +-4 cm of the region site
    and the plate touching the table. Pushing it fails (the arm cannot reach down behind it;
    fingers pressing inside it ride over its low sloped rim; docs/libero.md), so it is carried
    by its rim. The open gripper (fingers opening along y) comes down over the rim on the
    plate's +y side, one finger on the plate's floor, the other on the table outside, and
    closes there with a small downward push, pinching the sloped rim. Lifted 20 cm, the plate
    hangs almost upright from the pinch (its centre about 7 cm below and 1 cm to -y of the
    grip, its lowest edge about 3 cm to -y), clear of the cream cheese that stands between it
    and the region; it is carried over the region, lowered until its lower edge is just above
    the table 3 cm beyond the cheese's +y face, then laid down flat by moving the grip along +y
    and down (the lower edge stays, the plate turns flat under the grip, its centre ending
    about 5.6 cm to -y of the grip, about 2 cm inside the region's +y half and off the cheese)
    and let go. A pinch that slips (the plate not lifted after the lift) is let go and tried
    again from the plate's pose then, ``tries`` times in all."""
    goal = _site(p, "main_table_stove_front_region")
    cheese = _body(p, "cream_cheese_1")
    z0 = _body(p, "plate_1")[2]

    def attempt(q: dict, n: int) -> list[Waypoint]:
        plate = _body(q, "plate_1")
        grip = plate + np.array([0.0, PLATE_RIM, 0.012])
        press = plate + np.array([0.0, PLATE_RIM, 0.0])  # below where the fingers stop
        up = grip + np.array([0.0, 0.0, 0.2])
        # the grip above the landing spot: the plate's lower edge 3 cm beyond the cheese's
        # +y face (its half-width 2.1 cm), 3.2 cm to -y of the grip, and 5 mm above the table
        over = np.array([goal[0], cheese[1] + 0.083, up[2]])
        touch = np.array([over[0], over[1], z0 + 0.135])
        lay = np.array([goal[0], goal[1] + 0.061, grip[2] + 0.01])

        def carry(r: dict) -> list[Waypoint]:
            if _body(r, "plate_1")[2] > z0 + 0.008 or n >= tries:
                return [(over, GRIP_CLOSE, 0), (touch, GRIP_CLOSE, 0), (lay, GRIP_CLOSE, 0),
                        (lay, GRIP_OPEN, 10), (lay + np.array([0.0, 0.0, 0.1]), GRIP_OPEN, 0)]
            return [(np.asarray(r["eef"], np.float64), GRIP_OPEN, 8),
                    lambda s: attempt(s, n + 1)]
        return [(grip + np.array([0.0, 0.0, 0.1]), GRIP_OPEN, 0), (grip, GRIP_OPEN, 0),
                (press, GRIP_CLOSE, 25), (up, GRIP_CLOSE, 0), carry]
    return attempt(p, 1)


def task_waypoints(task: int, p: dict) -> list[Waypoint]:
    """The scripted plan of one task from the current poses (empty: no script)."""
    bowl, cheese = _body(p, BOWL), _body(p, "cream_cheese_1")
    bottle, plate = _body(p, "wine_bottle_1"), _body(p, "plate_1")
    rim = (0.0, 0.045)  # grasp the bowl by its rim, on the robot's side of it
    if task == 0:
        return _open_drawer(p, "middle")
    if task == 3:
        # In(bowl, top_region): the bowl inside the top drawer's region box, which moves out
        # with the drawer. The open drawer would hang over the bowl (the gripper cannot reach
        # its rim under it), so the bowl is first set down at a free spot 7 cm along +y (clear
        # of the cream cheese and the stove); the last pick reads the poses again once the
        # drawer is open, and carries the bowl 16 cm above the drawer's region (at 10 cm the
        # hanging bowl ran into the open drawer's front and pushed it shut)
        aside = np.array([-0.105, 0.07, bowl[2]])

        def into_drawer(q: dict) -> list[Waypoint]:
            return _pick_place_retry(q, BOWL, _site(q, "wooden_cabinet_1_top_region"),
                                     grasp_dz=0.01, grasp_dxy=rim, place_dz=0.03, lift=0.16)
        return (_pick_place_retry(p, BOWL, aside, grasp_dz=0.01, grasp_dxy=rim, place_dz=0.04,
                                  lift=0.08)
                + _open_drawer(p, "top") + [into_drawer])
    if task == 1:
        return _pick_place_retry(p, BOWL, _site(p, "flat_stove_1_cook_region"), grasp_dz=0.01,
                                 grasp_dxy=rim, place_dz=0.1)
    if task == 2:
        # On(bottle, wooden_cabinet_1_top_side): held by the neck as in T9 (grasped at 5 cm
        # the hand ran into the bottle and the grasp slipped, 20/25 without noise, 11/25 with
        # it), set down with its base 2 cm above the cabinet's top
        return _pick_place(bottle, _site(p, "wooden_cabinet_1_top_side"), grasp_dz=0.115,
                           place_dz=0.135, lift=0.17, approach=0.2, carry_step=0.03)
    if task == 4:
        return _pick_place_retry(p, BOWL, _site(p, "wooden_cabinet_1_top_side"), grasp_dz=0.01,
                                 grasp_dxy=rim, place_dz=0.08, lift=0.12)
    if task == 5:
        return _plate_by_rim(p)
    if task == 6:
        return _pick_place(cheese, bowl, grasp_dz=0.0, place_dz=0.09)
    if task == 7:
        # Turnon(flat_stove): the knob's hinge (about z, at the button body) at 0.5 rad or more.
        # Its grip is a bar 9 cm long along x and 2.4 cm wide over the hinge: grasp it across
        # its width at the hinge and turn the gripper 0.9 rad about z
        knob = np.asarray(p.get("body:flat_stove_1_button", _body(p, "flat_stove_1")),
                          np.float64)
        q0 = float(p.get("joint:flat_stove_1_button", 0.0))
        at = knob + np.array([0.0, 0.0, 0.03])
        up = at + np.array([0.0, 0.0, 0.1])
        yaw0, yaw1 = np.array([0.0, 0.0, q0]), np.array([0.0, 0.0, q0 + 0.9])
        return [(up, GRIP_OPEN, 0, yaw0), (at, GRIP_OPEN, 0, yaw0), (at, GRIP_CLOSE, 12, yaw0),
                (at, GRIP_CLOSE, 10, yaw1), (at, GRIP_OPEN, 8, yaw1), (up, GRIP_OPEN, 0, yaw1)]
    if task == 8:
        return _pick_place_retry(p, BOWL, plate, grasp_dz=0.01, grasp_dxy=rim, place_dz=0.08)
    if task == 9:
        # On(bottle, wine_rack_1_top_region): the bottle's base in a slanted slot just above the
        # rack's top front bar (the site's box, tilted with the rack). The bottle is 16 cm tall,
        # its neck (1 cm wide) from 5 to 16 cm: grasped lower, the neck runs into the palm; it
        # is held by the neck 10.5 cm up and set down with its base 1 cm above the site
        return _pick_place(bottle, _site(p, "wine_rack_1_top_region"), grasp_dz=0.105,
                           place_dz=0.115, lift=0.25, approach=0.2)
    return []


def _rotvec_to_mat(v: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(v))
    if th < 1e-12:
        return np.eye(3)
    k = np.asarray(v, np.float64) / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


def _mat_to_rotvec(r: np.ndarray) -> np.ndarray:
    c = np.clip((np.trace(r) - 1) / 2, -1.0, 1.0)
    th = float(np.arccos(c))
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if th < 1e-9:
        return 0.5 * w
    if np.pi - th < 1e-4:  # half a turn: the axis from the symmetric part
        k = np.sqrt(np.clip((np.diag(r) + 1) / 2, 0, None))
        k = k * np.where(w >= 0, 1.0, -1.0)
        return th * k / max(np.linalg.norm(k), 1e-12)
    return th * w / (2 * np.sin(th))


class LiberoScripted(CollectPolicy):
    """Waypoints from the object poses at the episode's start, a proportional controller on the
    eef position (and, for waypoints that name one, on the eef orientation), AR(1) noise
    (``noise`` in action units, correlation ``rho``) on the translation, and a gripper command
    per waypoint. ``done`` after the last waypoint (then it holds still)."""

    name = "scripted"

    def __init__(self, noise: float = 0.1, rho: float = 0.8, gain: float = 12.0,
                 tolerance: float = 0.012, patience: int = 60, rot_gain: float = 1.0,
                 rot_tolerance: float = 0.08):
        self.noise, self.rho, self.gain, self.tol = noise, rho, gain, tolerance
        self.patience = patience
        """Steps after which a waypoint that cannot be reached (a push blocked by its object,
        the arm at its reach) is given up for the next one."""
        self.rot_gain, self.rot_tol = rot_gain, rot_tolerance

    def reset(self, env: LiberoGoal, rng: np.random.Generator) -> None:
        p = env.poses()
        self.plan = task_waypoints(env.task, p)
        self.k, self.held, self.eps, self.spent = 0, 0, np.zeros(3), 0
        self.eef = np.asarray(p["eef"])
        self.r0 = _rotvec_to_mat(np.asarray(env.proprio()[3:6], np.float64))
        self.r_target = None

    @property
    def done(self) -> bool:
        return self.k >= len(self.plan)

    def _next(self) -> None:
        self.k, self.held, self.spent = self.k + 1, 0, 0

    def __call__(self, env: LiberoGoal, rng: np.random.Generator) -> np.ndarray:
        a = np.zeros(7, np.float32)
        while not self.done and callable(self.plan[self.k]):  # a stage planned only now
            self.plan[self.k:self.k + 1] = list(self.plan[self.k](env.poses()))
        if self.done:
            a[6] = self.plan[-1][1] if self.plan else GRIP_OPEN
            return a
        pro = env.proprio().astype(np.float64)
        eef = pro[:3]
        target, grip, hold = self.plan[self.k][:3]
        if len(self.plan[self.k]) > 3:
            self.r_target = _rotvec_to_mat(self.plan[self.k][3]) @ self.r0
        rot_err = np.zeros(3)
        if self.r_target is not None:
            rot_err = _mat_to_rotvec(self.r_target @ _rotvec_to_mat(pro[3:6]).T)
        err = target - eef
        self.spent += 1
        at = np.linalg.norm(err) < self.tol and np.linalg.norm(rot_err) < self.rot_tol
        if self.spent > self.patience + hold:
            self._next()
        elif at:
            self.held += 1
            if self.held >= max(1, hold):
                self._next()
        elif hold and (self.held or np.linalg.norm(err) < 3 * self.tol):
            self.held += 1  # a gripper wait counts even if the arm drifts or is held off a bit
            if self.held >= hold:
                self._next()
        self.eps = self.rho * self.eps + np.sqrt(1 - self.rho ** 2) * rng.normal(0, self.noise, 3)
        a[:3] = np.clip(self.gain * err + self.eps, -1.0, 1.0)
        if self.r_target is not None:
            a[3:6] = np.clip(self.rot_gain * rot_err, -0.6, 0.6)
        a[6] = grip
        return a
