"""ROS / MCAP recordings -> stores: ground truth from generated fixtures, bad input, the real corpus."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import ros_fixtures as F
import yaml
from click.testing import CliRunner

from converters import ConvertOptions
from raydata.cli import main
from raydata.convert import convert
from raydata.store import StoreReader
from raydata.store import format as fmt
from raydata.store.validate import validate_store

SIZE = (32, 32)


def expected_K(K: np.ndarray) -> np.ndarray:
    """By hand: 80x60 -> centre crop 60x60 at x0 = 10 -> resize by 32/60."""
    s = SIZE[0] / 60
    out = K.copy()
    out[0, 2] -= 10
    out[:2, :2] *= s
    out[:2, 2] = (out[:2, 2] + 0.5) * s - 0.5
    return out


def pooled_rays_by_hand(K: np.ndarray, cam_from_world: np.ndarray, distortion: tuple[str, list[float]] | None,
                        p: int = 16) -> np.ndarray:
    """Per-pixel Plücker rays averaged over p x p patches, from the DESIGN formulas (pinhole case)."""
    v, u = np.mgrid[0 : SIZE[0], 0 : SIZE[1]].astype(np.float64)
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1)
    if distortion:  # undistortion is OpenCV's iterative solve: use the geometry module on ground-truth inputs
        from raydata.geometry import Distortion, patch_rays

        return patch_rays(K.astype(np.float32)[None], cam_from_world[None], SIZE[0], SIZE[1], p,
                          Distortion.parse(*distortion))[0]
    xy = (np.linalg.inv(K) @ pix.T).T[:, :2]
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    d = (R.T @ np.concatenate([xy, np.ones((len(xy), 1))], 1).T).T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = -R.T @ t
    rays = np.concatenate([d, np.cross(o, d)], 1).reshape(SIZE[0], SIZE[1], 6)
    return rays.reshape(SIZE[0] // p, p, SIZE[1] // p, p, 6).mean(axis=(1, 3))


@pytest.fixture
def recipe(tmp_path: Path) -> Path:
    path = tmp_path / "recipe.yaml"
    path.write_text(F.RECIPE)
    return path


@pytest.mark.parametrize("fmt_name", sorted(F.WRITERS))
def test_converted_geometry_equals_ground_truth(tmp_path: Path, fmt_name: str, recipe: Path) -> None:
    rec = F.write_recording(fmt_name, tmp_path)
    foxglove = fmt_name.startswith("foxglove")
    if foxglove:  # no joint topics in the Foxglove fixture
        recipe.write_text(F.RECIPE.split("action:")[0])
    out = str(tmp_path / "out.zarr")
    # Lossless images: the pixels are compared with the sent ones below.
    summary = convert([rec], out, ConvertOptions(size=SIZE, recipe=recipe, image_codec="raw"))
    assert not summary.failed, summary.failed[0].error
    assert validate_store(out) == []
    r = StoreReader(out)
    assert r.num_frames == F.N_IMAGES
    t = r.lowdim(fmt.TIMESTAMP)
    np.testing.assert_array_equal(t, F.image_times_ns())
    t_s = (t - F.T0) / 1e9
    for cam, K, pose, dist in (("front", F.K_FRONT, np.broadcast_to(F.front_cam_from_world(), (len(t), 4, 4)), None),
                               ("wrist", F.K_WRIST, F.wrist_cam_from_world(t_s + 0.002), F.D_WRIST)):
        np.testing.assert_allclose(r.lowdim(fmt.camera_array(cam, "intrinsics")),
                                   np.broadcast_to(expected_K(K), (len(t), 3, 3)), rtol=1e-6)
        np.testing.assert_allclose(r.lowdim(fmt.camera_array(cam, "cam_from_world")), pose, atol=1e-6)
        rays = r.rays(cam, 0, len(t))
        for i in (0, len(t) - 1):
            np.testing.assert_allclose(rays[i], pooled_rays_by_hand(expected_K(K), pose[i], dist), atol=2e-4)
        rgb = r.read(fmt.camera_array(cam, "rgb"), 3, 4)[0]
        src = F.picture(cam, 3)[:, 10:70]
        import cv2

        want = cv2.resize(src, SIZE[::-1], interpolation=cv2.INTER_AREA)
        assert np.abs(rgb.astype(int) - want).max() <= 1
    cams = r.cameras
    assert r.info["world_frame"] == "base"  # declared by the episode: its poses map from TF's base
    assert cams["wrist"]["mount"] == "eye_in_hand" and cams["front"]["mount"] == "static"
    assert cams["wrist"]["distortion"]["model"] == "plumb_bob"
    if not foxglove:
        expected_action = np.concatenate([F.leader(t_s), F.gripper(t_s)[:, None]], 1)
        np.testing.assert_allclose(r.lowdim(fmt.ACTION), expected_action, atol=2e-3)  # linear interp of sines at 50 Hz
        np.testing.assert_allclose(r.lowdim(fmt.state_array("follower")), F.follower(t_s)[:, [2, 0]], atol=2e-3)
    report = summary.results[0].report
    assert report["dropped_frames"] == 0
    assert "camera_info /wrist/camera_info" in report["calibration"]["wrist"]


def test_auto_detection_and_fixed_fps(tmp_path: Path) -> None:
    rec = F.write_recording("ros1_bag", tmp_path)
    out = str(tmp_path / "o.zarr")
    summary = convert([rec], out, ConvertOptions(size=SIZE, fps=20.0))
    assert not summary.failed, summary.failed[0].error
    r = StoreReader(out)
    assert set(r.cameras) == {"front", "wrist"}  # names from topic namespaces
    # A 20 Hz clock over 10 Hz images with the default tolerance of half a tick (25 ms): every
    # other tick is 48 ms from the nearest image, so is dropped and counted.
    report = summary.results[0].report
    assert (r.num_frames, report["dropped_frames"]) == (11, 11)
    assert any("no front image within 25 ms" in k for k in report["dropped_reasons"])
    assert r.cameras["wrist"]["calibrated"]
    assert set(r.state_keys) == {"follower_joint_states"}  # the leader's joints become the action
    assert report["action_names"] == list(F.JOINTS)


def test_action_and_state_names_are_stored(tmp_path: Path, recipe: Path) -> None:
    """The store records the joint names (they were only in the report), in the recipe's order and subset."""
    rec = F.write_recording("ros2_mcap", tmp_path)
    out = str(tmp_path / "o.zarr")
    summary = convert([rec], out, ConvertOptions(size=SIZE, recipe=recipe))
    assert not summary.failed, summary.failed[0].error
    info = StoreReader(out).info
    assert info["action"]["names"] == [*F.JOINTS, "leader_gripper"]
    assert info["action"]["dim"] == len(F.JOINTS) + 1
    assert info["state"]["follower"] == {"dim": 2, "names": ["j3", "j1"]}


