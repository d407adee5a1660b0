"""Goal-conditioned environments, their data-collection policies and the dataset format.

All ids are registered here, in one place, with string entry points, so importing ``envs`` is
cheap and MuJoCo is imported only when a MuJoCo env is made.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402

ENVS: dict[str, str] = {
    "pusht": "rwm/PushT-v0",
    "tworoom": "rwm/TwoRoom-v0",
    "cube": "rwm/Cube-v0",
    "reacher": "rwm/Reacher-v0",
}
"""Short CLI name -> namespaced gymnasium id."""

_ENTRY = {
    "pusht": "envs.pusht:PushT",
    "tworoom": "envs.tworoom:TwoRoom",
    "cube": "envs.cube:Cube",
    "reacher": "envs.reacher:Reacher",
}
_POLICY = {
    "pusht": "envs.pusht:PushTWeakPolicy",
    "tworoom": "envs.tworoom:TwoRoomNoisyExpert",
    "cube": "envs.cube:CubeNoisyOracle",
    "reacher": "envs.base:RandomPolicy",
}

for _name, _id in ENVS.items():
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_ENTRY[_name], disable_env_checker=True)


def env_name(name_or_id: str) -> str:
    """Normalise a short name or a gymnasium id to the short name; raise ValueError if unknown."""
    if name_or_id in ENVS:
        return name_or_id
    for short, eid in ENVS.items():
        if eid == name_or_id:
            return short
    raise ValueError(f"unknown env {name_or_id!r}; choose from {', '.join(ENVS)}")


def _load(path: str):
    import importlib

    mod, attr = path.split(":")
    return getattr(importlib.import_module(mod), attr)


def env_class(name: str):
    return _load(_ENTRY[env_name(name)])


def env_spec(name: str):
    """The static ``EnvSpec`` of an env (dimensions, names), without building a simulator."""
    return env_class(name).spec_info


def make_env(name: str, resolution: int = 64, **kwargs):
    """Build an env by short name or id (unwrapped: no time limit, the harness counts steps)."""
    return env_class(name)(resolution=resolution, **kwargs)


def make_policy(name: str, **kwargs):
    """The data-collection policy of an env, as PROTOCOL.md describes."""
    return _load(_POLICY[env_name(name)])(**kwargs)
