"""nox sessions: ``tests`` (default), ``faults`` (the fault-injection tests), ``lint``, ``sweep``
(the default study at the quick preset).

Each session installs the package with the constraints file that pins the CPU torch wheel.
SIGTERM (``timeout``, Slurm, container runtimes) stops nox like Ctrl-C: it passes the stop on to
the command it runs (``harness sweep`` then stops its workers and keeps what is finished).
"""

import signal

import nox

nox.options.sessions = ["tests"]
INSTALL = ["-c", "constraints.txt", "-e", ".[dev]"]


def _sigterm_as_interrupt(signum, frame):
    raise KeyboardInterrupt


signal.signal(signal.SIGTERM, _sigterm_as_interrupt)


def _install(session, *args):
    """``session.install``, except with ``nox --no-venv`` (the environment in use)."""
    if session.venv_backend != "none":
        session.install(*args)


@nox.session(reuse_venv=True)
def tests(session):
    _install(session, *INSTALL)
    session.run("pytest", "-q", *session.posargs)


@nox.session(reuse_venv=True)
def faults(session):
    """Killed workers, SIGTERM, two sweep workers on PostgreSQL ($RWM_TEST_PG_URL, else skipped)."""
    _install(session, "-c", "constraints.txt", "-e", ".[dev,postgres]")
    session.run("pytest", "-q", "-rs", "-m", "faults", *session.posargs)


@nox.session(reuse_venv=True)
def lint(session):
    session.install("ruff")
    session.run("ruff", "check", ".")


@nox.session(reuse_venv=True)
def sweep(session):
    _install(session, *INSTALL)
    # on an interrupt nox waits a second for the command (which may have had the signal too),
    # then sends it SIGTERM and gives it the time to stop its workers (sweeps.worker.STOP_GRACE_S)
    session.run("harness", "sweep", "--preset", "quick", *session.posargs,
                interrupt_timeout=1.0, terminate_timeout=20.0)
