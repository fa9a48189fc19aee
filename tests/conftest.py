"""Shared test fixtures: the external corpus, temporary stores."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

REPO = Path(__file__).resolve().parents[1]
CORPUS = (REPO / ".." / "shared" / "corpus").resolve()


def corpus_path(relative: str) -> Path:
    """A file or folder in ../shared/corpus, or skip the test with the reason when it is absent."""
    path = CORPUS / relative
    if not path.exists():
        pytest.skip(f"external corpus file {relative} not found under {CORPUS} (only present beside the project checkout)")
    return path


@pytest.fixture
def store_url(tmp_path: Path) -> str:
    """A fresh local store path."""
    return str(tmp_path / "store.zarr")
