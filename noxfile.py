"""nox sessions: ``tests`` (default), ``lint``, ``sweep`` (the default study at the quick preset).

Each session installs the package with the constraints file that pins the CPU torch wheel.
"""

import os

import nox

nox.options.sessions = ["tests"]
os.environ.setdefault("MUJOCO_GL", "egl")
INSTALL = ["-c", "constraints.txt", "-e", ".[dev]"]


@nox.session(reuse_venv=True)
def tests(session):
    session.install(*INSTALL)
    session.run("pytest", "-q", *session.posargs, env={"MUJOCO_GL": "egl"})


@nox.session(reuse_venv=True)
def lint(session):
    session.install("ruff")
    session.run("ruff", "check", ".")


@nox.session(reuse_venv=True)
def sweep(session):
    session.install(*INSTALL)
    session.run("harness", "sweep", "--preset", "quick", *session.posargs,
                env={"MUJOCO_GL": "egl"})
