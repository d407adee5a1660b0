"""Reading result folders: the only way ``reports`` learns what ran.

A results folder (written by ``harness run``) holds its rows (``meta["rows"]``:
``episodes.parquet`` or ``probes.parquet``), ``strips/`` and ``meta.json``, as
:mod:`reports.schema` defines them: ``read`` parses the meta.json with the schema (its defaults
filled in) and checks that the rows have their stage's columns; a folder that does not follow
it is listed with the reason and not used. Nothing here parses folder names or knows how the
harness names its artifacts.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from reports.schema import SchemaError, missing_columns, parse_meta

PRESET_ORDER = ("paper", "quick", "smoke")
"""The pixel presets, best first."""
STATE_PRESET = "state"
"""The preset of the state track (the methods on the true state, meta.json ``"preset"``)."""
TRACKS = ("pixels", "state")
TRACK_LABEL = {"pixels": "Pixels", "state": "State"}


@dataclass
class ResultSet:
    """One results folder: its meta.json and its rows."""

    path: Path
    meta: dict = field(default_factory=dict)
    df: pd.DataFrame | None = None
    error: str = ""

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def experiment(self) -> str:
        return str(self.meta.get("experiment", "?"))

    @property
    def preset(self) -> str:
        return str(self.meta.get("preset", "?"))

    @property
    def usable(self) -> bool:
        return self.df is not None and len(self.df) > 0

    @property
    def cells(self) -> dict[str, dict]:
        return self.meta.get("cells") or {}

    def strip_of(self, cell: str, kind: str = "strip") -> Path | None:
        """The strip image of a cell (``kind``: ``strip``, or ``failure_strip``: its typical
        failures), if it has one."""
        rel = self.cells.get(cell, {}).get(kind)
        return self.path / rel if rel else None


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(1 << 22):
            h.update(block)
    return h.hexdigest()


def _checksum_error(folder: Path, checksums: dict[str, str]) -> str:
    """The first file of a results folder that is missing or not what its writer recorded
    (its rows file, its strips), as one line; "" when every one checks."""
    for name, sha in checksums.items():
        path = folder / name
        if not path.is_file():
            return f"{name} is missing (meta.json records it)"
        if _sha256(path) != sha:
            return (f"{name} does not match the checksum in meta.json (modified or damaged "
                    "since it was written)")
    return ""


def read(folder: Path) -> ResultSet:
    """A results folder; a missing, unreadable or foreign meta.json or rows file is recorded in
    ``error`` rather than raised."""
    rs = ResultSet(Path(folder))
    try:
        rs.meta = json.loads((rs.path / "meta.json").read_text())
    except FileNotFoundError:
        rs.error = "no meta.json"
        return rs
    except (OSError, json.JSONDecodeError) as e:
        rs.error = f"meta.json unreadable: {e}"
        return rs
    try:
        rs.meta = parse_meta(rs.meta).model_dump(mode="json")
    except SchemaError as e:  # another shape (a list, a number, fields off the schema)
        rs.error = str(e)
        rs.meta = {}  # nothing of it is used, not even to rank the folder
        return rs
    bad = _checksum_error(rs.path, rs.meta["checksums"])
    if bad:
        rs.error = bad
        return rs
    rows = rs.path / rs.meta["rows"]
    if rows.exists():
        try:
            df = pd.read_parquet(rows)
        except Exception as e:  # a corrupt file is reported, not raised
            rs.error = f"{rows.name} unreadable: {type(e).__name__}: {e}"
            return rs
        missing = missing_columns(df.columns, rs.meta["stage"]) if len(df) else []
        if missing:
            rs.error = f"{rows.name} lacks the columns {', '.join(missing)} of its stage"
            return rs
        rs.df = df
    return rs


def track_of(rs: ResultSet) -> str:
    """``state`` for the state preset's results, ``pixels`` for every other preset's."""
    return "state" if rs.preset == STATE_PRESET else "pixels"


def _rank(rs: ResultSet) -> tuple:
    """Best preset first; within a preset and experiment, the run that covers most (methods,
    then training seeds): the full run, then one restricted to fewer seeds (it still orders
    every method), then one restricted to fewer methods; then by name."""
    p = rs.preset
    order = (*PRESET_ORDER, STATE_PRESET)
    methods = len(rs.meta.get("methods") or ())
    seeds = len(rs.meta.get("seeds") or ())
    return (order.index(p) if p in order else len(order), p, -methods, -seeds, rs.name)


def find(runs: Path) -> list[ResultSet]:
    """Every results folder of a runs folder, best preset first (paper, quick, smoke, then the
    state track's, then others); within one, the run covering most methods, then most training
    seeds (the full run first)."""
    root = Path(runs) / "results"
    if not root.is_dir():
        return []
    found = [read(d) for d in sorted(root.iterdir()) if d.is_dir()]
    return sorted(found, key=_rank)


def tracks(found: list[ResultSet]) -> dict[str, dict[str, ResultSet]]:
    """Per track (``pixels``, ``state``) that has usable results, per experiment the result set
    its ledger and its Table 1 read: the first usable one in ``find``'s order (the best pixel
    preset; a full run before a restricted one)."""
    out: dict[str, dict[str, ResultSet]] = {}
    for rs in found:
        if rs.usable:
            out.setdefault(track_of(rs), {}).setdefault(rs.experiment, rs)
    return {t: out[t] for t in TRACKS if t in out}


def _protocol_key(rs: ResultSet) -> dict:
    """A results folder's protocol without its training seeds (what rows must share to be
    compared in one ledger)."""
    return {k: v for k, v in rs.meta["protocol"].items() if k != "train_seeds"}


def ledger_rows(found: list[ResultSet], primary: ResultSet) -> tuple[pd.DataFrame, list[str]]:
    """The rows a ledger reads for ``primary``'s experiment: its own, plus the (env, method)
    cells it lacks from the other usable folders of the same experiment, preset and protocol
    (a method run on its own, such as ``--method gcidm``); and the names of the folders read."""
    frames, names = [primary.df], [primary.name]
    have = set(zip(primary.df["env"], primary.df["method"]))
    for rs in found:
        if (rs is primary or not rs.usable or rs.experiment != primary.experiment
                or rs.preset != primary.preset or _protocol_key(rs) != _protocol_key(primary)):
            continue
        pairs = set(zip(rs.df["env"], rs.df["method"])) - have
        if not pairs:
            continue
        keep = [(e, m) in pairs for e, m in zip(rs.df["env"], rs.df["method"])]
        frames.append(rs.df[keep])
        names.append(rs.name)
        have |= pairs
    return pd.concat(frames, ignore_index=True), names
