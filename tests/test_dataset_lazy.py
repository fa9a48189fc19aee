"""A dataset opens from its manifest: shards are opened when their frames are read, and checked then."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import dataset_fixtures as DF
import numpy as np
import pytest
import zarr

import raydata.dataset as ds
from raydata.dataset import build_manifest, open_store, read_manifest, shard_entry, validate_dataset, write_manifest
from raydata.errors import DatasetError
from raydata.store import StoreReader
from raydata.store import format as fmt
from raydata.train.data import StoreDataset, load_arrays
from raydata.train.synthetic import make_store

SHARDS = 4
OLD_FIELDS = ("lengths", "episode_tasks", "episode_sources", "bytes")


@pytest.fixture(scope="module")
def lazy_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A dataset of 4 shards of 2 episodes each, of 5..8 frames, each episode its own source."""
    root = tmp_path_factory.mktemp("lazy") / "ds"
    entries = []
    for s in range(SHARDS):
        path = f"shards/s{s}.zarr"
        make_store(root / path, episodes=2, frames=5 + s, size=16, cameras=("agentview",), seed=s)
        zarr.open_array(str(root / path / fmt.EPISODE_SOURCE), mode="r+")[:] = [f"s{s}-e0", f"s{s}-e1"]
        entries.append(shard_entry(StoreReader(str(root / path)), path))
    write_manifest(str(root), build_manifest(entries))
    return root


def old_copy(dataset: Path, out: Path) -> Path:
    """The dataset with a manifest as written before the per-episode fields."""
    shutil.copytree(dataset, out)
    manifest = read_manifest(str(out))
    manifest["shards"] = [{k: v for k, v in e.items() if k not in OLD_FIELDS} for e in manifest["shards"]]
    (out / "dataset.json").write_text(json.dumps(manifest))
    return out


@pytest.fixture
def opens(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The URL of every shard a DatasetReader opens, in order."""
    seen: list[str] = []
    real = ds.StoreReader

    def counting(url: Any, *args: Any, **kwargs: Any) -> StoreReader:
        seen.append(str(url))
        return real(url, *args, **kwargs)

    monkeypatch.setattr(ds, "StoreReader", counting)
    return seen


def first_batch(reader: Any, frames: np.ndarray, stream: bool) -> dict[str, Any]:
    arrays = load_arrays(reader, ["agentview"], 4, True, 8, None, np.full(4, 0.1, np.float32),
                         np.full(4, 2.0, np.float32), stream=stream)
    return StoreDataset(arrays)[frames]


def test_open_reads_only_the_manifest_and_a_batch_opens_only_its_shards(lazy_dataset: Path,
                                                                         opens: list[str]) -> None:
    reader = open_store(str(lazy_dataset))
    assert opens == [str(lazy_dataset / "shards/s0.zarr")]  # the first, for the cameras' attrs
    assert reader.num_frames == sum(2 * (5 + s) for s in range(SHARDS)) and reader.num_shards == SHARDS
    assert reader.episode_sources == [f"s{s}-e{e}" for s in range(SHARDS) for e in range(2)]
    assert reader.tasks == ["lift the ball", "push the ball"] and len(reader.episode_task_index) == 2 * SHARDS
    reader.stats("action"), reader.nbytes_stored(), reader.array(fmt.camera_array("agentview", "rgb")).nbytes_stored()
    assert len(opens) == 1
    last = reader.episode_range(reader.num_episodes - 1)  # frames of the last shard only
    first_batch(reader, np.arange(*last), stream=True)
    assert opens == [str(lazy_dataset / "shards/s0.zarr"), str(lazy_dataset / "shards/s3.zarr")]


def test_lazy_reads_equal_an_old_manifest_which_still_opens(lazy_dataset: Path, tmp_path: Path,
                                                            opens: list[str]) -> None:
    old = open_store(str(old_copy(lazy_dataset, tmp_path / "old")))
    assert len(opens) == SHARDS  # no lengths recorded: every shard opened at once, as before
    lazy = open_store(str(lazy_dataset))
    DF.assert_same_episodes(lazy, old)
    np.testing.assert_array_equal(lazy.episode_task_index, old.episode_task_index)
    assert lazy.nbytes_stored() == old.nbytes_stored()
    frames = np.sort(np.random.default_rng(0).choice(lazy.num_frames, 12, replace=False))
    streamed, in_ram = first_batch(lazy, frames, stream=True), first_batch(old, frames, stream=False)
    for key in ("images", "rays", "actions", "lang", "frame"):
        np.testing.assert_array_equal(streamed[key].numpy(), in_ram[key].numpy(), err_msg=key)


def test_recorded_lengths_that_disagree_with_the_shard_are_one_line_when_read(lazy_dataset: Path,
                                                                              tmp_path: Path) -> None:
    copy = tmp_path / "ds"
    shutil.copytree(lazy_dataset, copy)
    manifest = read_manifest(str(copy))
    manifest["shards"][2]["lengths"] = [6, 8]  # shard s2 holds 7 + 7: same total, other boundaries
    (copy / "dataset.json").write_text(json.dumps(manifest))
    reader = open_store(str(copy))  # the manifest alone is consistent
    start, _ = reader.episode_range(0)
    reader.read(fmt.ACTION, start, start + 3)  # shard s0 reads
    with pytest.raises(DatasetError) as err:
        reader.read(fmt.ACTION, 0, reader.num_frames)
    assert str(err.value) == (f"{copy}: shard shards/s2.zarr: episode 0 has 7 frames, dataset.json records 6 "
                              "(the shard changed after it was recorded; run `raydata validate`)")
    errors = [p for p in validate_dataset(str(copy), quick=True) if p.severity == "error"]
    assert [(p.where, p.message.split(" (")[0]) for p in errors] == [
        ("dataset.json: shard shards/s2.zarr", "episode 0 has frames 7, dataset.json records 6")]


def test_malformed_per_episode_fields_are_one_line_naming_the_field(lazy_dataset: Path, tmp_path: Path) -> None:
    manifest = read_manifest(str(lazy_dataset))
    cases = {"lengths": ([7, 7, 7], "shards[1].lengths: must be a list of 2 non-negative frame counts"),
             "episode_tasks": ([0, 5], "shards[1].episode_tasks: must be a list of 2 indices into the entry's 2"),
             "episode_sources": (["a"], "shards[1].episode_sources: must be a list of 2 strings")}
    for key, (value, message) in cases.items():
        bad = json.loads(json.dumps(manifest))
        bad["shards"][1][key] = value
        with pytest.raises(DatasetError, match=r"^.*dataset\.json: " + message.replace("[", r"\[").replace("]", r"\]")):
            ds.check_manifest(bad, str(lazy_dataset))
    bad = json.loads(json.dumps(manifest))
    bad["shards"][1]["lengths"] = [1, 2]
    with pytest.raises(DatasetError, match=r"shards\[1\]\.lengths: sum to 3 frames, the entry records 12"):
        ds.check_manifest(bad, str(lazy_dataset))
