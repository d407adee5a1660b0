"""Goal-conditioned environments, their data-collection policies and the dataset format.

All env ids and collection policies are registered here, in one place, with string entry
points, so importing ``envs`` is cheap and MuJoCo is imported only when a MuJoCo env is made. A
new policy is one entry of :data:`POLICIES` (plus :data:`POLICY_FIELDS` if it reads a ``data``
field); making it an env's default is one line of :data:`DEFAULT_POLICY`.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402

from envs.config import ConfigError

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
POLICIES: dict[str, dict[str, str]] = {
    "pusht": {"expert": "envs.pusht:PushTExpertPolicy", "weak": "envs.pusht:PushTWeakPolicy"},
    "tworoom": {"expert": "envs.tworoom:TwoRoomNoisyExpert"},
    "cube": {"oracle": "envs.cube:CubeNoisyOracle"},
    "reacher": {"random": "envs.base:RandomPolicy"},
}
"""The data-collection policies of each env (``data.policy``), with string entry points."""

DEFAULT_POLICY: dict[str, str] = {
    "pusht": "expert",
    "tworoom": "expert",
    "cube": "oracle",
    "reacher": "random",
}
"""The policy the presets collect with (``make_config`` writes it into ``data.policy``)."""

POLICY_FIELDS: dict[tuple[str, str], dict[str, str]] = {
    ("pusht", "weak"): {"action_scale": "policy_scale"},
}
"""(env, policy) -> {policy keyword: the ``data`` field passed to it}; the fields a policy reads
(and so the only policy fields in its dataset's key)."""

BUILTIN_ENVS: tuple[str, ...] = tuple(ENVS)
"""The envs of the harness itself (the others come from plug-ins)."""
ENV_PACKAGES: dict[str, str] = {}
"""Plug-in env -> ``package==version`` of the package that registered it."""
ENV_MOTION: dict[str, tuple] = {}
"""Plug-in env -> its provenance motion groups (``envs.plugins.EnvPlugin.motion``)."""


def _check_env_plugin(p) -> str:
    from envs.plugins import EnvPlugin, require

    require(p, EnvPlugin, ("name", "entry", "policies", "default_policy"))
    if p.default_policy not in p.policies:
        raise ValueError(f"default_policy {p.default_policy!r} is not one of its policies "
                         f"({', '.join(p.policies)})")
    return p.name


def _register_env_plugins() -> None:
    from envs.plugins import load, loading_envs

    with loading_envs():
        plugins = load("envs", _check_env_plugin, set(ENVS) | {"libero_goal"})
    for p, pkg in plugins:
        ENVS[p.name] = p.gym_id or f"rwm-plugin/{p.name}-v0"
        _ENTRY[p.name] = p.entry
        POLICIES[p.name] = dict(p.policies)
        DEFAULT_POLICY[p.name] = p.default_policy
        ENV_PACKAGES[p.name] = pkg
        if p.motion:
            ENV_MOTION[p.name] = tuple(p.motion)



TASK_ENVS: dict[str, str] = {"libero_goal": "rwm/LiberoGoal-v0"}
"""Envs whose goal is a task id, not an image (``envs.libero``; Table 2, with its own config
``harness.config.LiberoConfig``), so no goal-image experiment picks them up; the simulator runs
in its own virtualenv (``harness libero setup``)."""
if "rwm/LiberoGoal-v0" not in gym.registry:
    gym.register(id="rwm/LiberoGoal-v0", entry_point="envs.libero:LiberoGoal",
                 disable_env_checker=True)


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


def check_policy(env: str, policy: str) -> None:
    """Raise ConfigError unless ``policy`` is one of ``env``'s collection policies."""
    valid = POLICIES[env_name(env)]
    if policy not in valid:
        raise ConfigError(f"unknown data.policy {policy!r} for {env}; choose from "
                          f"{', '.join(valid)}")


def policy_kwargs(env: str, data) -> dict:
    """The keyword arguments the policy of ``data`` (a DataConfig) takes from it."""
    fields = POLICY_FIELDS.get((env_name(env), data.policy), {})
    return {kw: getattr(data, f) for kw, f in fields.items()}


MUJOCO_ENVS = ("cube", "reacher")
"""Envs rendered by MuJoCo (``data.supersample`` applies to them)."""


def env_kwargs(env: str, data) -> dict:
    """The keyword arguments the env of ``data`` (a DataConfig) is built with: its rendering
    options (evaluation and probe renders use the dataset's, recorded in its manifest)."""
    return {"supersample": data.supersample} if data.supersample > 1 else {}


def make_policy(name: str, policy: str | None = None, **kwargs):
    """A data-collection policy of an env (default: the env's default policy), as PROTOCOL.md
    describes."""
    env = env_name(name)
    policy = DEFAULT_POLICY[env] if policy is None else policy
    check_policy(env, policy)
    return _load(POLICIES[env][policy])(**kwargs)


# last, so that a plug-in's module may import anything of ``envs`` (and what imports it)
_register_env_plugins()

for _name, _id in ENVS.items():
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_ENTRY[_name], disable_env_checker=True)
