"""Where a study lives.

- Default, no server: an Optuna :class:`~optuna.storages.JournalStorage` with a file backend at
  ``<runs>/sweeps/<key>/journal.log``. The journal is an append-only log with a file lock, so
  several worker processes of one machine (or of several, on a shared filesystem) can use it.
- ``--storage URL``: an RDB (``postgresql://``, ``mysql://``, ``sqlite:///``) so that workers on
  many machines share one study; Optuna's heartbeat marks a trial of a dead worker FAIL after
  GRACE_S seconds and re-queues it (RetryHeartbeatStaleTrialCallback, formerly
  RetryFailedTrialCallback), wherever the worker ran.
- ``--storage PATH`` (no ``://``): a journal file at that path.

The study *key* is ``<study>-<preset>``, plus a short hash when the envs or ``--set`` overrides
differ from the study's defaults (a different objective is a different study).
"""

from __future__ import annotations

import os
from pathlib import Path

from harness.config import ConfigError
from harness.runs import suffixed

RDB_SCHEMES = ("postgresql", "mysql", "sqlite")
DRIVER_HINTS = {
    "psycopg": "pip install 'psycopg[binary]', or use postgresql+psycopg2://... with "
               "psycopg2-binary (the [postgres] extra)",
    "psycopg2": "pip install psycopg2-binary (the [postgres] extra)",
    "MySQLdb": "pip install mysqlclient, or pip install pymysql and use mysql+pymysql://...",
    "pymysql": "pip install pymysql",
}
"""The driver SQLAlchemy imports for a URL -> how to get it."""
HEARTBEAT_S = 60
"""RDB heartbeat interval: a RUNNING trial without a heartbeat for GRACE_S is marked FAIL."""
GRACE_S = 180
MAX_RETRY = 2
"""Times a trial lost with its worker is queued again by the retry callback (a grid point
without a finished trial is queued again by every new ``harness sweep`` anyway)."""
JOURNAL = "journal.log"


class StorageError(ConfigError):
    """A storage URL that cannot be opened (unknown scheme, missing driver)."""


def study_key(study: str, preset: str, envs: tuple[str, ...] | list[str],
              default_envs: tuple[str, ...] | list[str], overrides: list[str] | tuple = (),
              method: str = "") -> str:
    """``<study>-<preset>``, with a hash suffix for non-default envs, any overrides or another
    method than the study's (``method``: the one given, "" when it is the study's)."""
    key = f"{study}-{preset}"
    extra = {}
    if method:
        extra["method"] = method
    if tuple(envs) != tuple(default_envs):
        extra["envs"] = list(envs)
    if overrides:
        extra["overrides"] = list(overrides)
    return suffixed(key, extra)


def sweep_dir(runs: Path, key: str) -> Path:
    """``<runs>/sweeps/<key>``: the journal (default storage), trial tables, locks."""
    return Path(runs) / "sweeps" / key


def journal_path(runs: Path, key: str) -> Path:
    return sweep_dir(runs, key) / JOURNAL


def _scheme(url: str) -> str:
    return url.split("://", 1)[0].split("+", 1)[0].lower()


def resolve(url: str | None, runs: Path, key: str) -> str:
    """The storage spec workers open: an RDB URL as given, else a journal file path."""
    if url is None:
        path = journal_path(runs, key)
    elif "://" in url:
        if _scheme(url) not in RDB_SCHEMES:
            raise StorageError(f"unsupported storage URL {url!r}: use postgresql://, mysql://, "
                               f"sqlite:/// or a journal file path")
        return url
    else:
        path = Path(url)
    path.parent.mkdir(parents=True, exist_ok=True)
    return str(path.resolve())


def is_rdb(spec: str) -> bool:
    return "://" in spec


def retry_callback():
    """Optuna's callback that queues a lost trial again (same params, ``failed_trial`` and
    ``retry_history`` in its system attrs): the RDB storage calls it for heartbeat-stale
    trials, the sweep itself for journal trials whose worker died."""
    import warnings

    import optuna

    st = optuna.storages
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        if hasattr(st, "RetryHeartbeatStaleTrialCallback"):  # optuna >= 4.9
            return st.RetryHeartbeatStaleTrialCallback(max_retry=MAX_RETRY)
        return st.RetryFailedTrialCallback(max_retry=MAX_RETRY)


def open_storage(spec: str, heartbeat: tuple[int, int] = (HEARTBEAT_S, GRACE_S)):
    """An Optuna storage for ``spec`` (see :func:`resolve`); an RDB gets a heartbeat every
    ``heartbeat[0]`` s, a trial without one for ``heartbeat[1]`` s is stale (FAIL, queued
    again by :func:`retry_callback`)."""
    import warnings

    import optuna
    from optuna.storages.journal import JournalFileBackend, JournalStorage

    if not is_rdb(spec):
        return JournalStorage(JournalFileBackend(spec))
    st = optuna.storages
    try:
        with warnings.catch_warnings():  # the heartbeat and its callback are marked experimental
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            cb = retry_callback()
            retry = {"heartbeat_stale_trial_callback": cb} \
                if hasattr(st, "RetryHeartbeatStaleTrialCallback") \
                else {"failed_trial_callback": cb}
            sqlite = _scheme(spec) == "sqlite"
            kw = {"engine_kwargs": {"connect_args": {"timeout": 60}}} if sqlite else {}
            interval, grace = (int(x) for x in heartbeat)
            storage = st.RDBStorage(spec, heartbeat_interval=interval, grace_period=grace,
                                    **retry, **kw)
            if sqlite:
                _serialize_sqlite(storage.engine)
            return storage
    except ImportError as e:  # optuna re-raises the driver's ModuleNotFoundError as ImportError
        missing = getattr(e.__cause__, "name", None) or getattr(e, "name", None) or "?"
        hint = DRIVER_HINTS.get(missing, f"pip install {missing}")
        raise StorageError(f"storage {redact(spec)} needs the database driver module "
                           f"{missing!r}: {hint}") from e
    except Exception as e:  # sqlalchemy.exc.OperationalError / ArgumentError and kin
        if type(e).__module__.startswith("sqlalchemy"):
            raise StorageError(f"cannot open storage {redact(spec)}: "
                               f"{str(e).splitlines()[0]}") from e
        raise


def _serialize_sqlite(engine) -> None:
    """Make every SQLite transaction take the write lock when it begins (``BEGIN IMMEDIATE``,
    the SQLAlchemy pysqlite recipe). Without it, two workers can both read a WAITING trial
    before either marks it RUNNING (no ``SELECT ... FOR UPDATE`` in SQLite) and run it twice."""
    from sqlalchemy import event

    @event.listens_for(engine, "connect")
    def _connect(dbapi_connection, _record):
        dbapi_connection.isolation_level = None  # pysqlite emits no BEGIN of its own

    @event.listens_for(engine, "begin")
    def _begin(conn):
        conn.exec_driver_sql("BEGIN IMMEDIATE")

    engine.dispose()  # pooled connections were opened before the listeners


def redact(spec: str) -> str:
    """The URL without its password (for messages)."""
    if "://" not in spec or "@" not in spec:
        return spec
    head, tail = spec.split("://", 1)
    cred, host = tail.rsplit("@", 1)
    user = cred.split(":", 1)[0]
    return f"{head}://{user}:***@{host}" if ":" in cred else spec


def dashboard_command(spec: str) -> str:
    """The command that watches this storage live."""
    if is_rdb(spec):
        return f"optuna-dashboard {redact(spec)}"
    rel = os.path.relpath(spec)
    return f"optuna-dashboard {spec if rel.startswith('..') else rel}"
