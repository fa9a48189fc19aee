"""Shared test fixtures: the external corpus, temporary stores, the local S3 server.

The helper modules beside this file (``ros_fixtures``, ``store_fixtures``...) import by name because
pyproject.toml puts ``tests`` on pytest's ``pythonpath``.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import pytest
from s3_fixtures import s3_server, s3_url  # noqa: F401  (the local S3 server fixtures, for every test module)

# Headless rendering for every MuJoCo test, set before any test module imports mujoco; a run that
# chose another backend (osmesa, glfw) keeps it.
os.environ.setdefault("MUJOCO_GL", "egl")

REPO = Path(__file__).resolve().parents[1]
CORPUS = (REPO / ".." / "shared" / "corpus").resolve()


def _corpus_file(relative: str) -> Path:
    path = CORPUS / relative
    if not path.exists():
        pytest.skip(f"external corpus file {relative} not found under {CORPUS} (only present beside the project "
                    "checkout)")
    return path


@pytest.fixture
def corpus_path() -> Callable[[str], Path]:
    """``corpus_path(relative)``: a file or folder in ../shared/corpus, or skip the test with the reason
    when it is absent."""
    return _corpus_file


@pytest.fixture
def store_url(tmp_path: Path) -> str:
    """A fresh local store path."""
    return str(tmp_path / "store.zarr")
