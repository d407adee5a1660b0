"""The trajectory dataset: Arrow IPC shards plus a manifest, read through memory maps.

Layout of a dataset folder::

    manifest.json          schema version, env id and config, policy, seed, counts, checksums
    shard-00000.arrow      Arrow IPC file, one record batch, rows = env steps
    ...

Columns: ``episode`` (int32), ``step`` (int32), ``pixels`` (fixed-size binary H*W*3, uint8 RGB),
``action`` (float32 x A), ``proprio`` (float32 x P), ``state`` (float64 x S, the full simulator
state), ``probe_state`` (float32 x Q). An episode of T env steps stores T + 1 rows: row i holds
the observation o_i and the action a_i taken from it; the last row's action is zeros and is never
used (``last`` marks it).

A dataset collected for a state encoder (``data.render=false``) has no ``pixels`` column and
its manifest says ``"frames": false``; reading its frames is an error naming the option.

The reader memory-maps the shards: pixel arrays are zero-copy views of the mapped files, the small
columns are concatenated in memory (``state`` and ``proprio``, the widest, only when first read:
training reads neither). Opening checks the manifest (schema, env, shard sizes, row counts and
sha256) so a truncated or mismatched dataset is an error, never silently used.

A dataset pickles as its folder (``__reduce__``): a DataLoader worker or a stage process that
receives one opens the same files again and maps them, so the frames are shared through the page
cache and a worker's memory does not grow with the dataset (a spawned worker would otherwise
unpickle every mapped view as a private copy).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow as pa

from envs.files import (
    ArtifactError,
    DiskFull,
    atomic_write_bytes,
    read_json,
    sha256_file,
    write_json,
)

SCHEMA_VERSION = 1
MANIFEST = "manifest.json"


class DatasetError(ArtifactError):
    """A dataset that is missing, incomplete, corrupted, or not the one asked for."""




def episode_table(rows: dict[str, np.ndarray]) -> pa.Table:
    """Build the Arrow table of one or more episodes from numpy columns (without ``pixels``
    when ``rows`` has none: a render-free dataset)."""
    cols = {}
    if "pixels" in rows:
        pixels = np.ascontiguousarray(rows["pixels"], dtype=np.uint8)  # (N, H, W, 3)
        n = pixels.shape[0]
        width = int(np.prod(pixels.shape[1:]))
        cols["pixels"] = pa.FixedSizeBinaryArray.from_buffers(
            pa.binary(width), n, [None, pa.py_buffer(pixels.tobytes())]
        )

    def fsl(a: np.ndarray, typ) -> pa.Array:
        a = np.ascontiguousarray(a)
        return pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1), type=typ), a.shape[1])

    return pa.table(
        {
            "episode": pa.array(rows["episode"].astype(np.int32)),
            "step": pa.array(rows["step"].astype(np.int32)),
            **cols,
            "action": fsl(rows["action"].astype(np.float32), pa.float32()),
            "proprio": fsl(rows["proprio"].astype(np.float32), pa.float32()),
            "state": fsl(rows["state"].astype(np.float64), pa.float64()),
            "probe_state": fsl(rows["probe_state"].astype(np.float32), pa.float32()),
        }
    )


def write_shard(table: pa.Table, path: Path) -> dict:
    """Write one shard atomically (a unique temporary name, removed on failure); return its
    manifest entry."""
    sink = pa.BufferOutputStream()
    with pa.ipc.new_file(sink, table.schema) as w:
        w.write_table(table, max_chunksize=table.num_rows)
    data = sink.getvalue()  # pa.Buffer
    atomic_write_bytes(path, data)
    return {
        "file": path.name,
        "rows": table.num_rows,
        "episodes": int(len(np.unique(table.column("episode").to_numpy()))),
        "bytes": data.size,
        "sha256": hashlib.sha256(memoryview(data)).hexdigest(),
    }


MANIFEST_KEYS = ("schema_version", "env", "env_id", "resolution", "rows", "episodes",
                 "content_hash", "shards")
"""The keys a manifest must have (more are informative)."""
SHARD_KEYS = ("file", "rows", "bytes", "sha256")
VERIFIED = ".verified.json"
"""Beside the manifest: the shards whose checksums were verified, with their size and times
then, so that a dataset is hashed once, not on every open (a rewritten shard is hashed
again)."""
_verified_here: dict[tuple, str] = {}
"""This process's verified shards, (path, size, mtime, ctime) -> sha256 (read-only folders)."""


