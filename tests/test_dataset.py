"""Datasets of shards: parallel conversion with local processes, kills, resume, reading, editing."""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import dataset_fixtures as DF
import numpy as np
import pytest
import torch
from click.testing import CliRunner
from s3_fixtures import S3Server

import converters.registry as registry
from converters import ConvertOptions
from raydata.cli import main
from raydata.convert import convert, plan_sources
from raydata.dataset import (
    DatasetError,
    DatasetReader,
    filter_episodes,
    merge,
    open_store,
    read_manifest,
    split,
    validate_dataset,
)
from raydata.errors import ConversionError
from raydata.store import StoreReader, validate_store
from raydata.store import format as fmt

OPTIONS = ConvertOptions(size=DF.SIZE)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Six recordings (three shards of two), ``r02.mcap`` broken; conftest.py's ``serial`` converts them."""
    return DF.write_recordings(tmp_path_factory.mktemp("recs"), n=6)


@pytest.fixture(scope="module")
def sharded(recordings: list[Path], tmp_path_factory: pytest.TempPathFactory) -> str:
    """The recordings in a 3-shard dataset (2 sources per shard, one of them broken)."""
    out = str(tmp_path_factory.mktemp("sharded") / "ds")
    summary = convert(recordings, out, OPTIONS, workers=2, shard_episodes=2)
    assert summary.shards == 3 and len(summary.failed) == 1
    return out


def test_dataset_reads_like_the_serial_store_and_validates(sharded: str, serial: str) -> None:
    reader = open_store(sharded)
    assert isinstance(reader, DatasetReader) and reader.num_shards == 3
    DF.assert_same_episodes(StoreReader(serial), reader)
    assert validate_dataset(sharded) == []
    manifest = read_manifest(sharded)
    assert manifest["episodes"] == 5 and manifest["frames"] == reader.num_frames
    # The manifest's merged stats are the store's stats over all frames, exactly (up to rounding).
    np.testing.assert_allclose(manifest["stats"]["action"]["mean"], StoreReader(serial).stats().mean, rtol=1e-12)
    assert not list(Path(sharded).rglob(".raydata-staging-*"))


def test_rerun_converts_nothing_and_retries_failures(recordings: list[Path], sharded: str, tmp_path: Path) -> None:
    copy = tmp_path / "ds"
    shutil.copytree(sharded, copy)
    again = convert(recordings, str(copy), OPTIONS, workers=2, shard_episodes=2)
    assert [r.status for r in again.results] == ["skipped"] * 2 + ["failed"] + ["skipped"] * 3
    assert read_manifest(str(copy))["shards"] == read_manifest(sharded)["shards"]


def test_shards_committed_but_unrecorded_are_adopted(recordings: list[Path], sharded: str, tmp_path: Path) -> None:
    """A driver killed after shards committed but before it wrote the manifest loses no work."""
    copy = tmp_path / "ds"
    shutil.copytree(sharded, copy)
    (copy / "dataset.json").unlink()
    again = convert(recordings, str(copy), OPTIONS, workers=1, executor="process", shard_episodes=2)
    # Every source the shards already hold is found there (the shard tasks skip them); none converts again.
    assert [r.status for r in again.results] == ["skipped"] * 2 + ["failed"] + ["skipped"] * 3
    DF.assert_same_episodes(open_store(sharded), open_store(str(copy)))


def _convert_cli(recs: list[Path], out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "raydata", "convert", *map(str, recs), "-o", str(out), "--size", "32x32",
            "--shard-episodes", "1", "--json", *extra]


def _assert_complete(out: Path, serial: str) -> None:
    reader = open_store(str(out))
    assert len(set(reader.episode_sources)) == reader.num_episodes  # no duplicate
    DF.assert_same_episodes(StoreReader(serial), reader)  # none lost, same order
    assert validate_dataset(str(out)) == []


