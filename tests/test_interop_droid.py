"""DROID calibration_info.json through the calibration-file loader, Euler convention checked by hand."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from raydata.calib.errors import CalibrationFileError
from raydata.calibration_files import (
    detect_format,
    load_calibration_file,
    read_droid_calibration,
    save_calibration_file,
)
from raydata.geometry import invert_transform


def rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


POSES = {"26405488_left": [0.11, 0.82, 0.05, -1.65, -0.18, -2.94],
         "19824535_left": [-0.075, 0.029, 0.023, -0.33, 0.006, -1.56]}


@pytest.fixture
def droid_file(tmp_path: Path) -> Path:
    path = tmp_path / "calibration_info.json"
    path.write_text(json.dumps({k: {"pose": v, "timestamp": 1673597556.07} for k, v in POSES.items()}))
    return path


def test_exterior_pose_is_base_from_cam_with_extrinsic_xyz_euler(droid_file: Path) -> None:
    assert detect_format(droid_file) == "droid"
    cams = {c.name: c for c in load_calibration_file(droid_file)}
    x, y, z, a, b, c = POSES["26405488_left"]
    base_from_cam = np.eye(4)
    base_from_cam[:3, :3] = rz(c) @ ry(b) @ rx(a)  # extrinsic x, then y, then z
    base_from_cam[:3, 3] = [x, y, z]
    cal = cams["26405488_left"]
    assert cal.K is None and cal.cam_from_ee is None
    np.testing.assert_allclose(cal.cam_from_world, invert_transform(base_from_cam), atol=1e-12)
    assert cal.extra["world_frame"] == "base" and cal.extra["timestamp"] == 1673597556.07


def test_hand_camera_is_relative_to_the_gripper(droid_file: Path) -> None:
    cams = {c.name: c for c in read_droid_calibration(droid_file, hand_cameras=["19824535"])}
    hand = cams["19824535_left"]
    assert hand.cam_from_world is None and hand.extra["parent"] == "gripper flange"
    x, y, z, a, b, c = POSES["19824535_left"]
    np.testing.assert_allclose(invert_transform(hand.cam_from_ee)[:3, :3], rz(c) @ ry(b) @ rx(a), atol=1e-12)
    np.testing.assert_allclose(invert_transform(hand.cam_from_ee)[:3, 3], [x, y, z], atol=1e-12)
    assert cams["26405488_left"].cam_from_world is not None


def test_save_and_load_round_trip(droid_file: Path, tmp_path: Path) -> None:
    cams = read_droid_calibration(droid_file, hand_cameras=["19824535"])
    out = tmp_path / "again.json"
    save_calibration_file(out, cams, format="droid")
    again = {c["pose"][0]: c for c in json.loads(out.read_text()).values()}
    for name, pose in POSES.items():
        np.testing.assert_allclose(json.loads(out.read_text())[name]["pose"], pose, atol=1e-12)
    assert len(again) == 2


@pytest.mark.parametrize("content", ["{not json", json.dumps({"cam": {"pose": [1, 2, 3]}}), json.dumps([1, 2])])
def test_bad_droid_files_fail_in_one_line(tmp_path: Path, content: str) -> None:
    path = tmp_path / "calibration_info.json"
    path.write_text(content)
    with pytest.raises(CalibrationFileError) as err:
        load_calibration_file(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_calibrate_from_droid_cli_writes_raydata_yaml_that_round_trips(droid_file: Path, tmp_path: Path) -> None:
    from click.testing import CliRunner

    from raydata.cli import main

    out = tmp_path / "cams.yaml"
    result = CliRunner().invoke(main, ["calibrate", "--from", "droid", str(droid_file), "--hand-camera", "19824535",
                                       "-o", str(out), "--json"])
    assert result.exit_code == 0, result.output
    shown = json.loads(result.stdout)["cameras"]
    direct = {c.name: c for c in read_droid_calibration(droid_file, hand_cameras=["19824535"])}
    written = {c.name: c for c in load_calibration_file(out)}
    assert detect_format(out) == "raydata" and set(shown) == set(written) == set(POSES)
    for name, cal in direct.items():
        for attr in ("cam_from_world", "cam_from_ee"):
            if getattr(cal, attr) is None:
                assert getattr(written[name], attr) is None and shown[name][attr] is None
            else:
                np.testing.assert_allclose(getattr(written[name], attr), getattr(cal, attr), atol=1e-9)
                np.testing.assert_allclose(shown[name][attr], getattr(cal, attr), atol=1e-9)
    assert written["26405488_left"].extra["world_frame"] == "base"
    # and back to DROID's own layout: the same numbers
    back = tmp_path / "calibration_info_again.json"
    result = CliRunner().invoke(main, ["calibrate", "--from", "raydata", str(out), "-o", str(back),
                                       "--format", "droid"])
    assert result.exit_code == 0, result.output
    for name, pose in POSES.items():
        np.testing.assert_allclose(json.loads(back.read_text())[name]["pose"], pose, atol=1e-9)
    # without --json: a table of the cameras
    result = CliRunner().invoke(main, ["calibrate", "--from", "droid", str(droid_file)])
    assert result.exit_code == 0 and "26405488" in result.output


@pytest.mark.parametrize("case", ["not_json", "fifo", "wrong_format", "unknown_hand_camera", "missing"])
def test_calibrate_from_bad_input_is_one_line(droid_file: Path, tmp_path: Path, case: str) -> None:
    import os

    from click.testing import CliRunner

    from raydata.cli import main

    args, path = ["--from", "droid"], tmp_path / "other_calibration.json"
    if case == "not_json":
        path.write_text("{not json")
        expect = "not readable JSON"
    elif case == "fifo":
        os.mkfifo(path)  # reading it would block forever
        expect = "FIFO"
    elif case == "wrong_format":
        args, path, expect = ["--from", "kalibr"], droid_file, "not kalibr"
    elif case == "unknown_hand_camera":
        args, path, expect = ["--from", "droid", "--hand-camera", "123"], droid_file, "--hand-camera 123 is none"
    else:
        expect = "no such file"
    out = tmp_path / "out.yaml"
    result = CliRunner().invoke(main, ["calibrate", *args, str(path), "-o", str(out)])
    assert result.exit_code == 1, result.output
    assert expect in result.output and str(path) in result.output and len(result.output.strip().splitlines()) == 1
    assert not out.exists()


def test_calibrate_from_takes_no_calibration_inputs(droid_file: Path) -> None:
    from click.testing import CliRunner

    from raydata.cli import main

    for args in (["--from", "droid"], [str(droid_file)], ["--from", "droid", str(droid_file), "--board", "charuco"],
                 ["--from", "raydata", str(droid_file), "--hand-camera", "x"]):
        result = CliRunner().invoke(main, ["calibrate", *args])
        assert result.exit_code == 2, (args, result.output)
