"""LeRobot in with `--calibration CAM=FILE`: a dataset without geometry columns gets K and poses from files."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from interop_fixtures import write_sim_like_store

from converters import ConvertOptions
from raydata.calibration_files import CameraCalibration, save_calibration_file
from raydata.cli import main
from raydata.errors import ConversionError
from raydata.geometry import invert_transform, make_transform
from raydata.interop.lerobot import EXTRINSICS_PREFIX, INTRINSICS_PREFIX, export_lerobot
from raydata.store import StoreReader
from raydata.store import format as fmt

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
pytest.importorskip("av")


def strip_geometry(ds: Path, out: Path) -> Path:
    """A copy of an exported dataset as a LeRobot user's own would be: no camera_intrinsics/extrinsics columns."""
    shutil.copytree(ds, out)
    info = json.loads((out / "meta/info.json").read_text())
    geometry = [k for k in info["features"] if k.startswith((INTRINSICS_PREFIX, EXTRINSICS_PREFIX))]
    assert len(geometry) == 4  # both cameras had both
    for k in geometry:
        del info["features"][k]
    for feature in info["features"].values():  # nor raydata's own camera block (its calibration provenance)
        (feature.get("info") or {}).pop("raydata.camera", None)
    (out / "meta/info.json").write_text(json.dumps(info))
    for f in (out / "data").glob("chunk-*/file-*.parquet"):
        table = pq.read_table(f)
        pq.write_table(table.drop_columns([c for c in geometry if c in table.column_names]), f)
    return out


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("lerobot_calib")
    store = write_sim_like_store(root / "sim.zarr", episodes=2)
    export_lerobot(store, root / "ds")
    bare = strip_geometry(root / "ds", root / "bare")
    r = StoreReader(store)
    front = CameraCalibration(
        "agentview", 64, 96, r.lowdim(fmt.camera_array("agentview", "intrinsics"))[0],
        cam_from_world=r.lowdim(fmt.camera_array("agentview", "cam_from_world"))[0],
        extra={"method": "simulation", "world_frame": "robot0_base"})
    # the fixture's wrist camera rides 12 cm out along the end effector's z, turned 180 degrees about x
    ee_from_wrist = make_transform(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.12])
    wrist_info = r.camera_info("wrist")
    wrist = CameraCalibration("wrist", 64, 96, r.lowdim(fmt.camera_array("wrist", "intrinsics"))[0],
                              distortion=wrist_info.distortion, cam_from_ee=invert_transform(ee_from_wrist))
    both = root / "calib.yaml"
    save_calibration_file(both, [front, wrist])
    single = root / "front_only.yaml"  # one camera under another name: taken for whichever camera it is given to
    save_calibration_file(single, CameraCalibration("cam0", 64, 96, front.K, cam_from_world=front.cam_from_world))
    return {"store": store, "ds": root / "ds", "bare": bare, "both": both, "single": single, "root": root}


def convert_cli(*args: str) -> tuple[int, str]:
    result = CliRunner().invoke(main, ["convert", *args, "--image-codec", "png"])
    assert "Traceback" not in result.output, result.output
    return result.exit_code, result.output