@pytest.mark.slow  # ~10-20 driver starts
def test_driver_killed_at_random_points_loses_and_duplicates_nothing(recordings: list[Path], serial: str,
                                                                     tmp_path: Path) -> None:
    out = tmp_path / "ds"
    cmd = _convert_cli(recordings, out, "--workers", "2")
    t0 = time.monotonic()
    full = subprocess.run(cmd, capture_output=True, text=True)
    duration = time.monotonic() - t0
    assert full.returncode == 1 and json.loads(full.stdout)["failed"] == 1, full.stderr
    shutil.rmtree(out)
    rng = random.Random(11)
    kills = completed = 0
    while kills < 10:
        assert kills + completed < 40
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        time.sleep(rng.uniform(0.5, duration))  # from the imports to the end of a whole fresh run
        if proc.poll() is None:
            if kills % 2:
                os.killpg(proc.pid, signal.SIGKILL)  # the driver and its workers, mid-write
            else:
                proc.kill()  # the driver alone: its workers must not write on
            kills += 1
        proc.wait()
        if (out / "dataset.json").exists():
            # Killed at any moment, what the manifest lists is whole and valid.
            assert [p for p in validate_dataset(str(out)) if p.severity == "error"] == []
        if proc.returncode == 1:  # finished before the kill (one recording is broken): start afresh
            completed += 1
            _assert_complete(out, serial)
            shutil.rmtree(out)
    final = subprocess.run(cmd, capture_output=True, text=True)
    summary = json.loads(final.stdout)
    assert summary["failed"] == 1 and summary["converted"] + summary["skipped"] == 5
    _assert_complete(out, serial)


@pytest.fixture
def crash_plugin(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.syspath_prepend(str(DF.install_crash_plugin(tmp_path / "plugin")))
    registry._instances.cache_clear()
    yield tmp_path
    registry._instances.cache_clear()
    sys.modules.pop("crashonce_plugin", None)


def test_killed_worker_is_retried(recordings: list[Path], serial: str, crash_plugin: Path, tmp_path: Path) -> None:
    crash = DF.crash_once_file(tmp_path, recordings[1])
    inputs = [recordings[0], crash, *recordings[2:]]
    out = tmp_path / "ds"
    summary = convert(inputs, str(out), OPTIONS, workers=2, shard_episodes=1)
    assert (tmp_path / f"{crash.resolve()}.crashed").exists()  # the worker really died once
    assert [r.status for r in summary.results] == ["converted"] * 2 + ["failed"] + ["converted"] * 3
    _assert_complete(out, serial)


def test_worker_dying_past_its_retries_fails_its_sources_only(recordings: list[Path], crash_plugin: Path,
                                                             tmp_path: Path) -> None:
    crash = DF.crash_once_file(tmp_path, recordings[1])
    out = tmp_path / "ds"
    summary = convert([recordings[0], crash], str(out), OPTIONS, workers=2, shard_episodes=1, retries=0)
    assert [r.status for r in summary.results] == ["converted", "failed"]
    assert "worker process died" in (summary.failed[0].error or "")
    assert open_store(str(out)).num_episodes == 1
    # The rerun converts it (the converter kills only once), into the same dataset.
    again = convert([recordings[0], crash], str(out), OPTIONS, workers=2, shard_episodes=1, retries=0)
    assert [r.status for r in again.results] == ["skipped", "converted"]


# -- training, bad input, tools ----------------------------------------------------------------------------


def _batches(url: str, seed: int, stream: bool) -> list[dict[str, torch.Tensor]]:
    from raydata.train.data import BatchIndexSampler, StoreDataset, load_arrays, pick_cameras

    reader = open_store(url)
    cams = pick_cameras(reader, None)
    stats = reader.stats("action")
    arrays = load_arrays(reader, cams, 4, True, 8, None, stats.mean.astype(np.float32),
                         np.maximum(stats.std, 1e-6).astype(np.float32), stream=stream)
    dataset = StoreDataset(arrays)
    sampler = iter(BatchIndexSampler(len(dataset), 8, seed=seed))
    return [dataset[next(sampler)] for _ in range(12)]


def test_training_reads_shards_exactly_as_the_single_store(sharded: str, serial: str) -> None:
    torch.set_num_threads(1)
    for seed, stream in ((0, False), (3, True)):  # decoded into RAM, and streamed batch by batch
        for a, b in zip(_batches(serial, seed, stream), _batches(sharded, seed, stream), strict=True):
            assert sorted(a) == sorted(b)
            for key in a:
                torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)


