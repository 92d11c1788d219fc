"""Run by the DDP / FSDP tests under ``torch.distributed.run``: train, write rank 0's losses."""

import json
import os
import sys
from pathlib import Path

import torch

from handvla.train.config import load_config
from handvla.train.data import DataSpec
from handvla.train.trainer import train

if __name__ == "__main__":
    torch.set_num_threads(1)
    data, run, out, *overrides = sys.argv[1:]
    stop = [o for o in overrides if o.startswith("stop_at=")]  # train to N, then resume to max_steps
    overrides = [o for o in overrides if o not in stop]
    config = load_config("tiny", overrides)
    if stop:
        final = config.max_steps
        config.max_steps = int(stop[0].split("=")[1])
    losses = train(config, [DataSpec(Path(data))], Path(run), progress=False).losses
    if stop:
        losses += train(
            None, [], Path(run), resume=True, overrides=[f"max_steps={final}"], progress=False
        ).losses
    if int(os.environ.get("RANK", "0")) == 0:
        Path(out).write_text(json.dumps(losses))
