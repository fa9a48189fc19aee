"""`raydata validate` catches every class of storage damage, and `info` survives it.

Each test damages a real store the way disks, copies and tools do (deleted, truncated, bit-flipped
chunks and shards, garbage metadata, NaN written by another tool) and checks that validation reports
it as error lines naming the array, episode and frame range, never as "valid" and never a traceback.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest
import zarr
from click.testing import CliRunner, Result
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from s3_fixtures import S3Server
from scipy.spatial.transform import Rotation
from store_fixtures import synthetic_episode

from raydata.cli import main
from raydata.errors import StoreError, StoreInputError
from raydata.geometry import CAMERA_ATOL, intrinsics_from_fovy
from raydata.store import (
    CameraFrames,
    CameraInfo,
    Episode,
    Frames,
    StoreLayout,
    StoreReader,
    StoreWriter,
    integrity,
    validate_store,
)
from raydata.store.validate import QUICK_UNITS

# Episodes of 13, 9 and 13 frames (global frames 0-12, 13-21, 22-34); shards of 8 frames.
LAYOUT = StoreLayout(frames_per_shard=8)
RGB = "data/cameras/front/rgb"


def _write(url: str, layout: StoreLayout = LAYOUT) -> None:
    with StoreWriter(url, fps=20, world_frame="robot_base", layout=layout) as writer:
        for i in range(3):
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


def _errors(url: str | Path, **kwargs: object) -> list[str]:
    return [str(p) for p in validate_store(url, **kwargs) if p.severity == "error"]


def _flip(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x10
    path.write_bytes(bytes(data))


def _no_traceback(result: Result) -> None:
    """A CLI run that ended by ``sys.exit`` (one-line errors), not by an exception escaping."""
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception


def _assert_reported(store: Path, expected: list[str]) -> None:
    """Exactly the expected error lines (prefixes), each one line; the CLI exits 1 without a traceback."""
    errors = _errors(store)
    assert len(errors) == len(expected), errors
    for line, want in zip(errors, expected, strict=True):
        assert line.startswith("error: " + want) and "\n" not in line, (line, want)
    result = CliRunner().invoke(main, ["validate", str(store)])
    _no_traceback(result)
    assert result.exit_code == 1
    # info reads no frames: it must still describe the store (or say in one line why it cannot)
    info = CliRunner().invoke(main, ["info", str(store)])
    _no_traceback(info)


# ---------------------------------------------------------------------------------------------------
# missing chunks and shards: damage, not fill values
# ---------------------------------------------------------------------------------------------------


def test_deleted_rgb_shard(store: Path) -> None:
    (store / RGB / "c/1/0/0/0").unlink()  # frames 8-15 would read as black
    _assert_reported(store, [f"{RGB}: episodes 0-1, global frames 8-15: chunk missing"])


@pytest.mark.parametrize("path", ["data/action", "data/timestamp", "data/state/qpos",
                                  "data/cameras/wrist/cam_from_world", "meta/episode_source", "meta/episode_ends"])
def test_deleted_lowdim_chunk(store: Path, path: str) -> None:
    for chunk in (store / path / "c").rglob("*"):
        if chunk.is_file():
            chunk.unlink()
    span = "episodes 0-2" if path.startswith("meta/") else "episodes 0-2, global frames 0-34"
    _assert_reported(store, [f"{path}: {span}: chunk missing"])


def test_absent_inner_chunk_of_a_shard(store: Path) -> None:
    """A shard whose index lists a frame as absent (a tool wrote it with zarr's default of skipping
    all-zero chunks): that frame reads as black, so it is damage."""
    with zarr.config.set({"array.write_empty_chunks": False}):
        array = zarr.open_group(store, mode="r+")[RGB]
        array[10] = 0
    _assert_reported(store, [f"{RGB}: episode 0, frame 10 (global frame 10): chunk missing"])


def test_single_task_store_keeps_every_chunk(tmp_path: Path) -> None:
    """The writer stores chunks equal to the fill value (task index 0 of a one-task store) too."""
    url = str(tmp_path / "one.zarr")
    with StoreWriter(url, layout=LAYOUT) as writer:
        for i in (0, 2):
            writer.append_episode(synthetic_episode(i))
    assert StoreReader(url).tasks == ["lift"]
    assert validate_store(url) == []


def test_missing_chunk_in_an_object_store() -> None:
    """Through the store's own listing, so fsspec stores (here memory://) are checked like local ones."""
    url = f"memory://{uuid.uuid4().hex}"
    _write(url)
    root = zarr.open_group(url, mode="r+")
    key = f"{RGB}/c/2/0/0/0"
    assert key in integrity.list_keys(root)
    zarr.core.sync.sync(root.store.delete(key))
    errors = _errors(url)
    assert len(errors) == 1 and errors[0].startswith(f"error: {RGB}: episodes 1-2, global frames 16-23: chunk missing")


