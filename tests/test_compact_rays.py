"""Compact rays (a shard per chunk, rounded to RAY_QUANTUM, zstd + shuffle) and the layout before them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from raydata.geometry import Distortion, patch_rays
from raydata.store import StoreReader
from raydata.store import format as fmt
from raydata.store.format import StoreLayout
from raydata.store.update import recompute_rays
from raydata.store.validate import validate_store
from raydata.train.data import GeometryRays, StreamedFrames, streamed_rays
from raydata.train.synthetic import HAND_CAMERA, make_store

# Episodes of 50 frames: shards (64 frames) straddle episode ends, and the last one is partial.
EPISODES, FRAMES = 3, 50


def expected_rays(reader: StoreReader, cam: str) -> np.ndarray:
    c = reader.cameras[cam]
    return patch_rays(reader.lowdim(fmt.camera_array(cam, "intrinsics")),
                      reader.lowdim(fmt.camera_array(cam, "cam_from_world")), c["height"], c["width"],
                      c["patch_size"], Distortion.from_dict(c.get("distortion")))


def ray_bytes_per_frame(reader: StoreReader, cam: str) -> float:
    return reader.array(fmt.camera_array(cam, "rays")).nbytes_stored() / reader.num_frames


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    root = tmp_path_factory.mktemp("rays")
    return {
        "compact": make_store(root / "compact.zarr", episodes=EPISODES, frames=FRAMES, size=64),
        "old": make_store(root / "old.zarr", episodes=EPISODES, frames=FRAMES, size=64,
                          layout=StoreLayout(compact_rays=False)),
    }


def test_compact_rays_are_small_within_quantum_and_validate(stores: dict[str, str]) -> None:
    compact, old = StoreReader(stores["compact"]), StoreReader(stores["old"])
    for cam in compact.cameras:
        array = compact.array(fmt.camera_array(cam, "rays"))
        assert array.chunks[0] == 64 and fmt.ray_quantum(array) == fmt.RAY_QUANTUM
        exact = expected_rays(compact, cam)
        got = compact.rays(cam, 0, compact.num_frames)
        assert got.dtype == np.float32 and got.shape == exact.shape
        assert np.abs(got.astype(np.float64) - exact).max() <= fmt.RAY_QUANTUM / 2 + 1e-7
        assert np.array_equal(got, fmt.quantize_rays(exact, fmt.RAY_QUANTUM))
        # The old layout stores the exact float32 values.
        assert np.array_equal(old.rays(cam, 0, old.num_frames), exact.astype(np.float32))
        assert fmt.ray_quantum(old.array(fmt.camera_array(cam, "rays"))) is None
    raw = int(np.prod(compact.array(fmt.camera_array("agentview", "rays")).shape[1:])) * 4
    # A static camera's repeated map costs next to nothing; the moving one's less than in the old layout.
    assert ray_bytes_per_frame(compact, "agentview") < raw / 10
    assert ray_bytes_per_frame(compact, HAND_CAMERA) < 0.75 * ray_bytes_per_frame(old, HAND_CAMERA)
    assert ray_bytes_per_frame(old, "agentview") > raw / 2
    assert validate_store(stores["compact"]) == []
    assert validate_store(stores["compact"], quick=True) == []
    assert validate_store(stores["old"]) == []


def test_streaming_rays_equal_stored_rays_in_both_layouts(stores: dict[str, str]) -> None:
    idx = np.array([0, 49, 50, 63, 64, 149, 7, 7])
    for name, kind in (("compact", GeometryRays), ("old", StreamedFrames)):
        reader = StoreReader(stores[name])
        for cam in reader.cameras:
            source = streamed_rays(reader, fmt.camera_array(cam, "rays"))
            assert isinstance(source, kind)
            assert np.array_equal(source[idx], reader.rays(cam, 0, reader.num_frames)[idx])


def test_recompute_converts_old_layout(tmp_path: Path) -> None:
    url = make_store(tmp_path / "old.zarr", episodes=2, frames=FRAMES, size=64, layout=StoreLayout(compact_rays=False))
    before = StoreReader(url)
    old_rays = {cam: before.rays(cam, 0, before.num_frames) for cam in before.cameras}
    assert before.array(fmt.camera_array(HAND_CAMERA, "rays")).chunks[0] == 1
    recompute_rays(url)
    after = StoreReader(url)
    for cam, rays in old_rays.items():
        array = after.array(fmt.camera_array(cam, "rays"))
        assert array.chunks[0] == 64 and fmt.ray_quantum(array) == fmt.RAY_QUANTUM
        assert np.array_equal(after.rays(cam, 0, after.num_frames), fmt.quantize_rays(rays, fmt.RAY_QUANTUM))
    assert validate_store(url) == []


@pytest.mark.parametrize(("height", "width", "patch"), [(16, 16, 16), (16, 32, 16), (32, 16, 16), (32, 48, 16),
                                                         (16, 16, 8)])
@pytest.mark.parametrize("frames", [10, 70])
def test_compact_rays_round_trip_for_every_patch_grid(tmp_path: Path, height: int, width: int, patch: int,
                                                      frames: int) -> None:
    """Stored rays equal the writer's rounded ``patch_rays`` for grids of one patch, one row, one column and
    more, in a partial chunk and across chunks: the compact layout's filters reorder each chunk, and a
    1x1 grid once came back scrambled (a Fortran-ordered view flattened in memory order)."""
    from raydata.geometry import intrinsics_from_fovy, invert_transform, make_transform
    from raydata.store import CameraFrames, CameraInfo, Episode, Frames, StoreWriter

    rng = np.random.default_rng(frames + height + width)
    K = intrinsics_from_fovy(60, height, width)
    poses = np.stack([invert_transform(make_transform(np.eye(3), [0.1 * t, 0.02 * t, 1.0 + rng.random()]))
                      for t in range(frames)])
    rgb = rng.integers(0, 255, (frames, height, width, 3), dtype=np.uint8)
    url = str(tmp_path / "s.zarr")
    with StoreWriter(url, fps=20, world_frame="base", layout=StoreLayout(frames_per_shard=64)) as w:
        w.append_episode(Episode("e0", Frames(
            timestamp=(50_000_000 * np.arange(frames)).astype(np.int64), action=np.zeros((frames, 2), np.float32),
            state={}, cameras={"cam": CameraFrames(rgb, K, poses)}),
            {"cam": CameraInfo(height, width, patch_size=patch)}, task="t"))
    reader = StoreReader(url)
    stored = reader.array(fmt.camera_array("cam", "rays"))[:]
    expected = fmt.quantize_rays(patch_rays(K.astype(np.float32), poses, height, width, patch), fmt.RAY_QUANTUM)
    assert stored.shape == (frames, height // patch, width // patch, 6)
    np.testing.assert_array_equal(stored, expected)
    assert [p for p in validate_store(url) if p.severity == "error"] == []


@pytest.mark.parametrize("compact", [True, False])
def test_a_camera_beyond_the_compact_range_is_one_line(tmp_path: Path, compact: bool) -> None:
    """Compact rays hold int32 steps of 2^-14: a camera 200 km from the world origin (ray moments ~2e5)
    would wrap around, so the writer refuses it and writes nothing; exact float32 rays take it."""
    from raydata.errors import StoreInputError
    from raydata.geometry import intrinsics_from_fovy, invert_transform, make_transform
    from raydata.store import CameraFrames, CameraInfo, Episode, Frames, StoreWriter

    K = intrinsics_from_fovy(60, 32, 32)
    pose = invert_transform(make_transform(np.diag([1.0, -1.0, -1.0]), [2e5, 0.0, 1.0]))
    episode = Episode("far", Frames(timestamp=np.arange(3, dtype=np.int64) * 50_000_000,
                                    action=np.zeros((3, 2), np.float32), state={},
                                    cameras={"cam": CameraFrames(np.zeros((3, 32, 32, 3), np.uint8), K, pose)}),
                      {"cam": CameraInfo(32, 32)}, task="t")
    url = str(tmp_path / "s.zarr")
    with StoreWriter(url, fps=20, world_frame="base", layout=StoreLayout(compact_rays=compact)) as w:
        if compact:
            with pytest.raises(StoreInputError, match="camera cam: ray components up to .* choose a world frame"):
                w.append_episode(episode)
        else:
            w.append_episode(episode)
    if compact:
        assert not (tmp_path / "s.zarr").exists()  # a refused first episode leaves no store behind
    else:
        assert StoreReader(url).num_episodes == 1
