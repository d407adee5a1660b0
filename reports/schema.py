"""The results contract: what a results folder's ``meta.json`` and rows hold.

The harness writes it (``harness.experiments.run``, for every experiment) through
:func:`results_meta`, and the report reads it (``reports.results.read``) through
:func:`parse_meta` and :func:`missing_columns`: one schema version, one definition, no guessing
on either side. A ``meta.json`` that does not parse, or rows without the columns their stage
promises, make the results folder unusable with a one-line reason (the report lists it).

This module imports pydantic and nothing of ours (``reports`` needs no torch, and the harness
may import it: it is the layer both sides agree on).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

SCHEMA_VERSION = 3
"""The version of ``meta.json`` written and read; a reader refuses any other (version 2 added
``table``, version 3 ``checksums``; an older folder is rebuilt from its cached cells by rerunning
its experiment)."""

TABLE_KINDS = ("table1", "table2", "table3", "closeloop", "probes", "scaling", "tagged")
"""The tables the report draws (``reports.tables.TABLES``): the experiment spec names its kind,
so the report never dispatches on experiment names."""

EVAL_COLUMNS = ("env", "method", "train_seed", "eval_seed", "episode", "success", "hard",
                "preset", "cell", "tag", "config_hash", "git_commit", "device")
"""The columns every evaluation row has (``episodes.parquet``): the cell, the seeds, the outcome,
whether the goal is hard, and the provenance of the stage that produced it. Protocol columns
(``h``, ``goal_offset``, ``budget``, ...) and the per-part errors (``err_*``) depend on the
experiment and the env."""

PROBE_COLUMNS = ("env", "method", "train_seed", "preset", "cell", "tag", "config_hash",
                 "git_commit", "device")
"""The columns every probe row has (``probes.parquet``)."""

ROW_COLUMNS = {"eval": EVAL_COLUMNS, "probe": PROBE_COLUMNS}


class SchemaError(ValueError):
    """A ``meta.json`` that does not follow this schema; the message is one line."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class CellMeta(_Strict):
    """One cell of a results folder: an (env, method, training seed, tag) and its artifacts."""

    env: str
    method: str
    seed: int
    tag: str = ""
    artifact: str
    """The cell's eval or probe folder, relative to the runs folder."""
    strip: str | None = None
    """Its strip image (an episode, or the decoded probe), relative to the results folder."""
    failure_strip: str | None = None
    """Its typical failures (start, end, goal), relative to the results folder."""
    dataset: str
    """Its dataset folder, relative to the runs folder (a key of ``ResultsMeta.datasets``)."""
    config: dict[str, Any]
    """The resolved config of the cell."""
    model: dict[str, Any] | None = None
    """The trained model: its folder, steps, wall time and final validation metrics."""


class ResultsMeta(_Strict):
    """A results folder's ``meta.json``."""

    schema_version: Literal[3] = SCHEMA_VERSION
    experiment: str
    description: str = ""
    table: Literal[TABLE_KINDS]  # type: ignore[valid-type]
    """The kind of table its rows make (:data:`TABLE_KINDS`; ``tagged``: one column per tag)."""
    preset: str
    stage: Literal["eval", "probe"]
    rows: str
    """The rows file in the folder (``episodes.parquet`` or ``probes.parquet``)."""
    envs: list[str]
    methods: list[str]
    seeds: list[int]
    """The training seeds."""
    tags: dict[str, list[str]] = Field(default_factory=lambda: {"": []})
    """Each tag of the experiment and the overrides it adds (``""``: none)."""
    overrides: list[str] = Field(default_factory=list)
    protocol: dict[str, Any]
    """The evaluation protocol as run (a key's list when cells differ)."""
    cells: dict[str, CellMeta]
    datasets: dict[str, dict[str, Any]] = Field(default_factory=dict)
    """Per dataset folder: its size, policy and provenance block."""
    failures: dict[str, str] = Field(default_factory=dict)
    """The jobs that failed, label -> reason."""
    wall_s: float
    created: str
    comparability: str | None = None
    """Why the rows are not comparable to the published ones, when they are not (Table 2)."""
    demo_success: list[dict[str, Any]] = Field(default_factory=list)
    """Table 2: the scripted demonstrations' success per task."""
    checksums: dict[str, str]
    """The sha256 of the rows file and of each strip (paths relative to the folder), written
    with them; the reader checks them (``reports.results.read``)."""
    stage_wall_s: dict[str, float] = Field(default_factory=dict)
    """Table 2: the wall time of each stage."""


def results_meta(**fields) -> dict:
    """The ``meta.json`` of a results folder as plain JSON values, checked against the schema
    (a writer's mistake fails here, not in the report)."""
    return ResultsMeta(**fields).model_dump(mode="json")


def parse_meta(obj: Any) -> ResultsMeta:
    """A ``meta.json``'s content as :class:`ResultsMeta`; :class:`SchemaError` (one line: the
    version, or the first field that does not fit) when it does not follow the schema."""
    if not isinstance(obj, dict):
        raise SchemaError(f"meta.json holds {type(obj).__name__}, not an object")
    version = obj.get("schema_version")
    if version != SCHEMA_VERSION:
        raise SchemaError(f"meta.json schema version {version!r}; this report reads version "
                          f"{SCHEMA_VERSION} (rerun its experiment: finished stages are reused)")
    try:
        return ResultsMeta.model_validate(obj)
    except ValidationError as e:
        err = e.errors()[0]
        where = ".".join(str(p) for p in err["loc"]) or "meta.json"
        raise SchemaError(f"meta.json does not follow the results schema: {where}: "
                          f"{err['msg']} ({e.error_count()} error(s))") from None


def missing_columns(columns, stage: str) -> list[str]:
    """The columns a stage's rows promise (:data:`ROW_COLUMNS`) that ``columns`` lacks."""
    have = set(columns)
    return [c for c in ROW_COLUMNS.get(stage, ()) if c not in have]
