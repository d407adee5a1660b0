"""Atomic file writes: a reader never sees a half-written file (write to a temporary name in the
same folder, flush it to disk, then rename). Every package writes its artifacts through these.

Temporary names are unique (pid and a random token), so two processes never touch each other's
temporary files. A write that fails removes its temporary file; a full disk is a
:class:`DiskFull` naming the file that could not be written.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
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


def write_parquet(df, path: Path) -> str:
    """A pandas DataFrame to ``path`` (without its index); returns the file's sha256, which
    the writer records where the readers check it (:func:`read_parquet`)."""
    buf = io.BytesIO()
    df.to_parquet(buf, index=False)
    atomic_write_bytes(path, buf.getbuffer())
    return hashlib.sha256(buf.getbuffer()).hexdigest()


def sha256_file(path: str | Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


class ChecksumMismatch(ArtifactError):
    """A file that is not what its writer recorded (modified or damaged since)."""


def verify(path: str | Path, sha256: str | None, fix: str) -> None:
    """Raise :class:`ChecksumMismatch` (one line naming the file and ``fix``) unless ``path``
    exists and has the checksum ``sha256`` its writer recorded."""
    path = Path(path)
    if not path.is_file():
        raise ChecksumMismatch(f"{path}: missing, though its writer recorded it; {fix}")
    if sha256 is None or sha256_file(path) != sha256:
        what = "has no recorded checksum" if sha256 is None else \
            "does not match the checksum recorded when it was written (modified or damaged)"
        raise ChecksumMismatch(f"{path}: {what}; {fix}")


def read_parquet(path: str | Path, sha256: str | None, fix: str):
    """The rows of a parquet file after :func:`verify`; an unreadable one is a
    ChecksumMismatch too (one line)."""
    import pandas as pd

    verify(path, sha256, fix)
    try:
        return pd.read_parquet(path)
    except Exception as e:  # valid checksum, unreadable file: written damaged
        raise ChecksumMismatch(f"{path}: unreadable ({type(e).__name__}: {e}); {fix}") from None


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
