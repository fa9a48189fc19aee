"""Chunks bound to their store, array and position: a chunk that is intact but in the wrong place fails
`raydata validate` (raydata/store/binding.py).

Every case moves real chunk files the way a copy or a tool would: they still decode and pass their
codec checksums, so only the binding can tell.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import zarr
from click.testing import CliRunner
from s3_fixtures import S3Server
from store_fixtures import slice_frames, synthetic_episode

from raydata.cli import main
from raydata.store import StoreLayout, StoreWriter, binding, validate_store

# Episodes of 13, 9 and 13 frames (global frames 0-12, 13-21, 22-34); shards of 8 frames.
LAYOUT = StoreLayout(frames_per_shard=8)
FRONT, WRIST = "data/cameras/front/rgb", "data/cameras/wrist/rgb"
TESTS = Path(__file__).resolve().parent


def _write(url: str, episodes: int = 3) -> None:
    with StoreWriter(url, fps=20, layout=LAYOUT) as writer:
        for i in range(episodes):
            writer.append_episode(synthetic_episode(i))


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("pristine") / "store.zarr"
    _write(str(path))
    assert validate_store(path) == []
    return path


@pytest.fixture
def store(pristine: Path, tmp_path: Path) -> Path:
    path = tmp_path / "store.zarr"
    shutil.copytree(pristine, path)
    return path


def _swap(a: Path, b: Path) -> None:
    assert a.read_bytes() != b.read_bytes()
    tmp = a.with_name(a.name + ".swap")
    a.rename(tmp)
    b.rename(a)
    tmp.rename(b)


def _assert_reported(store: Path | str, expected: list[str], storage_options: dict | None = None) -> None:
    """Exactly these error lines (prefixes), and `raydata validate` exits 1 printing each."""
    errors = [str(p) for p in validate_store(store, storage_options) if p.severity == "error"]
    assert len(errors) == len(expected), errors
    for line, want in zip(errors, expected, strict=True):
        assert line.startswith("error: " + want) and "\n" not in line, (line, want)
    args = ["validate", str(store)]
    for key, value in (storage_options or {}).items():
        args += ["--storage-option", f"{key}={value}"]
    result = CliRunner().invoke(main, args)
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    assert result.exit_code == 1
    for want in expected:
        assert want.split(": ")[0] in result.output


def _moved(chunk: str) -> str:
    return f"chunk {chunk} was not written at this array and position"


def test_chunks_swapped_between_cameras(store: Path) -> None:
    _swap(store / FRONT / "c/1/0/0/0", store / WRIST / "c/1/0/0/0")
    _assert_reported(store, [f"{FRONT}: episodes 0-1, global frames 8-15: {_moved('c/1/0/0/0')}",
                             f"{WRIST}: episodes 0-1, global frames 8-15: {_moved('c/1/0/0/0')}"])


def test_chunks_swapped_between_frames_of_one_array(store: Path) -> None:
    _swap(store / FRONT / "c/0/0/0/0", store / FRONT / "c/3/0/0/0")
    _assert_reported(store, [f"{FRONT}: episode 0, frames 0-7 (global frames 0-7): {_moved('c/0/0/0/0')}",
                             f"{FRONT}: episode 2, frames 2-9 (global frames 24-31): {_moved('c/3/0/0/0')}"])


def test_chunk_copied_from_another_store_with_the_same_layout(store: Path, tmp_path: Path) -> None:
    """Another store's shard of the same shape and codecs decodes here and passes its checksums."""
    other = tmp_path / "other.zarr"
    with StoreWriter(str(other), fps=20, layout=LAYOUT) as writer:
        writer.append_episode(synthetic_episode(5))
    shutil.copyfile(other / FRONT / "c/0/0/0/0", store / FRONT / "c/0/0/0/0")
    _assert_reported(store, [f"{FRONT}: episode 0, frames 0-7 (global frames 0-7): {_moved('c/0/0/0/0')}"])


def test_records_removed(store: Path) -> None:
    shutil.rmtree(store / FRONT / binding.DIR)
    _assert_reported(store, [f"{FRONT}: episode 0, frames 0-7 (global frames 0-7): chunk c/0/0/0/0 has no binding "
                             "record"] + [f"{FRONT}: " for _ in range(4)])