def _stamp(path: Path) -> tuple[int, int, int]:
    st = path.stat()
    return st.st_size, st.st_mtime_ns, st.st_ctime_ns


def _column(table: pa.Table, name: str) -> np.ndarray:
    """A numeric column of a shard as numpy ((rows,) or (rows, width)), zero-copy where Arrow
    allows it."""
    col = table.column(name).combine_chunks()
    if isinstance(col.type, pa.FixedSizeListType):
        vals = col.flatten().to_numpy(zero_copy_only=False)
        return vals.reshape(-1, col.type.list_size)
    return col.to_numpy()


def _reopen(root: str, env_id: str | None) -> TrajectoryDataset:
    return TrajectoryDataset(root, env_id=env_id, verify=False)


def content_hash(shards: list[dict]) -> str:
    """A dataset's content hash: of its shards' checksums, in order (the collectors write it)."""
    return hashlib.sha256("".join(e["sha256"] for e in shards).encode()).hexdigest()[:16]


def manifest_inconsistency(m: dict) -> str:
    """What is inconsistent in a manifest's own records ("" when nothing): its content hash
    against its shard list, a shard listed twice, its row and byte totals against the shards'."""
    shards = m["shards"]
    files = [e["file"] for e in shards]
    twice = sorted({f for f in files if files.count(f) > 1})
    if twice:
        return f"shard {twice[0]} is listed {files.count(twice[0])} times"
    sums = [e["sha256"] for e in shards]
    if len(set(sums)) != len(sums):
        return "two shard entries have the same checksum (one shard listed under two names)"
    if content_hash(shards) != m["content_hash"]:
        return "its content hash does not match its shard list"
    if sum(int(e["rows"]) for e in shards) != m["rows"]:
        return f"its rows {m['rows']} != the sum of its shards' rows"
    if "bytes" in m and sum(int(e["bytes"]) for e in shards) != m["bytes"]:
        return f"its bytes {m['bytes']} != the sum of its shards' bytes"
    return ""


