"""Shared helpers of the trainer tests (tests/test_train_*.py): thread pinning, a small store, tiny configs."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import pytest
import torch

from raydata.train.config import TrainConfig, preset
from raydata.train.synthetic import make_store


@pytest.fixture(autouse=True)
def one_thread():
    """Small CPU ops on a shared 2-core machine are far faster without OpenMP thread contention."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> str:
    """2 episodes x 24 frames, 3 cameras (one eye-in-hand) at 32x32: 2x2 ray patches per view."""
    return make_store(tmp_path_factory.mktemp("train") / "synthetic.zarr", episodes=2, frames=24, size=32)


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