def test_unbound_store_validates_with_one_warning_and_stays_unbound(store: Path) -> None:
    """A store written before bindings (no attrs binding, no records): valid, one warning line; a
    writer appending to it does not start recording (its earlier chunks never were)."""
    root = zarr.open_group(store, mode="r+")
    info = dict(root.attrs["raydata"])
    del info["binding"]
    root.attrs["raydata"] = info
    for records in store.rglob(binding.DIR):
        shutil.rmtree(records)
    for _ in range(2):
        problems = validate_store(store)
        assert [p.severity for p in problems] == ["warning"], problems
        assert "not bound to their array and position" in str(problems[0])
        with StoreWriter(store) as writer:
            if not writer.has_source("synthetic-3"):
                writer.append_episode(synthetic_episode(3))
    assert "binding" not in zarr.open_group(store, mode="r").attrs["raydata"]
    assert not list(store.rglob(binding.DIR))


_INTERRUPTED = """
import os, sys
from store_fixtures import slice_frames, synthetic_episode
from raydata.store import StoreLayout, StoreWriter
writer = StoreWriter(sys.argv[1], layout=StoreLayout(frames_per_shard=8))
episode = synthetic_episode(1)
with writer.episode(episode.source_id, episode.task, episode.cameras) as ep:
    ep.append(slice_frames(episode.frames, 0, 6))  # frames 13-18: shard 1 (8-15) rewritten, never committed
    os._exit(0)
"""


def test_resume_after_an_interrupted_write_validates_clean(tmp_path: Path) -> None:
    url = str(tmp_path / "store.zarr")
    _write(url, 1)  # 13 frames: shard 1 (frames 8-15) partly committed
    before = (Path(url) / FRONT / "c/1/0/0/0").read_bytes()
    env = {**os.environ, "PYTHONPATH": f"{TESTS}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    subprocess.run([sys.executable, "-c", _INTERRUPTED, url], env=env, check=True)
    assert (Path(url) / FRONT / "c/1/0/0/0").read_bytes() != before, "the killed write should rewrite shard 1"
    problems = validate_store(url)
    assert [p for p in problems if p.severity == "error"] == [], problems
    assert any("partly committed last chunks differ from their binding records" in str(p) for p in problems), problems
    with StoreWriter(url):  # reopened and closed with nothing to add: it drops the tail and records shard 1 anew
        pass
    assert validate_store(url) == []
    with StoreWriter(url) as writer:
        episode = synthetic_episode(1)
        with writer.episode(episode.source_id, episode.task, episode.cameras) as ep:
            for start in range(0, len(episode.frames), 4):
                ep.append(slice_frames(episode.frames, start, start + 4))
    assert validate_store(url) == []


def test_swap_on_s3(s3_server: S3Server, s3_url: str) -> None:
    so = s3_server.storage_options
    _write_s3 = StoreWriter(s3_url, fps=20, layout=LAYOUT, storage_options=so)
    with _write_s3 as writer:
        for i in range(2):
            writer.append_episode(synthetic_episode(i))
    assert validate_store(s3_url, so) == []
    root = zarr.open_group(s3_url, mode="r+", storage_options=so)
    proto = zarr.core.buffer.default_buffer_prototype()
    sync = zarr.core.sync.sync
    a, b = (sync(root.store.get(f"{cam}/c/0/0/0/0", prototype=proto)) for cam in (FRONT, WRIST))
    sync(root.store.set(f"{FRONT}/c/0/0/0/0", b))
    sync(root.store.set(f"{WRIST}/c/0/0/0/0", a))
    _assert_reported(s3_url, [f"{FRONT}: episode 0, frames 0-7 (global frames 0-7): {_moved('c/0/0/0/0')}",
                              f"{WRIST}: episode 0, frames 0-7 (global frames 0-7): {_moved('c/0/0/0/0')}"],
                     so)


def test_records_are_small_json_beside_the_chunks(pristine: Path) -> None:
    body = json.loads((pristine / FRONT / binding.DIR / "0.json").read_bytes())
    assert body["scheme"] == binding.SCHEME and sorted(body["chunks"]) == [f"c/{i}/0/0/0" for i in range(5)]