class TrajectoryDataset:
    """A memory-mapped dataset folder. ``len(ds)`` is the number of rows (env steps)."""

    def __init__(self, root: str | Path, *, env_id: str | None = None, verify: bool = True):
        self.root = Path(root)
        mpath = self.root / MANIFEST
        again = f"delete {self.root} and run the same command again to collect it anew"
        if not mpath.exists():
            raise DatasetError(f"{self.root}: no {MANIFEST} (missing or incomplete dataset)")
        try:
            self.manifest = json.loads(mpath.read_text())
        except (OSError, ValueError) as e:
            raise DatasetError(f"{mpath}: unreadable manifest ({e}); {again}") from None
        m = self.manifest
        if not isinstance(m, dict):
            raise DatasetError(f"{mpath}: not a manifest (a JSON object); {again}")
        lacks = [k for k in MANIFEST_KEYS if k not in m]
        bad_shards = not isinstance(m.get("shards", []), list) or not all(
            isinstance(e, dict) and all(k in e for k in SHARD_KEYS) for e in m.get("shards", []))
        if lacks or bad_shards:
            what = f"lacks {', '.join(lacks)}" if lacks else "has malformed shard entries"
            raise DatasetError(f"{mpath}: the manifest {what}; {again}")
        if m.get("schema_version") != SCHEMA_VERSION:
            raise DatasetError(
                f"{self.root}: schema version {m.get('schema_version')} != {SCHEMA_VERSION}; "
                f"{again}"
            )
        if env_id is not None and m.get("env_id") != env_id:
            raise DatasetError(f"{self.root}: dataset is for {m.get('env_id')}, not {env_id}")
        edited = manifest_inconsistency(m)
        if edited:
            raise DatasetError(f"{mpath}: {edited} (an edited or damaged manifest); {again}")
        self._env_id_arg, self._verify_arg = env_id, verify
        self.has_frames = bool(m.get("frames", True))
        """Whether the shards hold images (False: collected with ``data.render=false``)."""
        self._pixels: list[np.ndarray] = []
        self._tables: list[pa.Table] = []
        small: dict[str, list[np.ndarray]] = {k: [] for k in ("episode", "step", "action",
                                                              "probe_state")}
        res = int(m["resolution"])
        verified = read_json(self.root / VERIFIED, {}) if verify else {}
        verified = verified if isinstance(verified, dict) else {}
        newly = False
        for entry in m["shards"]:
            path = self.root / entry["file"]
            if not path.exists():
                raise DatasetError(f"{self.root}: shard {entry['file']} is missing; {again}")
            if path.stat().st_size != entry["bytes"]:
                raise DatasetError(
                    f"{path}: size {path.stat().st_size} != {entry['bytes']} in the manifest "
                    f"(truncated or rewritten shard); {again}"
                )
            if verify:
                stamp = _stamp(path)
                known = verified.get(entry["file"])
                if (known != [*stamp, entry["sha256"]]
                        and _verified_here.get((str(path), *stamp)) != entry["sha256"]):
                    if sha256_file(path) != entry["sha256"]:
                        raise DatasetError(f"{path}: checksum mismatch (corrupted shard); "
                                           f"{again}")
                    _verified_here[(str(path), *stamp)] = entry["sha256"]
                    verified[entry["file"]] = [*stamp, entry["sha256"]]
                    newly = True
            try:
                table = pa.ipc.open_file(pa.memory_map(str(path), "r")).read_all()
                if table.num_rows != entry["rows"]:
                    raise DatasetError(f"{path}: {table.num_rows} rows != {entry['rows']}; "
                                       f"{again}")
                if self.has_frames:
                    col = table.column("pixels")
                    pix = col.chunk(0) if col.num_chunks == 1 else col.combine_chunks()
                    buf = pix.buffers()[1]
                    arr = np.frombuffer(buf, dtype=np.uint8,
                                        count=table.num_rows * res * res * 3,
                                        offset=pix.offset * res * res * 3)
                    arr.flags.writeable = False
                    self._pixels.append(arr.reshape(table.num_rows, res, res, 3))  # zero-copy
                for k in small:
                    small[k].append(_column(table, k))
                self._tables.append(table)
            except (pa.ArrowException, KeyError, ValueError, OSError) as e:
                raise DatasetError(f"{path}: not a valid shard ({type(e).__name__}: {e}); "
                                   f"{again}") from None
        if newly:  # remembered for the next open (best effort: the folder may be read-only)
            with contextlib.suppress(OSError, DiskFull):
                write_json(self.root / VERIFIED, verified)
        if not self._tables:
            raise DatasetError(f"{self.root}: no shards")
        self.episode = np.concatenate(small["episode"]).astype(np.int64)
        self.step = np.concatenate(small["step"]).astype(np.int64)
        self.action = np.concatenate(small["action"]).astype(np.float32)
        self.probe_state = np.concatenate(small["probe_state"]).astype(np.float32)
        if len(self.episode) != m["rows"]:
            raise DatasetError(f"{self.root}: {len(self.episode)} rows != {m['rows']}; {again}")
        n_eps = len(np.unique(self.episode))
        if "episodes" in m and n_eps != m["episodes"]:
            raise DatasetError(f"{mpath}: {m['episodes']} episodes, the shards hold {n_eps} "
                               f"(an edited or damaged manifest); {again}")
        sizes = [t.num_rows for t in self._tables]
        self._offsets = np.concatenate([[0], np.cumsum(sizes)])
        # Episode bounds: first and last row of each row's episode.
        change = np.flatnonzero(np.diff(self.episode)) + 1
        starts = np.concatenate([[0], change])
        ends = np.concatenate([change, [len(self.episode)]]) - 1
        ep_index = np.repeat(np.arange(len(starts)), ends - starts + 1)
        self.ep_first = starts[ep_index]
        self.ep_last = ends[ep_index]
        self.last = np.arange(len(self.episode)) == self.ep_last
        self.render_every = int(m.get("render_every", 1))
        """Rows whose step is a multiple of this have an image (``data.render_every``)."""
        self.rendered = self.step % self.render_every == 0

    def __reduce__(self):
        """Pickled as its folder: the receiving process maps the same shards again (already
        verified here), so no frame is copied into it."""
        return (_reopen, (str(self.root), self._env_id_arg))

    @functools.cached_property
    def state(self) -> np.ndarray:
        """(N, S) float64 full simulator states (read from the maps on first use)."""
        return np.concatenate([_column(t, "state") for t in self._tables]).astype(np.float64)

    @functools.cached_property
    def proprio(self) -> np.ndarray:
        """(N, P) float32 proprioception (read from the maps on first use)."""
        return np.concatenate([_column(t, "proprio") for t in self._tables]).astype(np.float32)

    # --- facts --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.episode)

    @property
    def env_id(self) -> str:
        return self.manifest["env_id"]

    @property
    def env(self) -> str:
        return self.manifest["env"]

    @property
    def resolution(self) -> int:
        return int(self.manifest["resolution"])

    @property
    def env_kwargs(self) -> dict:
        """Keyword arguments the env was built with (rendering options); evaluation and probe
        renders use the same."""
        return dict(self.manifest.get("env_kwargs", {}))

    @property
    def action_dim(self) -> int:
        return self.action.shape[1]

    @property
    def episodes(self) -> np.ndarray:
        return np.unique(self.episode)

    @property
    def content_hash(self) -> str:
        return self.manifest["content_hash"]

    # --- access -------------------------------------------------------------------------------
    def pixels(self, rows: np.ndarray) -> np.ndarray:
        """Images of the given rows, uint8 (N, H, W, 3); reads only those rows from the maps."""
        if not self.has_frames:
            raise DatasetError(f"{self.root}: this dataset stores no frames (collected with "
                               "data.render=false, for state encoders); a pixel encoder needs "
                               "a dataset collected with data.render=true")
        rows = np.asarray(rows, dtype=np.int64)
        flat = rows.reshape(-1)
        shard = np.searchsorted(self._offsets, flat, side="right") - 1
        out = np.empty((flat.size, self.resolution, self.resolution, 3), np.uint8)
        for s in np.unique(shard):
            sel = shard == s
            out[sel] = self._pixels[s][flat[sel] - self._offsets[s]]
        return out.reshape(*rows.shape, self.resolution, self.resolution, 3)

    def rows_with_future(self, offset: int) -> np.ndarray:
        """Rows with at least ``offset`` env steps left in their episode."""
        return np.flatnonzero(np.arange(len(self)) + offset <= self.ep_last)

    def episode_split(self, val_frac: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Episode ids split into (train, val), disjoint; at least one of each when possible."""
        eps = self.episodes
        rng = np.random.default_rng(seed)
        perm = rng.permutation(eps)
        n_val = int(round(len(eps) * val_frac))
        n_val = min(max(n_val, 1), len(eps) - 1) if len(eps) > 1 else 0
        return np.sort(perm[n_val:]), np.sort(perm[:n_val])


class SegmentView:
    """The frame-skip view: model steps of ``frame_skip`` env steps with action blocks.

    A sample anchored at row r has the frames at rows r + j*frame_skip for j in
    -(history-1) .. segment (history frames before the segment start are clamped to the
    episode's first row) and the action blocks of the segment's model steps::

        frames  (history - 1 + segment + 1,)  row indices
        actions (segment, frame_skip * action_dim)
    """

    def __init__(self, ds: TrajectoryDataset, frame_skip: int, segment: int, history: int):
        self.ds, self.fs, self.L, self.k = ds, frame_skip, segment, history
        if frame_skip % ds.render_every:
            raise DatasetError(f"{ds.root}: frames rendered every {ds.render_every} steps cannot "
                               f"feed a frame skip of {frame_skip} (it must be a multiple)")
        n = np.arange(len(ds))
        ok = (n + segment * frame_skip <= ds.ep_last) & ds.rendered
        self.anchors = np.flatnonzero(ok)

    def __len__(self) -> int:
        return len(self.anchors)

    def frame_rows(self, anchor_rows: np.ndarray) -> np.ndarray:
        """(N, k - 1 + L + 1) row indices of the frames of the samples anchored at these rows."""
        r = np.asarray(anchor_rows, dtype=np.int64)[:, None]
        j = np.arange(-(self.k - 1), self.L + 1)[None, :]
        rows = r + j * self.fs
        return np.maximum(rows, self.ds.ep_first[r[:, 0]][:, None])

    def action_blocks(self, anchor_rows: np.ndarray) -> np.ndarray:
        """(N, L, frame_skip * action_dim) action blocks of the segment's model steps."""
        r = np.asarray(anchor_rows, dtype=np.int64)[:, None]
        rows = r + np.arange(self.L * self.fs)[None, :]  # (N, L*fs)
        acts = self.ds.action[rows]  # (N, L*fs, A)
        return acts.reshape(len(r), self.L, self.fs * self.ds.action_dim)
