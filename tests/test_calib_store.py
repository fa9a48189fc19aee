"""``raydata calibrate --store S --camera C``: calibration written into a store, end to end through the CLI.

Each store holds an uncalibrated camera whose frames are synthetic tag renders at a known pose;
the CLI must write K, cam_from_world for every frame, rays that validate and provenance, and leave
the store byte for byte unchanged on every bad input.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from calib_fixtures import (
    CAM_FROM_EE,
    CAM_FROM_WORLD,
    LAYOUT,
    SIZE,
    K,
    gripper_tag_views,
    intrinsics_file,
    layout_file,
    pose_errors,
    rgb,
)
from click.testing import CliRunner

from raydata.calib.synthetic import look_at, render_tags
from raydata.cli import main
from raydata.geometry import invert_transform, xyz_quat_from_transform
from raydata.store import CameraFrames, CameraInfo, Episode, Frames, StoreReader, StoreWriter, validate_store
from raydata.store import format as fmt


def _make_store(url: str, images: list[np.ndarray], state: dict[str, np.ndarray] | None = None) -> str:
    n = len(images)
    frames = Frames(timestamp=np.arange(n, dtype=np.int64) * 100_000_000, action=np.zeros((n, 2), np.float32),
                    state=state or {}, cameras={"front": CameraFrames(rgb=np.stack([rgb(i) for i in images]))})
    with StoreWriter(url, fps=10.0) as writer:
        writer.append_episode(Episode("synthetic", frames, {"front": CameraInfo(*SIZE, patch_size=16)},
                                      task="calibrate"))
    return url


def _snapshot(url: str) -> dict[str, str]:
    """sha256 of every file in the store: arrays, chunks and attrs."""
    root = Path(url)
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _calibrate(url: str, *args: str) -> tuple[int, str]:
    res = CliRunner().invoke(main, ["calibrate", "--store", url, "--camera", "front", *args])
    return res.exit_code, res.output


def test_static_apriltag_into_store(tmp_path: Path) -> None:
    images = [render_tags(K, SIZE, LAYOUT, CAM_FROM_WORLD) for _ in range(3)]
    url = _make_store(str(tmp_path / "s.zarr"), images)
    assert StoreReader(url).cameras["front"]["calibrated"] is False
    layout, intr = layout_file(tmp_path), intrinsics_file(tmp_path)
    code, out = _calibrate(url, "--apriltag", "--tags", str(layout), "--intrinsics", str(intr), "--json")
    assert code == 0, out
    cam = json.loads(out[out.index("{"):])["cameras"]["front"]
    assert cam["frames_used"] == 3 and cam["frames_rejected"] == 0

    reader = StoreReader(url)
    info = reader.cameras["front"]
    assert info["calibrated"] and info["has_intrinsics"] and info["has_extrinsics"]
    np.testing.assert_allclose(reader.lowdim(fmt.camera_array("front", "intrinsics")), np.broadcast_to(K, (3, 3, 3)),
                               atol=1e-4)
    poses = reader.lowdim(fmt.camera_array("front", "cam_from_world"))
    assert poses.shape == (3, 4, 4)
    mm, deg = pose_errors(poses, CAM_FROM_WORLD)
    assert mm < 1.0 and deg < 0.1, (mm, deg)  # measured 0.29 mm, 0.026 deg
    assert validate_store(url) == []  # rays agree with the new K and poses
    prov = info["calibration"]
    assert prov["method"] == "apriltag-static" and prov["reprojection_rms_px"] < 0.1 and prov["frames_used"] == 3
    assert prov["date"][:2] == "20" and prov["inputs"] == {"store": url, "tags": str(layout), "intrinsics": str(intr)}


def _blank() -> np.ndarray:
    return np.full(SIZE, 128, np.uint8)


@pytest.mark.parametrize("case", ["no tag detected", "unknown tag id", "tag size missing", "no frames show the layout"])
def test_bad_input_leaves_the_store_unchanged(tmp_path: Path, case: str) -> None:
    images = [_blank(), _blank()] if case == "no tag detected" else [render_tags(K, SIZE, LAYOUT, CAM_FROM_WORLD)]
    url = _make_store(str(tmp_path / "s.zarr"), images)
    layout = layout_file(tmp_path)
    if case == "unknown tag id":
        layout.write_text("family: tag36h11\ntags: "
                          "{600: {size: 0.08, world_from_tag: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}}\n")
    elif case == "tag size missing":
        layout.write_text("family: tag36h11\ntags: {0: {world_from_tag: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}}\n")
    elif case == "no frames show the layout":
        layout.write_text("family: tag36h11\ntags: "
                          "{42: {size: 0.08, world_from_tag: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}}\n")
    before = _snapshot(url)
    code, out = _calibrate(url, "--apriltag", "--tags", str(layout), "--intrinsics", str(intrinsics_file(tmp_path)))
    assert code == 1
    expected = {"no tag detected": r"frame 0, frame 1", "unknown tag id": "unknown tag id 600",
                "tag size missing": "tag 0: size missing",
                "no frames show the layout": r"detected only ids \[0, 1, 2, 3\]"}[case]
    assert re.search(expected, " ".join(out.split())), out
    assert _snapshot(url) == before
    assert StoreReader(url).cameras["front"]["calibrated"] is False


# -- hand-eye with the robot poses read from the store's state ------------------------------------

def _state(world_from_ee: np.ndarray, layout: int) -> np.ndarray:
    if layout == 7:
        xyz, quat = xyz_quat_from_transform(world_from_ee)
        return np.concatenate([xyz, quat], axis=1).astype(np.float32)
    return world_from_ee.reshape(-1, 16).astype(np.float32)


def _wrist_views(n: int, rng: np.random.Generator,
                 cam_from_ee: np.ndarray) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """A wrist camera circling the (fixed) tag board: images, world_from_ee (N, 4, 4) and true cam_from_world."""
    centre = np.array([0.1, 0.1, 0.0])
    truth = []
    for _ in range(n):
        azimuth, elevation = rng.uniform(0, 2 * np.pi), rng.uniform(np.radians(50), np.radians(75))
        eye = centre + 0.5 * np.array([np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation),
                                       np.sin(elevation)])
        truth.append(look_at(eye, centre + rng.normal(scale=0.02, size=3), roll_rad=rng.uniform(-0.5, 0.5)))
    truth = np.stack(truth)
    world_from_ee = invert_transform(truth) @ cam_from_ee  # world_from_cam @ cam_from_ee
    return [render_tags(K, SIZE, LAYOUT, T) for T in truth], world_from_ee, truth


@pytest.mark.parametrize("layout", [7, 16])
def test_eye_in_hand_from_store_state_writes_every_frames_pose(tmp_path: Path, layout: int) -> None:
    rng = np.random.default_rng(layout)
    images, world_from_ee, truth = _wrist_views(12, rng, CAM_FROM_EE)
    # One extra frame where the wrist looks away from the tags: still gets cam_from_world from its ee pose.
    away = look_at([1.0, 1.0, 0.5], [2.0, 2.0, 0.5])
    images.append(_blank())
    world_from_ee = np.concatenate([world_from_ee, (invert_transform(away) @ CAM_FROM_EE)[None]])
    truth = np.concatenate([truth, away[None]])
    url = _make_store(str(tmp_path / "s.zarr"), images, {"ee_pose": _state(world_from_ee, layout)})
    code, out = _calibrate(url, "--apriltag", "--tags", str(layout_file(tmp_path)), "--intrinsics",
                           str(intrinsics_file(tmp_path)), "--ee-pose-key", "ee_pose", "--json")
    assert code == 0, out
    cam = json.loads(out[out.index("{"):])["cameras"]["front"]
    assert cam["method"] == "handeye-eye-in-hand" and cam["frames_used"] == 12 and cam["frames_rejected"] == 1
    got = np.asarray(cam["cam_from_ee"])
    # float32 state (as a store keeps it) limits the poses to ~1e-7 relative: far below the bound.
    assert np.linalg.norm(got[:3, 3] - CAM_FROM_EE[:3, 3]) < 1e-3
    assert pose_errors(invert_transform(got), invert_transform(CAM_FROM_EE))[1] < 0.1
    reader = StoreReader(url)
    poses = reader.lowdim(fmt.camera_array("front", "cam_from_world"))
    assert poses.shape == (13, 4, 4)
    mm, deg = pose_errors(poses, truth)
    assert mm < 1.0 and deg < 0.1, (mm, deg)  # measured 0.01 mm, 0.002 deg
    assert validate_store(url) == []
    prov = reader.cameras["front"]["calibration"]
    assert prov["method"] == "handeye-eye-in-hand" and prov["inputs"]["ee_pose_key"] == "ee_pose"
    np.testing.assert_allclose(prov["cam_from_ee"], got)


def test_eye_to_hand_from_store_state(tmp_path: Path) -> None:
    images, world_from_ee = gripper_tag_views(12, np.random.default_rng(5), tag_id=0)
    url = _make_store(str(tmp_path / "s.zarr"), images, {"ee_pose": _state(world_from_ee, 16)})
    tags = tmp_path / "tag.yaml"
    tags.write_text("family: tag36h11\ntags: {0: {size: 0.06}}\n")
    code, out = _calibrate(url, "--apriltag", "--mount", "eye-to-hand", "--tags", str(tags), "--intrinsics",
                           str(intrinsics_file(tmp_path)), "--ee-pose-key", "ee_pose", "--json")
    assert code == 0, out
    poses = StoreReader(url).lowdim(fmt.camera_array("front", "cam_from_world"))
    mm, deg = pose_errors(poses, CAM_FROM_WORLD)
    assert mm < 1.0 and deg < 0.1, (mm, deg)  # measured 0.003 mm, 0.001 deg
    assert validate_store(url) == []


@pytest.mark.parametrize("case", ["bad state layout", "unknown state key", "eye-in-hand without store poses"])
def test_hand_eye_store_errors_leave_it_unchanged(tmp_path: Path, case: str) -> None:
    images, world_from_ee, _ = _wrist_views(10, np.random.default_rng(0), CAM_FROM_EE)
    state = _state(world_from_ee, 7)[:, :5] if case == "bad state layout" else _state(world_from_ee, 7)
    url = _make_store(str(tmp_path / "s.zarr"), images, {"ee_pose": state})
    args = ["--apriltag", "--tags", str(layout_file(tmp_path)), "--intrinsics", str(intrinsics_file(tmp_path))]
    if case == "eye-in-hand without store poses":
        poses = tmp_path / "poses.yaml"
        poses.write_text(yaml.safe_dump({f"frame {i}": T.tolist() for i, T in enumerate(world_from_ee)}))
        args += ["--poses", str(poses)]
    else:
        args += ["--ee-pose-key", "ee_pose" if case == "bad state layout" else "gripper"]
    before = _snapshot(url)
    code, out = _calibrate(url, *args)
    assert code == 1
    expected = {"bad state layout": "shape (10, 5) is not an end-effector pose",
                "unknown state key": "no state key 'gripper'",
                "eye-in-hand without store poses": "needs every frame's end-effector pose"}[case]
    assert expected in " ".join(out.split()), out
    assert _snapshot(url) == before
