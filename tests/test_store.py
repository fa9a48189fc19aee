"""Store format v1: round trips, atomic episodes, resume, crash safety, validation."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import crash_writer
import numpy as np
import pytest
import zarr
from store_fixtures import H, W, slice_frames, synthetic_episode

from raydata.errors import StoreError, StoreInputError
from raydata.geometry import Distortion, patch_rays
from raydata.store import (
    CameraFrames,
    CameraInfo,
    Episode,
    Frames,
    StoreReader,
    StoreWriter,
    recompute_rays,
    set_camera_geometry,
    validate_store,
)
from raydata.store import format as fmt

TESTS = Path(__file__).parent


def _write(url: str, n: int = 3) -> list[Episode]:
    episodes = [synthetic_episode(i) for i in range(n)]
    with StoreWriter(url, fps=20, world_frame="robot_base") as writer:
        for ep in episodes:
            writer.append_episode(ep)
    return episodes


def _assert_episode_equal(got: Episode, want: Episode) -> None:
    T = len(want.frames)
    assert got.source_id == want.source_id and got.task == want.task
    np.testing.assert_array_equal(got.frames.timestamp, want.frames.timestamp)
    assert got.frames.action.dtype == np.float32
    np.testing.assert_array_equal(got.frames.action, want.frames.action)
    assert set(got.frames.state) == set(want.frames.state)
    for key, value in want.frames.state.items():
        np.testing.assert_array_equal(got.frames.state[key], value)
    for cam, data in want.frames.cameras.items():
        g = got.frames.cameras[cam]
        np.testing.assert_array_equal(g.rgb, data.rgb)
        if data.intrinsics is None:
            assert g.intrinsics is None and g.cam_from_world is None
            continue
        np.testing.assert_array_equal(g.intrinsics, np.broadcast_to(data.intrinsics, (T, 3, 3)).astype(np.float32))
        np.testing.assert_array_equal(g.cam_from_world, np.broadcast_to(data.cam_from_world, (T, 4, 4)))
        assert got.cameras[cam] == want.cameras[cam] or got.cameras[cam].distortion == want.cameras[cam].distortion


@pytest.mark.parametrize("kind", ["local", "memory"])
def test_round_trip_bit_for_bit(tmp_path: Path, kind: str) -> None:
    url = str(tmp_path / "s.zarr") if kind == "local" else f"memory://{uuid.uuid4().hex}"
    episodes = _write(url)
    reader = StoreReader(url)
    assert reader.num_episodes == 3
    assert reader.num_frames == sum(len(e.frames) for e in episodes)
    for i, want in enumerate(episodes):
        _assert_episode_equal(reader.load_episode(i), want)
    assert reader.cameras["raw"]["calibrated"] is False
    assert not reader.has_array(fmt.camera_array("raw", "rays"))
    assert reader.cameras["wrist"]["distortion_model"] == "plumb_bob"
    assert validate_store(url) == []


def test_readable_with_plain_zarr(store_url: str) -> None:
    episodes = _write(store_url, 2)
    root = zarr.open_group(store_url, mode="r")
    info = root.attrs["raydata"]
    assert info["format"] == "raydata" and info["version"] == 1
    ends = root["meta/episode_ends"][:]
    np.testing.assert_array_equal(ends, np.cumsum([len(e.frames) for e in episodes]))
    start = ends[0]
    np.testing.assert_array_equal(root["data/cameras/front/rgb"][start], episodes[1].frames.cameras["front"].rgb[0])
    rays = root["data/cameras/wrist/rays"][start]
    assert rays.shape == (H // 16, W // 16, 6)
    assert list(root["meta/episode_source"][:]) == ["synthetic-0", "synthetic-1"]
    assert [info["tasks"][i] for i in root["meta/episode_task"][:]] == ["lift", "stack"]


def test_rays_match_geometry_module(store_url: str) -> None:
    episodes = _write(store_url, 2)
    reader = StoreReader(store_url)
    info = episodes[1].cameras["wrist"]
    start, stop = reader.episode_range(1)
    cam = episodes[1].frames.cameras["wrist"]
    expected = patch_rays(cam.intrinsics.astype(np.float32), cam.cam_from_world, H, W, 16, info.distortion)
    # Compact rays are rounded to RAY_QUANTUM: within half of it of patch_rays.
    np.testing.assert_allclose(reader.rays("wrist", start, stop), expected, atol=fmt.RAY_QUANTUM / 2 + 1e-6)


def test_streamed_episode_equals_whole_episode(tmp_path: Path) -> None:
    ep = synthetic_episode(4, length=23)
    _write_one = StoreWriter(str(tmp_path / "whole.zarr"))
    _write_one.append_episode(ep)
    _write_one.close()
    with (StoreWriter(str(tmp_path / "streamed.zarr")) as writer,
          writer.episode(ep.source_id, ep.task, ep.cameras) as epw):
        for start in range(0, 23, 5):
            epw.append(slice_frames(ep.frames, start, start + 5))
    a, b = StoreReader(str(tmp_path / "whole.zarr")), StoreReader(str(tmp_path / "streamed.zarr"))
    _assert_episode_equal(b.load_episode(0), ep)
    np.testing.assert_array_equal(a.rays("wrist", 0, 23), b.rays("wrist", 0, 23))


def test_resume_skips_committed_sources(store_url: str) -> None:
    _write(store_url, 2)
    with StoreWriter(store_url) as writer:
        assert writer.has_source("synthetic-1") and not writer.has_source("synthetic-2")
        with pytest.raises(StoreInputError, match="already in the store"):
            writer.append_episode(synthetic_episode(1))
        writer.append_episode(synthetic_episode(2))
    assert StoreReader(store_url).episode_sources == ["synthetic-0", "synthetic-1", "synthetic-2"]


def test_stats_and_action_windows(store_url: str) -> None:
    episodes = _write(store_url, 3)
    reader = StoreReader(store_url)
    actions = np.concatenate([e.frames.action for e in episodes]).astype(np.float64)
    stats = reader.stats("action")
    np.testing.assert_allclose(stats.mean, actions.mean(axis=0), rtol=1e-6)
    np.testing.assert_allclose(stats.std, actions.std(axis=0), rtol=1e-6)
    np.testing.assert_array_equal(stats.maximum, actions.max(axis=0))
    qpos = np.concatenate([e.frames.state["qpos"] for e in episodes])
    np.testing.assert_allclose(reader.stats("state/qpos").mean, qpos.mean(axis=0), rtol=1e-5)
    start, stop = reader.episode_range(1)
    window = reader.action_window(stop - 3, 10)
    np.testing.assert_array_equal(window[:3], episodes[1].frames.action[-3:])
    np.testing.assert_array_equal(window[3:], np.repeat(episodes[1].frames.action[-1:], 7, axis=0))
    np.testing.assert_array_equal(reader.action_window(start, 2), episodes[1].frames.action[:2])


def _bad(ep: Episode, **changes: object) -> Episode:
    frames = ep.frames
    cams = dict(frames.cameras)
    for key, value in changes.items():
        cam, field = key.split("__")
        cams[cam] = CameraFrames(**{**vars(cams[cam]), field: value})
    return Episode(ep.source_id, Frames(frames.timestamp, frames.action, frames.state, cams), ep.cameras, ep.task)


@pytest.mark.parametrize(
    ("make_bad", "message"),
    [
        (lambda ep: _bad(ep,
                         wrist__cam_from_world=np.where(np.arange(len(ep.frames))[:, None, None] == 3, np.nan,
                                                        ep.frames.cameras["wrist"].cam_from_world)),
         r"camera wrist cam_from_world: cam_from_world: contains NaN or inf at index \(3,\)"),
        (lambda ep: _bad(ep, front__cam_from_world=np.diag([1.0, 1.0, 1.2, 1.0])), "not orthonormal"),
        (lambda ep: _bad(ep, front__intrinsics=np.diag([-5.0, 5.0, 1.0])), "focal lengths must be positive"),
        (lambda ep: _bad(ep, front__rgb=np.zeros((len(ep.frames), H + 1, W, 3), np.uint8)), "camera info says 48x32"),
        (lambda ep: _bad(ep, raw__intrinsics=np.eye(3)), "calibrate all episodes alike"),
        (lambda ep: Episode(ep.source_id,
                            Frames(ep.frames.timestamp[::-1].copy(), ep.frames.action, ep.frames.state,
                                   ep.frames.cameras), ep.cameras),
         "timestamps go backwards"),
        (lambda ep: Episode(ep.source_id,
                            Frames(ep.frames.timestamp, np.full_like(ep.frames.action, np.nan), ep.frames.state,
                                   ep.frames.cameras), ep.cameras),
         "action, frame 0: NaN or inf"),
    ],
)
def test_bad_input_is_rejected_and_loses_nothing(store_url: str, make_bad, message: str) -> None:
    episodes = _write(store_url, 2)
    with StoreWriter(store_url) as writer:
        with pytest.raises(StoreInputError, match=message) as info:
            writer.append_episode(make_bad(synthetic_episode(7)))
        assert "episode 2 (synthetic-7)" in str(info.value)
        writer.append_episode(synthetic_episode(8))  # the writer is still usable
    reader = StoreReader(store_url)
    assert reader.episode_sources == ["synthetic-0", "synthetic-1", "synthetic-8"]
    for i, want in enumerate(episodes):
        _assert_episode_equal(reader.load_episode(i), want)
    assert validate_store(store_url) == []


def test_exception_inside_episode_rolls_back(store_url: str) -> None:
    _write(store_url, 1)
    ep = synthetic_episode(5, length=20)
    with (StoreWriter(store_url) as writer, pytest.raises(RuntimeError),
          writer.episode(ep.source_id, ep.task, ep.cameras) as epw):
        epw.append(slice_frames(ep.frames, 0, 10))
        raise RuntimeError("source broke mid-episode")
    reader = StoreReader(store_url)
    assert reader.num_episodes == 1
    assert reader.array(fmt.ACTION).shape[0] == reader.num_frames
    assert validate_store(store_url) == []


def test_second_writer_is_refused(store_url: str) -> None:
    with StoreWriter(store_url), pytest.raises(StoreError, match="another process is writing"):
        StoreWriter(store_url)


def test_not_a_store_is_a_clear_error(tmp_path: Path) -> None:
    zarr.open_group(str(tmp_path / "plain.zarr"), mode="w").attrs["x"] = 1
    with pytest.raises(StoreError, match="not a raydata store"):
        StoreReader(str(tmp_path / "plain.zarr"))
    with pytest.raises(StoreError, match="no zarr store here"):
        StoreReader(str(tmp_path / "missing.zarr"))


def test_crash_safety_under_sigkill(tmp_path: Path) -> None:
    """A writer killed at random moments (>= 20 kills) never loses or corrupts committed episodes."""
    url = str(tmp_path / "crash.zarr")
    total = 400
    rng = np.random.default_rng(0)
    env = {**os.environ, "PYTHONPATH": f"{TESTS}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    previous = 0
    kills = 0
    episode_s = 0.0
    while kills < 20:
        proc = crash_writer.ForkedWriter(url, total)  # forked from a server that imported raydata once
        assert proc.readline().strip() == b"opened"
        if not episode_s:  # the first run times one episode: kill moments scale with the machine's speed
            t0 = time.monotonic()
            assert proc.readline().startswith(b"committed")
            episode_s = time.monotonic() - t0
        time.sleep(float(rng.uniform(0.05, 2.0)) * episode_s)  # anywhere in the first two episodes
        proc.kill()
        kills += 1
        problems = [p for p in validate_store(url) if p.severity == "error"]
        assert problems == [], problems
        reader = StoreReader(url)
        assert reader.num_episodes >= previous
        assert reader.episode_sources == [f"synthetic-{i}" for i in range(reader.num_episodes)]
        for e in sorted({0, reader.num_episodes - 1}):
            if reader.num_episodes:
                _assert_episode_equal(reader.load_episode(e), synthetic_episode(e, length=40))
        previous = reader.num_episodes
    assert 0 < previous < total, "kills should have landed mid-run"
    small_total = previous + 3
    done = subprocess.run([sys.executable, str(TESTS / "crash_writer.py"), url, str(small_total)], env=env,
                          capture_output=True)
    assert done.returncode == 0, done.stderr.decode()
    reader = StoreReader(url)
    assert reader.episode_sources == [f"synthetic-{i}" for i in range(small_total)]  # no duplicates
    assert validate_store(url) == []


# ---------------------------------------------------------------------------------------------------
# validate: every corruption is caught and located
# ---------------------------------------------------------------------------------------------------


def _corrupt(url: str, path: str, index: tuple, value: object) -> None:
    array = zarr.open_group(url, mode="r+")[path]
    data = array[:]
    data[index] = value
    array[:] = data


@pytest.mark.parametrize(
    ("path", "index", "value", "expected"),
    [
        ("data/cameras/wrist/cam_from_world", (17, 0, 0), 1.3,
         "data/cameras/wrist/cam_from_world: episode 1, frame {f17}"),
        ("data/cameras/front/intrinsics", (4, 0, 0), -10.0, "data/cameras/front/intrinsics: episode 0, frame 4"),
        ("data/cameras/front/rays", (9, 1, 1, 2), 5.0, "data/cameras/front/rays: episode 0, frame 9"),
        ("data/action", (2, 3), np.nan, "data/action: episode 0, frame 2"),
        ("data/timestamp", (6,), 0, "data/timestamp: episode 0, frame 6"),
        ("data/cameras/wrist/cam_from_world", (2, 1, 3), np.inf,
         "data/cameras/wrist/cam_from_world: episode 0, frame 2"),
        ("data/cameras/front/intrinsics", (5, 1, 0), 0.5, "data/cameras/front/intrinsics: episode 0, frame 5"),
    ],
)
def test_validate_locates_corruption(store_url: str, path: str, index: tuple, value: object, expected: str) -> None:
    episodes = _write(store_url, 3)
    n0 = len(episodes[0].frames)
    _corrupt(store_url, path, index, value)
    problems = [p for p in validate_store(store_url) if p.severity == "error"]
    assert len(problems) >= 1
    assert any(str(p).startswith("error: " + expected.format(f17=17 - n0)) for p in problems), problems


def test_validate_rejects_nonmonotone_ends_and_short_arrays(store_url: str) -> None:
    _write(store_url, 3)
    root = zarr.open_group(store_url, mode="r+")
    ends = root["meta/episode_ends"][:]
    root["meta/episode_ends"][:] = [ends[1], ends[0], ends[2]]
    assert any("episode_ends not strictly increasing" in str(p) for p in validate_store(store_url))
    root["meta/episode_ends"][:] = ends
    root["data/cameras/wrist/rgb"].resize((int(ends[-1]) - 2, H, W, 3))
    problems = validate_store(store_url)
    assert any(f"data/cameras/wrist/rgb: {int(ends[-1]) - 2} frames, but episode_ends says {int(ends[-1])}" in str(p)
               for p in problems), problems


def test_recompute_rays_with_new_patch_size(store_url: str) -> None:
    _write(store_url, 2)
    done = recompute_rays(store_url, patch_size=4)
    assert set(done) == {"front", "wrist"}
    reader = StoreReader(store_url)
    assert reader.rays("front", 0, 1).shape == (1, H // 4, W // 4, 6)
    assert reader.cameras["front"]["patch_size"] == 4
    assert validate_store(store_url) == []


def test_set_camera_geometry_calibrates_a_raw_camera(store_url: str) -> None:
    _write(store_url, 2)
    K = np.array([[40.0, 0, 23.5], [0, 40.0, 15.5], [0, 0, 1]])
    with pytest.raises(StoreInputError, match="not orthonormal"):
        set_camera_geometry(store_url, "raw", intrinsics=K, cam_from_world=np.diag([2.0, 1, 1, 1]),
                            distortion=None, calibration={})
    assert StoreReader(store_url).cameras["raw"]["calibrated"] is False  # nothing written on error
    skewed = K + [[0, 0.5, 0], [0, 0, 0], [0, 0, 0]]
    with pytest.raises(StoreInputError, match="skew"):
        set_camera_geometry(store_url, "raw", intrinsics=skewed, cam_from_world=np.eye(4),
                            distortion=Distortion("plumb_bob", (0.1, 0, 0, 0)), calibration={})
    assert StoreReader(store_url).cameras["raw"]["calibrated"] is False
    assert not StoreReader(store_url).has_array(fmt.camera_array("raw", "intrinsics"))
    set_camera_geometry(store_url, "raw", intrinsics=K, cam_from_world=np.eye(4), distortion=None,
                        calibration={"method": "apriltag", "reprojection_rms_px": 0.4})
    reader = StoreReader(store_url)
    assert reader.cameras["raw"]["calibrated"] and reader.cameras["raw"]["calibration"]["method"] == "apriltag"
    np.testing.assert_allclose(reader.rays("raw", 0, 1)[0], patch_rays(K, np.eye(4), H, W, 16)[...],
                               atol=fmt.RAY_QUANTUM / 2 + 1e-6)
    assert validate_store(store_url) == []


class _Killed(BaseException):
    """Stands for the process dying: raised by every store write after the chosen one."""


def test_every_write_boundary_of_a_commit_is_safe(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Fault injection at each store write of an append: the store always opens and validates."""
    import shutil

    from zarr.storage import LocalStore

    template = str(tmp_path / "template.zarr")
    _write(template, 1)
    real_set = LocalStore.set
    calls = {"n": 0, "limit": None}

    async def dying_set(self, key, value):  # noqa: ANN001
        calls["n"] += 1
        if calls["limit"] is not None and calls["n"] > calls["limit"]:
            raise _Killed(key)
        return await real_set(self, key, value)

    monkeypatch.setattr(LocalStore, "set", dying_set)
    url = str(tmp_path / "probe.zarr")
    shutil.copytree(template, url)
    with StoreWriter(url) as writer:
        calls["n"] = 0
        writer.append_episode(synthetic_episode(1))
    total = calls["n"]
    assert total > 10
    for limit in range(total):
        shutil.rmtree(url)
        shutil.copytree(template, url)
        calls.update(n=0, limit=None)
        writer = StoreWriter(url)
        calls.update(n=0, limit=limit)
        with pytest.raises(_Killed):
            writer.append_episode(synthetic_episode(1))
        writer.close()
        calls["limit"] = None
        assert [p for p in validate_store(url) if p.severity == "error"] == [], f"killed after write {limit}"
        reader = StoreReader(url)
        assert reader.episode_sources == ["synthetic-0"]
        _assert_episode_equal(reader.load_episode(0), synthetic_episode(0))
        with StoreWriter(url) as resumed:
            resumed.append_episode(synthetic_episode(1))
        assert StoreReader(url).episode_sources == ["synthetic-0", "synthetic-1"]


