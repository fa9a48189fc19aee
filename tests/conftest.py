"""Shared test fixtures: the external corpus, temporary stores, the local S3 server.

The helper modules beside this file (``ros_fixtures``, ``store_fixtures``...) import by name because
pyproject.toml puts ``tests`` on pytest's ``pythonpath``.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from s3_fixtures import s3_server, s3_url  # noqa: F401  (the local S3 server fixtures, for every test module)

# Headless rendering for every MuJoCo test, set before any test module imports mujoco; a run that
# chose another backend (osmesa, glfw) keeps it.
os.environ.setdefault("MUJOCO_GL", "egl")
# pytest-xdist's workers export COLUMNS=80 and LINES=24; without them every worker sees what a plain
# run sees (commands whose output is a pipe print tables at full width; tests that want 80 set it).
for _name in ("COLUMNS", "LINES"):
    os.environ.pop(_name, None)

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


@pytest.fixture(autouse=True)
def one_torch_thread() -> Iterator[None]:
    """One torch thread per test where a test module uses torch: small CPU ops on a shared 2-core
    machine are far faster without OpenMP thread contention (tests without torch never import it)."""
    torch = sys.modules.get("torch")
    if torch is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> str:
    """A trainer store: 2 episodes x 24 frames, 3 cameras (one eye-in-hand) at 32x32, 2x2 ray patches per view."""
    from raydata.train.synthetic import make_store

    return str(make_store(tmp_path_factory.mktemp("train") / "synthetic.zarr", episodes=2, frames=24, size=32))


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Four small recordings in several formats (ROS 1 bag, ROS 2 and ROS 1 MCAP), ``r02.mcap`` random bytes:
    the inputs of the parallel-conversion tests (a module that needs more overrides this fixture)."""
    import dataset_fixtures as DF

    return DF.write_recordings(tmp_path_factory.mktemp("recs"), n=4)


@pytest.fixture(scope="module")
def serial(recordings: list[Path], tmp_path_factory: pytest.TempPathFactory) -> str:
    """``recordings`` converted by one serial run into one store: what every parallel run must equal."""
    import dataset_fixtures as DF

    from converters import ConvertOptions
    from raydata.convert import convert

    out = str(tmp_path_factory.mktemp("serial") / "s.zarr")
    summary = convert(recordings, out, ConvertOptions(size=DF.SIZE))
    assert [r.status for r in summary.results] == DF.expected_statuses(len(recordings))
    return out
