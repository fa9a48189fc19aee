"""Scripted collection, HDF5 replay through the converter, eye-in-hand geometry, ``raydata demo``."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("robosuite")
h5py = pytest.importorskip("h5py")

from click.testing import CliRunner  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from converters import ConvertOptions  # noqa: E402
from raydata.cli import main  # noqa: E402
from raydata.convert import convert  # noqa: E402
from raydata.geometry import make_transform  # noqa: E402
from raydata.sim.collect import collect  # noqa: E402
from raydata.sim.perturb import PerturbRanges  # noqa: E402
from raydata.store import StoreReader, validate_store  # noqa: E402
from raydata.store import format as fmt  # noqa: E402

CAMS = ["agentview", "sideview", "robot0_eye_in_hand"]


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """One successful perturbed Lift demo (64x64, 3 cameras) in a store and an HDF5 file."""
    d = tmp_path_factory.mktemp("sim")
    summary = collect("Lift", 1, d / "lift.zarr", cameras=CAMS, size=(64, 64), seed=1, hdf5=d / "lift.hdf5",
                      perturb=PerturbRanges())
    return d, summary


@pytest.mark.slow
def test_collect_keeps_successful_demos_and_validates(collected):
    d, summary = collected
    assert summary.successes == 1 and summary.success_rate > 0
    assert validate_store(d / "lift.zarr") == []
    r = StoreReader(d / "lift.zarr")
    assert r.num_episodes == 1 and set(r.cameras) == set(CAMS)
    assert r.tasks == ["lift the red cube"]
    # Stored in the robot base frame; world_from_base and each episode's perturbation are recorded.
    group = zarr.open_group(str(d / "lift.zarr"), mode="r")
    attrs = group.attrs["raydata"]
    assert attrs["world_frame"] == "robot0_base"
    np.testing.assert_allclose(np.asarray(attrs["source"]["world_from_base"])[:3, 3], [-0.56, 0.0, 0.912], atol=1e-6)
    (source_id,) = group[fmt.EPISODE_SOURCE][:]
    drawn = attrs["source"]["perturbations"][source_id]
    assert set(drawn) == {"agentview", "sideview"} and abs(drawn["agentview"]["azimuth_deg"]) <= 20
    assert r.cameras["robot0_eye_in_hand"]["mount"] == "eye_in_hand" and r.cameras["agentview"]["mount"] == "static"
    rgb = r.read(fmt.camera_array("agentview", "rgb"), 0, r.num_frames)
    assert rgb.std() > 10  # not blank
    # The simulator's success check ran; the stored end-effector height shows the lift too.
    eef = r.lowdim(fmt.state_array("robot0_eef_pos"))
    assert eef[-1, 2] - eef[:, 2].min() > 0.03


@pytest.mark.slow
def test_eye_in_hand_pose_moves_with_the_end_effector(collected):
    d, _ = collected
    r = StoreReader(d / "lift.zarr")
    poses = r.lowdim(fmt.camera_array("robot0_eye_in_hand", "cam_from_world"))
    centres = np.linalg.inv(poses)[:, :3, 3]
    assert np.linalg.norm(centres - centres[0], axis=1).max() > 0.05
    eef_pos = r.lowdim(fmt.state_array("robot0_eef_pos")).astype(np.float64)
    eef_quat = r.lowdim(fmt.state_array("robot0_eef_quat")).astype(np.float64)
    world_from_eef = make_transform(Rotation.from_quat(eef_quat).as_matrix(), eef_pos)
    cam_from_eef = poses @ world_from_eef
    # Rigidly mounted: cam_from_eef is one constant (float32 state storage limits the agreement).
    np.testing.assert_allclose(cam_from_eef, np.broadcast_to(cam_from_eef[0], cam_from_eef.shape), atol=1e-5)
    static = r.lowdim(fmt.camera_array("agentview", "cam_from_world"))
    np.testing.assert_array_equal(static, np.broadcast_to(static[0], static.shape))


@pytest.mark.slow
def test_replaying_the_hdf5_reproduces_the_store(collected):
    d, _ = collected
    with h5py.File(d / "lift.hdf5") as f:
        args = json.loads(f["data"].attrs["env_args"])
        assert args["env_name"] == "Lift" and f["data"].attrs["total"] == f["data/demo_0/states"].shape[0]
        assert f["data/demo_0/obs/agentview_image"].shape[1:] == (64, 64, 3)
        rewards = f["data/demo_0/rewards"][:]  # sparse: 1 while solved, and the demo ends solved
        assert set(np.unique(rewards)) <= {0.0, 1.0} and rewards[0] == 0.0 and (rewards[-5:] == 1.0).all()
    summary = convert([d / "lift.hdf5"], str(d / "replay.zarr"), ConvertOptions(size=(64, 64), cameras=CAMS))
    assert not summary.failed, summary.to_dict()
    a, b = StoreReader(d / "lift.zarr"), StoreReader(d / "replay.zarr")
    assert a.num_frames == b.num_frames
    for cam in CAMS:
        for name in ("intrinsics", "cam_from_world", "rays"):
            def values(r: StoreReader, cam: str = cam, name: str = name) -> np.ndarray:
                return r.rays(cam, 0, r.num_frames) if name == "rays" else r.lowdim(fmt.camera_array(cam, name))

            np.testing.assert_allclose(values(b), values(a), atol=1e-9, err_msg=f"{cam} {name}")
        ia = a.read(fmt.camera_array(cam, "rgb"), 0, a.num_frames).astype(int)
        ib = b.read(fmt.camera_array(cam, "rgb"), 0, b.num_frames).astype(int)
        assert np.abs(ia - ib).mean() < 0.05, cam
    np.testing.assert_array_equal(a.lowdim(fmt.ACTION), b.lowdim(fmt.ACTION))
    for key in a.state_keys:
        np.testing.assert_allclose(a.lowdim(fmt.state_array(key)), b.lowdim(fmt.state_array(key)), atol=1e-7)
    assert b.tasks == a.tasks


@pytest.mark.slow
def test_raydata_demo_end_to_end(tmp_path):
    result = CliRunner().invoke(main, ["demo", "-o", str(tmp_path), "--episodes", "1", "--size", "64x64", "--json"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout[result.stdout.index("{"):])
    assert out["problems"] == [] and out["store_episodes"] == 1
    assert set(out["cameras"]) == set(CAMS)
    png = (tmp_path / "contact_sheet.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    assert (tmp_path / "demo.hdf5").is_file()


@pytest.mark.slow
def test_convert_perturb_renders_the_requested_variant(collected):
    """`convert --perturb` orbits the recorded static cameras exactly as collection would, seeded."""
    from raydata.geometry import CV_FROM_GL, invert_transform, project_points
    from raydata.sim.frames import ROBOT_BASE, world_from_body
    from raydata.sim.modelxml import compile_model, repair_asset_paths
    from raydata.sim.perturb import PerturbRanges, orbit_camera, sample_perturbation, static_cameras
    from raydata.sim.state import set_flat_state

    d, _ = collected
    out = d / "variant.zarr"
    result = CliRunner().invoke(main, ["convert", str(d / "lift.hdf5"), "-o", str(out), "--cameras",
                                       "agentview,robot0_eye_in_hand", "--size", "64x64", "--perturb", "--azimuth",
                                       "15", "--elevation", "5", "--distance", "0.05", "--seed", "7", "--json"])
    assert result.exit_code == 0, result.output
    assert validate_store(out) == []
    with h5py.File(d / "lift.hdf5") as f:
        model = compile_model(repair_asset_paths(f["data/demo_0"].attrs["model_file"]))
        state0 = f["data/demo_0/states"][0]
    data = mujoco.MjData(model)
    set_flat_state(model, data, state0)
    bases, look_at = static_cameras(model, data, ["agentview"])
    # Demo 0 draws from (seed, 0): the same draw as collection's sampler with these ranges.
    want = sample_perturbation(np.random.default_rng([7, 0]), PerturbRanges(15.0, 5.0, 0.05))
    world_from_base = world_from_body(model, data, ROBOT_BASE)
    orbit = orbit_camera(bases["agentview"], look_at["agentview"], want)
    expected = CV_FROM_GL @ invert_transform(orbit) @ world_from_base
    r = StoreReader(out)
    poses = r.lowdim(fmt.camera_array("agentview", "cam_from_world"))
    np.testing.assert_allclose(poses, np.broadcast_to(expected, poses.shape), atol=1e-9)
    assert np.linalg.norm(poses[0] - CV_FROM_GL @ invert_transform(bases["agentview"]) @ world_from_base) > 0.01
    # The look-at point (base frame) projects to the principal point with the stored K and pose.
    K = r.lowdim(fmt.camera_array("agentview", "intrinsics"))[0]
    point = invert_transform(world_from_base) @ np.append(look_at["agentview"], 1.0)
    uv, _ = project_points(K, poses[0], point[None, :3])
    np.testing.assert_allclose(uv[0], K[:2, 2], atol=1e-6)
    assert r.cameras["agentview"]["calibration"]["perturbation"]["azimuth_deg"] == pytest.approx(want.azimuth_deg)
    # The eye-in-hand camera is not perturbed: it matches the collected store frame for frame.
    a = StoreReader(d / "lift.zarr")
    np.testing.assert_allclose(r.lowdim(fmt.camera_array("robot0_eye_in_hand", "cam_from_world")),
                               a.lowdim(fmt.camera_array("robot0_eye_in_hand", "cam_from_world")), atol=1e-9)
