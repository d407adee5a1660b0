"""The RWM paper's published numbers, for rows and columns beside ours (never mixed into ours).

Every value here is copied from ``paper/rwm_paper.tex`` (the numbers PROTOCOL.md lists under
"The numbers to put beside ours") and carries its source. A value keeps the precision it was
printed with (``96.0`` stays ``96.0``, ``85.78`` stays ``85.78``) so that a rendered table shows
what the paper shows. Nothing here is measured by this harness.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

PAPER = "RWM paper (paper/rwm_paper.tex)"
SOURCE_TABLE1 = f"{PAPER}, Table 1 (tab:continuous-control)"
SOURCE_TABLE3 = f"{PAPER}, Table 3 (tab:component-ablation)"
SOURCE_CLOSELOOP = f"{PAPER}, Sec. 'Effect of the closeloop interval' (fig:closeloop_ablation)"
SOURCE_PROBES = f"{PAPER}, Sec. 'Role of the training objectives'"


@dataclass(frozen=True)
class Value:
    """A published number: mean, optional std, and the decimals it was printed with."""

    mean: float
    std: float | None = None
    digits: int = 2
    std_digits: int | None = None

    def __str__(self) -> str:
        m = f"{self.mean:.{self.digits}f}"
        if self.std is None:
            return m
        sd = self.digits if self.std_digits is None else self.std_digits
        return f"{m} ± {self.std:.{sd}f}"


def _decimals(text: str) -> int:
    return len(text.split(".", 1)[1]) if "." in text else 0


def v(text: str) -> Value | None:
    """Parse a published cell as printed: ``"96.0±4.0"``, ``"89±4"``, ``"88.67"``, ``"--"``.

    A std printed as ``.0`` (the paper's short form of 0.0) keeps the mean's decimals.
    """
    text = text.replace(" ", "")
    if text in ("--", "-", ""):
        return None
    m = re.fullmatch(r"([0-9.]+)(?:±([0-9.]+))?", text)
    if not m:
        raise ValueError(f"bad published value {text!r}")
    mean_s, std_s = m.groups()
    digits = _decimals(mean_s)
    if std_s is None:
        return Value(float(mean_s), None, digits)
    return Value(float(mean_s), float(std_s), digits, max(digits, _decimals(std_s))
                 if std_s.startswith(".") else _decimals(std_s))


@dataclass(frozen=True)
class PublishedRow:
    """One published row of Table 1."""

    method: str
    inference: str
    cls: str  # "search-based" or "direct"
    values: dict[str, Value | None]  # env -> value (None: not reported)
    macro: Value | None
    source: str = SOURCE_TABLE1
    note: str = ""
    key: str = ""  # the harness method it corresponds to, if any
    published: bool = field(default=True, init=False)


def _row(method, inference, cls, pusht, cube, reacher, tworoom, macro, key="", note=""):
    return PublishedRow(method, inference, cls,
                        {"pusht": v(pusht), "cube": v(cube), "reacher": v(reacher),
                         "tworoom": v(tworoom)}, v(macro), key=key, note=note)


_DAGGER = "partial task coverage or a distinct reproduction protocol from INTACT (paper's dagger)"

TABLE1: list[PublishedRow] = [
    _row("DINO-WM", "CEM", "search-based", "74.0±4.5", "86.0±4.7", "79.0±5.1", "100.0±.0",
         "84.75"),
    _row("LeWM", "CEM 300×(30/10)", "search-based", "96.0±4.0", "74.0±3.0", "86.0±5.0",
         "87.0±2.5", "85.75", key="lewm"),
    _row("Fast-LeWM", "CEM", "search-based", "96.0", "80.0", "88.0", "98.0", "90.50"),
    _row("Fast-LeWM + SC", "CEM + score", "search-based", "98.0", "82.0", "90.0", "98.0",
         "92.00"),
    _row("Qantara†", "CEM 300×30, K=4", "search-based", "90.1±1.1", "93.7±.7", "80.9±1.8",
         "100.0±.0", "91.18", note=_DAGGER),
    _row("PRISM†", "MPPI 128×30", "search-based", "89±4", "79±6", "--", "--", "--",
         note=_DAGGER),
    _row("C-JEPA†", "CEM 300×30", "search-based", "88.67", "--", "--", "--", "--",
         note=_DAGGER),
    _row("INTACT", "Pure CEM 300×30", "search-based", "88.44±1.17", "68.44±.77", "83.67±.67",
         "82.89±.84", "80.86±.51"),
    _row("INTACT", "Actor-guided CEM 300×30", "search-based", "93.56±.96", "96.89±.19",
         "86.67±.88", "98.00±1.15", "93.78±.77"),
    _row("INTACT", "Guarded actor 128×3", "search-based", "92.22±.69", "99.78±.19", "97.44±.77",
         "98.00±1.15", "96.86±.38"),
    _row("GC-IDM", "Goal-conditioned IDM", "direct", "84.7±5.0", "99.3±1.2", "100.0±.0",
         "100.0±.0", "96.00", key="gcidm"),
    _row("INTACT", "Goal-conditioned IDM", "direct", "85.78±1.54", "100.00±.00", "97.67±.00",
         "97.89±1.26", "95.33±.58"),
    _row("RWM", "Representation plan + IDM", "direct", "95.44±0.69", "100.00±.00", "97.89±.19",
         "99.67±.00", "98.25±.14", key="rwm"),
]
"""Table 1 (success %, mean ± std across three training seeds where the paper gives a std)."""

TABLE1_NOTE = ("Published rows are external references and are not paired controls "
               "(the paper's own caption).")

TABLE3: dict[str, Value] = {
    "int": v("95.56"),
    "enc+consist": v("39.37"),
    "int+enc": v("96.17"),
    "int+consist": v("95.23"),
    "all": v("96.00"),
}
"""Table 3: PushT SR (%) by loss set (training seed 3072), in the paper's row order; the loss
set names are the ``tag`` of table3 results."""

CLOSELOOP_MACRO: dict[int, Value] = {5: v("98.33"), 25: v("69.17")}
"""Closed-loop interval: macro SR (%) at h=5 and h=25 (the only values given in the text)."""

STATE_PROBE_R2_ENC: dict[str, Value] = {"without L_enc": v("0.95"), "with L_enc": v("0.98")}
"""State-probe R^2 with and without L_IDM^enc (text of the component ablation)."""


def value_of(x: Value | None) -> tuple[float, float]:
    """(mean, std) with NaN for missing parts."""
    if x is None:
        return math.nan, math.nan
    return x.mean, (math.nan if x.std is None else x.std)


# --- Table 2: LIBERO-Goal ------------------------------------------------------------------------
SOURCE_TABLE2 = f"{PAPER}, Table 2 (tab:libero-goal)"


@dataclass(frozen=True)
class PublishedTaskRow:
    """One published row of Table 2: per-task SR (T0..T9, fractions) and the mean."""

    method: str
    size: str  # model size as printed (billions of parameters)
    tasks: tuple[Value, ...]
    mean: Value
    external: bool = False  # OpenVLA-OFT: a large pretrained external reference
    key: str = ""  # the harness method it corresponds to, if any


def _task_row(method, size, cells: str, mean: str, external=False, key=""):
    vals = tuple(v(c) for c in cells.split())
    assert len(vals) == 10
    return PublishedTaskRow(method, size, vals, v(mean), external, key)


TABLE2: list[PublishedTaskRow] = [
    _task_row("LeWM + OFT-head", "0.07B", "0.64 0.78 0.70 0.76 0.90 0.44 0.60 0.94 0.70 0.66",
              "0.712"),
    _task_row("RC-aux + OFT-head", "0.07B", "0.92 0.86 0.80 0.78 0.96 0.48 0.70 0.96 0.86 0.80",
              "0.812"),
    _task_row("RWM", "0.03B", "1.00 0.98 0.94 0.92 0.96 0.90 0.64 1.00 1.00 0.96", "0.930",
              key="rwm_libero"),
    _task_row("OpenVLA-OFT", "7B", "0.98 0.92 0.96 0.86 1.00 1.00 1.00 1.00 1.00 0.98", "0.970",
              external=True),
]
"""Table 2 (per-task SR on LIBERO-Goal as fractions, T0..T9 in LIBERO's task order, then the
mean): ViT-Small RWM, 3 training seeds on 8 GPUs, RC-aux's evaluation (LIBERO's checker, one-hot
task id, agent-view and eye-in-hand cameras, 50 episodes per task, at most 600 steps)."""

TABLE2_NOTE = ("OpenVLA-OFT 7B is a large pretrained external reference (the paper's own "
               "framing); LeWM and RC-aux use an OFT action head.")
