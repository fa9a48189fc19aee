"""`raydata sheet` (contact sheet + projection check) and `raydata view` (rerun .rrd) on a sim-like,
a teleop (ROS 2 MCAP) and a partly uncalibrated store."""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

pytest.importorskip("matplotlib")

import ros_fixtures as F
from interop_fixtures import write_sim_like_store
from store_fixtures import synthetic_episode

from converters import ConvertOptions
from raydata.cli import main
from raydata.convert import convert
from raydata.geometry import project_points
from raydata.store import StoreReader, StoreWriter
from raydata.store import format as fmt
from raydata.viz import eef_state_key, new_figure, projection_panel


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    root = tmp_path_factory.mktemp("stores")
    sim = str(write_sim_like_store(root / "sim.zarr", episodes=2))
    rec = F.write_recording("ros2_mcap", root)
    recipe = root / "recipe.yaml"
    recipe.write_text(F.RECIPE)
    teleop = str(root / "teleop.zarr")
    summary = convert([rec], teleop, ConvertOptions(size=(32, 32), recipe=recipe))
    assert not summary.failed, summary.failed[0].error
    mixed = str(root / "mixed.zarr")
    with StoreWriter(mixed, fps=20) as w:
        w.append_episode(synthetic_episode(0, 6))  # one camera without K or pose
    return {"sim": sim, "teleop": teleop, "mixed": mixed}


@pytest.mark.parametrize("kind", ["sim", "teleop", "mixed"])
def test_sheet_cli_writes_a_png(stores: dict[str, str], kind: str, tmp_path: Path) -> None:
    out = tmp_path / f"{kind}.png"
    result = CliRunner().invoke(main, ["sheet", stores[kind], "-o", str(out)])
    assert result.exit_code == 0, result.output
    import matplotlib.image as mpimg

    image = mpimg.imread(out)
    assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 600
    assert image[..., :3].std() > 0.05  # something was drawn


def test_sheet_rejects_a_missing_episode(stores: dict[str, str], tmp_path: Path) -> None:
    result = CliRunner().invoke(main, ["sheet", stores["sim"], "--episode", "7", "-o", str(tmp_path / "x.png")])
    assert result.exit_code == 2 and "episodes 0..1" in result.output
    assert not (tmp_path / "x.png").exists()


def test_projection_panel_marks_the_projected_end_effector(stores: dict[str, str]) -> None:
    r = StoreReader(stores["sim"])
    key = eef_state_key(r)
    assert key == "robot0_eef_pos"
    start, stop = r.episode_range(1)
    K = r.lowdim(fmt.camera_array("agentview", "intrinsics"))[start]
    pose = r.lowdim(fmt.camera_array("agentview", "cam_from_world"))[start]
    eef = r.lowdim(fmt.state_array(key))[start:stop].astype(np.float64)
    image = r.read(fmt.camera_array("agentview", "rgb"), start, start + 1)[0]
    fig = new_figure((3, 2))
    ax = fig.add_subplot(111)
    projection_panel(ax, image, K, pose, None, 0.2, eef, 0)
    ring = ax.collections[-1].get_offsets()[0]
    expected, _ = project_points(K, pose, eef[:1])
    np.testing.assert_allclose(ring, expected[0], atol=1e-6)
    # the fixture drew the end effector as a dark disk there: a right calibration hits it
    u, v = np.round(ring).astype(int)
    assert image[v, u].mean() < 60 < image.mean()
    origin = ax.lines[0].get_xydata()[0]
    np.testing.assert_allclose(origin, project_points(K, pose, np.zeros((1, 3)))[0][0], atol=1e-6)


def _rrd_rows(path: Path) -> Counter:
    import rerun.chunk as rrc

    rows: Counter = Counter()
    for chunk in rrc.RrdReader(str(path)).store().stream():
        for name in chunk.to_record_batch().schema.names:
            if ":" in name:
                rows[(chunk.entity_path, name)] += chunk.num_rows
    return rows