def test_damage_on_s3(s3_server: S3Server, s3_url: str) -> None:
    """A deleted and a corrupted shard on (local, moto) S3: found through the object listing and checksums."""
    so = s3_server.storage_options
    with StoreWriter(s3_url, fps=20, layout=LAYOUT, storage_options=so) as writer:
        for i in range(3):
            writer.append_episode(synthetic_episode(i))
    assert validate_store(s3_url, so) == []
    root = zarr.open_group(s3_url, mode="r+", storage_options=so)
    sync = zarr.core.sync.sync
    sync(root.store.delete(f"{RGB}/c/2/0/0/0"))
    key = "data/cameras/wrist/rgb/c/0/0/0/0"
    raw = bytearray(sync(root.store.get(key, prototype=zarr.core.buffer.default_buffer_prototype())).to_bytes())
    raw[40] ^= 0x10
    sync(root.store.set(key, zarr.core.buffer.default_buffer_prototype().buffer.from_bytes(bytes(raw))))
    errors = [str(p) for p in validate_store(s3_url, so) if p.severity == "error"]
    assert len(errors) == 2, errors
    assert errors[0].startswith("error: data/cameras/front/rgb: episodes 1-2, global frames 16-23: chunk missing")
    assert errors[1].startswith("error: data/cameras/wrist/rgb: episode 0, frame 0 (global frame 0): chunk does not "
                                "decode: checksum mismatch")


# ---------------------------------------------------------------------------------------------------
# chunks that do not decode
# ---------------------------------------------------------------------------------------------------


def test_truncated_rgb_shard(store: Path) -> None:
    shard = store / RGB / "c/3/0/0/0"  # frames 24-31, all in episode 2
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    _assert_reported(store, [f"{RGB}: episode 2, frames 2-9 (global frames 24-31): chunk does not decode"])


def test_bit_flip_inside_an_rgb_shard_is_caught_by_its_checksum(store: Path) -> None:
    _flip(store / RGB / "c/0/0/0/0", 40)  # inside the first inner chunk (frame 0)
    errors = _errors(store)
    assert errors == [f"error: {RGB}: episode 0, frame 0 (global frame 0): chunk does not decode: "
                      "checksum mismatch (bit flip or overwritten bytes)"]


def test_bit_flip_in_a_shard_index(store: Path) -> None:
    shard = store / RGB / "c/1/0/0/0"
    _flip(shard, shard.stat().st_size - 10)
    _assert_reported(store, [f"{RGB}: episodes 0-1, global frames 8-15: chunk does not decode: checksum mismatch"])


