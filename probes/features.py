"""Frozen-encoder features: encoded points z and constructed points z~, extracted once and cached.

The frame-skip grid: an env step row r of an episode is a model step of phase
``(r - ep_first) % frame_skip``; consecutive model steps are rows r and r + frame_skip of the same
episode, and the action between them is the block ``action[r : r + frame_skip]``
(frame_skip * A). With ``all_rows`` every row is encoded (all phases, frame_skip times the
samples); otherwise only phase 0 (every frame_skip-th row from the episode start).

A segment is anchored at an encoded row t with u = t + L * frame_skip in the same episode
(L = the model's ``segment``); its path points are the rows t + i * frame_skip, i = 0..L, and its
constructed interior points are ``z~_i = (1 - i/L) z_t + (i/L) z_u`` for i = 1..L-1
(``models.rwm.construct``, the training code's own path). Every encoded anchor is used, so
segments overlap and one row has up to L - 1 constructed points (with different weights).

A *point set* names the samples of one probe input without materialising them: for each sample,
the dataset ``rows`` it stands for, and the ``seg``/``pos`` of a constructed point (``seg = -1``
for an encoded point). ``pair_sets`` builds the probe inputs of the paper:

- state probe: ``z`` (every encoded row) and ``z_tilde`` (every interior point of every segment),
  target ``probe_state`` of the row;
- action probe, target the action block between the two model steps, at the left row:
  ``z_z`` = (z_r, z_{r+fs}) for every consecutive encoded pair;
  ``z_ztilde`` = (z_{t+i}, z~_{t+i+1}) for i = 0..L-2 (the right point interior, so constructed);
  ``ztilde_ztilde`` = (z~_{t+i}, z~_{t+i+1}) for i = 1..L-2 (both interior; needs L >= 3).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from envs.files import write_json

FEATURES_VERSION = 1
ALL_ROWS_MAX = 60_000
"""Encode every row (all frame-skip phases) when the dataset has at most this many rows."""
ENCODE_BATCH = 256


# --- the index --------------------------------------------------------------------------------
@dataclass(frozen=True)
class ProbeIndex:
    """Which rows are encoded and how they form model-step pairs and segments."""

    rows: np.ndarray
    """(N,) dataset rows that are encoded, ascending; feature i is row ``rows[i]``."""
    fidx: np.ndarray
    """(n_rows,) feature index of each dataset row, -1 where not encoded."""
    pairs: np.ndarray
    """(P, 2) feature indices of consecutive model steps (rows r, r + frame_skip)."""
    segments: np.ndarray
    """(M, L + 1) feature indices of the path points of each segment (anchor first)."""
    frame_skip: int
    segment: int


def build_index(ep_first: np.ndarray, ep_last: np.ndarray, frame_skip: int, segment: int,
                all_rows: bool = True) -> ProbeIndex:
    """The index of a dataset with per-row episode bounds ``ep_first``/``ep_last`` (N,)."""
    n = len(ep_first)
    r = np.arange(n)
    fs, L = int(frame_skip), int(segment)
    enc = r if all_rows else r[(r - ep_first) % fs == 0]
    fidx = np.full(n, -1, np.int64)
    fidx[enc] = np.arange(len(enc))
    has_next = enc + fs <= ep_last[enc]
    pairs = np.stack([fidx[enc[has_next]], fidx[enc[has_next] + fs]], 1)  # (P, 2)
    anchors = enc[enc + L * fs <= ep_last[enc]]
    seg_rows = anchors[:, None] + fs * np.arange(L + 1)[None, :]  # (M, L+1)
    segments = fidx[seg_rows]
    assert (pairs >= 0).all() and (segments >= 0).all()
    return ProbeIndex(enc.astype(np.int64), fidx, pairs.reshape(-1, 2).astype(np.int64),
                      segments.reshape(-1, L + 1).astype(np.int64), fs, L)


@dataclass(frozen=True)
class PointSet:
    """Samples of one probe input: the rows they stand for, and where constructed, the segment
    and the path position (1..L-1) of the point; ``seg = -1`` for an encoded point."""

    rows: np.ndarray  # (n,)
    seg: np.ndarray  # (n,)
    pos: np.ndarray  # (n,)

    def __len__(self) -> int:
        return len(self.rows)


@dataclass(frozen=True)
class PairSet:
    """Samples of the action probe: left and right points and the row of the target block."""

    left: PointSet
    right: PointSet

    @property
    def target_rows(self) -> np.ndarray:
        return self.left.rows

    def __len__(self) -> int:
        return len(self.left)


STATE_SETS = ("z", "z_tilde")
ACTION_SETS = ("z_z", "z_ztilde", "ztilde_ztilde")


def _encoded(rows: np.ndarray) -> PointSet:
    rows = np.asarray(rows, np.int64)
    return PointSet(rows, np.full(len(rows), -1, np.int64), np.full(len(rows), -1, np.int64))


def _on_path(index: ProbeIndex, positions: list[int], constructed: bool) -> PointSet:
    """Points at path positions ``positions`` of every segment (segment-major order)."""
    M = len(index.segments)
    seg = np.repeat(np.arange(M), len(positions))
    pos = np.tile(np.asarray(positions, np.int64), M)
    rows = index.rows[index.segments[seg, pos]] if M else np.zeros(0, np.int64)
    if not constructed:
        return _encoded(rows)
    return PointSet(rows.astype(np.int64), seg.astype(np.int64), pos)


def state_sets(index: ProbeIndex) -> dict[str, PointSet]:
    L = index.segment
    return {"z": _encoded(index.rows),
            "z_tilde": _on_path(index, list(range(1, L)), constructed=True)}


def action_sets(index: ProbeIndex) -> dict[str, PairSet]:
    L = index.segment
    left = list(range(0, L - 1))
    both = list(range(1, L - 1))
    return {
        "z_z": PairSet(_encoded(index.rows[index.pairs[:, 0]]),
                       _encoded(index.rows[index.pairs[:, 1]])),
        "z_ztilde": PairSet(_on_path(index, left, constructed=False),
                            _on_path(index, [i + 1 for i in left], constructed=True)),
        "ztilde_ztilde": PairSet(_on_path(index, both, constructed=True),
                                 _on_path(index, [i + 1 for i in both], constructed=True)),
    }


def pair_sets(index: ProbeIndex) -> tuple[dict[str, PointSet], dict[str, PairSet]]:
    return state_sets(index), action_sets(index)


# --- the features -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Features:
    """Encoded points and constructed interior points of one (model, dataset)."""

    index: ProbeIndex
    z: np.ndarray
    """(N, D) encodings of ``index.rows``."""
    ztilde: np.ndarray
    """(M, L - 1, D) constructed interior points of each segment (positions 1..L-1)."""

    @property
    def dim(self) -> int:
        return self.z.shape[1]

    def gather(self, pts: PointSet) -> np.ndarray:
        """(n, D) the inputs of a point set."""
        out = self.z[self.index.fidx[pts.rows]]  # fancy indexing: a copy
        c = pts.seg >= 0
        if c.any():
            out[c] = self.ztilde[pts.seg[c], pts.pos[c] - 1]
        return out

    def gather_pairs(self, pairs: PairSet) -> np.ndarray:
        """(n, 2D) concatenated (left, right) inputs of a pair set."""
        return np.concatenate([self.gather(pairs.left), self.gather(pairs.right)], 1)


def constructed_points(z: np.ndarray, index: ProbeIndex) -> np.ndarray:
    """(M, L-1, D) interior points of each segment, with the training code's ``construct``."""
    import torch

    from models.rwm import construct

    L = index.segment
    if len(index.segments) == 0:
        return np.zeros((0, L - 1, z.shape[1]), np.float32)
    z_t = torch.from_numpy(z[index.segments[:, 0]])
    z_u = torch.from_numpy(z[index.segments[:, -1]])
    path = construct(z_t, z_u, L)  # (M, L+1, D)
    return path[:, 1:-1].numpy().astype(np.float32)


