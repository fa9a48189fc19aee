"""Training straight from a compressed store: streamed batches equal cached ones, --cache modes, a short run."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from torch.utils.data import DataLoader
from train_fixtures import tiny_cfg

from raydata.cli import main
from raydata.store import StoreLayout, StoreReader
from raydata.store import format as fmt
from raydata.train.data import (
    BatchIndexSampler,
    DecodedCache,
    GeometryRays,
    StoreDataset,
    StreamedFrames,
    decoded_bytes,
    load_arrays,
    resolve_cache,
)
from raydata.train.loop import train
from raydata.train.synthetic import make_store


@pytest.fixture(scope="module")
def stores(tmp_path_factory) -> dict[str, str]:
    """2 episodes x 40 frames at 32x32 per codec: batches span a full and a partial shard."""
    root = tmp_path_factory.mktemp("stream")
    return {c: make_store(root / f"{c}.zarr", episodes=2, frames=40, size=32, layout=StoreLayout(rgb_codec=c))
            for c in ("raw", "png", "jpeg")}


def _arrays(url: str, cache: Path | None, stream: bool):
    r = StoreReader(url)
    a = r.lowdim(fmt.ACTION).shape[1]
    return load_arrays(r, sorted(r.cameras), 10, True, 16, cache, np.zeros(a, np.float32), np.ones(a, np.float32),
                       stream=stream)


@pytest.mark.parametrize("codec, workers", [("raw", 0), ("png", 0), ("jpeg", 0), ("jpeg", 1)])
def test_streamed_batches_equal_cached(stores: dict[str, str], codec: str, workers: int, tmp_path: Path) -> None:
    """Same sampler, same batches: exact for every codec, since the cache holds the store's decoded
    frames (for jpeg: the same lossy decode), and both equal what zarr itself decodes."""
    url = stores[codec]
    streamed, cached = _arrays(url, None, True), _arrays(url, tmp_path / "cache", False)
    # Compact rays (a shard per chunk) are pooled from K and poses, rounded like the stored ones.
    assert all(isinstance(v, StreamedFrames) for v in streamed.rgb)
    assert all(isinstance(v, GeometryRays) for v in streamed.rays)
    loaders = [DataLoader(StoreDataset(a), batch_size=None, num_workers=workers,
                          sampler=BatchIndexSampler(80, 16, seed=1)) for a in (streamed, cached)]
    reader = StoreReader(url)
    for _, (s, c) in zip(range(6), zip(*loaders, strict=True), strict=False):  # the first 6 batches
        assert s.keys() == c.keys()
        for key in s:
            assert torch.equal(s[key], c[key]), key
        idx = s["frame"].numpy()
        for v, cam in enumerate(sorted(reader.cameras)):
            np.testing.assert_array_equal(s["images"][:, v].numpy(), reader.array(fmt.camera_array(cam, "rgb"))[:][idx])


def test_jpeg_stream_close_to_raw_pixels(stores: dict[str, str]) -> None:
    idx = [0, 5, 39, 40, 63, 64, 79]
    jpeg, raw = StoreDataset(_arrays(stores["jpeg"], None,
                                     True))[idx], StoreDataset(_arrays(stores["raw"], None, True))[idx]
    diff = (jpeg["images"].float() - raw["images"].float()).abs()
    assert 0 < diff.mean() < 3
    for key in ("rays", "actions", "lang", "frame"):
        assert torch.equal(jpeg[key], raw[key]), key


def test_streamed_frames_pickle_and_index(stores: dict[str, str]) -> None:
    frames = StreamedFrames(StoreReader(stores["png"]), fmt.camera_array("agentview", "rgb"))
    again = pickle.loads(pickle.dumps(frames))
    full = StoreReader(stores["png"]).read(fmt.camera_array("agentview", "rgb"), 0, 80)
    np.testing.assert_array_equal(again[3], full[3])
    np.testing.assert_array_equal(again[70:75], full[70:75])
    np.testing.assert_array_equal(again[np.array([79, 0, 64])], full[[79, 0, 64]])
    with pytest.raises(IndexError, match="outside the committed"):
        again[np.array([80])]


def test_cache_modes(stores: dict[str, str], tmp_path: Path) -> None:
    r = StoreReader(stores["jpeg"])
    cams = sorted(r.cameras)
    need = decoded_bytes(r, cams, True)
    assert need == 80 * 3 * (32 * 32 * 3 + 2 * 2 * 6 * 4)
    assert resolve_cache(r, cams, True, "off", tmp_path / "c", 100.0) is None
    assert resolve_cache(r, cams, True, str(tmp_path / "mine"), tmp_path / "c", 0.0) == tmp_path / "mine"
    assert resolve_cache(r, cams, True, "auto", tmp_path / "c", need / 1e9) == tmp_path / "c"
    assert resolve_cache(r, cams, True, "auto", tmp_path / "c", (need - 1) / 1e9) is None  # over budget: stream
    # a cache already built counts as fitting, whatever the budget
    _arrays(stores["jpeg"], tmp_path / "built", False)
    assert DecodedCache(r, tmp_path / "built").complete(cams, True)
    assert resolve_cache(r, cams, True, "auto", tmp_path / "built", 0.0) == tmp_path / "built"


def test_train_from_jpeg_store_without_cache(stores: dict[str, str], tmp_path: Path) -> None:
    cfg = tiny_cfg(stores["jpeg"], tmp_path / "run", steps=3, batch_size=8)
    cfg.data.cache = "off"
    result = train(cfg, progress=False)
    assert result.step == 3 and np.isfinite(result.losses).all()
    assert not (tmp_path / "run" / "cache").exists()  # nothing decoded to disk


def test_train_cli_cache_flags(stores: dict[str, str], tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "cli"
    result = runner.invoke(main, ["train", "rayvit", "--store", stores["jpeg"], "--preset", "tiny", "--steps", "2",
                                  "--batch-size", "8", "--cache", "auto", "--cache-budget", "0", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert not (out / "cache").exists()  # budget 0: streamed
    bad = runner.invoke(main, ["train", "rayvit", "--store", stores["jpeg"], "--cache-budget", "-1"])
    assert bad.exit_code == 2


def test_streaming_from_an_fsspec_store() -> None:
    """Remote stores (here fsspec's memory://, as s3:// goes) stream through zarr's store API with ranged reads."""
    import uuid

    url = make_store(f"memory://stream-{uuid.uuid4().hex}.zarr", episodes=2, frames=40, size=32,
                     layout=StoreLayout(rgb_codec="jpeg"))
    reader = StoreReader(url)
    idx = [0, 5, 63, 64, 79]
    batch = StoreDataset(_arrays(url, None, True))[idx]
    for v, cam in enumerate(sorted(reader.cameras)):
        np.testing.assert_array_equal(batch["images"][:, v].numpy(), reader.array(fmt.camera_array(cam, "rgb"))[:][idx])
        np.testing.assert_array_equal(batch["rays"][:, v].numpy(), reader.rays(cam, 0, 80)[idx])
