"""Run by the DDP / FSDP tests under ``torch.distributed.run``: train, write rank 0's losses.

``python ddp_worker.py DATA RUN OUT [key=value ...]`` starts a run; ``... OUT --resume [key=value ...]``
continues the run in RUN (a fresh launch, as a user resumes a stopped job).
"""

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
    if overrides[:1] == ["--resume"]:
        result = train(None, [], Path(run), resume=True, overrides=overrides[1:], progress=False)
    else:
        result = train(load_config("tiny", overrides), [DataSpec(Path(data))], Path(run), progress=False)
    if int(os.environ.get("RANK", "0")) == 0:
        Path(out).write_text(json.dumps(result.losses))
