"""Mode 1 (static camera from tags with known poses): synthetic renders, the CLI, the real pupil-labs set, bad input."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from calib_fixtures import CAM_FROM_WORLD, LAYOUT, SIZE, K, intrinsics_file, layout_file, pose_errors
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from raydata.calib import CalibrationError, CalibrationFileError, DetectionError
from raydata.calib.apriltag import Tag, TagLayout, detect_tags, load_tag_layout, tag_corners, tag_pose_candidates
from raydata.calib.static import calibrate_static_camera
from raydata.calib.synthetic import look_at, render_planar, render_tags, tag_texture
from raydata.cli import main
from raydata.geometry import invert_transform, make_transform, project_points


def _frames(n: int, noise: float = 0.0, blur: float = 0.0, seed: int = 0):
    rng = np.random.default_rng(seed)
    return [(f"f{k}.png", render_tags(K, SIZE, LAYOUT, CAM_FROM_WORLD, noise_std=noise, blur_sigma=blur, rng=rng))
            for k in range(n)]


def _errors(T: np.ndarray) -> tuple[float, float]:
    return pose_errors(T, CAM_FROM_WORLD)


def test_detected_corners_match_projection_subpixel() -> None:
    cam_from_tag = make_transform(Rotation.from_rotvec([0.3, -0.2, 0.4]).as_matrix() @ np.diag([1, -1, -1.0]),
                                  [0.01, -0.02, 0.45])
    image = render_planar(K, SIZE, [(tag_texture("tag36h11", 7)[0], cam_from_tag, 0.1)])
    (det,) = detect_tags(image)
    truth, _ = project_points(K, cam_from_tag, tag_corners(0.1))
    assert det.id == 7
    assert np.abs(det.corners - truth).max() < 0.1  # TL, TR, BR, BL order and the half-pixel fix
    best = tag_pose_candidates(det.corners, 0.1, K, None)[0]
    assert np.linalg.norm(best[:3, 3] - cam_from_tag[:3, 3]) < 1e-3


def test_static_pose_noise_free_within_1mm_and_0p1deg() -> None:
    result = calibrate_static_camera(_frames(2), LAYOUT, K, None)
    mm, deg = _errors(result.cam_from_world)
    assert mm < 1.0 and deg < 0.1, (mm, deg)
    assert result.reprojection_rms_px < 0.1
    assert result.refinement.startswith("pycolmap")
    assert result.extra["tags_seen"] == [0, 1, 2, 3]


@pytest.mark.parametrize("noise,blur", [(4.0, 0.8), (8.0, 1.5)])
def test_static_pose_with_noise_and_blur(noise: float, blur: float) -> None:
    # Measured here: 0.12-0.22 mm and 0.01-0.02 deg over 5 frames; the bound leaves 5x margin.
    result = calibrate_static_camera(_frames(5, noise, blur, seed=3), LAYOUT, K, None)
    mm, deg = _errors(result.cam_from_world)
    assert mm < 1.5 and deg < 0.15, (mm, deg)
    assert result.reprojection_rms_px < 0.5


def test_static_rejects_a_frame_where_the_camera_moved() -> None:
    frames = _frames(4)
    frames.append(("moved.png", render_tags(K, SIZE, LAYOUT, look_at([0.15, -0.3, 0.5], [0.1, 0.1, 0.0]))))
    result = calibrate_static_camera(frames, LAYOUT, K, None)
    assert "moved.png" in result.frames_rejected and len(result.frames_used) == 4
    assert _errors(result.cam_from_world)[0] < 1.0


def _write_inputs(tmp_path, frames):
    """The images, ``layout.yaml`` and ``camera_info.yaml`` of the simplest call."""
    folder = tmp_path / "images"
    folder.mkdir()
    for name, image in frames:
        cv2.imwrite(str(folder / name), image)
    layout_file(tmp_path)
    intrinsics_file(tmp_path)
    return folder


def test_cli_simplest_call_as_written(tmp_path) -> None:
    folder = _write_inputs(tmp_path, _frames(2))
    args = ["calibrate", "--apriltag", "--images", str(folder), "--tags", str(tmp_path / "layout.yaml"),
            "--intrinsics", str(tmp_path / "camera_info.yaml"), "--json"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    cam = out["cameras"]["images"]
    for key in ("K", "distortion_model", "distortion", "cam_from_world", "reprojection_rms_px", "frames_used",
                "frames_rejected"):
        assert key in cam
    assert cam["frames_used"] == 2 and cam["frames_rejected"] == 0 and cam["distortion_model"] == "none"
    assert _errors(np.asarray(cam["cam_from_world"]))[0] < 1.0


def test_report_png_shows_the_calibrations_own_residuals(tmp_path) -> None:
    frames = _frames(3)
    frames[2] = ("shifted.png", np.roll(frames[2][1], 2, axis=1))  # 2 px off: its residuals must show in the report
    folder = _write_inputs(tmp_path, frames)
    res = CliRunner().invoke(main, ["calibrate", "--apriltag", "--images", str(folder), "--tags",
                                    str(tmp_path / "layout.yaml"), "--intrinsics", str(tmp_path / "camera_info.yaml"),
                                    "--report", str(tmp_path / "rep")])
    assert res.exit_code == 0, res.output
    png = cv2.imread(str(tmp_path / "rep" / "images_calibration.png"))
    assert png is not None and png.shape[0] > 600 and png.shape[1] > 900
    # Residual arrows (yellow, 20x) appear only where the calibration leaves residuals: in the
    # shifted frame's panel (the worst, drawn second = right) far more than in the best one (left).
    yellow = (png[..., 2] > 200) & (png[..., 1] > 200) & (png[..., 0] < 80)
    top = yellow[png.shape[0] // 10: png.shape[0] * 2 // 5]  # the first row of panels, below the legend
    left, right = top[:, : png.shape[1] // 2].sum(), top[:, png.shape[1] // 2:].sum()
    assert right > 5 * max(left, 1), (left, right)


def test_cli_no_tag_detected_names_the_frames(tmp_path) -> None:
    blank = [(f"empty{k}.png", np.full((480, 640), 128, np.uint8)) for k in range(2)]
    folder = _write_inputs(tmp_path, blank)
    res = CliRunner().invoke(main, ["calibrate", "--apriltag", "--images", str(folder), "--tags",
                                    str(tmp_path / "layout.yaml"), "--intrinsics", str(tmp_path / "camera_info.yaml"),
                                    "--json"])
    assert res.exit_code == 1
    assert "empty0.png" in res.output and "empty1.png" in res.output and "no tag36h11 tag" in res.output


def test_no_layout_tag_detected_says_which_ids_were_seen() -> None:
    layout = TagLayout("tag36h11", {42: Tag(42, 0.08, np.eye(4))}, "layout.yaml")
    with pytest.raises(DetectionError, match=r"detected only ids \[0, 1, 2, 3\]"):
        calibrate_static_camera(_frames(1), layout, K, None)


def test_inconsistent_image_sizes() -> None:
    frames = _frames(1) + [("small.png", np.zeros((240, 320), np.uint8))]
    with pytest.raises(CalibrationError, match="inconsistent image sizes.*small.png"):
        calibrate_static_camera(frames, LAYOUT, K, None)


@pytest.mark.parametrize("text,match", [
    ("family: tag36h11\ntags: {0: {world_from_tag: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}}\n",
     "tag 0: size missing"),
    ("family: tag36h11\ntags: {600: {size: 0.05}}\n", "unknown tag id 600: family tag36h11 has ids 0..586"),
    ("family: tag99h1\ntags: {0: {size: 0.05}}\n", "unknown tag family"),
    ("family: tag36h11\ntags: {0: {size: 0.05, world_from_tag: [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}}\n",
     "world_from_tag"),
    ("tags: {}\n", "non-empty 'tags'"),
])
def test_bad_layouts(tmp_path, text: str, match: str) -> None:
    path = tmp_path / "layout.yaml"
    path.write_text(text)
    with pytest.raises(CalibrationFileError, match=match):
        load_tag_layout(path)


def test_static_mode_needs_tag_poses() -> None:
    with pytest.raises(CalibrationFileError, match="missing for tags \\[0\\]"):
        calibrate_static_camera(_frames(1), TagLayout("tag36h11", {0: Tag(0, 0.08, None)}), K, None)


# The rotation set was recorded by Xiaohan-Wang/apriltag2_detection on a Duckiebot; test_info.yaml's
# pose (x 0.30, y 0, z 0.05 m; rotx = roty = 0, rotz = the angle in the file name) is the tag in the
# *vehicle* frame (x forward, y left, z up), not the camera's. pupil-labs' own test only prints
# pose_t beside it and asserts nothing. That repository's rotation_utils.py gives the mount: the
# camera sits at (0.10, 0, 0.05) m in the vehicle, tilted 19 deg down about a pivot 0.05 m behind
# its centre. Mapped through that mount our poses are compared with the ground truth as meant.
_TILT = np.radians(19.0)
_VEH_FROM_CAMX = make_transform(np.eye(3), [0.10, 0.0, 0.05])
_CAMZ_FROM_CAMX = make_transform(np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]]), np.zeros(3))  # x fwd -> OpenCV
_CAM_FROM_CAMZ = make_transform(Rotation.from_rotvec([_TILT, 0, 0]).as_matrix(),
                                [0.0, 0.05 * (1 - np.cos(_TILT)), 0.05 * np.sin(_TILT)])
VEH_FROM_CAM = _VEH_FROM_CAMX @ invert_transform(_CAMZ_FROM_CAMX) @ invert_transform(_CAM_FROM_CAMZ)


def _yaw_elevation_deg(veh_from_tag: np.ndarray) -> tuple[float, float]:
    """Heading and elevation of the tag's normal (pointing back at the robot) in the vehicle frame."""
    n = -veh_from_tag[:3, 2]
    return float(np.degrees(np.arctan2(n[1], n[0]))), float(np.degrees(np.arcsin(-n[2])))


