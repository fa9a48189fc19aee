"""Stores whose rays were pooled at another patch size than the backbone's train without a rewrite:
the rays are pooled again from the stored K and poses, in every loader mode."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import torch
from train_fixtures import tiny_cfg

from raydata.geometry import patch_rays
from raydata.store import StoreReader
from raydata.store import format as fmt
from raydata.train.checkpoint import load_checkpoint
from raydata.train.data import GeometryRays, StoreDataset, load_arrays
from raydata.train.loop import train
from raydata.train.synthetic import make_store


@pytest.fixture(scope="module")
def patch8_store(tmp_path_factory) -> str:
    return make_store(tmp_path_factory.mktemp("patch8") / "p8.zarr", episodes=2, frames=24, size=32, patch_size=8)


def expected_rays(reader: StoreReader, cam: str, patch: int) -> np.ndarray:
    K = reader.lowdim(fmt.camera_array(cam, "intrinsics")).astype(np.float32)
    T = reader.lowdim(fmt.camera_array(cam, "cam_from_world"))
    return patch_rays(K, T, 32, 32, patch)


@pytest.mark.parametrize("mode", ["stream", "cache", "ram"])
def test_rays_are_pooled_at_the_backbone_patch_size(patch8_store: str, tmp_path: Path, mode: str, caplog) -> None:
    reader = StoreReader(patch8_store)
    cams = sorted(reader.cameras)
    assert reader.rays(cams[0], 0, 1).shape == (1, 4, 4, 6)  # the store holds patch-8 rays
    mean, std = np.zeros(4, np.float32), np.ones(4, np.float32)
    with caplog.at_level(logging.INFO, logger="raydata.train.data"):
        arrays = load_arrays(reader, cams, 10, True, 512, tmp_path / "cache" if mode == "cache" else None, mean, std,
                             stream=mode == "stream", patch_size=16)
    assert sum("pooling them from the stored K and poses" in r.getMessage() for r in caplog.records) == 1
    frames = [0, 7, 30, reader.num_frames - 1]
    batch = StoreDataset(arrays)[frames]
    assert batch["rays"].shape == (4, 3, 2, 2, 6)
    for v, cam in enumerate(cams):
        want = expected_rays(reader, cam, 16)[frames]
        np.testing.assert_allclose(batch["rays"][:, v].numpy(), want, atol=1e-6)
        # Independent of patch_rays at 16: pooling is an average, so 2x2 blocks of the stored patch-8 rays agree.
        stored = reader.rays(cam, 0, reader.num_frames)[frames]
        pooled = stored.reshape(4, 2, 2, 2, 2, 6).mean(axis=(2, 4))
        # The stored rays are rounded to RAY_QUANTUM (compact rays): within half of it.
        np.testing.assert_allclose(batch["rays"][:, v].numpy(), pooled, atol=fmt.RAY_QUANTUM / 2 + 1e-6)
    if mode == "cache":
        assert isinstance(arrays.rays[0], np.memmap)
    if mode == "stream":
        assert isinstance(arrays.rays[0], GeometryRays)


def test_backbone_patch_size_that_does_not_divide_the_image_is_one_clear_error(tmp_path: Path) -> None:
    from raydata.errors import StoreError

    url = make_store(tmp_path / "p8.zarr", episodes=1, frames=12, size=40, patch_size=8)
    reader = StoreReader(url)
    with pytest.raises(StoreError, match=r"40x40, not divisible by the backbone's patch size 16"):
        GeometryRays(reader, sorted(reader.cameras)[0], 16)


def test_patch8_store_trains_the_patch16_backbone(patch8_store: str, tmp_path: Path) -> None:
    from raydata.train.rollout import Policy

    cfg = tiny_cfg(patch8_store, tmp_path / "run", steps=2)
    cfg.optim.batch_size = 4
    result = train(cfg)
    assert result.step == 2 and all(np.isfinite(result.losses))
    meta = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")["meta"]
    assert {i["patch_size"] for i in meta["camera_info"].values()} == {16}  # rollouts pool at the trained size
    policy = Policy.load(tmp_path / "run" / "checkpoints" / "last.pt", device="cpu")
    reader = StoreReader(patch8_store)
    cams = policy.cameras
    K = {c: reader.lowdim(fmt.camera_array(c, "intrinsics"))[0] for c in cams}
    T = {c: reader.lowdim(fmt.camera_array(c, "cam_from_world"))[0] for c in cams}
    assert policy.rays(K, T).shape == (len(cams), 2, 2, 6)
    images = {c: reader.read(fmt.camera_array(c, "rgb"), 0, 1)[0] for c in cams}
    with torch.no_grad():
        assert policy(images, K, T, reader.tasks[0]).shape == (cfg.policy.horizon, 4)