@pytest.mark.parametrize("kind", ["sim", "teleop", "mixed"])
def test_view_writes_an_rrd_rerun_reads_back(stores: dict[str, str], kind: str, tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    out = tmp_path / "ep.rrd"
    episode = 1 if kind == "sim" else 0
    result = CliRunner().invoke(main, ["view", stores[kind], "--episode", str(episode), "-o", str(out)])
    assert result.exit_code == 0, result.output
    r = StoreReader(stores[kind])
    start, stop = r.episode_range(episode)
    n = stop - start
    rows = _rrd_rows(out)
    assert rows[("/world", "ViewCoordinates:xyz")] == 1
    for cam, c in r.cameras.items():
        base = f"/world/cameras/{cam}"
        assert rows[(f"{base}/image", "Image:buffer")] == n
        if c["calibrated"]:
            assert rows[(base, "Transform3D:translation")] == n
            assert rows[(base, "Transform3D:mat3x3")] == n
            assert rows[(f"{base}/image", "Pinhole:image_from_camera")] >= 1
            assert rows[(f"/rays/{cam}", "Image:buffer")] == n
        else:
            assert (base, "Transform3D:translation") not in rows and (f"/rays/{cam}", "Image:buffer") not in rows
    if kind == "sim":  # robot0_eef_pos + robot0_eef_quat: the end effector's whole pose, with its axes
        assert rows[("/world/end_effector", "Transform3D:translation")] == n
        assert rows[("/world/end_effector/axes", "Arrows3D:vectors")] == 1
    elif kind == "mixed":  # a position only (state `eef`): points, no made-up orientation
        assert rows[("/world/end_effector", "Points3D:positions")] == n
        assert ("/world/end_effector", "Transform3D:translation") not in rows
    else:  # the teleop store's state names no end effector
        assert not any(e.startswith("/world/end_effector") for e, _ in rows)
    action_dim = r.lowdim(fmt.ACTION).shape[1]
    assert sum(1 for (e, comp) in rows if e.startswith("/action/") and comp == "Scalars:scalars") == action_dim
    assert all(v == n for (e, comp), v in rows.items() if comp == "Scalars:scalars")


def test_view_geometry_values_round_trip(stores: dict[str, str], tmp_path: Path) -> None:
    rrc = pytest.importorskip("rerun.chunk")
    out = tmp_path / "ep.rrd"
    from raydata.interop.rerun_view import write_rrd

    write_rrd(stores["sim"], out, 1)
    r = StoreReader(stores["sim"])
    start, stop = r.episode_range(1)
    poses = r.lowdim(fmt.camera_array("wrist", "cam_from_world"))[start:stop]
    K = r.lowdim(fmt.camera_array("wrist", "intrinsics"))[start]
    translation, pinhole = None, None
    for chunk in rrc.RrdReader(str(out)).store().stream():
        batch = chunk.to_record_batch()
        if chunk.entity_path == "/world/cameras/wrist" and "Transform3D:translation" in batch.schema.names:
            translation = np.asarray(batch.column("Transform3D:translation").to_pylist(),
                                     dtype=np.float64).reshape(-1, 3)
            mats = np.asarray(batch.column("Transform3D:mat3x3").to_pylist(), dtype=np.float64).reshape(-1, 3, 3)
        if chunk.entity_path == "/world/cameras/wrist/image" and "Pinhole:image_from_camera" in batch.schema.names:
            pinhole = np.asarray(batch.column("Pinhole:image_from_camera").to_pylist(), dtype=np.float64).reshape(3, 3)
    np.testing.assert_allclose(translation, poses[:, :3, 3], atol=1e-6)
    np.testing.assert_allclose(np.swapaxes(mats, 1, 2), poses[:, :3, :3], atol=1e-6)  # rerun stores column-major
    np.testing.assert_allclose(pinhole.T, K, atol=1e-6)


def test_view_logs_the_known_frames_and_the_end_effector_pose(stores: dict[str, str], tmp_path: Path) -> None:
    """No TF tree in a store: the world frame's name, each camera's frame id and the end-effector pose are logged."""
    rrc = pytest.importorskip("rerun.chunk")
    from scipy.spatial.transform import Rotation

    from raydata.interop.rerun_view import write_rrd

    out = tmp_path / "ep.rrd"
    summary = write_rrd(stores["sim"], out, 1)
    assert summary["end_effector"] == "pose from state robot0_eef_pos+robot0_eef_quat"
    r = StoreReader(stores["sim"])
    start, stop = r.episode_range(1)
    values: dict[tuple[str, str], list] = {}
    for chunk in rrc.RrdReader(str(out)).store().stream():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if name in ("world_frame", "frame_id", "mount") or name.startswith("Transform3D:"):
                values.setdefault((chunk.entity_path, name), []).extend(batch.column(name).to_pylist())
    assert values[("/world", "world_frame")] == [["robot0_base"]] == [[r.info["world_frame"]]]
    assert values[("/world/cameras/wrist", "frame_id")] == [["robot0_eye_in_hand"]]
    assert values[("/world/cameras/wrist", "mount")] == [["eye_in_hand"]]
    translation = np.asarray(values[("/world/end_effector", "Transform3D:translation")], np.float64).reshape(-1, 3)
    mats = np.asarray(values[("/world/end_effector", "Transform3D:mat3x3")], np.float64).reshape(-1, 3, 3)
    np.testing.assert_allclose(translation, r.lowdim(fmt.state_array("robot0_eef_pos"))[start:stop], atol=1e-6)
    quat = r.lowdim(fmt.state_array("robot0_eef_quat"))[start:stop]
    np.testing.assert_allclose(np.swapaxes(mats, 1, 2), Rotation.from_quat(quat).as_matrix(), atol=1e-6)
    # world_from_ee (parent from child), unlike the cameras' cam_from_world
    relations = values[("/world/end_effector", "Transform3D:relation")]
    assert len(relations) == stop - start and len(set(map(str, relations))) == 1
    assert relations[0] != values[("/world/cameras/wrist", "Transform3D:relation")][0]


def test_missing_extra_error_names_the_extra_with_its_brackets(stores: dict[str, str], tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """rich markup ate ``[viz]`` out of ``pip install 'raydata[viz]'`` in the one-line error."""
    class NoRerun:
        def find_spec(self, name: str, path: object = None, target: object = None) -> None:
            if name == "rerun" or name.startswith("rerun."):
                raise ModuleNotFoundError(f"No module named {name!r}", name=name)

    for name in [m for m in sys.modules if m == "rerun" or m.startswith("rerun.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setattr(sys, "meta_path", [NoRerun(), *sys.meta_path])
    result = CliRunner().invoke(main, ["view", stores["sim"], "-o", str(tmp_path / "x.rrd")])
    assert result.exit_code == 1
    assert "raydata[viz] extra (pip install '.[viz]'" in result.output and "\n" not in result.output.strip()
    assert not (tmp_path / "x.rrd").exists()