def test_files_restore_k_and_poses_of_static_and_wrist_cameras(data: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "back.zarr"
    code, output = convert_cli(str(data["bare"]), "-o", str(out), "--calibration", f"agentview={data['single']}",
                               "--calibration", f"wrist={data['both']}", "--json")
    assert code == 0, output
    a, b = StoreReader(data["store"]), StoreReader(out)
    assert b.num_frames == a.num_frames
    for cam in ("agentview", "wrist"):
        for arr in ("intrinsics", "cam_from_world"):
            np.testing.assert_allclose(b.lowdim(fmt.camera_array(cam, arr)), a.lowdim(fmt.camera_array(cam, arr)),
                                       atol=1e-6, err_msg=f"{cam} {arr}")
        np.testing.assert_allclose(b.rays(cam, 0, b.num_frames), a.rays(cam, 0, a.num_frames), atol=1e-5)
    assert b.camera_info("wrist").distortion == a.camera_info("wrist").distortion
    front, wrist = b.cameras["agentview"], b.cameras["wrist"]
    assert front["calibration"]["intrinsics"] == "file front_only.yaml"
    assert front["calibration"]["extrinsics"] == "file front_only.yaml cam_from_world (static)"
    assert front["mount"] == "static" and wrist["mount"] == "eye_in_hand"
    assert wrist["calibration"]["extrinsics"] == ("file calib.yaml cam_from_ee @ state robot0_eef_pos+robot0_eef_quat "
                                                  "(per frame)")
    assert wrist["calibration"]["calibration_file"] == str(data["both"])
    # the summary says where each camera's geometry came from
    report = json.loads(output[output.index("{"):])["sources"][0]["calibration"]
    assert report["wrist"].startswith("K: file calib.yaml; pose: file calib.yaml cam_from_ee"), report


def test_a_file_replaces_the_geometry_columns_and_says_so(data: dict[str, Path], tmp_path: Path) -> None:
    """As a ROS recipe's calibration_file replaces camera_info: the file wins, the attrs name the unused column."""
    moved = CameraCalibration("agentview", 64, 96, np.array([[70.0, 0, 48], [0, 70, 32], [0, 0, 1]]),
                              cam_from_world=make_transform(np.eye(3), [0.0, 0.0, 2.0]))
    path = tmp_path / "recalibrated.yaml"
    save_calibration_file(path, moved)
    out = tmp_path / "back.zarr"
    code, output = convert_cli(str(data["ds"]), "-o", str(out), "--calibration", f"agentview={path}")
    assert code == 0, output
    a, b = StoreReader(data["store"]), StoreReader(out)
    np.testing.assert_allclose(b.lowdim(fmt.camera_array("agentview", "intrinsics")),
                               np.repeat(moved.K[None], b.num_frames, axis=0))
    np.testing.assert_allclose(b.lowdim(fmt.camera_array("agentview", "cam_from_world"))[-1], moved.cam_from_world)
    calib = b.cameras["agentview"]["calibration"]
    assert calib["intrinsics"] == f"file recalibrated.yaml (the dataset's {INTRINSICS_PREFIX}agentview column not used)"
    assert f"{EXTRINSICS_PREFIX}agentview column not used" in calib["extrinsics"]
    # the camera without --calibration still reads its columns
    np.testing.assert_allclose(b.lowdim(fmt.camera_array("wrist", "cam_from_world")),
                               a.lowdim(fmt.camera_array("wrist", "cam_from_world")), atol=1e-6)
    assert b.cameras["wrist"]["calibration"] == a.cameras["wrist"]["calibration"]


def _bad(kind: str, data: dict[str, Path], tmp: Path) -> tuple[list[str], str]:
    """Arguments for one bad --calibration, and the text its one-line error must hold."""
    if kind == "wrong_camera":
        return ([str(data["bare"]), "--calibration", f"front={data['both']}"],
                "has no camera 'front' (cameras: agentview, wrist)")
    if kind == "file_without_that_camera":
        return [str(data["bare"]), "--calibration", f"wrist={_two_others(tmp)}"], "none named 'wrist'"
    if kind == "size_mismatch":
        path = tmp / "big.yaml"
        save_calibration_file(path, CameraCalibration("agentview", 480, 640, np.array([[500.0, 0, 320], [0, 500, 240],
                                                                                      [0, 0, 1]])))
        return ([str(data["bare"]), "--calibration", f"agentview={path}"],
                f"{path}: calibration of agentview is for 640x480 images but observation.images.agentview frames are "
                "96x64")
    if kind == "missing_file":
        return [str(data["bare"]), "--calibration", f"agentview={tmp / 'nope.yaml'}"], "nope.yaml: no such file"
    if kind == "not_a_calibration_file":
        path = tmp / "notes.yaml"
        path.write_text("shopping: [milk, eggs]\n")
        return [str(data["bare"]), "--calibration", f"agentview={path}"], "not a known calibration file"
    if kind == "fifo":
        path = tmp / "calib.yaml"
        os.mkfifo(path)  # reading it would block forever
        return [str(data["bare"]), "--calibration", f"agentview={path}"], "FIFO"
    if kind == "wrist_without_end_effector_pose":
        plain = tmp / "plain"  # without meta/raydata.json the state is one `state` array: no pose is named
        shutil.copytree(data["bare"], plain)
        (plain / "meta/raydata.json").unlink()
        return [str(plain), "--calibration", f"wrist={data['both']}"], "has no end-effector pose state"
    raise AssertionError(kind)


def _two_others(tmp: Path) -> Path:
    path = tmp / "stereo.yaml"
    K = np.array([[60.0, 0, 48], [0, 60, 32], [0, 0, 1]])
    save_calibration_file(path, [CameraCalibration("left", 64, 96, K), CameraCalibration("right", 64, 96, K)])
    return path


@pytest.mark.parametrize("kind", ["wrong_camera", "file_without_that_camera", "size_mismatch", "missing_file",
                                  "not_a_calibration_file", "fifo", "wrist_without_end_effector_pose"])
def test_bad_calibration_fails_in_one_line_and_leaves_no_store(data: dict[str, Path], tmp_path: Path,
                                                               kind: str) -> None:
    args, expect = _bad(kind, data, tmp_path)
    out = tmp_path / "out.zarr"
    code, output = convert_cli(*args, "-o", str(out))
    assert code == 1, output
    lines = [line for line in output.splitlines() if expect in line]
    assert len(lines) == 1, output  # said once, on one line
    assert not out.exists() and not (tmp_path / "out.zarr.lock").exists()


def test_calibration_for_other_inputs_is_one_line(data: dict[str, Path], tmp_path: Path) -> None:
    import ros_fixtures as F

    rec = F.write_recording("ros2_mcap", tmp_path)
    out = tmp_path / "out.zarr"
    code, output = convert_cli(str(rec), "-o", str(out), "--calibration", f"front={data['both']}")
    assert code == 1
    assert sum("--calibration applies to LeRobot datasets only" in line for line in output.splitlines()) == 1, output
    assert not out.exists()


def test_options_check_calibration_names_and_syntax(data: dict[str, Path]) -> None:
    with pytest.raises(ConversionError, match="--calibration wrist: not one of the cameras chosen with --cameras"):
        ConvertOptions(cameras=["agentview"], calibration={"wrist": data["both"]})
    assert ConvertOptions(calibration={"wrist": str(data["both"])}).calibration == {"wrist": data["both"]}
    for bad in ("wrist", "=x.yaml", "wrist="):
        result = CliRunner().invoke(main, ["convert", str(data["bare"]), "-o", "x.zarr", "--calibration", bad])
        assert result.exit_code == 2 and "expected CAM=FILE" in result.output, result.output
    result = CliRunner().invoke(main, ["convert", str(data["bare"]), "-o", "x.zarr", "--calibration",
                                       f"wrist={data['both']}", "--calibration", f"wrist={data['single']}"])
    assert result.exit_code == 2 and "camera wrist given twice" in result.output


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs")
def test_unreadable_calibration_files_are_refused_by_the_reader(tmp_path: Path) -> None:
    """The checks live in load_calibration_file, so every caller (options, converters, calibrate --from) gets them."""
    from raydata.calibration_files import load_calibration_file
    from raydata.errors import CalibrationFileError

    binary = tmp_path / "cam.ini"
    binary.write_bytes(b"[image]\n\xff\xfe\x00")
    fifo = tmp_path / "cam.yaml"
    os.mkfifo(fifo)
    with pytest.raises(CalibrationFileError, match="not a text calibration file"):  # was a UnicodeDecodeError
        load_calibration_file(binary)
    with pytest.raises(CalibrationFileError, match="FIFO"):  # was "no such calibration file"
        load_calibration_file(fifo)
    with pytest.raises(ConversionError, match="--calibration wrist: .*not a text calibration file"):
        ConvertOptions(calibration={"wrist": binary})


def test_what_the_file_lacks_comes_from_the_columns(data: dict[str, Path], tmp_path: Path) -> None:
    """A DROID file has poses and no K: the pose from the file, K from the dataset's column."""
    a = StoreReader(data["store"])
    front = a.lowdim(fmt.camera_array("agentview", "cam_from_world"))[0]
    droid = tmp_path / "calibration_info.json"
    save_calibration_file(droid, CameraCalibration("agentview", None, None, None, cam_from_world=front), format="droid")
    out = tmp_path / "back.zarr"
    code, output = convert_cli(str(data["ds"]), "-o", str(out), "--calibration", f"agentview={droid}")
    assert code == 0, output
    b = StoreReader(out)
    for arr in ("intrinsics", "cam_from_world"):
        np.testing.assert_allclose(b.lowdim(fmt.camera_array("agentview", arr)),
                                   a.lowdim(fmt.camera_array("agentview", arr)), atol=1e-6)
    calib = b.cameras["agentview"]["calibration"]
    assert calib["intrinsics"] == f"column {INTRINSICS_PREFIX}agentview"
    assert calib["extrinsics"].startswith("file calibration_info.json cam_from_world (static)")
    assert calib["file"] == {"world_frame": "base", "format": "droid"}
    assert b.camera_info("agentview").distortion == a.camera_info("agentview").distortion


def test_file_k_follows_size(data: dict[str, Path], tmp_path: Path) -> None:
    """--size crops and resizes: K from a file is updated exactly as K from the columns is."""
    by_file, by_columns = tmp_path / "file.zarr", tmp_path / "columns.zarr"
    code, output = convert_cli(str(data["bare"]), "-o", str(by_file), "--size", "32x32",
                               "--calibration", f"agentview={data['both']}", "--calibration", f"wrist={data['both']}")
    assert code == 0, output
    code, output = convert_cli(str(data["ds"]), "-o", str(by_columns), "--size", "32x32")
    assert code == 0, output
    f, c = StoreReader(by_file), StoreReader(by_columns)
    for cam in ("agentview", "wrist"):
        np.testing.assert_allclose(f.lowdim(fmt.camera_array(cam, "intrinsics")),
                                   c.lowdim(fmt.camera_array(cam, "intrinsics")), atol=1e-6)
        assert f.camera_info(cam).height == 32
