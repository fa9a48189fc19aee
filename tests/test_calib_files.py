"""Calibration files: real ROS / Kalibr files parse to the right numbers; every format round-trips."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from raydata.calib import (
    CalibrationFileError,
    CameraCalibration,
    detect_format,
    load_calibration_file,
    save_calibration_file,
)
from raydata.calibration_files import FORMATS
from raydata.geometry import Distortion, make_transform

KALIBR = "calib_yaml/ethz-asl_kalibr_PR-merge/working_directory"


@pytest.mark.corpus
def test_ros_camera_info_yaml_real_file(corpus_path: Callable[[str], Path]) -> None:
    path = corpus_path("calib_yaml/UbiquityRobotics_raspicam_node/camera_info/camerav2_1280x960.yaml")
    assert detect_format(path) == "ros"
    (cal,) = load_calibration_file(path)
    assert (cal.name, cal.height, cal.width) == ("camerav2_1280x960", 960, 1280)
    np.testing.assert_allclose(cal.K, [[999.461170663331, 0, 642.2582577578172],
                                       [0, 996.9611451866272, 474.1471906434548], [0, 0, 1]])
    assert cal.distortion.model == "plumb_bob"
    np.testing.assert_allclose(cal.distortion.coeffs, [0.1644274736100891, -0.2717244716038656,
                                                       -0.002867946281892625, -9.69782173585606e-05, 0])
    assert cal.extra["projection_matrix"][0][0] == pytest.approx(1022.143981933594)


@pytest.mark.corpus
@pytest.mark.parametrize("name,n", [("calib5.ini", 5), ("calib8.ini", 8)])
def test_ros_ini_real_files(name: str, n: int, corpus_path: Callable[[str], Path]) -> None:
    path = corpus_path(f"calib_yaml/ros-perception_image_common/camera_calibration_parsers/test/{name}")
    (cal,) = load_calibration_file(path)
    assert (cal.name, cal.height, cal.width) == ("mono_left", 480, 640)
    np.testing.assert_allclose(cal.K[[0, 0, 1, 1], [0, 2, 1, 2]], [369.344588, 320.739078, 367.154330, 203.592450])
    assert len(cal.distortion.coeffs) == n
    assert cal.distortion.model == ("rational_polynomial" if n == 8 else "plumb_bob")
    assert cal.distortion.coeffs[0] == pytest.approx(0.189544)


@pytest.mark.corpus
def test_kalibr_camchain_real_file(corpus_path: Callable[[str], Path]) -> None:
    (cal,) = load_calibration_file(corpus_path(f"{KALIBR}/camchain-camera.yaml"))
    assert detect_format(corpus_path(f"{KALIBR}/camchain-camera.yaml")) == "kalibr"
    assert (cal.name, cal.height, cal.width) == ("cam0", 480, 640)
    np.testing.assert_allclose(cal.K[[0, 1, 0, 1], [0, 1, 2, 2]],
                               [277.95596230891084, 278.4167467580337, 315.5269754313737, 244.46893770533453])
    assert cal.distortion.model == "equidistant"
    assert cal.distortion.coeffs[2] == pytest.approx(-0.024196671184075886)
    np.testing.assert_allclose(cal.cam_from_world, np.eye(4))
    assert cal.extra["rostopic"] == "/cam0/image_raw"


@pytest.mark.corpus
def test_kalibr_camchain_imucam_real_file(corpus_path: Callable[[str], Path]) -> None:
    (cal,) = load_calibration_file(corpus_path(f"{KALIBR}/camchain-imucam-camera_imu.yaml"))
    assert cal.extra["world_frame"] == "imu"
    assert cal.cam_from_world[0, 0] == pytest.approx(-0.9995184472361309)
    np.testing.assert_allclose(cal.cam_from_world[:3, 3],
                               [0.04246317973602691, 0.0005184030993907625, -0.015973750407470507])
    assert cal.extra["timeshift_cam_imu"] == pytest.approx(-0.005869528576852833)
    assert cal.K[0, 0] == pytest.approx(274.51623038381354)


@pytest.mark.corpus
def test_non_camera_kalibr_files_are_refused_by_name(corpus_path: Callable[[str], Path]) -> None:
    path = corpus_path(f"{KALIBR}/imu.yaml")
    with pytest.raises(CalibrationFileError, match="imu.yaml: not a known calibration file"):
        load_calibration_file(path)


def _camera(model: str | None = "plumb_bob", coeffs=(0.1, -0.2, 0.001, 0.002, 0.0),
            pose: bool = True) -> CameraCalibration:
    rng = np.random.default_rng(0)
    T = make_transform(Rotation.from_rotvec(rng.normal(size=3)).as_matrix(), rng.normal(size=3))
    return CameraCalibration(
        name="front", height=480, width=640, K=[[600.5, 0, 319.25], [0, 601.75, 241.5], [0, 0, 1]],
        distortion=Distortion(model, coeffs) if model else None, cam_from_world=T if pose else None,
    )


def _same(a: CameraCalibration, b: CameraCalibration, pose: bool = True) -> None:
    assert (a.height, a.width) == (b.height, b.width)
    np.testing.assert_allclose(a.K, b.K, rtol=1e-12)
    assert a.distortion_model == b.distortion_model
    np.testing.assert_allclose(a.distortion_coeffs, b.distortion_coeffs, rtol=1e-12)
    if pose:
        np.testing.assert_allclose(a.cam_from_world, b.cam_from_world, atol=1e-12)


@pytest.mark.parametrize("fmt", ["raydata", "opencv"])
def test_round_trip_with_pose(tmp_path, fmt: str) -> None:
    cal = _camera()
    cal.cam_from_ee = np.linalg.inv(cal.cam_from_world)
    cal.extra["reprojection_rms_px"] = 0.25
    path = tmp_path / "c.yaml"
    save_calibration_file(path, cal, format=fmt)
    assert detect_format(path) == fmt
    (back,) = load_calibration_file(path)
    _same(cal, back)
    np.testing.assert_allclose(back.cam_from_ee, cal.cam_from_ee, atol=1e-12)
    assert back.extra["reprojection_rms_px"] == 0.25


@pytest.mark.parametrize("fmt,model,coeffs", [
    ("ros", "plumb_bob", (0.1, -0.2, 0.001, 0.002, 0.003)),
    ("ros", "rational_polynomial", (0.1, -0.2, 0.001, 0.002, 0.003, 0.01, 0.02, 0.03)),
    ("ros", "equidistant", (0.01, -0.02, 0.003, -0.004)),
    ("ros", None, ()),
    ("ros_ini", "plumb_bob", (0.1, -0.2, 0.001, 0.002, 0.003)),
    ("ros_ini", "rational_polynomial", (0.1, -0.2, 0.001, 0.002, 0.003, 0.01, 0.02, 0.03)),
    ("kalibr", "plumb_bob", (0.1, -0.2, 0.001, 0.002)),
    ("kalibr", "equidistant", (0.01, -0.02, 0.003, -0.004)),
])
def test_round_trip_intrinsics(tmp_path, fmt: str, model, coeffs) -> None:
    cal = _camera(model, coeffs, pose=False)
    path = tmp_path / ("c.ini" if fmt == "ros_ini" else "c.yaml")
    save_calibration_file(path, cal, format=fmt)
    assert detect_format(path) == fmt
    (back,) = load_calibration_file(path)
    _same(cal, back, pose=False)


def test_kalibr_chain_round_trip(tmp_path) -> None:
    cams = [_camera(), _camera()]
    cams[1].name = "right"
    cams[1].cam_from_world = make_transform(np.eye(3), [-0.12, 0, 0]) @ cams[0].cam_from_world
    for c in cams:
        c.extra["world_frame"] = "imu"
        c.distortion = Distortion("plumb_bob", (0.1, -0.2, 0.001, 0.002))
    path = tmp_path / "camchain.yaml"
    save_calibration_file(path, cams, format="kalibr")
    data = yaml.safe_load(path.read_text())
    np.testing.assert_allclose(np.asarray(data["cam1"]["T_cn_cnm1"])[:3, 3], [-0.12, 0, 0], atol=1e-12)
    back = load_calibration_file(path)
    for a, b in zip(cams, back, strict=True):
        np.testing.assert_allclose(a.cam_from_world, b.cam_from_world, atol=1e-12)
    # Without T_cam_imu the chain is rooted at cam0 and T_cn_cnm1 still gives the relative pose.
    for c in data.values():
        c.pop("T_cam_imu")
    path.write_text(yaml.safe_dump(data))
    b0, b1 = load_calibration_file(path)
    np.testing.assert_allclose(b0.cam_from_world, np.eye(4))
    np.testing.assert_allclose(b1.cam_from_world[:3, 3], [-0.12, 0, 0], atol=1e-12)


@pytest.mark.parametrize("eye_on_hand", [True, False])
def test_easy_handeye_round_trip(tmp_path, eye_on_hand: bool) -> None:
    T = _camera().cam_from_world
    cal = CameraCalibration("camera_color_optical_frame", None, None, None,
                            cam_from_ee=T if eye_on_hand else None, cam_from_world=None if eye_on_hand else T)
    path = tmp_path / "handeye.yaml"
    save_calibration_file(path, cal, format="easy_handeye")
    data = yaml.safe_load(path.read_text())
    assert data["parameters"]["eye_on_hand"] is eye_on_hand
    assert set(data["transformation"]) == {"x", "y", "z", "qx", "qy", "qz", "qw"}
    # easy_handeye stores the camera pose in the effector/base frame: the inverse of cam_from_*.
    np.testing.assert_allclose([data["transformation"][k] for k in "xyz"], np.linalg.inv(T)[:3, 3], atol=1e-12)
    (back,) = load_calibration_file(path)
    np.testing.assert_allclose(back.cam_from_ee if eye_on_hand else back.cam_from_world, T, atol=1e-12)


def test_easy_handeye2_transform_schema(tmp_path) -> None:
    path = tmp_path / "eih.yaml"
    path.write_text(
        "parameters:\n  name: eih_cam1\n  calibration_type: eye_in_hand\n  robot_base_frame: lbr/link_0\n"
        "  robot_effector_frame: lbr/link_ee\n  tracking_base_frame: camera_link\n"
        "transform:\n  translation: {x: 0.045043, y: -0.00705, z: 0.17073}\n"
        "  rotation: {x: -0.705247, y: 0.001393, z: -0.708959, w: 0.001506}\n"
    )
    (cal,) = load_calibration_file(path)
    ee_from_cam = np.linalg.inv(cal.cam_from_ee)
    np.testing.assert_allclose(ee_from_cam[:3, 3], [0.045043, -0.00705, 0.17073])
    assert cal.name == "camera_link" and cal.K is None


def test_opencv_stereo_file(tmp_path) -> None:
    path = tmp_path / "stereo.yml"
    fs = __import__("cv2").FileStorage(str(path), 1)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    for name, value in (("M1", K), ("D1", np.zeros((1, 5))), ("M2", K), ("D2", np.zeros((1, 5))),
                        ("R", np.eye(3)), ("T", np.array([[-0.1], [0.0], [0.0]]))):
        fs.write(name, value)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.release()
    c1, c2 = load_calibration_file(path)
    np.testing.assert_allclose(c2.cam_from_world[:3, 3], [-0.1, 0, 0])
    assert c1.height == 480


@pytest.mark.parametrize("text,match", [
    ("foo: 1\n", "not a known calibration file"),
    ("raydata_calibration: 2\ncameras: {}\n", "version 2"),
    ("image_width: 640\nimage_height: 480\ncamera_matrix: {rows: 3, cols: 3, data: [1, 0, 0, 0, 1]}\n",
     "3x3 but 5 values"),
    ("cam0: {camera_model: omni, intrinsics: [1, 2, 3, 4], resolution: [640, 480]}\n", "omni"),
    ("cam0: {intrinsics: [1, 1, 3, 4], distortion_model: fov, resolution: [640, 480]}\n", "fov"),
    ("image_width: 640\nimage_height: 480\ncamera_matrix: {rows: 3, cols: 3, data: [-1, 0, 0, 0, 1, 0, 0, 0, 1]}\n",
     "focal lengths must be positive"),
    ("a: [unclosed\n", "cannot read calibration file"),
])
def test_bad_files_name_the_file(tmp_path, text: str, match: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(CalibrationFileError, match=match) as info:
        load_calibration_file(path)
    assert "bad.yaml" in str(info.value)


def test_missing_file_and_unknown_format(tmp_path) -> None:
    with pytest.raises(CalibrationFileError, match="no such file"):
        load_calibration_file(tmp_path / "nope.yaml")
    with pytest.raises(CalibrationFileError, match="unknown calibration format"):
        save_calibration_file(tmp_path / "x.yaml", _camera(), format="matlab")
    assert set(FORMATS) == {"raydata", "ros", "ros_ini", "kalibr", "opencv", "easy_handeye", "droid"}
