"""Stores written by earlier raydata versions (tests/fixtures) still open, read and validate the same.

The expected values were read once from each fixture with the code that wrote it; a change of the
reader that alters any of them breaks old stores.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zarr

from raydata.errors import StoreError
from raydata.geometry import Distortion
from raydata.store import CameraInfo, StoreReader, validate_store
from raydata.store import format as fmt

FIXTURES = Path(__file__).parent / "fixtures"
V1_R3 = FIXTURES / "store_v1_r3.zarr"

V1_R3_CAMERAS = {
    "front": CameraInfo(32, 32, 16, Distortion("plumb_bob", (-0.1, 0.01, 0.0, 0.0, 0.0)),
                        {"method": "apriltag", "reprojection_rms_px": 0.314}, "front_optical", "static"),
    "wrist": CameraInfo(32, 32, 8, None, {"method": "synthetic"}, None, "eye_in_hand"),
    "raw": CameraInfo(32, 32, 16, None, {}, None, None),
}


def _copy(tmp_path: Path) -> Path:
    return Path(shutil.copytree(V1_R3, tmp_path / "copy.zarr"))


def _edit_attrs(store: Path, edit: Any) -> None:
    root = zarr.open_group(str(store), mode="r+")
    info = dict(root.attrs[fmt.ATTRS_KEY])  # type: ignore[arg-type]
    edit(info)
    root.attrs[fmt.ATTRS_KEY] = info


def test_v1_r3_reads_as_written() -> None:
    r = StoreReader(V1_R3)
    assert (r.num_episodes, r.num_frames, r.tasks, r.fps, r.state_keys) == (2, 6, ["lift", "stack"], 20, ["qpos"])
    assert r.episode_sources == ["fixture-0", "fixture-1"] and [r.episode_task(e) for e in (0, 1)] == ["lift", "stack"]
    assert r.info["world_frame"] == "table" and r.info["writer"] == "raydata 0.1.0"
    assert r.info["binding"]["scheme"] == "blake2b64-key/1"
    assert r.info["action"] == {"names": ["x", "y", "z", "grip"], "dim": 4}
    assert r.info["state"] == {"qpos": {"names": ["j0", "j1"], "dim": 2}}
    assert list(r.cameras) == ["front", "wrist", "raw"]
    assert {cam: r.camera_info(cam) for cam in r.cameras} == V1_R3_CAMERAS
    keys = ("has_intrinsics", "has_extrinsics", "calibrated", "image_codec", "jpeg_quality")
    flags = {cam: tuple(c[k] for k in keys) for cam, c in r.cameras.items()}
    assert flags == {"front": (True, True, True, "jpeg", 90), "wrist": (True, True, True, "jpeg", 90),
                     "raw": (False, False, False, "jpeg", 90)}
    front, wrist = r.rays("front", 0, 6), r.rays("wrist", 0, 6)
    assert front.shape == (6, 2, 2, 6) and wrist.shape == (6, 4, 4, 6)
    assert float(np.abs(front).sum()) == pytest.approx(51.765380859375, rel=1e-6)
    assert float(np.abs(wrist).sum()) == pytest.approx(161.15386962890625, rel=1e-6)
    batch = r.frames(0, 3)
    assert batch.cameras["raw"].intrinsics is None and batch.cameras["wrist"].rgb.shape == (3, 32, 32, 3)
    assert r.stats("action").count == 6 and r.stats("action").mean[0] == pytest.approx(-0.8814551333586375)
    with pytest.raises(StoreError, match="camera 'raw' is uncalibrated and has no rays"):
        r.rays("raw", 0, 1)
    assert validate_store(V1_R3) == []


@pytest.mark.parametrize(("edit", "message"), [
    (lambda i: i.update(format="other"), "not a raydata store (no attrs['raydata'] with format 'raydata')"),
    (lambda i: i.update(version=2), "format version 2 is not supported (expected 1)"),
    (lambda i: i.update(cameras=[]), "attrs['raydata']['cameras'] is list, not a dict"),
    (lambda i: i.update(tasks="lift"), "attrs['raydata']['tasks'] is str, not a list"),
])
def test_malformed_attrs_are_the_readers_one_line(tmp_path: Path, edit: Any, message: str) -> None:
    store = _copy(tmp_path)
    _edit_attrs(store, edit)
    with pytest.raises(StoreError) as caught:
        StoreReader(store)
    assert str(caught.value) == f"{store}: {message}"


