"""Store -> LeRobot v3.0 -> store, checked against LeRobot's own format expectations."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from interop_fixtures import write_sim_like_store

from converters import ConvertOptions
from raydata.cli import main
from raydata.convert import convert, plan_sources
from raydata.errors import ConversionError
from raydata.interop import InteropError
from raydata.interop.lerobot import export_lerobot
from raydata.interop.video import VideoWriter
from raydata.store import StoreReader, validate_store
from raydata.store import format as fmt

# raydata's LeRobot modules import these lazily, so the imports above work without them
pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
av = pytest.importorskip("av")

CORPUS_V3 = "lerobot/rerun-io_rerun/tests/assets/lerobot/v30_apple_storage"


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def import_store(dataset: Path, out: Path, image_codec: str = "png") -> StoreReader:
    """Import with a lossless store codec, so image differences are the video codec's alone."""
    options = ConvertOptions(image_codec=image_codec)
    summary = convert(plan_sources([dataset], options), str(out), options).to_dict()
    assert summary["failed"] == 0, summary
    return StoreReader(out)


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("lerobot")
    store = write_sim_like_store(root / "sim.zarr", episodes=3)
    export_lerobot(store, root / "ds")
    return store, root / "ds"


def test_round_trip_exact_geometry_and_psnr(exported: tuple[Path, Path], tmp_path: Path) -> None:
    store, ds = exported
    a, b = StoreReader(store), import_store(ds, tmp_path / "back.zarr")
    assert validate_store(str(tmp_path / "back.zarr")) == []
    assert b.num_episodes == a.num_episodes and b.tasks == a.tasks
    assert b.info["world_frame"] == a.info["world_frame"]
    assert a.fps == 20 and b.fps == a.fps  # came back `irregular` although info.json says 20
    worst = np.inf
    for e in range(a.num_episodes):
        ea, eb = a.load_episode(e), b.load_episode(e)
        assert ea.task == eb.task
        np.testing.assert_array_equal(ea.frames.timestamp, eb.frames.timestamp)
        np.testing.assert_array_equal(ea.frames.action, eb.frames.action)
        assert set(ea.frames.state) == set(eb.frames.state)
        for k in ea.frames.state:
            np.testing.assert_array_equal(ea.frames.state[k], eb.frames.state[k])
        for cam, fa in ea.frames.cameras.items():
            fb = eb.frames.cameras[cam]
            np.testing.assert_allclose(fb.intrinsics, fa.intrinsics, atol=1e-6)
            np.testing.assert_allclose(fb.cam_from_world, fa.cam_from_world, atol=1e-6)
            assert fb.rgb.shape == fa.rgb.shape
            worst = min(worst, psnr(fa.rgb, fb.rgb))
    for cam in a.cameras:
        assert b.camera_info(cam) == a.camera_info(cam)
        np.testing.assert_allclose(b.rays(cam, 0, b.num_frames), a.rays(cam, 0, a.num_frames), atol=1e-5)
    print(f"PSNR after libsvtav1 crf 30 round trip: worst episode/camera {worst:.1f} dB")
    assert worst >= 35.0