@pytest.mark.parametrize("path", ["data/action", "data/cameras/front/intrinsics", "meta/episode_ends"])
def test_truncated_and_flipped_lowdim_chunk(store: Path, path: str) -> None:
    chunk = next(c for c in (store / path / "c").rglob("*") if c.is_file())
    _flip(chunk, chunk.stat().st_size // 2)
    if path == "meta/episode_ends":  # the reader needs it to find any frame: one line, nothing else
        errors = _errors(store)
        assert len(errors) == 1 and "meta/episode_ends" in errors[0] and "checksum mismatch" in errors[0], errors
        return
    _assert_reported(store, [f"{path}: episodes 0-2, global frames 0-34: chunk does not decode: checksum mismatch"])
    chunk.write_bytes(chunk.read_bytes()[:5])
    _assert_reported(store, [f"{path}: episodes 0-2, global frames 0-34: chunk does not decode"])


@pytest.mark.parametrize("garbage", [
    b"\x00\xffgarbage", b'{"zarr_format": 3, "node_type": "array"}', b"",
    b'{"zarr_format": 3, "node_type": "array", "shape": [35], "data_type": "float99",'
    b' "chunk_grid": {}, "chunk_key_encoding": {}, "codecs": [], "fill_value": 0}',
])
@pytest.mark.parametrize("path", [RGB, "data/action"])
def test_garbage_array_metadata(store: Path, path: str, garbage: bytes) -> None:
    (store / path / "zarr.json").write_bytes(garbage)
    _assert_reported(store, [f"{path}: unreadable zarr.json"])
    d = json.loads(CliRunner().invoke(main, ["info", str(store), "--json"]).stdout)
    assert len(d["damaged"]) == 1 and path in d["damaged"][0] and "unreadable zarr.json" in d["damaged"][0]
    human = CliRunner().invoke(main, ["info", str(store)])
    assert human.exit_code == 0 and "damaged:" in human.output


@pytest.mark.parametrize(("key", "value", "expected"), [
    ("patch_size", 0, "must be positive integers"),
    ("patch_size", 5, "not divisible by patch size 5"),
    ("height", "32", "must be positive integers"),
])
def test_garbage_camera_attrs(store: Path, key: str, value: object, expected: str) -> None:
    root = zarr.open_group(store, mode="r+")
    info = root.attrs["raydata"]
    info["cameras"]["front"][key] = value
    root.attrs["raydata"] = info
    errors = _errors(store)
    assert len(errors) == 1 and errors[0].startswith("error: attrs cameras.front: ") and expected in errors[0], errors
    _no_traceback(CliRunner().invoke(main, ["info", str(store)]))


def test_garbage_episode_ends_metadata_is_one_line(store: Path) -> None:
    (store / "meta/episode_ends/zarr.json").write_bytes(b"{not json")
    errors = _errors(store)
    assert len(errors) == 1 and "meta/episode_ends: unreadable zarr.json (not JSON" in errors[0], errors
    proc = subprocess.run([sys.executable, "-m", "raydata", "info", str(store)], capture_output=True, text=True)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr and proc.stderr.strip().count("\n") == 0, proc.stderr


# ---------------------------------------------------------------------------------------------------
# non-finite values in every float array
# ---------------------------------------------------------------------------------------------------


def _write_nan(store: Path, path: str, index: tuple[int, ...]) -> str:
    """Write a NaN at ``index`` of ``path`` behind the writer's back; returns the location validate names."""
    array = zarr.open_group(store, mode="r+")[path]
    data = array[:]
    data[index] = np.nan
    array[:] = data
    frame = index[0]
    episode, local = (0, frame) if frame < 13 else (2, frame - 22)
    return f"{path}: episode {episode}, frame {local} (global frame {frame}): "


@pytest.mark.parametrize(("path", "index"), [
    ("data/cameras/front/intrinsics", (9, 0, 0)),
    ("data/cameras/wrist/cam_from_world", (9, 2, 3)),
    ("data/action", (9, 0)),
    ("data/state/eef", (9, 1)),
])
def test_nan_in_any_float_array(store: Path, path: str, index: tuple[int, ...]) -> None:
    _assert_reported(store, [_write_nan(store, path, index) + "NaN or inf"])


@pytest.mark.parametrize(("camera", "index"), [("front", (9, 1, 1, 2)), ("wrist", (30, 0, 0, 0))])
@pytest.mark.parametrize("compact", [False, True])
def test_nan_written_into_rays_is_reported(tmp_path: Path, camera: str, index: tuple[int, ...], compact: bool) -> None:
    """Exact float32 rays keep the NaN and validate names it; compact rays hold int32 steps, where a NaN
    cannot exist (zarr's cast turns it into a huge value), so validate names the frame whose rays no
    longer match K and the pose, and the chunk whose bytes the store never wrote."""
    url = tmp_path / "store.zarr"
    _write(str(url), StoreLayout(frames_per_shard=8, compact_rays=compact))
    where = _write_nan(url, f"data/cameras/{camera}/rays", index)
    errors = _errors(url)
    if not compact:
        assert errors == [f"error: {where}NaN or inf"]
        return
    assert len(errors) == 2, errors
    assert any("was not written at this array" in e for e in errors)
    assert any(e.startswith(f"error: {where}rays disagree with intrinsics and cam_from_world") for e in errors)


# ---------------------------------------------------------------------------------------------------
# stores written without checksums; --quick; progress; --json
# ---------------------------------------------------------------------------------------------------


def test_store_without_checksums_is_a_warning(tmp_path: Path) -> None:
    url = tmp_path / "old.zarr"
    _write(str(url), StoreLayout(frames_per_shard=8, checksum=False))
    problems = validate_store(url)
    assert [p.severity for p in problems] == ["warning"] and "no chunk checksums" in problems[0].message
    # Blosc's own framing still catches truncation of an unchecksummed chunk.
    chunk = url / "data/action/c/0/0"
    chunk.write_bytes(chunk.read_bytes()[:20])
    assert any("data/action" in e and "does not decode" in e for e in _errors(url))


def test_quick_samples_shards_and_says_so(store: Path) -> None:
    (store / RGB / "c/0/0/0/0").unlink()
    # The listing covers every key even in quick mode.
    assert any("chunk missing" in e for e in _errors(store, quick=True))
    result = CliRunner().invoke(main, ["validate", str(store), "--quick"])
    assert result.exit_code == 1 and f"quick: up to {QUICK_UNITS} shards" in result.output


def test_progress_reports_every_stored_object(pristine: Path) -> None:
    seen: dict[str, list[int]] = {}
    def progress(phase: str, advance: int, total: int) -> None:
        seen.setdefault(phase, []).extend([advance, total])

    assert validate_store(pristine, progress=progress) == []
    chunks = seen["chunks"]
    assert sum(chunks[::2]) == chunks[1] > 20  # 5 shards x 5 image arrays plus the low-dimensional chunks
    assert sum(seen["rays"][::2]) == 2 * 35


def test_validate_json_of_damage(store: Path) -> None:
    (store / RGB / "c/4/0/0/0").unlink()
    result = CliRunner().invoke(main, ["validate", str(store), "--json"])
    assert result.exit_code == 1
    report = json.loads(result.stdout)
    assert report["valid"] is False
    assert [p["where"] for p in report["problems"]] == [f"{RGB}: episode 2, frames 10-12 (global frames 32-34)"]


# ---------------------------------------------------------------------------------------------------
# info: readable at 80 columns, names, ROS-style unset fps / world frame, damage in one line
# ---------------------------------------------------------------------------------------------------


def test_info_at_80_columns_with_names_and_unset_fields(tmp_path: Path) -> None:
    url = str(tmp_path / "ros.zarr")
    ep = synthetic_episode(0)
    with StoreWriter(url) as writer, writer.episode(ep.source_id, ep.task, ep.cameras) as episode:
        episode.set_names(action_names=[f"joint_{i}" for i in range(7)], state_names={"eef": ["x", "y", "z"]})
        episode.append(ep.frames)
    proc = subprocess.run([sys.executable, "-m", "raydata", "info", url], capture_output=True, text=True,
                          env={**os.environ, "COLUMNS": "80"})
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0] == url  # the store's path, whole however long the folder's (so it is not held to 80)
    assert max(len(line) for line in lines[1:]) <= 80, proc.stdout
    out = proc.stdout
    assert "None" not in out and "irregular" in out and "not set" in out
    assert "joint_0" in out and "state eef (3): x, y, z" in out
    for cam in ("front", "wrist", "raw"):  # each camera's row starts with its full name
        assert any(line.lstrip("│ ").startswith(cam) for line in lines), out
    d = json.loads(CliRunner().invoke(main, ["info", url, "--json"]).stdout)
    assert d["action_names"][0] == "joint_0" and d["state_names"]["eef"] == ["x", "y", "z"]
    assert d["fps"] is None and d["damaged"] == []