def _cv2_baseline(gray: np.ndarray, K: np.ndarray, size: float) -> np.ndarray | None:
    """Plain cv2.aruco (default parameters, no refinement) + solvePnP IPPE_SQUARE: ``cam_from_tag``."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    corners, ids, _ = cv2.aruco.ArucoDetector(dictionary, cv2.aruco.DetectorParameters()).detectMarkers(gray)
    if ids is None or len(ids) == 0:
        return None
    ok, rvec, tvec = cv2.solvePnP(tag_corners(size), corners[0].reshape(4, 1, 2).astype(np.float64), K, np.zeros(5),
                                  flags=cv2.SOLVEPNP_IPPE_SQUARE)
    return make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel())


@pytest.mark.corpus
def test_pupil_labs_rotation_set_against_its_ground_truth(corpus_path: Callable[[str], Path]) -> None:
    """Measured (ours; cv2 baseline within 2.4 mm and 2.7 deg of it in every view it detects, 14/15):
    x 0.287-0.298 m, y -0.015..0 m, z 0.023 m in all 15 views (a constant 27 mm below the stated
    0.05: the mount height in the authors' code does not match the recording); the tag normal's
    heading differs from the angle by 0.2-3.2 deg for a <= -10 and 2-8 deg for a >= 10 (median
    3.2 deg; worst at +-10..20 where the view is nearest face-on and IPPE's tilt is weakest, as
    for the baseline), and the tag stands upright to within 4.3 deg.
    """
    root = corpus_path("apriltag/pupil-labs_apriltags/test")
    info = yaml.safe_load((root / "test_info.yaml").read_text())["rotation_test"]
    Kp = np.asarray(info["K"], float).reshape(3, 3)
    truth = np.array([info["posx"], info["posy"], info["posz"]])
    heading_err, baseline_gap = [], []
    for name in info["files"]:
        angle = int(re.search(r"rotation_(-?\d+)", name).group(1))
        gray = cv2.imread(str(root / name), cv2.IMREAD_GRAYSCALE)
        (det,) = detect_tags(gray)
        veh_from_tag = VEH_FROM_CAM @ tag_pose_candidates(det.corners, info["tag_size"], Kp, None)[0]
        np.testing.assert_allclose(veh_from_tag[:3, 3], truth, atol=0.035, err_msg=name)
        assert abs(veh_from_tag[2, 3] - 0.023) < 0.003, name  # the constant height offset (docstring)
        yaw, elevation = _yaw_elevation_deg(veh_from_tag)
        heading_err.append(yaw - angle)
        assert abs(elevation) < 6.0, (name, elevation)
        baseline = _cv2_baseline(gray, Kp, info["tag_size"])
        if baseline is not None:
            baseline = VEH_FROM_CAM @ baseline
            normal_gap = np.degrees(np.arccos(np.clip(baseline[:3, 2] @ veh_from_tag[:3, 2], -1, 1)))
            baseline_gap.append((np.linalg.norm(baseline[:3, 3] - veh_from_tag[:3, 3]), normal_gap))
    assert len(heading_err) == 15 and len(baseline_gap) >= 14
    assert np.max(np.abs(heading_err)) < 10.0 and np.median(np.abs(heading_err)) < 5.0, np.round(heading_err, 1)
    # Our detector and corner convention are not the cause of the shortfall: plain cv2 agrees.
    gaps = np.asarray(baseline_gap)
    assert gaps[:, 0].max() < 0.005 and gaps[:, 1].max() < 4.0, gaps


def _small_tag_views(size_px: float, n: int, seed: int):
    """Grey images of one tilted tag whose black square is about ``size_px`` wide (blur 0.8, noise 3)."""
    rng = np.random.default_rng(seed)
    views = []
    for _ in range(n):
        tag_id = int(rng.integers(0, 500))
        depth = K[0, 0] * 0.05 / size_px
        R = Rotation.from_rotvec(rng.normal(scale=0.35, size=3)).as_matrix() @ np.diag([1, -1, -1.0])
        cam_from_tag = make_transform(R, [rng.uniform(-0.25, 0.25) * depth, rng.uniform(-0.2, 0.2) * depth, depth])
        image = render_planar(K, SIZE, [(tag_texture("tag36h11", tag_id)[0], cam_from_tag, 0.05)],
                              noise_std=3.0, blur_sigma=0.8, rng=rng)
        views.append((image, project_points(K, cam_from_tag, tag_corners(0.05))[0], tag_id))
    return views


def test_small_tags_are_found_at_least_as_often_as_plain_cv2_and_more_precisely() -> None:
    """16-18 px tags: the default detector used to find 4-14 of 30 where plain cv2.aruco finds 14-23
    (benchmarks/bench_apriltag.py); now it finds more than cv2, with sub-0.4 px median corners."""
    plain = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11),
                                    cv2.aruco.DetectorParameters())
    ours = theirs = 0
    errors = []
    views = _small_tag_views(16, 12, seed=160) + _small_tag_views(18, 12, seed=180)
    for image, truth, tag_id in views:
        found = {d.id: d.corners for d in detect_tags(image)}
        _, ids, _ = plain.detectMarkers(image)
        theirs += ids is not None and tag_id in ids.ravel()
        if tag_id in found:
            ours += 1
            errors.extend(np.linalg.norm(found[tag_id] - truth, axis=1))
    assert ours >= theirs and ours >= 0.6 * len(views), (ours, theirs)
    assert np.median(errors) < 0.4, np.median(errors)


@pytest.mark.corpus
def test_every_decodable_tag_in_the_apriltag_projects_photos_is_found(corpus_path: Callable[[str], Path]) -> None:
    """The pupil-labs/apriltags test photos hold 20 tags cv2.aruco can decode (the union over its
    settings); plain cv2.aruco finds 19, raydata's detector before this one 19 (it lost the 17 px tag 328)."""
    root = corpus_path("apriltag/pupil-labs_apriltags/test")
    found = {p.name: sorted(d.id for d in detect_tags(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)))
             for p in sorted(root.glob("*.png"))}
    assert found.pop("test_image.png") == [60, 82, 318, 328, 387]
    assert len(found) == 15 and all(ids == [76] for ids in found.values()), found