def test_world_frame_is_declared_by_episodes_and_must_agree(store_url: str) -> None:
    first = synthetic_episode(0)
    first.world_frame = "robot0_base"
    with StoreWriter(store_url) as writer:
        writer.append_episode(first)
        other = synthetic_episode(1)
        other.world_frame = "map"
        with pytest.raises(StoreInputError, match="frame 'map', but the store's world frame is 'robot0_base'"):
            writer.append_episode(other)
        writer.append_episode(synthetic_episode(2))  # no frame named: the store's applies
    reader = StoreReader(store_url)
    assert reader.info["world_frame"] == "robot0_base" and reader.num_episodes == 2


# ---------------------------------------------------------------------------------------------------
# writer edge cases: shard alignment, streaming consistency, failed commits
# ---------------------------------------------------------------------------------------------------


def _data_stats(url: str, key: str) -> tuple[np.ndarray, np.ndarray, int]:
    values = StoreReader(url).lowdim(fmt.ACTION if key == "action" else f"data/{key}").astype(np.float64)
    return values.mean(axis=0), values.std(axis=0), len(values)


@pytest.mark.parametrize("reopen", [False, True])
def test_failed_commit_leaves_stats_of_committed_episodes_only(store_url: str, monkeypatch: pytest.MonkeyPatch,
                                                               reopen: bool) -> None:
    """A commit that dies after the attrs write (stats, tasks) but before episode_ends grows must not
    leak the dead episode into the stats of later episodes, in this writer or the next one."""
    from raydata.store import writer as writer_module

    _write(store_url, 1)
    real = writer_module.append_then_grow

    def dies(*args: object) -> None:
        raise _Killed("before episode_ends")

    with StoreWriter(store_url) as writer:
        monkeypatch.setattr(writer_module, "append_then_grow", dies)
        with pytest.raises(_Killed):
            writer.append_episode(synthetic_episode(5, length=30))
        monkeypatch.setattr(writer_module, "append_then_grow", real)
        assert writer.info["stats"]["episodes"] == 1 or reopen
        if not reopen:
            writer.append_episode(synthetic_episode(6))
    if reopen:
        with StoreWriter(store_url) as writer:
            writer.append_episode(synthetic_episode(6))
    reader = StoreReader(store_url)
    assert reader.episode_sources == ["synthetic-0", "synthetic-6"]
    assert reader.info["stats"]["episodes"] == 2
    for key in ("action", "state/qpos"):
        mean, std, count = _data_stats(store_url, key)
        stored = reader.stats(key)
        assert stored.count == count
        np.testing.assert_allclose(stored.mean, mean, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(stored.std, std, rtol=1e-6, atol=1e-9)


def test_streamed_batches_must_carry_the_same_fields(store_url: str) -> None:
    """The first episode has no store schema to check against: its own batches must agree."""
    ep = synthetic_episode(0, length=12)
    second = slice_frames(ep.frames, 6, 12)
    del second.state["eef"]
    with StoreWriter(store_url) as writer:
        with (pytest.raises(StoreInputError, match=r"episode 0 \(synthetic-0\), frames.*frame 6.*state/eef"),
              writer.episode(ep.source_id, ep.task, ep.cameras) as epw):
            epw.append(slice_frames(ep.frames, 0, 6))
            epw.append(second)
        assert writer.num_episodes == 0
        writer.append_episode(ep)
    assert validate_store(store_url) == []
    _assert_episode_equal(StoreReader(store_url).load_episode(0), ep)


def test_per_frame_intrinsics_of_the_wrong_length_name_the_field(store_url: str) -> None:
    ep = synthetic_episode(0, length=8)
    bad = _bad(ep, wrist__intrinsics=np.broadcast_to(np.eye(3), (5, 3, 3)))
    want = r"camera wrist intrinsics: expected \(3, 3\) or \(8, 3, 3\), got \(5, 3, 3\)"
    with StoreWriter(store_url) as writer, pytest.raises(StoreInputError, match=want):
        writer.append_episode(bad)


def test_camera_model_must_match_the_store(store_url: str) -> None:
    """A later episode with another distortion or patch size would store rays the attrs cannot explain."""
    _write(store_url, 1)
    ep = synthetic_episode(1)
    ep.cameras["wrist"] = CameraInfo(H, W, patch_size=16, distortion=Distortion("plumb_bob", (-0.2, 0.0, 0.0, 0.0)))
    with StoreWriter(store_url) as writer:
        with pytest.raises(StoreInputError, match=r"episode 1 \(synthetic-1\), camera wrist: distortion"):
            writer.append_episode(ep)
        ep.cameras["wrist"] = CameraInfo(H, W, patch_size=8,
                                         distortion=synthetic_episode(0).cameras["wrist"].distortion)
        with pytest.raises(StoreInputError, match=r"camera wrist: patch_size 8, but the store's is 16"):
            writer.append_episode(ep)
        writer.append_episode(synthetic_episode(1))
    assert validate_store(store_url) == []


@pytest.mark.parametrize("lengths", [(3, 2), (5, 9, 4), (8, 8, 1)])
def test_small_shards_partial_tail_and_rollback_after_flush(tmp_path: Path, lengths: tuple[int, ...]) -> None:
    """Episodes shorter than a shard, episodes that start inside a partial shard, streamed batches that
    cross shard boundaries, and an episode rolled back after some of its shards were flushed."""
    layout = fmt.StoreLayout(frames_per_shard=4)
    url = str(tmp_path / "s.zarr")
    episodes = [synthetic_episode(i, length=n) for i, n in enumerate(lengths)]
    with StoreWriter(url, layout=layout) as writer:
        for i, ep in enumerate(episodes):
            # A doomed episode first: long enough to flush whole shards before it fails.
            doomed = synthetic_episode(100 + i, length=11)
            with pytest.raises(RuntimeError), writer.episode(doomed.source_id, doomed.task, doomed.cameras) as epw:
                for start in range(0, 11, 3):
                    epw.append(slice_frames(doomed.frames, start, start + 3))
                assert epw._written > 0, "no shard was flushed before the failure"
                raise RuntimeError("source broke")
            with writer.episode(ep.source_id, ep.task, ep.cameras) as epw:
                for start in range(0, len(ep.frames), 3):
                    epw.append(slice_frames(ep.frames, start, start + 3))
    reader = StoreReader(url)
    assert reader.episode_sources == [e.source_id for e in episodes]
    assert reader.array(fmt.camera_array("front", "rgb")).shards[0] == 4
    for i, want in enumerate(episodes):
        _assert_episode_equal(reader.load_episode(i), want)
    assert validate_store(url) == []


def test_first_commit_dying_after_its_attrs_leaves_no_schema(store_url: str) -> None:
    """The attrs of a first episode that never committed (cameras, state) must not bind the next one."""
    # A real death: a writer that closes removes a store it created without committing anything.
    dies = ("import os, signal, sys\n"
            "from store_fixtures import synthetic_episode\n"
            "from raydata.store import StoreWriter, writer\n"
            "writer.append_then_grow = lambda *args: os.kill(os.getpid(), signal.SIGKILL)\n"
            "StoreWriter(sys.argv[1]).append_episode(synthetic_episode(0))\n")
    env = {**os.environ, "PYTHONPATH": f"{TESTS}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    assert subprocess.run([sys.executable, "-c", dies, store_url], env=env).returncode == -signal.SIGKILL
    assert "raw" in zarr.open_group(store_url, mode="r").attrs["raydata"]["cameras"]  # the dead commit's attrs
    ep = synthetic_episode(1, with_uncalibrated=False)
    del ep.frames.state["eef"]
    with StoreWriter(store_url) as writer:
        writer.append_episode(ep)
    reader = StoreReader(store_url)
    assert sorted(reader.cameras) == ["front", "wrist"] and reader.state_keys == ["qpos"]
    assert validate_store(store_url) == []