def test_shard_with_other_cameras_is_refused_by_name(recordings: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "ds"
    assert not convert(recordings[:2], str(out), ConvertOptions(size=DF.SIZE, cameras=["front"]), workers=2).failed
    # New recordings (new sources) converted with both cameras cannot join: named camera sets.
    summary = convert(recordings[3:5], str(out), OPTIONS, workers=2)
    assert [r.status for r in summary.results] == ["failed", "failed"]
    assert "cameras ['front', 'wrist'] differ from ['front']" in (summary.failed[0].error or "")
    assert open_store(str(out)).num_episodes == 2 and validate_dataset(str(out)) == []


def test_merge_refuses_other_patch_size_by_name(recordings: list[Path], tmp_path: Path) -> None:
    a, b = str(tmp_path / "a.zarr"), str(tmp_path / "b.zarr")
    convert(recordings[:1], a, OPTIONS)
    convert(recordings[1:2], b, ConvertOptions(size=DF.SIZE, patch_size=8))
    with pytest.raises(DatasetError, match=r"b.zarr: camera 'front' has patch_size 8, but \S*a.zarr has 16"):
        merge([a, b], str(tmp_path / "m"))
    assert not (tmp_path / "m" / "dataset.json").exists()
    result = CliRunner().invoke(main, ["merge", a, b, "-o", str(tmp_path / "m")])
    assert result.exit_code == 1 and "patch_size 8" in result.output and "Traceback" not in result.output


def test_merge_reindexes_tasks_and_refuses_duplicates(recordings: list[Path], tmp_path: Path) -> None:
    a, b = str(tmp_path / "a.zarr"), str(tmp_path / "b.zarr")
    convert(recordings[:2], a, ConvertOptions(size=DF.SIZE, task="stack"))
    convert(recordings[3:4], b, ConvertOptions(size=DF.SIZE, task="pour"))
    convert(recordings[4:5], b, ConvertOptions(size=DF.SIZE, task="stack"))
    # The merged dataset references its inputs outside it: reading them is opted into.
    merged = open_store(str(tmp_path / "m"), allow_external=True) if merge([b, a], str(tmp_path / "m")) else None
    assert merged.tasks == ["pour", "stack"]
    assert [merged.episode_task(e) for e in range(merged.num_episodes)] == ["pour", "stack", "stack", "stack"]
    assert validate_dataset(str(tmp_path / "m"), allow_external=True) == []
    with pytest.raises(DatasetError, match="is in both"):
        merge([a, a], str(tmp_path / "m2"))


def test_validate_names_a_missing_shard_in_one_line(sharded: str, tmp_path: Path) -> None:
    copy = tmp_path / "ds"
    shutil.copytree(sharded, copy)
    gone = read_manifest(str(copy))["shards"][1]["path"]
    shutil.rmtree(copy / gone)
    result = CliRunner().invoke(main, ["validate", str(copy)])
    assert result.exit_code == 1
    lines = [line for line in result.output.splitlines() if line.startswith(("error", "warning"))]
    assert lines == [f"error: dataset.json: shard {gone}: missing (listed in the manifest, not on storage)"]
    reader = open_store(str(copy))  # opened from the manifest: the missing shard is found when read
    with pytest.raises(DatasetError, match=f"shard {gone} listed in dataset.json cannot be opened"):
        reader.read(fmt.ACTION, 0, reader.num_frames)
    (copy / "dataset.json").write_text('{"format": "raydata-dataset", "version": 1, "shards": [{"path": 3')
    torn = CliRunner().invoke(main, ["validate", str(copy)])
    assert torn.exit_code == 1
    errors = [line for line in torn.output.splitlines() if line.startswith("error")]
    assert len(errors) == 1 and errors[0].startswith(f"error: {copy / 'dataset.json'}: cannot read the dataset "
                                                     "manifest: Expecting")


def test_info_and_rays_take_a_dataset(sharded: str, tmp_path: Path) -> None:
    copy = tmp_path / "ds"
    shutil.copytree(sharded, copy)
    info = CliRunner().invoke(main, ["info", str(copy), "--json"])
    assert info.exit_code == 0, info.output
    assert json.loads(info.output)["episodes"] == 5
    rays = CliRunner().invoke(main, ["rays", str(copy), "--patch-size", "8", "--json"])
    assert rays.exit_code == 0, rays.output
    assert read_manifest(str(copy))["geometry"]["cameras"]["front"]["patch_size"] == 8
    assert validate_dataset(str(copy)) == []
    assert open_store(str(copy)).rays("front", 0, 1).shape == (1, 4, 4, 6)


def test_split_and_filter(sharded: str, tmp_path: Path) -> None:
    copy = tmp_path / "ds"
    shutil.copytree(sharded, copy)
    whole = open_store(str(copy))
    result = CliRunner().invoke(main, ["split", str(copy), "--val", "0.4", "--seed", "5", "--json"])
    assert result.exit_code == 0, result.output
    train, val = open_store(str(copy), split="train"), open_store(str(copy), split="val")
    assert val.num_episodes == 2 and train.num_episodes == 3
    assert sorted(train.episode_sources + val.episode_sources) == sorted(whole.episode_sources)
    assert split(str(copy), 0.4, seed=5)["shards"] == read_manifest(str(copy))["shards"]  # same seed, same split
    e = whole.episode_sources.index(val.episode_sources[0])
    a, b = whole.episode_range(e)
    np.testing.assert_array_equal(val.read("data/cameras/front/rgb", 0, b - a),
                                  whole.read("data/cameras/front/rgb", a, b))
    with pytest.raises(DatasetError, match="no split recorded"):
        open_store(sharded, split="val")

    picked = filter_episodes(str(copy), str(tmp_path / "f"), episodes=[1, 3, 4])
    f = open_store(str(tmp_path / "f"), allow_external=True)  # references copy's shards, outside f
    assert f.episode_sources == [whole.episode_sources[i] for i in (1, 3, 4)] and picked["episodes"] == 3
    for i, src in zip(range(3), f.episode_sources, strict=True):
        a, b = f.episode_range(i)
        c, d = whole.episode_range(whole.episode_sources.index(src))
        np.testing.assert_array_equal(f.read("data/action", a, b), whole.read("data/action", c, d))
    np.testing.assert_allclose(f.stats().mean, f.lowdim("data/action").astype(np.float64).mean(axis=0), rtol=1e-9)
    assert validate_dataset(str(tmp_path / "f"), allow_external=True) == []
    bad = CliRunner().invoke(main, ["filter", str(copy), "-o", str(tmp_path / "g"), "--task", "nope"])
    assert bad.exit_code == 1 and "no task 'nope'" in bad.output


def test_parallel_run_refuses_an_existing_single_store(recordings: list[Path], serial: str, tmp_path: Path) -> None:
    store = tmp_path / "s.zarr"
    shutil.copytree(serial, store)
    with pytest.raises(ConversionError, match="is a single store"):
        convert(recordings, str(store), OPTIONS, workers=2)
    assert validate_store(str(store)) == []


def test_plan_order_is_kept_whatever_finishes_first(recordings: list[Path], serial: str, tmp_path: Path) -> None:
    plan = plan_sources(recordings, OPTIONS)
    out = tmp_path / "ds"
    convert(plan, str(out), OPTIONS, workers=2, shard_episodes=1)
    assert open_store(str(out)).episode_sources == StoreReader(serial).episode_sources


def test_dataset_arrays_index_like_store_arrays(sharded: str, serial: str) -> None:
    import pickle

    from raydata.dataset import streamed_frames
    from raydata.train.data import StreamedFrames

    store, data = StoreReader(serial), open_store(sharded)
    path = "data/cameras/wrist/rgb"
    a, b = store.array(path), data.array(path)
    n = store.num_frames
    assert b.shape == (n,) + a.shape[1:] and b.dtype == a.dtype
    rng = np.random.default_rng(0)
    idx = rng.integers(0, n, 17)
    for key in (0, n - 1, -1, slice(5, 30), slice(None, None, 7), idx, (slice(3, 9), 0)):
        expected = a.get_orthogonal_selection((key,)) if isinstance(key, np.ndarray) else a[key]
        np.testing.assert_array_equal(expected, b[key], err_msg=str(key))
    # The streaming loader's per-shard reader crosses to DataLoader workers (pickled) and reads the same frames.
    frames = pickle.loads(pickle.dumps(streamed_frames(data, path, StreamedFrames)))
    np.testing.assert_array_equal(frames[idx], a.get_orthogonal_selection((idx,)))



@pytest.mark.slow  # a local S3 server
def test_recordings_on_s3_into_a_dataset_on_s3(recordings: list[Path], serial: str, s3_server: S3Server,
                                               tmp_path: Path) -> None:
    """URL inputs are listed without reading them, downloaded by the worker converting them and
    removed after; shards and manifest go straight to the object store."""
    import glob
    import tempfile

    import fsspec

    so = s3_server.storage_options
    fs = fsspec.filesystem("s3", **so)
    prefix = s3_server.url("raw").removeprefix("s3://")
    for rec in recordings:
        fs.put_file(str(rec), f"{prefix}/{rec.name}")
    out = s3_server.url("ds")
    summary = convert([f"s3://{prefix}/r0*"], out, OPTIONS, workers=2, shard_episodes=2, storage_options=so)
    assert [Path(r.source.id).name for r in summary.results] == [r.name for r in recordings]
    assert [r.status for r in summary.results] == ["converted"] * 2 + ["failed"] + ["converted"] * 3
    assert summary.results[0].source.id == f"s3://{prefix}/r00.bag"
    assert validate_dataset(out, so) == []
    DF.assert_same_episodes(StoreReader(serial), open_store(out, so), sources=False)
    assert not glob.glob(str(Path(tempfile.gettempdir()) / "raydata-input-*"))
    again = convert([f"s3://{prefix}/r0*"], out, OPTIONS, workers=2, shard_episodes=2, storage_options=so)
    assert [r.status for r in again.results] == ["skipped"] * 2 + ["failed"] + ["skipped"] * 3
    bad = convert([f"s3://{prefix}/nothing*"], out, OPTIONS, workers=2, storage_options=so)
    assert "the pattern matches nothing" in (bad.failed[0].error or "")
    one = convert([f"s3://{prefix}/r00.bag"], str(tmp_path / "one.zarr"), OPTIONS, storage_options=so)  # serially
    assert [r.status for r in one.results] == ["converted"] and StoreReader(str(tmp_path / "one.zarr")).num_frames == 12


@pytest.mark.slow  # builds and steps a tiny model
def test_train_on_one_side_of_a_split(sharded: str, tmp_path: Path) -> None:
    copy = tmp_path / "ds"
    shutil.copytree(sharded, copy)
    split(str(copy), 0.4, seed=2)
    run = tmp_path / "run"
    result = CliRunner().invoke(main, ["train", "rayvit", "--store", str(copy), "--split", "train", "--preset", "tiny",
                                       "--allow-random-init", "--allow-placeholder-language", "--steps", "1",
                                       "--batch-size", "8", "--workers", "0", "--device", "cpu", "--out", str(run),
                                       "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads((run / "config.json").read_text())["data"]["split"] == "train"
    val_only = CliRunner().invoke(main, ["train", "rayvit", "--store", sharded, "--split", "val", "--preset", "tiny",
                                         "--dry-run", "--allow-random-init", "--allow-placeholder-language"])
    assert val_only.exit_code == 1 and "no split recorded" in val_only.output


def test_reads_across_shard_and_selection_boundaries(sharded: str, tmp_path: Path) -> None:
    """Any frame range of a filtered dataset (episodes picked across shards, with gaps) equals the
    same frames gathered episode by episode from the full dataset."""
    whole = open_store(sharded)
    keep = [0, 2, 3]
    filter_episodes(sharded, str(tmp_path / "f"), episodes=keep)
    picked = open_store(str(tmp_path / "f"), allow_external=True)
    expected = np.concatenate([whole.read("data/action", *whole.episode_range(e)) for e in keep])
    rng = np.random.default_rng(1)
    n = picked.num_frames
    assert n == len(expected)
    for _ in range(50):
        a, b = sorted(rng.integers(0, n + 1, 2))
        np.testing.assert_array_equal(picked.read("data/action", int(a), int(b)), expected[a:b])
    idx = rng.integers(0, n, 40)
    np.testing.assert_array_equal(picked.array("data/action")[idx], expected[idx])
    with pytest.raises(IndexError):
        picked.read("data/action", 0, n + 1)
