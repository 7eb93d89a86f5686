"""Trains under ``accelerate launch`` (or plain python) and logs, per rank, every sample it encodes.

    ddp_probe.py CONFIG.json LOG_DIR [STOP_AFTER]

CONFIG.json is a ``TrainConfig``; each rank appends ``{"id", "index"}`` lines to
``LOG_DIR/rank<N>.jsonl`` in the order it trains them; with STOP_AFTER every rank exits (status 3)
right after the resumable state of that step is saved, as a killed run would be resumed from.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from agentvln.training import train as trainer

config = trainer.TrainConfig.model_validate_json(Path(sys.argv[1]).read_text())
logs = Path(sys.argv[2])
stop_after = int(sys.argv[3]) if len(sys.argv) > 3 else None
load_sample, save_state = trainer.load_sample, trainer._save_state


def logged_load(data: trainer.Data, processor: Any, index: int) -> dict[str, Any]:
    from accelerate import PartialState

    with open(logs / f"rank{PartialState().process_index}.jsonl", "a") as f:
        f.write(json.dumps({"id": data.sample_id(index), "index": index}) + "\n")
    return load_sample(data, processor, index)


def stopping_save(accelerator: Any, state_dir: Path, step: int, *args: Any) -> None:
    save_state(accelerator, state_dir, step, *args)
    if step == stop_after:
        sys.exit(3)


trainer.load_sample = logged_load
trainer._save_state = stopping_save
logs.mkdir(parents=True, exist_ok=True)
trainer.train(config)