def test_two_frames_that_disagree_use_the_better_one() -> None:
    """A frame from where the camera was and a noisier one after it moved: each explains only itself,
    so the consensus is the one that fits best, and the other is rejected with its number."""
    rng = np.random.default_rng(5)
    good = ("good.png", render_tags(K, SIZE, LAYOUT, CAM_FROM_WORLD))
    moved = ("moved.png", render_tags(K, SIZE, LAYOUT, look_at([0.05, -0.4, 0.4], [0.1, 0.1, 0.0]),
                                      noise_std=12.0, blur_sigma=1.5, rng=rng))
    for frames in ([good, moved], [moved, good]):
        result = calibrate_static_camera(frames, LAYOUT, K, None)
        assert result.frames_used == ["good.png"] and "moved.png" in result.frames_rejected
        assert _errors(result.cam_from_world)[0] < 1.0


@pytest.mark.parametrize("max_rms", [0.2, 0.25, 0.3, 0.35])
def test_no_frame_used_is_above_max_rms(max_rms: float) -> None:
    """Frames of rising noise: every frame kept is within --max-rms after the final refinement."""
    rng = np.random.default_rng(0)
    frames = [(f"n{k}.png",
               render_tags(K, SIZE, LAYOUT, CAM_FROM_WORLD, noise_std=12.0 * (1 + k), blur_sigma=1.5, rng=rng))
              for k in range(4)]
    result = calibrate_static_camera(frames, LAYOUT, K, None, max_rms_px=max_rms)
    assert result.frames_used and max(result.per_frame_rms_px.values()) <= max_rms, result.per_frame_rms_px
    assert set(result.frames_used) | set(result.frames_rejected) == {name for name, _ in frames}


def test_cli_fails_when_no_frame_is_within_max_rms(tmp_path) -> None:
    rng = np.random.default_rng(1)
    frames = [(f"f{k}.png", render_tags(K, SIZE, LAYOUT, CAM_FROM_WORLD, noise_std=20.0, blur_sigma=1.5, rng=rng))
              for k in range(2)]
    folder = _write_inputs(tmp_path, frames)
    result = CliRunner().invoke(main, ["calibrate", "--apriltag", "--images", str(folder), "--tags",
                                       str(tmp_path / "layout.yaml"), "--intrinsics",
                                       str(tmp_path / "camera_info.yaml"), "--max-rms", "0.01", "--json"])
    assert result.exit_code == 1 and "--max-rms 0.01" in result.output and "Traceback" not in result.output
    assert "f0.png" in result.output and "f1.png" in result.output
