"""Shared ground truth and synthetic views for the calibration tests (tests/test_calib_*.py).

Every scene is rendered by raydata.calib.synthetic at a known pose, so a test compares what the
CLI or the solver recovers with these constants.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from raydata.calib.apriltag import Tag, TagLayout
from raydata.calib.boards import BoardSpec
from raydata.calib.synthetic import board_texture, look_at, render_planar, tag_texture
from raydata.geometry import camera_center, invert_transform, make_transform

K = np.array([[600.0, 0, 319.5], [0, 600, 239.5], [0, 0, 1]])
SIZE = (480, 640)  # (height, width)
#: Four 8 cm tags 0.2 m apart on the table (world z = 0), and a static camera looking down at them.
LAYOUT = TagLayout("tag36h11", {i: Tag(i, 0.08, make_transform(np.eye(3), [x, y, 0.0]))
                                for i, (x, y) in enumerate([(0, 0), (0.2, 0), (0, 0.2), (0.2, 0.2)])})
CAM_FROM_WORLD = look_at([0.1, -0.35, 0.45], [0.1, 0.1, 0.0])
#: A wrist camera's mount, and a tag's mount on the gripper (eye-to-hand).
CAM_FROM_EE = make_transform(Rotation.from_rotvec([0.05, -0.1, -1.5]).as_matrix(), [0.02, -0.06, 0.09])
EE_FROM_TARGET = make_transform(Rotation.from_rotvec([0.0, 0.2, 0.1]).as_matrix(), [0.0, 0.01, 0.08])

#: Board intrinsics ground truth (deliberately not K) and the three board kinds with their extra CLI flags.
K_TRUE = np.array([[610.0, 0, 322.0], [0, 606.0, 236.5], [0, 0, 1]])
BOARDS = {
    "checkerboard": (BoardSpec("checkerboard", 9, 6, 0.03), []),
    "circles": (BoardSpec("circles", 7, 5, 0.04), []),
    "charuco": (BoardSpec("charuco", 7, 5, 0.04, marker=0.03), ["--marker", "0.03"]),
}


def rgb(gray: np.ndarray) -> np.ndarray:
    return np.repeat(gray[..., None], 3, axis=-1)


def board_args(spec: BoardSpec, extra: list[str]) -> list[str]:
    return ["--board", spec.kind, "--cols", str(spec.cols), "--rows", str(spec.rows), "--spacing", str(spec.spacing),
            *extra]


def board_views(spec: BoardSpec, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """``n`` grey views of a board seen by ``K_TRUE``: facing the camera, tilted up to ~35 degrees,
    filling a third to a half of the view, pixel noise sigma 2 grey levels."""
    texture, size = board_texture(spec)
    images = []
    for _ in range(n):
        rotvec = np.r_[rng.uniform(-0.6, 0.6, 2), rng.uniform(-0.3, 0.3)]
        R = Rotation.from_rotvec(rotvec).as_matrix() @ np.diag([1, -1, -1.0])
        cam_from_board = make_transform(R, [rng.uniform(-0.04, 0.04), rng.uniform(-0.03, 0.03), rng.uniform(0.5, 0.65)])
        images.append(render_planar(K_TRUE, SIZE, [(texture, cam_from_board, size)], noise_std=2.0, rng=rng))
    return images


def gripper_tag_views(n: int, rng: np.random.Generator, *, tag_id: int = 3,
                      noise_std: float = 0.0) -> tuple[list[np.ndarray], np.ndarray]:
    """Eye-to-hand: a 6 cm tag at ``EE_FROM_TARGET`` on the gripper, facing the static camera at
    ``CAM_FROM_WORLD`` (world = robot base), tilted by up to ~30 degrees. Returns the grey views and
    each view's ``base_from_ee (n, 4, 4)``."""
    images, base_from_ee = [], []
    for _ in range(n):
        R = Rotation.from_rotvec(rng.normal(scale=0.3, size=3)).as_matrix() @ np.diag([1, -1, -1.0])
        cam_from_target = make_transform(R, [rng.normal(scale=0.04), rng.normal(scale=0.03),
                                             0.4 + rng.normal(scale=0.04)])
        images.append(render_planar(K, SIZE, [(tag_texture("tag36h11", tag_id)[0], cam_from_target, 0.06)],
                                    noise_std=noise_std, rng=rng))
        base_from_ee.append(invert_transform(CAM_FROM_WORLD) @ cam_from_target @ invert_transform(EE_FROM_TARGET))
    return images, np.stack(base_from_ee)


def write_images(folder: Path, images: list[np.ndarray]) -> Path:
    """``folder/0.png, 1.png, ...``."""
    folder.mkdir()
    for i, image in enumerate(images):
        cv2.imwrite(str(folder / f"{i}.png"), image)
    return folder


def layout_file(tmp_path: Path, layout: TagLayout = LAYOUT) -> Path:
    """``layout`` as a tag layout YAML file (docs/calibrate.md)."""
    data = {"family": layout.family, "tags": {
        i: {"size": t.size, **({"world_from_tag": t.world_from_tag.tolist()} if t.world_from_tag is not None else {})}
        for i, t in layout.tags.items()}}
    path = tmp_path / "layout.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def intrinsics_file(tmp_path: Path, K_file: np.ndarray = K) -> Path:
    """A ROS camera_info YAML of a ``SIZE`` camera with ``K_file`` and no distortion."""
    path = tmp_path / "camera_info.yaml"
    path.write_text(yaml.safe_dump({"image_width": SIZE[1], "image_height": SIZE[0], "camera_name": "front",
                                    "camera_matrix": {"rows": 3, "cols": 3, "data": K_file.ravel().tolist()},
                                    "distortion_model": "plumb_bob",
                                    "distortion_coefficients": {"rows": 1, "cols": 5, "data": [0.0] * 5}}))
    return path


def pose_errors(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(camera centre error in mm, rotation error in degrees) of ``cam_from_world`` poses ``(..., 4, 4)``; the worst."""
    mm = np.linalg.norm(camera_center(T) - camera_center(truth), axis=-1) * 1000
    dR = T[..., :3, :3] @ np.swapaxes(truth[..., :3, :3], -1, -2)
    deg = np.degrees(np.linalg.norm(Rotation.from_matrix(dR.reshape(-1, 3, 3)).as_rotvec(), axis=-1))
    return float(np.max(mm)), float(np.max(deg))
