"""Model checkpoints and run folders: reading a checkpoint (checked), loading a finished run's
module, the checkpoint a run resumes from, the random states a checkpoint carries, and putting
the final weights in place (verified). No Lightning is imported here."""

from __future__ import annotations

import csv
import json
import os
import random
import zipfile
from pathlib import Path

import numpy as np
import torch

from envs.config import ConfigError
from envs.files import ArtifactError, atomic_write_bytes, read_json, tmp_path, writing
from models.methods import module_class


class CheckpointError(ArtifactError):
    """A model checkpoint or run folder that cannot be read; the message says what to do."""


def read_checkpoint(path: Path) -> dict:
    """The checkpoint at ``path`` (tensors memory-mapped), checked: a complete archive whose
    records pass their CRCs, with weights and a step count. CheckpointError says why not."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
        if bad is not None:
            raise CheckpointError(f"record {bad} fails its checksum")
        ck = torch.load(path, map_location="cpu", weights_only=False, mmap=True)
    except CheckpointError as e:
        raise CheckpointError(f"{path}: corrupted checkpoint ({e})") from None
    except Exception as e:  # truncated, not a zip archive, not a checkpoint
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise CheckpointError(f"{path}: unreadable checkpoint ({reason})") from None
    if not isinstance(ck, dict) or "state_dict" not in ck or "global_step" not in ck:
        raise CheckpointError(f"{path}: not a Lightning checkpoint (no weights or step count)")
    return ck


def load_module(run_dir: str | Path, device: str | torch.device = "cpu"):
    """The trained module of a finished run folder, in eval mode, on ``device``. An unreadable
    run folder or checkpoint is a CheckpointError naming the file and what to do."""
    run_dir = Path(run_dir)
    again = f"delete {run_dir} and run the same command again to train it anew"
    info = read_json(run_dir / "config.json")
    if not isinstance(info, dict) or "method" not in info:
        raise CheckpointError(f"{run_dir / 'config.json'}: missing or unreadable; {again}")
    path = run_dir / "model.ckpt"
    if not path.exists():
        raise CheckpointError(f"{run_dir}: no finished model (model.ckpt); {again}")
    try:
        read_checkpoint(path)
        cls = module_class(info["method"])
    except (CheckpointError, ValueError) as e:
        raise CheckpointError(f"{e}; {again}") from None
    try:
        mod = cls.load_from_checkpoint(path, map_location=torch.device(device),
                                       weights_only=False)
    except ConfigError as e:
        raise CheckpointError(f"{path}: its config is invalid ({e}); {again}") from None
    except (TypeError, KeyError, RuntimeError, ValueError) as e:
        # another method's checkpoint, renamed or reshaped weights: not this folder's model
        why = " ".join(str(e).split())[:200]
        raise CheckpointError(f"{path}: not a {info['method']} checkpoint that this harness "
                              f"builds ({type(e).__name__}: {why}); {again}") from None
    for section, saved in info.items():  # config.json says what trained it: the same sections
        held = mod.hparams.get(section)
        if isinstance(saved, dict) and isinstance(held, dict) and _plain(saved) != _plain(held):
            raise CheckpointError(f"{run_dir / 'config.json'}: its {section!r} section does not "
                                  f"match the checkpoint's (edited since training?); {again}")
    return mod.eval()


def _plain(d: dict):
    """A config section as JSON would hold it (tuples as lists)."""
    return json.loads(json.dumps(d, default=str))


def read_metrics(run_dir: Path) -> dict[str, float]:
    """Last logged value of each metric in metrics.csv."""
    path = run_dir / "metrics.csv"
    out: dict[str, float] = {}
    if not path.exists():
        return out
    with open(path) as f:
        for row in csv.DictReader(f):
            for k, v in row.items():
                if v not in ("", None) and k not in ("epoch",):
                    try:
                        out[k] = float(v)
                    except ValueError:
                        pass
    return out


def resume_point(ckdir: Path, set_aside: bool = True
                  ) -> tuple[Path | None, int | None, list[str]]:
    """The checkpoint to resume from: the one with the most steps among those that load. An
    unreadable one is renamed ``*.corrupt`` (kept for inspection; unless ``set_aside`` is false,
    as in the data-parallel processes of rank > 0). Returns the checkpoint, its step and what to
    tell the user."""
    best, best_step, notes = None, -1, []
    for p in sorted(ckdir.glob("*.ckpt"), key=lambda p: p.stat().st_mtime, reverse=True):
        try:
            step = int(read_checkpoint(p)["global_step"])
        except CheckpointError as e:
            bad = p.with_name(p.name + ".corrupt")
            if not set_aside:
                continue
            os.replace(p, bad)
            notes.append(f"{e}; set aside as {bad.name}")
            continue
        if step > best_step:
            best, best_step = p, step
    if notes and best is not None:
        notes.append(f"resuming from {best} (step {best_step})")
    elif notes:
        notes.append("no readable checkpoint left: training from the start")
    return best, (best_step if best is not None else None), notes


def rng_state() -> dict:
    """The random states as tensors and plain values (a checkpoint that loads with
    ``weights_only=True``)."""
    _, keys, pos, has_gauss, gauss = np.random.get_state()
    state = {"torch": torch.get_rng_state(),
             "numpy": [torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss),
                       float(gauss)],
             "python": random.getstate()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state(("MT19937", keys.numpy().astype(np.uint32), pos, has_gauss, gauss))
    version, internal, gauss_next = state["python"]
    random.setstate((version, tuple(internal), gauss_next))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def promote(final: Path, target: Path, module, steps: int) -> None:
    """Put the final checkpoint in place as ``target`` after checking that it loads, holds
    ``steps`` steps and exactly the module's weights."""
    ck = read_checkpoint(final)
    if int(ck["global_step"]) != steps:
        raise CheckpointError(f"{final}: holds step {ck['global_step']}, not the final {steps}")
    mine = module.state_dict()
    theirs = ck["state_dict"]
    if set(mine) != set(theirs) or not all(torch.equal(mine[k].detach().cpu(), theirs[k])
                                           for k in mine):
        raise CheckpointError(f"{final}: its weights are not the final weights")
    del ck, theirs
    tmp = tmp_path(target)
    with writing(target, tmp):
        try:
            os.link(final, tmp)  # no second copy on disk
        except OSError:
            atomic_write_bytes(tmp, final.read_bytes())
        os.replace(tmp, target)
