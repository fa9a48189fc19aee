"""Helpers of the trainer tests (tests/test_train_*.py): tiny configs, metrics files (their fixtures,
one torch thread and a small store, are in conftest.py)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

from raydata.train.config import TrainConfig, preset


def tiny_cfg(store: str, out: Path, steps: int, **optim: Any) -> TrainConfig:
    """The ``tiny`` preset on ``store``, writing to ``out``, a metrics row every step."""
    cfg = preset("tiny")
    cfg.data.store = store
    cfg.run.out = str(out)
    cfg.run.log_every = 1
    cfg.optim.steps = steps
    for k, v in optim.items():
        setattr(cfg.optim, k, v)
    return cfg


def read_metrics(path: Path) -> list[dict[str, float]]:
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]
