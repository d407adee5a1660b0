"""A stage's rows on disk, checksummed: the rows file of an eval or probe folder and its done
status (with the file's sha256), the resumable parts of a stage (one eval seed, one task) with a
checksum beside each, and the readers that check them.

A later stage, the results gatherer, the sweeps and the rehearsal read rows through
:func:`read_rows`, so a rows file modified after it was written is one line
(``envs.files.ChecksumMismatch``), never a silently different table.
"""

from __future__ import annotations

from pathlib import Path

from envs.files import (
    atomic_write_text,
    read_json,
    read_parquet,
    sha256_file,
    verify,
    write_json,
    write_parquet,
)

ROWS = {"eval": "episodes.parquet", "probe": "probes.parquet"}
"""The rows file of an evaluation and of a probe folder."""


IMAGES = ("strip.png", "failures.png", "decode.png")
"""The images a stage folder may hold, which the results gatherer copies into the report."""
RECORDED = (*IMAGES, "config.json")
"""The files beside a stage's rows whose checksums its done status records (the images, and
the config the cell ran with)."""


def finish_rows(folder: Path, kind: str, df, parts=(), **status) -> None:
    """Write a stage's rows and then its done status with their checksum (what
    :func:`read_rows` checks) and those of the folder's images (what :func:`recorded` checks);
    then remove the resumable ``parts`` the rows were built from (nothing reads them again, so
    none is left to go stale)."""
    folder = Path(folder)
    sha = write_parquet(df, folder / ROWS[kind])
    images = {n: sha256_file(folder / n) for n in RECORDED if (folder / n).is_file()}
    write_json(folder / "status.json", {"state": "done", **status, "sha256": sha,
                                        "images": images})
    for part in parts:
        part = Path(part)
        for p in (part, part.with_name(part.name + ".sha256")):
            p.unlink(missing_ok=True)


def recorded(folder: Path, name: str) -> Path | None:
    """A finished stage folder's image or other recorded file ``name``, verified against the
    checksum its stage recorded (a mismatch, or a recorded file gone, is one line); None when
    the stage recorded none. Folders finished before these checksums were recorded are taken as
    they are."""
    folder = Path(folder)
    status = read_json(folder / "status.json", {}) or {}
    sums = status.get("images")
    path = folder / name
    if not isinstance(sums, dict):  # an older harness's folder
        return path if path.is_file() else None
    if name not in sums:
        return None
    verify(path, sums[name], f"delete {folder} and run the same command again to build it anew")
    return path


def read_rows(kind: str, folder: Path):
    """The rows of a finished eval or probe folder, verified against the checksum its stage
    recorded (a mismatch is one line, :class:`envs.files.ChecksumMismatch`). Rows written
    before checksums were recorded are taken once and their checksum recorded then."""
    folder = Path(folder)
    status = read_json(folder / "status.json", {}) or {}
    path = folder / ROWS[kind]
    if "sha256" not in status and path.is_file():  # an older harness's folder: adopted
        status["sha256"] = sha256_file(path)
        write_json(folder / "status.json", status)
    return read_parquet(path, status.get("sha256"), f"delete {folder} and run the same "
                        "command again to build it anew")


def write_part(df, path: Path) -> None:
    """A resumable stage's part (one eval seed, one task) with its checksum beside it."""
    sha = write_parquet(df, path)
    atomic_write_text(path.with_name(path.name + ".sha256"), sha)


def read_part(path: Path):
    """A part an interrupted run wrote, or None when it is missing or does not match its
    checksum (then it is removed, and built again)."""
    import pandas as pd

    side = path.with_name(path.name + ".sha256")
    try:
        if sha256_file(path) == side.read_text().strip():
            return pd.read_parquet(path)
    except (OSError, ValueError):
        pass
    for p in (path, side):
        p.unlink(missing_ok=True)
    return None