def test_uncalibrated_camera_is_stored_without_geometry(tmp_path: Path) -> None:
    events = [e for e in F.scene_events() if e.kind != "info" and e.topic != "/tf_static"]
    rec = F.write_ros2_mcap(tmp_path / "r.mcap", events)
    out = str(tmp_path / "o.zarr")
    summary = convert([rec], out, ConvertOptions(size=SIZE))
    assert not summary.failed, summary.failed[0].error
    r = StoreReader(out)
    assert not r.cameras["front"]["calibrated"] and not r.has_array(fmt.camera_array("front", "rays"))
    assert "uncalibrated" in summary.results[0].report["calibration"]["front"]
    assert validate_store(out) == []


def test_static_extrinsics_from_recipe(tmp_path: Path) -> None:
    events = [e for e in F.scene_events() if e.topic != "/tf_static"]
    rec = F.write_ros2_mcap(tmp_path / "r.mcap", events)
    from raydata.geometry import xyz_quat_from_transform

    xyz, q = xyz_quat_from_transform(F.BASE_FROM_FRONT)
    recipe = tmp_path / "r.yaml"
    recipe.write_text(f"world_frame: base\ncameras:\n  front:\n    topic: /front/image/compressed\n"
                      f"    extrinsics: {{parent: base, xyz: {xyz.tolist()}, quat_xyzw: {q.tolist()}}}\n")
    out = str(tmp_path / "o.zarr")
    summary = convert([rec], out, ConvertOptions(size=SIZE, recipe=recipe))
    assert not summary.failed, summary.failed[0].error
    np.testing.assert_allclose(StoreReader(out).lowdim(fmt.camera_array("front", "cam_from_world"))[0],
                               F.front_cam_from_world(), atol=1e-9)


