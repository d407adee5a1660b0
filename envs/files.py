"""Atomic file writes: a reader never sees a half-written file (write to a temporary name in the
same folder, flush it to disk, then rename). Every package writes its artifacts through these.

Temporary names are unique (pid and a random token), so two processes never touch each other's
temporary files. A write that fails removes its temporary file; a full disk is a
:class:`DiskFull` naming the file that could not be written.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import secrets
from pathlib import Path

TMP_MARK = ".tmp-"
"""Every temporary name contains this (``remove_temporaries`` finds them by it)."""


class ArtifactError(RuntimeError):
    """An artifact (dataset, checkpoint, run folder) that cannot be read or trusted; the message
    names the file and says what to do."""


class DiskFull(RuntimeError):
    """No space left on the device while writing an artifact (the message names the file)."""


def is_disk_full(e: BaseException | None) -> bool:
    """Is ``e`` (or an exception it was raised from) a full disk or an exceeded quota?"""
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, DiskFull):
            return True
        if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        text = str(e)
        if "No space left on device" in text or "errno 28]" in text.lower():
            return True
        e = e.__cause__ or e.__context__
    return False


def disk_full(path: str | Path) -> DiskFull:
    return DiskFull(f"no space left on device while writing {path}; free some space and run "
                    "the same command again (completed work is kept)")


def tmp_path(path: Path) -> Path:
    """A unique temporary name beside ``path``."""
    return path.with_name(f"{path.name}{TMP_MARK}{os.getpid()}-{secrets.token_hex(3)}")


@contextlib.contextmanager
def writing(path: str | Path, tmp: str | Path | None = None):
    """Around the writing of ``path`` (through ``tmp``): on any failure remove ``tmp``; turn a
    full disk into :class:`DiskFull` naming ``path``."""
    try:
        yield
    except BaseException as e:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        if isinstance(e, Exception) and not isinstance(e, DiskFull) and is_disk_full(e):
            raise disk_full(path) from e
        raise


def _write_file(f, data) -> None:
    """Write ``data`` to the open binary file ``f`` (the one place artifact bytes reach a
    file; tests patch it to simulate a full disk)."""
    f.write(data)


def atomic_write_bytes(path: str | Path, data) -> None:
    """Write ``data`` (bytes or a buffer) to ``path`` atomically and durably."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(path)
    with writing(path, tmp):
        with open(tmp, "wb") as f:
            _write_file(f, data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def write_json(path: Path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, default=str))


def read_json(path: Path, default=None):
    """The parsed file, or ``default`` when it is missing or unreadable."""
    try:
        return json.loads(Path(path).read_text())
    except (FileNotFoundError, NotADirectoryError, json.JSONDecodeError, UnicodeDecodeError):
        return default


def write_parquet(df, path: Path) -> None:
    """A pandas DataFrame to ``path`` (without its index)."""
    buf = io.BytesIO()
    df.to_parquet(buf, index=False)
    atomic_write_bytes(path, buf.getbuffer())


def remove_temporaries(folder: str | Path) -> list[Path]:
    """Delete the temporary files left in ``folder`` by killed writers (call it only while
    holding the lock of the artifact that owns the folder); return what was removed."""
    removed = []
    folder = Path(folder)
    if not folder.is_dir():
        return removed
    for p in folder.iterdir():
        if ".tmp" in p.name and p.is_file():
            with contextlib.suppress(OSError):
                p.unlink()
                removed.append(p)
    return removed
