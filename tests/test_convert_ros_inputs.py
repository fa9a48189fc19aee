"""ROS conversion inputs beyond the main scene: raw encodings, distortion models, episode splitting,
calibration files from the recipe, stable source ids, and the MCAP conformance corpus."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
import ros_fixtures as F
import yaml
from test_convert_ros import SIZE, expected_K

from converters import ConvertOptions
from raydata.convert import convert
from raydata.store import StoreReader
from raydata.store import format as fmt
from raydata.store.validate import validate_store

WRIST_ONLY = "world_frame: base\ncameras:\n  wrist: {topic: /wrist/image_raw, camera_info: /wrist/camera_info}\n"


def _convert(tmp_path: Path, rec: Path, recipe: str | None = None, **options: object) -> tuple[StoreReader, object]:
    recipe_path = None
    if recipe is not None:
        recipe_path = tmp_path / "recipe.yaml"
        recipe_path.write_text(recipe)
    out = str(tmp_path / "out.zarr")
    summary = convert([rec], out, ConvertOptions(recipe=recipe_path, **options))  # type: ignore[arg-type]
    assert not summary.failed, summary.failed[0].error
    assert validate_store(out) == []
    return StoreReader(out), summary


# -- sensor_msgs/Image encodings ----------------------------------------------------------------------


@pytest.mark.parametrize("encoding,writer", [("rgb8", "ros2_mcap"), ("bgr8", "ros1_bag"), ("mono8", "ros2_mcap"),
                                             ("mono16", "ros1_bag"), ("16UC1", "ros2_mcap")])
def test_raw_image_encodings(tmp_path: Path, encoding: str, writer: str) -> None:
    rec = F.WRITERS[writer](tmp_path / f"r{F.SUFFIX[writer]}", F.scene_events(wrist_encoding=encoding))
    # Full size (no resize), so the stored pixels must equal the sent ones exactly; 80x60 = 4x3 patches of 20.
    r, _ = _convert(tmp_path, rec, WRIST_ONLY, patch_size=20, image_codec="raw")
    rgb = r.read(fmt.camera_array("wrist", "rgb"), 0, r.num_frames)
    for i in (0, 7):
        np.testing.assert_array_equal(rgb[i], F.stored_rgb(F.picture("wrist", i), encoding))
    np.testing.assert_allclose(r.lowdim(fmt.camera_array("wrist", "intrinsics"))[0], F.K_WRIST, rtol=1e-6)


# -- CameraInfo distortion models -----------------------------------------------------------------------


def _rays_by_opencv(K: np.ndarray, model: str, coeffs: list[float], cam_from_world: np.ndarray,
                    p: int = 16) -> np.ndarray:
    """Pooled Plücker rays with pixels undistorted by OpenCV directly (not via raydata.geometry)."""
    v, u = np.mgrid[0 : SIZE[0], 0 : SIZE[1]].astype(np.float64)
    pix = np.stack([u.ravel(), v.ravel()], 1)[:, None, :]
    if model == "equidistant":
        xy = cv2.fisheye.undistortPoints(pix, K, np.asarray(coeffs, np.float64),
                                         criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))[:, 0]
    else:
        xy = cv2.undistortPoints(pix, K, np.asarray(coeffs, np.float64),
                                 criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))[:, 0]
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    d = (R.T @ np.concatenate([xy, np.ones((len(xy), 1))], 1).T).T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rays = np.concatenate([d, np.cross(-R.T @ t, d)], 1).reshape(SIZE[0], SIZE[1], 6)
    return rays.reshape(SIZE[0] // p, p, SIZE[1] // p, p, 6).mean(axis=(1, 3))


@pytest.mark.parametrize("model,coeffs,writer", [
    ("rational_polynomial", [0.08, -0.02, 0.001, -0.0005, 0.003, 0.01, -0.004, 0.002], "ros2_mcap"),
    ("equidistant", [0.05, -0.01, 0.002, -0.0005], "ros1_bag"),
])
def test_camera_info_distortion_models(tmp_path: Path, model: str, coeffs: list[float], writer: str) -> None:
    rec = F.WRITERS[writer](tmp_path / f"r{F.SUFFIX[writer]}", F.scene_events(wrist_distortion=(model, coeffs)))
    r, _ = _convert(tmp_path, rec, WRIST_ONLY, size=SIZE)
    info = r.cameras["wrist"]
    assert info["distortion"]["model"] == model
    np.testing.assert_allclose(info["distortion"]["coeffs"][: len(coeffs)], coeffs)
    K = expected_K(F.K_WRIST)
    np.testing.assert_allclose(r.lowdim(fmt.camera_array("wrist", "intrinsics"))[0], K, rtol=1e-6)
    t_s = (r.lowdim(fmt.TIMESTAMP) - F.T0) / 1e9
    poses = F.wrist_cam_from_world(t_s)  # the wrist is its own clock: stamps are its image times
    rays = r.rays("wrist", 0, r.num_frames)
    for i in (0, r.num_frames - 1):
        np.testing.assert_allclose(rays[i], _rays_by_opencv(K, model, coeffs, poses[i]), atol=2e-4)


# -- episode splitting -------------------------------------------------------------------------------------


def test_split_gap_makes_episodes_with_stable_ids(tmp_path: Path) -> None:
    gap_ns = 5_000_000_000
    events = F.scene_events()
    second = [e for e in F.shifted(events, gap_ns) if e.topic != "/tf_static"]
    rec = F.write_ros2_mcap(tmp_path / "two_takes.mcap", sorted(events + second, key=lambda e: e.t_ns))
    recipe = WRIST_ONLY + "episodes: {split_gap_s: 1.0}\n"
    r, summary = _convert(tmp_path, rec, recipe, size=SIZE)
    ids = [f"{rec.resolve()}#episode_1", f"{rec.resolve()}#episode_2"]
    assert r.episode_sources == ids
    assert [r.episode_range(e) for e in (0, 1)] == [(0, F.N_IMAGES), (F.N_IMAGES, 2 * F.N_IMAGES)]
    t = r.lowdim(fmt.TIMESTAMP)
    wrist = F.image_times_ns() + 2_000_000  # the wrist camera is the clock
    np.testing.assert_array_equal(t, np.concatenate([wrist, wrist + gap_ns]))
    # The second take's TF is the first one's, shifted: the same poses at the shifted times.
    pose = r.lowdim(fmt.camera_array("wrist", "cam_from_world"))
    np.testing.assert_allclose(pose[F.N_IMAGES:], pose[: F.N_IMAGES], atol=1e-9)
    again = convert([rec], str(tmp_path / "out.zarr"), ConvertOptions(size=SIZE, recipe=tmp_path / "recipe.yaml"))
    assert [(res.source.id, res.status) for res in again.results] == [(i, "skipped") for i in ids]
    # Below the gap nothing splits, and the id is the plain path.
    (tmp_path / "recipe.yaml").write_text(WRIST_ONLY + "episodes: {split_gap_s: 10}\n")
    one = convert([rec], str(tmp_path / "one.zarr"), ConvertOptions(size=SIZE, recipe=tmp_path / "recipe.yaml"))
    assert [res.source.id for res in one.results] == [str(rec.resolve())] and one.results[0].frames == 2 * F.N_IMAGES


# -- calibration files named by the recipe ------------------------------------------------------------------


def _front_only_recording(tmp_path: Path, hw: tuple[int, int]) -> Path:
    """The front camera at ``hw``, with no camera_info (its calibration comes from a file)."""
    events = [F.Event(e.topic, e.kind, e.t_ns,
                      {**e.data, "rgb": cv2.resize(e.data["rgb"], hw[::-1])}) if e.kind == "png" else e
              for e in F.scene_events(include={"png", "tf"}) if e.topic.startswith("/front") or e.topic == "/tf_static"]
    return F.write_ros2_mcap(tmp_path / "front.mcap", events)


@pytest.mark.corpus
def test_ros_camera_info_yaml_from_corpus(tmp_path: Path, corpus_path: Callable[[str], Path]) -> None:
    path = corpus_path("calib_yaml/UbiquityRobotics_raspicam_node/camera_info/camerav2_410x308.yaml")
    raw = yaml.safe_load(path.read_text())
    K = np.asarray(raw["camera_matrix"]["data"], np.float64).reshape(3, 3)
    rec = _front_only_recording(tmp_path, (raw["image_height"], raw["image_width"]))
    r, summary = _convert(tmp_path, rec, f"world_frame: base\ncameras:\n  front:\n    topic: /front/image/compressed\n"
                                         f"    calibration_file: {path}\n", size=SIZE)
    # By hand: 410x308 -> centre crop 308x308 at x0 = 51 -> resize by 32/308.
    s = SIZE[0] / 308
    want = K.copy()
    want[0, 2] -= 51
    want[:2, :2] *= s
    want[:2, 2] = (want[:2, 2] + 0.5) * s - 0.5
    np.testing.assert_allclose(r.lowdim(fmt.camera_array("front", "intrinsics"))[0], want, rtol=1e-6)
    assert r.cameras["front"]["distortion"]["coeffs"][:4] == pytest.approx(raw["distortion_coefficients"]["data"][:4])
    np.testing.assert_allclose(r.lowdim(fmt.camera_array("front", "cam_from_world"))[0], F.front_cam_from_world(),
                               atol=1e-9)
    assert summary.results[0].report["calibration"]["front"].startswith("K: file camerav2_410x308.yaml")
    # The same file for images of another size is refused, naming both sizes.
    bad = convert([F.write_recording("ros2_mcap", tmp_path, "small")], str(tmp_path / "bad.zarr"),
                  ConvertOptions(size=SIZE, recipe=tmp_path / "recipe.yaml"))
    assert "410x308" in (bad.failed[0].error or "") and "80x60" in (bad.failed[0].error or "")


def test_kalibr_camchain_gives_k_and_pose(tmp_path: Path) -> None:
    cam1_from_cam0 = np.linalg.inv(F.BASE_FROM_FRONT)
    chain = {
        "cam0": {"camera_model": "pinhole", "intrinsics": [100.0, 100.0, 40.0, 30.0], "distortion_model": "radtan",
                 "distortion_coeffs": [0.0, 0.0, 0.0, 0.0], "resolution": [160, 120], "rostopic": "/other/image_raw"},
        "cam1": {"T_cn_cnm1": cam1_from_cam0.tolist(), "camera_model": "pinhole",
                 "intrinsics": [float(F.K_FRONT[i, j]) for i, j in ((0, 0), (1, 1), (0, 2), (1, 2))],
                 "distortion_model": "radtan", "distortion_coeffs": [0.01, -0.002, 0.0003, 0.0001],
                 "resolution": [F.W, F.H], "rostopic": "/front/image/compressed"},
    }
    (tmp_path / "camchain.yaml").write_text(yaml.safe_dump(chain))
    events = [e for e in F.scene_events() if e.kind != "info" and e.topic != "/tf_static"]
    rec = F.write_ros1_bag(tmp_path / "r.bag", events)
    recipe = ("cameras:\n  front:\n    topic: /front/image/compressed\n    calibration_file: camchain.yaml\n"
              "    calibration_camera: cam1\n")
    r, summary = _convert(tmp_path, rec, recipe, size=SIZE)
    np.testing.assert_allclose(r.lowdim(fmt.camera_array("front", "intrinsics"))[0], expected_K(F.K_FRONT), rtol=1e-6)
    # Kalibr's world is cam0: cam1's pose is T_cn_cnm1 itself.
    np.testing.assert_allclose(r.lowdim(fmt.camera_array("front", "cam_from_world"))[0], cam1_from_cam0, atol=1e-9)
    assert r.cameras["front"]["distortion"]["model"] == "plumb_bob"
    assert "file camchain.yaml" in summary.results[0].report["calibration"]["front"]
    (tmp_path / "recipe.yaml").write_text(recipe.replace("cam1", "cam7"))
    bad = convert([rec], str(tmp_path / "bad.zarr"), ConvertOptions(size=SIZE, recipe=tmp_path / "recipe.yaml"))
    assert "cam7" in (bad.failed[0].error or "") and "cam0" in (bad.failed[0].error or "")


# -- stable source ids ---------------------------------------------------------------------------------------


def test_resume_recognises_a_recording_by_another_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "data" / "sub").mkdir(parents=True)
    rec = F.write_recording("ros1_bag", tmp_path / "data")
    monkeypatch.chdir(tmp_path / "data" / "sub")
    out = str(tmp_path / "o.zarr")
    first = convert(["../rec.bag"], out, ConvertOptions(size=SIZE))
    assert [r.status for r in first.results] == ["converted"]
    assert StoreReader(out).episode_sources == [str(rec.resolve())]
    monkeypatch.chdir(tmp_path)
    second = convert(["data/rec.bag", str(rec), "./data/sub/../rec.bag"], out, ConvertOptions(size=SIZE))
    assert [r.status for r in second.results] == ["skipped"]  # one recording, named three ways
    assert StoreReader(out).num_episodes == 1


# -- MCAP conformance corpus ------------------------------------------------------------------------------------


def _conformance_files() -> list[Path]:
    root = Path(__file__).resolve().parents[1] / ".." / "shared" / "corpus" / "mcap" / "foxglove_mcap_conformance"
    return sorted(root.rglob("*.mcap")) if root.is_dir() else []


@pytest.mark.corpus
@pytest.mark.parametrize("name", [p.name for p in _conformance_files()] or ["(corpus absent)"])
def test_mcap_conformance_files(tmp_path: Path, name: str) -> None:
    files = {p.name: p for p in _conformance_files()}
    if name not in files:
        pytest.skip("../shared/corpus/mcap/foxglove_mcap_conformance is not present")
    path = files[name]
    summary = convert([path], str(tmp_path / "o.zarr"), ConvertOptions())
    assert len(summary.failed) == 1  # no file of the suite has images
    err = summary.failed[0].error or ""
    assert err.startswith(str(path))
    if path.read_bytes().startswith(b"version https://git-lfs"):
        assert "Git LFS pointer" in err
    else:
        assert "no image topics" in err and "example (Example)" in err


def test_ros2_bag_directory_named_like_a_ros1_bag(tmp_path: Path) -> None:
    """ROS 2 bag directories are often called ``x.bag``; rosbags' ``AnyReader`` picks ROS 1 by that
    suffix, so they are read with ``rosbag2.Reader`` (its public API) instead."""
    for storage in ("sqlite3", "mcap"):
        bag = F.write_ros2_bag(tmp_path / f"take_{storage}.bag", F.scene_events(), storage=storage)
        assert bag.is_dir()
        (tmp_path / storage).mkdir()
        r, _ = _convert(tmp_path / storage, bag, WRIST_ONLY, patch_size=20)
        assert r.num_frames == F.N_IMAGES


# -- MCAP message encodings ------------------------------------------------------------------------------------


def test_a_new_mcap_encoding_is_one_registration(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An encoding with no decoder is one line naming the file, topic and encoding; registering a
    factory for it (mcap's ``decoder_for`` interface) is all it takes to convert the recording."""
    import json
    from types import SimpleNamespace

    from converters.ros import sources

    rec = F.write_foxglove_json_mcap(tmp_path / "x.mcap", F.scene_events(), message_encoding="x-test-json")
    out = str(tmp_path / "refused.zarr")
    summary = convert([rec], out, ConvertOptions(recipe=None))
    assert len(summary.failed) == 1
    assert summary.failed[0].error == (f"{rec}: topic /tf: no decoder for jsonschema/x-test-json "
                                       "(raydata decodes cdr, json, protobuf, ros1 messages)")

    class Factory:
        def decoder_for(self, message_encoding: str, schema: object) -> object:
            assert message_encoding == "x-test-json" and schema is not None
            return lambda data: json.loads(data, object_hook=lambda d: SimpleNamespace(**d))

    monkeypatch.setattr(sources, "MCAP_DECODER_FACTORIES", dict(sources.MCAP_DECODER_FACTORIES))
    sources.register_mcap_decoder("x-test-json", Factory)
    (tmp_path / "recipe.yaml").write_text(WRIST_ONLY)
    summary = convert([rec], str(tmp_path / "out.zarr"), ConvertOptions(recipe=tmp_path / "recipe.yaml", patch_size=20))
    assert not summary.failed, summary.failed[0].error
    assert StoreReader(str(tmp_path / "out.zarr")).num_frames == F.N_IMAGES