def action_blocks(action: np.ndarray, rows: np.ndarray, frame_skip: int) -> np.ndarray:
    """(n, frame_skip * A) the action blocks starting at ``rows``."""
    r = np.asarray(rows, np.int64)[:, None] + np.arange(frame_skip)[None, :]
    return action[r].reshape(len(rows), -1)


def encoder_fn(module):
    """The frozen encoder of a trained module as ``uint8 (B, H, W, 3) tensor -> (B, D)``.

    LeWM's planning space is its projected embedding: ``encode_emb`` is used where a module has
    it; a dict output is read at ``"emb"``."""
    fn = getattr(module, "encode_emb", None) or module.encode

    def enc(frames):
        out = fn(frames)
        if isinstance(out, dict):
            out = out["emb"]
        return out

    return enc


def encode_rows(module, ds, rows: np.ndarray, *, batch: int = ENCODE_BATCH, device=None,
                progress=None) -> np.ndarray:
    """(len(rows), D) float32 encodings of the observations at ``rows`` (frames, or probe
    states for a state encoder; eval mode, no grad), on ``device`` (default: the module's);
    ``progress(done, total)`` after each batch."""
    import torch

    if device is None:
        device = next(module.parameters()).device
    module = module.to(device).eval()
    enc = encoder_fn(module)
    out: list[np.ndarray] = []
    n = len(rows)
    states = getattr(module, "reads_state", False)
    with torch.no_grad():
        for i in range(0, n, batch):
            part = rows[i: i + batch]
            obs = ds.probe_state[part] if states else ds.pixels(part)
            frames = torch.from_numpy(obs).to(device)
            out.append(enc(frames).float().cpu().numpy())
            if progress:
                progress(min(i + batch, n), n)
    return np.concatenate(out).astype(np.float32) if out else np.zeros((0, 0), np.float32)


def extract(module, ds, *, frame_skip: int, segment: int, all_rows: bool | None = None,
            device=None, progress=None) -> Features:
    """Encode the dataset with a frozen module and construct the segments' interior points."""
    if all_rows is None:
        all_rows = len(ds) <= ALL_ROWS_MAX
    index = build_index(ds.ep_first, ds.ep_last, frame_skip, segment, all_rows)
    z = encode_rows(module, ds, index.rows, device=device, progress=progress)
    return Features(index, z, constructed_points(z, index))


# --- the cache ----------------------------------------------------------------------------------
def save(path: Path, feats: Features, meta: dict) -> None:
    """features.npz (atomic) with a features.json beside it."""
    import os

    path.parent.mkdir(parents=True, exist_ok=True)
    ix = feats.index
    tmp = path.with_name(f"{path.stem}.tmp{os.getpid()}.npz")
    np.savez(tmp, z=feats.z, ztilde=feats.ztilde, rows=ix.rows, fidx=ix.fidx, pairs=ix.pairs,
             segments=ix.segments, frame_skip=ix.frame_skip, segment=ix.segment,
             meta=json.dumps(meta, sort_keys=True, default=str))
    tmp.replace(path)
    write_json(path.with_suffix(".json"), meta)


def load(path: Path) -> Features:
    with np.load(path) as f:
        ix = ProbeIndex(f["rows"], f["fidx"], f["pairs"], f["segments"], int(f["frame_skip"]),
                        int(f["segment"]))
        return Features(ix, f["z"], f["ztilde"])
