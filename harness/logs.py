"""Keep library chatter (Lightning tips, device banners, known-harmless warnings) off the console."""

from __future__ import annotations

import logging
import warnings


def quiet_libraries() -> None:
    """Call before training; imports lightning first, since importing it resets its log level."""
    import lightning.pytorch  # noqa: F401

    for name in ("lightning.pytorch", "lightning.fabric", "lightning", "pytorch_lightning"):
        logging.getLogger(name).setLevel(logging.WARNING)
    for pattern in (
        ".*does not have many workers.*",
        ".*exists and is not empty.*",
        ".*LeafSpec.*",
        ".*ckpt_path.*",
        ".*no last checkpoint available.*",
        ".*The number of training batches.*",
        ".*litlogger.*",
        ".*Checkpoint directory.*exists and is not empty.*",
        ".*GPU available.*",
        ".*predict_dataloader.*",
        ".*precision.*is not supported.*",
        ".*bf16.*",
        ".*module\\(s\\) in eval mode.*",  # GC-IDM's frozen LeWM, by design
    ):
        warnings.filterwarnings("ignore", message=pattern)
