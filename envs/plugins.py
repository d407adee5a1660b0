"""Plug-ins: methods, envs and experiments that installed packages register through entry points.

A package declares them in its ``pyproject.toml``::

    [project.entry-points."rwm_harness.methods"]
    gcbc = "rwm_gcbc:METHOD"          # a models.methods.Method (or a list of them)
    [project.entry-points."rwm_harness.envs"]
    mygrid = "my_pkg:ENV"             # an envs.plugins.EnvPlugin
    [project.entry-points."rwm_harness.experiments"]
    mine = "my_pkg:EXPERIMENT"        # a harness.experiments.Experiment

They are read once, when the registry that holds them is imported (``envs`` for envs,
``models.methods`` for methods, ``harness.experiments`` for experiments), before any config is
built. A plug-in that fails to load (its import fails, its object is not of the right type, a
field is missing, its name is a built-in one) is left out and recorded in :data:`ERRORS` as one
line naming the package and the fix; the built-in rows still run, ``harness methods`` and
``harness envs`` show the line and exit 2, and a command that names the broken plug-in fails
with that line.

This module imports nothing heavy: entry points are strings until they are loaded, and a
plug-in's entry point should name an object in a light module (its torch code is imported when
its module class is, at training or evaluation).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from importlib.metadata import EntryPoint, entry_points

GROUPS = {"methods": "rwm_harness.methods", "envs": "rwm_harness.envs",
          "experiments": "rwm_harness.experiments"}
"""The entry-point group of each kind of plug-in."""

ERRORS: list[str] = []
"""One line per plug-in that could not be loaded (package, what is wrong, the fix)."""
FAILED: dict[str, str] = {}
"""The entry-point name of each plug-in that could not be loaded -> its line of ERRORS (a
command that names it fails with that line)."""


@dataclass(frozen=True)
class EnvPlugin:
    """What the protocol needs of an outside env: its class, which keeps the contract of
    ``envs.base.GoalEnv`` (``spec_info``: action, state and probe-state sizes; the success
    parts and rule; ``is_hard_goal``; ``noop_action``), and its data-collection policies."""

    name: str
    """Short name (``--env NAME``); not a built-in one."""
    entry: str
    """``package.module:Class`` of the env (a ``GoalEnv`` subclass)."""
    policies: dict[str, str]
    """Collection policy name -> ``package.module:Class`` (``envs.base.CollectPolicy``)."""
    default_policy: str
    """The policy the presets collect with (one of ``policies``)."""
    motion: tuple[tuple[str, tuple[int, ...], str, str], ...] = ()
    """Provenance: (name, probe-state indices, ``linear`` | ``angle``, unit) of each object
    whose motion between start and goal the report shows (``envs.provenance.MOTION``)."""
    gym_id: str = ""
    """Its gymnasium id (default ``rwm-plugin/<name>-v0``)."""
    package: str = field(default="", compare=False)
    """The distribution that registered it, ``name==version`` (set when it is loaded)."""


def distribution(ep: EntryPoint) -> str:
    """``name==version`` of the package that declares an entry point (``unknown`` if none)."""
    dist = getattr(ep, "dist", None)
    if dist is None:
        return "unknown"
    return f"{dist.metadata['Name']}=={dist.version}"


def load(kind: str, check, builtin: set[str]) -> list[tuple[object, str]]:
    """Each loaded plug-in object of ``kind`` with its package, in entry-point name order.
    ``check(obj)`` returns its name or raises TypeError/ValueError saying what is wrong; a name
    in ``builtin`` (or one already loaded) is refused. Failures go to :data:`ERRORS`."""
    out: list[tuple[object, str]] = []
    seen = set(builtin)
    for ep in sorted(entry_points(group=GROUPS[kind]), key=lambda e: e.name):
        pkg = distribution(ep)
        where = f"plug-in {ep.name!r} of {pkg} ({GROUPS[kind]} = {ep.value!r})"
        try:
            obj = ep.load()
        except Exception as e:  # its import failed: the package's own error
            _fail(ep.name, f"{where}: cannot be imported ({type(e).__name__}: {e}); fix the "
                           f"package or uninstall it (pip uninstall {pkg.split('==')[0]})")
            continue
        for item in obj if isinstance(obj, (list, tuple)) else [obj]:
            try:
                name = check(item)
            except (TypeError, ValueError) as e:
                _fail(ep.name, f"{where}: {e}")
                continue
            if name in seen:  # the built-in (or first) one keeps the name and still runs
                ERRORS.append(f"{where}: the name {name!r} is taken (a built-in one or "
                              "another plug-in's); rename it in the package")
                continue
            seen.add(name)
            out.append((item, pkg))
    return out


_loading = False
_deferred: list = []


@contextlib.contextmanager
def loading_envs():
    """While the env plug-ins load (inside ``import envs``): a plug-in module that imports
    ``models.methods`` defers the method plug-ins' loading to the end of it (the same module
    may register both, and is then not yet fully imported)."""
    global _loading
    _loading = True
    try:
        yield
    finally:
        _loading = False
        while _deferred:
            _deferred.pop(0)()


def when_envs_loaded(fn) -> None:
    """Call ``fn`` now, or once the env plug-ins have loaded if they are loading."""
    if _loading:
        _deferred.append(fn)
    else:
        fn()


def _fail(name: str, line: str) -> None:
    ERRORS.append(line)
    FAILED.setdefault(name, line)


def require(obj, cls: type, fields: tuple[str, ...]) -> None:
    """``obj`` is a ``cls`` with every one of ``fields`` set (TypeError or ValueError saying
    which is not, for :func:`load`'s line)."""
    if not isinstance(obj, cls):
        raise TypeError(f"expected {cls.__module__}.{cls.__qualname__}, got "
                        f"{type(obj).__name__}")
    lacks = [f for f in fields if not getattr(obj, f, None)]
    if lacks:
        raise ValueError(f"lacks {', '.join(lacks)}; set them in its {cls.__name__}")
