"""``python -m models.ddp RUN/ddp.json``: one data-parallel training (``train.devices > 1``).

``models.train.train`` writes ``ddp.json`` (the method, dataset, config sections, seed) into the
run folder and runs this command; Lightning's DDPStrategy starts the processes of rank > 0 as the
same command with ``LOCAL_RANK`` set, so every process trains the same run and rank 0 writes it.
Ctrl-C or SIGTERM stops every rank at the end of a step (rank 0 saves the checkpoint); rank 0
exits with 130 or 143 then, the others with 0 (Lightning stops rank 0 when another rank fails).
"""

from __future__ import annotations

import sys
from pathlib import Path


def main(path: str) -> int:
    from envs.config import parse
    from envs.dataset import TrajectoryDataset
    from envs.files import read_json
    from envs.procs import interrupt_on_sigterm, last_signal, stop_with_parent
    from models.config import ModelConfig, TrainConfig
    from models.devices import ddp_rank
    from models.methods import load
    from models.methods import method as method_spec
    from models.train import train

    interrupt_on_sigterm()  # until training installs its stop-at-step-end handlers
    # rank 0 dies with the stage that launched it, the other ranks with rank 0: no rank outlives
    # the training (and its artifact lock) waiting on a collective
    stop_with_parent()
    a = read_json(Path(path))
    spec = method_spec(a["method"])
    section = parse(load(a["section_class"]), a[spec.section], spec.section)
    ds = TrajectoryDataset(a["dataset"], verify=False)  # the launching stage verified it
    try:
        train(a["method"], ds, Path(a["out"]), model=parse(ModelConfig, a["model"], "model"),
              section=section, train=parse(TrainConfig, a["train"], "train"), seed=a["seed"],
              trains_on=a["trains_on"], ddp_process=True)
    except KeyboardInterrupt:
        return 0 if ddp_rank() else 128 + last_signal()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