# ---------------------------------------------------------------------------------------------------
# camera validity: one definition for the writer and the validator (issue 14)
# ---------------------------------------------------------------------------------------------------


def _one_camera_episode(pose: np.ndarray) -> Episode:
    T = 2
    frames = Frames(
        timestamp=np.arange(T, dtype=np.int64), action=np.zeros((T, 2), np.float32), state={},
        cameras={"cam": CameraFrames(rgb=np.full((T, 16, 16, 3), 7, np.uint8),
                                     intrinsics=intrinsics_from_fovy(60, 16, 16), cam_from_world=pose)},
    )
    return Episode("ep", frames, {"cam": CameraInfo(16, 16, patch_size=8)})


def test_pose_at_the_tolerance_is_written_and_validates() -> None:
    pose = np.eye(4)
    pose[3, 3] = 1 + 5e-6  # rejected by `validate` before there was one definition of a valid pose
    url = f"memory://{uuid.uuid4().hex}"
    with StoreWriter(url) as writer:
        writer.append_episode(_one_camera_episode(pose))
    assert validate_store(url) == []


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), scale=st.floats(0.0, 3 * CAMERA_ATOL),
       bottom=st.floats(-3 * CAMERA_ATOL, 3 * CAMERA_ATOL))
def test_any_pose_the_writer_accepts_validates(seed: int, scale: float, bottom: float) -> None:
    rng = np.random.default_rng(seed)
    pose = np.eye(4)
    pose[:3, :3] = Rotation.random(random_state=seed).as_matrix() + scale * rng.normal(size=(3, 3))
    pose[:3, 3] = rng.normal(size=3)
    pose[3] += bottom * rng.normal(size=4)
    url = f"memory://{uuid.uuid4().hex}"
    try:
        with StoreWriter(url) as writer:
            writer.append_episode(_one_camera_episode(pose))
    except StoreInputError:
        return  # refused: nothing to validate
    assert validate_store(url) == []


def test_reader_reports_damage_as_one_store_error(store: Path) -> None:
    chunk = store / "data/action/c/0/0"
    _flip(chunk, chunk.stat().st_size // 2)
    with pytest.raises(StoreError, match=r"data/action: frames \[0, 35\) unreadable \(checksum mismatch"):
        StoreReader(store).lowdim("data/action")