def test_progress_reports_each_recordings_frames(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("converters.ros.converter.BATCH_FRAMES", 5)  # several batches from a 12-frame recording
    recs = [F.write_recording("ros1_bag", tmp_path, "a"), F.write_recording("ros2_mcap", tmp_path, "b")]
    out = str(tmp_path / "o.zarr")
    calls: list[tuple[str, int, int | None]] = []
    summary = convert(recs, out, ConvertOptions(size=SIZE),
                      on_frames=lambda source, frames, total: calls.append((Path(source.id).name, frames, total)))
    assert not summary.failed, summary.failed[0].error
    assert [c[0] for c in calls] == sorted(c[0] for c in calls)  # serial: one recording after the other
    for result in summary.results:
        mine = [(frames, total) for name, frames, total in calls if name == Path(result.source.id).name]
        n = result.frames
        assert [f for f, _ in mine] == [*range(0, n, 5), n]  # from 0, batch by batch, to the stored frames
        assert {t for _, t in mine} == {n}  # the total is known before decoding starts
    assert sum(r.frames for r in summary.results) == StoreReader(out).num_frames == 2 * F.N_IMAGES


def test_recipe_mistakes_name_file_and_key(tmp_path: Path) -> None:
    rec = F.write_recording("ros2_mcap", tmp_path)
    recipe = tmp_path / "r.yaml"
    for text, want in (
        ("fps: fast\n", "recipe key fps: expected a positive number of at most 1000, got 'fast'"),
        ("sync_tolerance_ms: -5\n", "recipe key sync_tolerance_ms"),
        ("episodes: {split_gap: 2}\n", "recipe key episodes: unknown keys ['split_gap']"),
        ("cameras:\n  front: {topic: /front/image/compressed, camera_inf: /front/camera_info}\n",
         "recipe key cameras.front: unknown keys ['camera_inf']"),
        ("cameras: [/front/image/compressed]\n", "recipe key cameras: expected a mapping"),
        ("action: [{topic: /leader/gripper, field: position}]\n",
         "topic /leader/gripper: recipe field 'position' does not exist in std_msgs/msg/Float64 (fields: data)"),
    ):
        recipe.write_text(text)
        err = _one_error(tmp_path, rec, recipe=recipe)
        assert want in err, err
        assert err.startswith(str(recipe) if "recipe key" in want else str(rec)), err


# -- bad input -----------------------------------------------------------------------------------------


def _one_error(tmp_path: Path, rec: Path, **options: object) -> str:
    summary = convert([rec], str(tmp_path / "bad.zarr"), ConvertOptions(size=SIZE, **options))  # type: ignore[arg-type]
    assert len(summary.failed) == 1
    return summary.failed[0].error or ""


def test_truncated_and_random_files(tmp_path: Path) -> None:
    good = F.write_recording("ros2_mcap", tmp_path)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    err = _one_error(tmp_path, cut)
    assert str(cut) in err and ("truncated" in err or "cannot read MCAP" in err)
    bag = F.write_recording("ros1_bag", tmp_path)
    cut_bag = tmp_path / "cut.bag"
    cut_bag.write_bytes(bag.read_bytes()[: bag.stat().st_size // 2])
    assert str(cut_bag) in _one_error(tmp_path, cut_bag)
    noise = tmp_path / "noise.mcap"
    noise.write_bytes(np.random.default_rng(0).bytes(4096))
    assert "not an MCAP file or ROS 1 bag" in _one_error(tmp_path, noise)


def test_no_image_topics_lists_topics(tmp_path: Path) -> None:
    rec = F.write_ros2_mcap(tmp_path / "r.mcap", F.scene_events(include={"tf", "joints"}))
    err = _one_error(tmp_path, rec)
    assert "no image topics" in err and "/leader/joint_states" in err


def test_recipe_topic_missing_lists_available(tmp_path: Path) -> None:
    rec = F.write_recording("ros2_mcap", tmp_path)
    recipe = tmp_path / "r.yaml"
    recipe.write_text("cameras:\n  left: {topic: /left/image_raw}\n")
    err = _one_error(tmp_path, rec, recipe=recipe)
    assert "/left/image_raw" in err and "/front/image/compressed" in err and "/wrist/image_raw" in err


def test_camera_info_size_mismatch(tmp_path: Path) -> None:
    rec = F.write_ros2_mcap(tmp_path / "r.mcap", F.scene_events(camera_info_size=(480, 640)))
    err = _one_error(tmp_path, rec)
    assert "/front/camera_info" in err and "640x480" in err and "80x60" in err


def test_non_monotonic_header_stamps(tmp_path: Path) -> None:
    rec = F.write_ros2_mcap(tmp_path / "r.mcap", F.scene_events(swap_stamps=True))
    err = _one_error(tmp_path, rec)
    assert "/front/image/compressed" in err and "backwards" in err


def test_tf_without_path_to_world(tmp_path: Path) -> None:
    events = [e for e in F.scene_events() if e.topic != "/tf_static"]
    rec = F.write_ros2_mcap(tmp_path / "r.mcap", events)
    err = _one_error(tmp_path, rec, world_frame="base")
    assert "front_optical" in err and str(rec) in err


def test_many_recordings_failure_isolated_and_resume(tmp_path: Path) -> None:
    d = tmp_path / "recs"
    d.mkdir()
    F.write_recording("ros2_mcap", d, "a")
    (d / "b.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\0" * 50)
    F.write_recording("ros1_bag", d, "c")
    out = str(tmp_path / "o.zarr")
    first = convert([d], out, ConvertOptions(size=SIZE))
    assert [r.status for r in first.results] == ["converted", "failed", "converted"]
    assert "b.mcap" in first.failed[0].error
    assert validate_store(out) == [] and StoreReader(out).num_episodes == 2
    F.write_recording("ros2_mcap", d, "b")  # the broken recording, fixed
    second = convert([d], out, ConvertOptions(size=SIZE))
    assert {Path(r.source.id).name: r.status for r in second.results} == {"a.mcap": "skipped", "b.mcap": "converted",
                                                                          "c.bag": "skipped"}
    assert StoreReader(out).num_episodes == 3


def test_cli_convert_and_inspect(tmp_path: Path) -> None:
    rec = F.write_recording("ros1_bag", tmp_path)
    import json

    res = CliRunner().invoke(main, ["convert", str(rec), "-o", str(tmp_path / "o.zarr"), "--size", "32x32", "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output[res.output.index("{"):])
    assert "TF base->wrist_optical (per frame)" in summary["sources"][0]["calibration"]["wrist"]
    res = CliRunner().invoke(main, ["inspect", str(rec), "--json"])
    assert res.exit_code == 0, res.output
    info = json.loads(res.output)
    assert {c["name"] for c in info["cameras"]} == {"front", "wrist"}
    assert info["tf"]["roots"] == ["base"] and info["tf"]["frames"]["ee"]["kind"] == "dynamic"
    assert "/wrist/image_raw" in info["suggested_recipe"]
    suggested = yaml.safe_load(info["suggested_recipe"])  # the same signals as converting without a recipe
    assert suggested["action"] == [{"topic": "/leader/joint_states", "field": "position"}]
    assert [s["topic"] for s in suggested["state"].values()] == ["/follower/joint_states"]
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"junk")
    res = CliRunner().invoke(main, ["convert", str(bad), "-o", str(tmp_path / "o2.zarr")])
    assert res.exit_code == 1


def test_inspect_prints_yaml_with_a_pasteable_recipe(tmp_path: Path) -> None:
    """Without --json, inspect printed a Python dict with the recipe as one escaped string."""
    rec = F.write_recording("ros2_mcap", tmp_path)
    as_json = json.loads(CliRunner().invoke(main, ["inspect", str(rec), "--json"]).output)
    res = CliRunner().invoke(main, ["inspect", str(rec)])
    assert res.exit_code == 0, res.output
    summary, recipe = res.output.split("# Suggested recipe", 1)
    described = yaml.safe_load(summary)
    assert described["tf"] == as_json["tf"] and described["cameras"] == as_json["cameras"]
    pasted = tmp_path / "recipe.yaml"
    pasted.write_text(recipe.split("\n", 1)[1])  # everything after the comment line, as a user would copy it
    assert yaml.safe_load(pasted.read_text()) == yaml.safe_load(as_json["suggested_recipe"])
    out = str(tmp_path / "o.zarr")
    assert not convert([rec], out, ConvertOptions(size=SIZE, recipe=pasted)).failed


# -- real corpus ---------------------------------------------------------------------------------------


@pytest.mark.corpus
@pytest.mark.parametrize("rel,size,camera,K", [
    ("rosbag/UbiquityRobotics_fiducials/fiducial_slam/test/aruco_images.bag", (480, 640), "raspicam_node",
     [1014.3431, 637.2464, 1011.6937, 469.5664]),
    ("rosbag/UbiquityRobotics_fiducials/fiducial_slam/test/fiducial_board_611.bag", (360, 640), "camera",
     [1276.7046, 634.8877, 1274.3428, 379.8318]),
    ("mcap/rerun-io_rerun/crates/store/re_data_loader/tests/assets/rosbag2_2025_09_10-13_03_56_0.mcap", (240, 320),
     "image",
     [500.0, 320.0, 500.0, 240.0]),
])
def test_corpus_real_intrinsics(tmp_path: Path, rel: str, size: tuple[int, int], camera: str, K: list[float],
                                corpus_path: Callable[[str], Path]) -> None:
    path = corpus_path(rel)
    out = str(tmp_path / "o.zarr")
    # patch 8: 360 rows are not a multiple of 16, and a size the patches do not tile is refused
    summary = convert([path], out, ConvertOptions(size=size, patch_size=8))
    assert not summary.failed, summary.failed[0].error
    r = StoreReader(out)
    got = r.lowdim(fmt.camera_array(camera, "intrinsics"))[0]
    s = size[1] / 1280 if "rosbag/" in rel else 0.5  # 2x downscale, aspect kept: no crop
    fx, cx, fy, cy = K
    np.testing.assert_allclose([got[0, 0], got[0, 2], got[1, 1], got[1, 2]],
                               [fx * s, (cx + 0.5) * s - 0.5, fy * s, (cy + 0.5) * s - 0.5], atol=1e-3)
    assert validate_store(out) == []


@pytest.mark.corpus
def test_corpus_rosbag2_dir_and_failures(tmp_path: Path, corpus_path: Callable[[str], Path]) -> None:
    out = str(tmp_path / "o.zarr")
    summary = convert([corpus_path("rosbag/AIT_ros2bag_tools/ros2bag_tools/test/images.bag")], out, ConvertOptions())
    assert not summary.failed, summary.failed[0].error
    assert StoreReader(out).num_frames == 3  # 2x2 mono8, no camera_info -> uncalibrated
    err = _one_error(tmp_path, corpus_path("rosbag/cruise-automation_rosbag.js/fixtures/example-lz4.bag"))
    assert "no image topics" in err and "/tf" in err
    err = _one_error(tmp_path, corpus_path("mcap/ros2_rosbag2/rosbag2_tests/resources/mcap/cdr_test/cdr_test_0.mcap"))
    assert "no image topics" in err
    ten = corpus_path("mcap/foxglove_mcap_conformance/tests/conformance/data/TenMessages/TenMessages.mcap")
    # The corpus may hold the real file or its Git LFS pointer: each has its own message.
    is_pointer = ten.read_bytes().startswith(b"version https://git-lfs")
    assert ("Git LFS pointer" if is_pointer else "no image topics") in _one_error(tmp_path, ten)


def test_ray_executor_says_how_to_install(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from raydata.errors import RaydataError

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError, installed or not
    rec = F.write_recording("ros1_bag", tmp_path)
    with pytest.raises(RaydataError, match="pip install"):
        convert([rec], str(tmp_path / "o.zarr"), ConvertOptions(size=SIZE), workers=2, executor="ray")


def test_suggested_recipe_converts_a_file_whose_state_covers_no_frame(tmp_path: Path) -> None:
    """inspect suggested a recipe naming /joint_state, whose messages (all after the images) cover no
    frame: a recipe's states are required, so the suggestion made convert fail on its own file.
    Without a recipe the state is dropped, and that is now said on screen, not only in --json."""
    late = F.T0 + 60_000_000_000  # a minute after the last image
    events = [e for e in F.scene_events() if e.kind in {"png", "info", "tf"}]
    events += [F.Event("/joint_state", "joints", late + k * 20_000_000,
                       {"names": F.JOINTS, "position": F.follower(k / 50)}) for k in range(5)]
    rec = F.write_ros2_mcap(tmp_path / "rec.mcap", sorted(events, key=lambda e: e.t_ns))
    res = CliRunner().invoke(main, ["inspect", str(rec), "--json"])
    assert res.exit_code == 0, res.output
    suggested = json.loads(res.output)["suggested_recipe"]
    assert "state" not in yaml.safe_load(suggested) and "/joint_state) left out" in suggested
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(suggested)
    res = CliRunner().invoke(main, ["convert", str(rec), "-o", str(tmp_path / "r.zarr"), "--recipe", str(recipe),
                                    "--size", "32x32"])
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(main, ["convert", str(rec), "-o", str(tmp_path / "auto.zarr"), "--size", "32x32"])
    assert res.exit_code == 0, res.output
    assert "joint_state: its messages cover none of the frames" in res.output  # on screen, without --json