def test_dataset_meets_lerobot_format_expectations(exported: tuple[Path, Path]) -> None:
    store, ds = exported
    reader = StoreReader(store)
    info = json.loads((ds / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and isinstance(info["fps"], int)
    fps = info["fps"]
    feats = info["features"]
    data = pq.read_table(ds / "data/chunk-000/file-000.parquet")
    assert data.num_rows == info["total_frames"] == reader.num_frames
    non_video = {k for k, f in feats.items() if f["dtype"] != "video"}
    assert set(data.column_names) == non_video
    for key in non_video:
        col, ft = data.column(key), feats[key]
        if ft["shape"] == [1]:
            assert str(col.type) == {"float32": "float", "float64": "double"}.get(ft["dtype"], ft["dtype"]), key
        else:
            assert {len(v) for v in col.to_pylist()} == {ft["shape"][0]}, key
            assert str(col.type.value_type) == {"float32": "float", "float64": "double"}[ft["dtype"]], key
    # the per-frame bookkeeping LeRobot indexes with
    index = data.column("index").to_numpy()
    np.testing.assert_array_equal(index, np.arange(data.num_rows))
    ts, fi = data.column("timestamp").to_numpy(), data.column("frame_index").to_numpy()
    np.testing.assert_allclose(ts, fi / fps, atol=1e-6)
    episodes = pq.read_table(ds / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert len(episodes) == info["total_episodes"] == reader.num_episodes
    tasks = pq.read_table(ds / "meta/tasks.parquet")
    task_of = dict(zip(tasks.column("task_index").to_pylist(), tasks.column("__index_level_0__").to_pylist(),
                       strict=True))
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]
    ep_col = data.column("episode_index").to_numpy()
    for row in episodes:
        e = row["episode_index"]
        rows = np.flatnonzero(ep_col == e)
        assert (rows[0], rows[-1] + 1) == (row["dataset_from_index"], row["dataset_to_index"])
        assert row["length"] == len(rows) == np.diff(reader.episode_range(e))[0]
        assert row["tasks"] == [task_of[int(data.column("task_index")[rows[0]].as_py())]] == [reader.episode_task(e)]
        for stat in ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"):
            assert f"stats/action/{stat}" in row
    stats = json.loads((ds / "meta/stats.json").read_text())
    assert stats["action"]["count"] == [reader.num_frames]
    np.testing.assert_allclose(stats["action"]["mean"], reader.lowdim(fmt.ACTION).mean(0), atol=1e-5)
    assert np.shape(stats["observation.images.agentview"]["mean"]) == (3, 1, 1)
    q = [stats["action"][k] for k in ("min", "q01", "q10", "q50", "q90", "q99", "max")]
    assert np.all(np.diff(np.asarray(q), axis=0) >= -1e-6)  # quantiles ordered inside [min, max]
    for key in (k for k, f in feats.items() if f["dtype"] == "video"):
        path = ds / info["video_path"].format(video_key=key, chunk_index=0, file_index=0)
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            assert [stream.height, stream.width, 3] == feats[key]["shape"]
            assert feats[key]["info"]["video.codec"] == stream.codec_context.name.replace("libdav1d", "av1")
            decoded = [float(f.pts * stream.time_base) for f in container.decode(stream)]
        assert len(decoded) == info["total_frames"]
        # LeRobot decodes frame i of episode e at from_timestamp + timestamp, within tolerance_s = 1e-4
        for row in episodes:
            rows = slice(row["dataset_from_index"], row["dataset_to_index"])
            query = row[f"videos/{key}/from_timestamp"] + ts[rows].astype(np.float64)
            nearest = np.abs(np.asarray(decoded)[None, :] - query[:, None]).min(1)
            assert nearest.max() < 1e-4, (key, row["episode_index"], nearest.max())
            span = row[f"videos/{key}/to_timestamp"] - row[f"videos/{key}/from_timestamp"]
            assert span == pytest.approx(row["length"] / fps)
        cam = feats[key]["info"]["raydata.camera"]
        assert cam["intrinsics_feature"] in feats and cam["extrinsics_feature"] in feats
    raydata_json = json.loads((ds / "meta/raydata.json").read_text())
    assert raydata_json["attrs"]["cameras"] == json.loads(json.dumps(reader.info["cameras"]))


def test_odd_sizes_are_padded_and_cropped_back(tmp_path: Path) -> None:
    store = write_sim_like_store(tmp_path / "odd.zarr", episodes=1, T=6, h=33, w=47, patch=1)
    summary = export_lerobot(store, tmp_path / "ds")
    assert any("padded to 48x34" in n for n in summary["notes"])
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    assert info["features"]["observation.images.wrist"]["shape"] == [34, 48, 3]
    back = import_store(tmp_path / "ds", tmp_path / "back.zarr")
    assert (back.cameras["wrist"]["height"], back.cameras["wrist"]["width"]) == (33, 47)
    a = StoreReader(store).load_episode(0).frames.cameras["wrist"]
    b = back.load_episode(0).frames.cameras["wrist"]
    np.testing.assert_allclose(b.intrinsics, a.intrinsics, atol=1e-6)
    assert psnr(a.rgb, b.rgb) >= 30


def test_fps_must_be_an_integer(tmp_path: Path) -> None:
    store = write_sim_like_store(tmp_path / "s.zarr", episodes=1, T=4, fps=29.97)
    with pytest.raises(InteropError, match=r"fps 29.97 is not an integer.*--fps"):
        export_lerobot(store, tmp_path / "ds")
    assert not (tmp_path / "ds").exists()
    assert export_lerobot(store, tmp_path / "ds", fps=30)["fps"] == 30
    # the export keeps the store's own 29.97 Hz timestamps: read back, they are not a 30 fps clock
    assert import_store(tmp_path / "ds", tmp_path / "back.zarr").fps is None


def test_export_refuses_a_non_empty_target_and_leaves_it(tmp_path: Path) -> None:
    store = write_sim_like_store(tmp_path / "s.zarr", episodes=1, T=4)
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "mine.txt").write_text("keep")
    result = CliRunner().invoke(main, ["export", str(store), "-o", str(tmp_path / "ds")])
    assert result.exit_code == 1 and "not an empty directory" in result.output
    assert [p.name for p in (tmp_path / "ds").iterdir()] == ["mine.txt"]
    assert not [p for p in tmp_path.iterdir() if "partial" in p.name]


def test_corpus_v3_metadata_fails_naming_each_inconsistency(tmp_path: Path, corpus_path: Callable[[str], Path]) -> None:
    root = corpus_path(CORPUS_V3)
    from converters.lerobot import LeRobotConverter

    conv = LeRobotConverter()
    assert conv.claims(root)
    with pytest.raises(ConversionError) as err:
        conv.sources(root, ConvertOptions())
    msg = str(err.value)
    assert "total_frames is 14983 but the episode table holds 3 episodes of 899 frames" in msg
    assert "videos/observation.image/chunk-000/file-000.mp4: missing" in msg and "\n" not in msg
    # with the totals repaired, only the missing video is left to report
    copy = tmp_path / "ds"
    shutil.copytree(root, copy)
    for p in copy.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    info = json.loads((copy / "meta/info.json").read_text())
    info["total_frames"] = 899
    (copy / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(ConversionError,
                       match=r"^[^;]*file-000\.mp4: missing \(video observation\.image of episodes \[0, 1, 2\]\)$"):
        conv.sources(copy, ConvertOptions())


def test_video_frame_count_mismatch_names_file_and_numbers(exported: tuple[Path, Path], tmp_path: Path) -> None:
    _, ds = exported
    copy = tmp_path / "ds"
    shutil.copytree(ds, copy)
    video = copy / "videos/observation.images.wrist/chunk-000/file-000.mp4"
    writer = VideoWriter(video, 20, 64, 96, "h264", 30)
    writer.write(np.zeros((5, 64, 96, 3), np.uint8))
    writer.close()
    summary = convert(plan_sources([copy], ConvertOptions()), str(tmp_path / "s.zarr"), ConvertOptions()).to_dict()
    errors = [s["error"] for s in summary["sources"] if s["error"]]
    assert errors and "file-000.mp4: episode 0 of observation.images.wrist has 5 video frames" in errors[0]
    assert "but 12 data rows" in errors[0]
    # a video at twice the rate holds more frames inside the episode's time range than there are rows
    writer = VideoWriter(video, 40, 64, 96, "h264", 30)
    writer.write(np.zeros((80, 64, 96, 3), np.uint8))
    writer.close()
    summary = convert(plan_sources([copy], ConvertOptions()), str(tmp_path / "s2.zarr"), ConvertOptions()).to_dict()
    errors = [s["error"] for s in summary["sources"] if s["error"]]
    assert errors
    want = "episode 0 of observation.images.wrist has 24 video frames in [0.0000, 0.6000) s, but 12 data rows"
    assert want in errors[0]


def test_registry_claims_without_heavy_imports(exported: tuple[Path, Path]) -> None:
    _, ds = exported
    code = ("import sys; from converters.registry import converter_for; "
            f"c = converter_for({str(ds)!r}); assert c.name == 'lerobot', c.name; "
            "heavy = [m for m in ('pyarrow', 'av') if m in sys.modules]; assert not heavy, heavy")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parents[1])


def test_export_cli_json_and_episode_selection(exported: tuple[Path, Path], tmp_path: Path) -> None:
    store, _ = exported
    result = CliRunner().invoke(main, ["export", str(store), "-o", str(tmp_path / "ds"), "--episodes", "1-2",
                                       "--vcodec", "h264", "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output[result.output.index("{"):])
    assert summary["episodes"] == 2 and summary["vcodec"] == "h264"
    back = import_store(tmp_path / "ds", tmp_path / "back.zarr")
    a = StoreReader(store)
    assert back.num_episodes == 2
    np.testing.assert_array_equal(back.load_episode(0).frames.action, a.load_episode(1).frames.action)
    bad = CliRunner().invoke(main, ["export", str(store), "-o", str(tmp_path / "x"), "--episodes", "9"])
    assert bad.exit_code == 1 and "out of range" in bad.output


def test_rerun_lerobot_reader_opens_the_export(exported: tuple[Path, Path]) -> None:
    """A second, independent LeRobot reader (rerun's, in Rust) lists the episodes and every feature."""
    experimental = pytest.importorskip("rerun.experimental")
    store, ds = exported
    reader = StoreReader(store)
    lr = experimental.LeRobotReader(str(ds))
    assert lr.episodes() == list(range(reader.num_episodes))
    rows: dict[str, int] = {}
    for chunk in lr.stream(1):
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    n = int(np.diff(reader.episode_range(1))[0])
    assert rows["/action"] == n
    for cam in reader.cameras:
        assert f"/observation.images.{cam}" in rows
        assert rows[f"/camera_intrinsics.{cam}"] >= n and rows[f"/camera_extrinsics.{cam}"] >= n


def test_a_dataset_of_shards_exports_as_one_lerobot_dataset(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from interop_fixtures import sim_like_episode

    from raydata.dataset import ALLOW_EXTERNAL_ENV, merge
    from raydata.store import StoreWriter

    monkeypatch.setenv(ALLOW_EXTERNAL_ENV, "1")  # the merged dataset references the shard stores beside it

    for i in range(2):
        with StoreWriter(str(tmp_path / f"shard{i}.zarr"), fps=20, world_frame="robot0_base") as w:
            w.append_episode(sim_like_episode(i, T=5))
    merge([str(tmp_path / "shard0.zarr"), str(tmp_path / "shard1.zarr")], str(tmp_path / "all"))
    summary = export_lerobot(tmp_path / "all", tmp_path / "ds")
    assert summary["episodes"] == 2 and summary["frames"] == 10
    back = import_store(tmp_path / "ds", tmp_path / "back.zarr")
    np.testing.assert_array_equal(back.load_episode(1).frames.action, sim_like_episode(1, T=5).frames.action)


def test_v21_dataset_imports(exported: tuple[Path, Path], tmp_path: Path) -> None:
    """The v2.1 layout (a parquet and an mp4 per episode, JSON-lines metadata), made from the v3 export."""
    store, ds = exported
    info = json.loads((ds / "meta/info.json").read_text())
    root = tmp_path / "v21"
    data = pq.read_table(ds / "data/chunk-000/file-000.parquet")
    episodes = pq.read_table(ds / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    reader = StoreReader(store)
    for row in episodes:
        e = row["episode_index"]
        part = root / f"data/chunk-000/episode_{e:06d}.parquet"
        part.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(data.slice(row["dataset_from_index"], row["length"]), part)
        start, stop = reader.episode_range(e)
        for cam in reader.cameras:
            writer = VideoWriter(root / f"videos/chunk-000/observation.images.{cam}/episode_{e:06d}.mp4", info["fps"],
                                 64, 96, "libsvtav1", 30)
            writer.write(reader.read(fmt.camera_array(cam, "rgb"), start, stop))
            writer.close()
    (root / "meta").mkdir()
    rows = [{"episode_index": r["episode_index"], "tasks": r["tasks"], "length": r["length"]} for r in episodes]
    (root / "meta/episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    tasks = pq.read_table(ds / "meta/tasks.parquet")
    task_rows = zip(tasks.column("task_index").to_pylist(), tasks.column("__index_level_0__").to_pylist(), strict=True)
    (root / "meta/tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n"
                                                   for i, t in task_rows))
    info.update(codebase_version="v2.1", data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                video_path="videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4")
    (root / "meta/info.json").write_text(json.dumps(info))
    back = import_store(root, tmp_path / "back.zarr")
    assert back.num_episodes == reader.num_episodes
    for e in range(reader.num_episodes):
        a, b = reader.load_episode(e), back.load_episode(e)
        assert a.task == b.task
        np.testing.assert_array_equal(a.frames.action, b.frames.action)
        np.testing.assert_allclose(b.frames.cameras["wrist"].cam_from_world, a.frames.cameras["wrist"].cam_from_world,
                                   atol=1e-6)
        assert psnr(a.frames.cameras["wrist"].rgb, b.frames.cameras["wrist"].rgb) >= 35
    # without meta/raydata.json the state is one `state` array
    assert back.state_keys == ["state"]


@pytest.mark.parametrize("damage", ["fifo_video", "bad_info", "bad_parquet"])
def test_hostile_or_damaged_datasets_fail_in_one_line(exported: tuple[Path, Path], tmp_path: Path, damage: str) -> None:
    import os

    from converters.lerobot import LeRobotConverter

    _, ds = exported
    copy = tmp_path / "ds"
    shutil.copytree(ds, copy)
    if damage == "fifo_video":
        target = copy / "videos/observation.images.wrist/chunk-000/file-000.mp4"
        target.unlink()
        os.mkfifo(target)  # opening it would block forever
        expect = "FIFO"
    elif damage == "bad_info":
        target = copy / "meta/info.json"
        target.write_text('{"codebase_version": "v3.0", "features": ')
        expect = "not readable JSON"
    else:
        target = copy / "data/chunk-000/file-000.parquet"
        target.write_bytes(b"PAR1 not really")
        expect = "not a readable parquet file"
    with pytest.raises(ConversionError) as err:
        LeRobotConverter().sources(copy, ConvertOptions())
    assert str(target) in str(err.value) and expect in str(err.value) and "\n" not in str(err.value)


def test_image_features_inside_parquet_import(exported: tuple[Path, Path], tmp_path: Path) -> None:
    """LeRobot's `image` dtype: PNG bytes in the data parquet (HF datasets' Image struct), no video file."""
    import cv2

    store, ds = exported
    reader = StoreReader(store)
    copy = tmp_path / "ds"
    shutil.copytree(ds, copy)
    shutil.rmtree(copy / "videos/observation.images.wrist")
    info = json.loads((copy / "meta/info.json").read_text())
    feature = info["features"]["observation.images.wrist"]
    info["features"]["observation.images.wrist"] = {"dtype": "image", "shape": feature["shape"],
                                                   "names": ["height", "width", "channel"], "info": {}}
    (copy / "meta/info.json").write_text(json.dumps(info))
    rgb = reader.read(fmt.camera_array("wrist", "rgb"), 0, reader.num_frames)
    pngs = [cv2.imencode(".png", cv2.cvtColor(im, cv2.COLOR_RGB2BGR))[1].tobytes() for im in rgb]
    data_path = copy / "data/chunk-000/file-000.parquet"
    data = pq.read_table(data_path)
    images = pa.array([{"bytes": b, "path": None} for b in pngs],
                      pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
    pq.write_table(data.append_column("observation.images.wrist", images), data_path)
    back = import_store(copy, tmp_path / "back.zarr")
    np.testing.assert_array_equal(back.read(fmt.camera_array("wrist", "rgb"), 0, back.num_frames), rgb)  # PNG: lossless
    np.testing.assert_allclose(back.lowdim(fmt.camera_array("wrist", "cam_from_world")),
                               reader.lowdim(fmt.camera_array("wrist", "cam_from_world")), atol=1e-6)
    # a frame given only as a path is refused, not opened
    images = pa.array([{"bytes": None, "path": "/etc/passwd"}] * len(pngs), images.type)
    pq.write_table(data.append_column("observation.images.wrist", images), data_path)
    summary = convert(plan_sources([copy], ConvertOptions()), str(tmp_path / "x.zarr"), ConvertOptions()).to_dict()
    assert all("has no embedded image bytes" in s["error"] for s in summary["sources"])


def test_store_without_actions_exports_and_round_trips(tmp_path: Path) -> None:
    """A recording with no action topic (a 0-wide action column, as ROS bags without commands give) exports:
    the list column's offsets come from the row count (this was a ZeroDivisionError)."""
    import dataclasses

    from interop_fixtures import sim_like_episode

    from raydata.store import StoreWriter

    ep = sim_like_episode(0, T=6)
    ep = dataclasses.replace(ep, frames=dataclasses.replace(ep.frames, action=np.zeros((6, 0), np.float32)))
    store = tmp_path / "noaction.zarr"
    with StoreWriter(str(store), fps=20, world_frame="robot0_base") as writer:
        writer.append_episode(ep)
    export_lerobot(store, tmp_path / "ds")
    back = import_store(tmp_path / "ds", tmp_path / "back.zarr")
    assert back.load_episode(0).frames.action.shape == (6, 0)
