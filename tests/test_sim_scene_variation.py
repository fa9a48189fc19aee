"""RoboCasa-style scene variation in ``sim collect``: a jittered robot base carrying the static cameras,
a wider object placement, poses in the scene-fixed table frame; without the options nothing changes."""

from __future__ import annotations

import json

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("robosuite")
h5py = pytest.importorskip("h5py")

from click.testing import CliRunner  # noqa: E402

from raydata.cli import main  # noqa: E402
from raydata.geometry import invert_transform, make_transform, patch_rays, project_points  # noqa: E402
from raydata.sim.cameras import CameraRig  # noqa: E402
from raydata.sim.collect import collect, collection_config  # noqa: E402
from raydata.sim.env import SimEnv  # noqa: E402
from raydata.sim.errors import SimError  # noqa: E402
from raydata.sim.frames import ROBOT_BASE  # noqa: E402
from raydata.sim.modelxml import compile_model  # noqa: E402
from raydata.sim.options import PerturbRanges, SceneVariation, sample_perturbation  # noqa: E402
from raydata.sim.perturb import orbit_camera  # noqa: E402
from raydata.sim.state import set_flat_state  # noqa: E402
from raydata.sim.tasks import get_task  # noqa: E402
from raydata.store import StoreReader, validate_store  # noqa: E402
from raydata.store import format as fmt  # noqa: E402

CAMS = ["agentview", "robot0_eye_in_hand"]
SIZE = 64
SCENE = SceneVariation(base_jitter_m=(0.15, 0.05), placement_range_m=0.15)


@pytest.fixture(scope="module")
def jittered(tmp_path_factory):
    """Two Lift demos with base jitter and wide placement (64x64, PNG: exact pixels), store and HDF5."""
    d = tmp_path_factory.mktemp("scene")
    collect("Lift", 2, d / "j.zarr", cameras=CAMS, size=(SIZE, SIZE), seed=0, hdf5=d / "j.hdf5", scene=SCENE,
            image_codec="png")
    return d


def _episode(r: StoreReader, cam: str, what: str, ep: int) -> np.ndarray:
    return r.read(fmt.camera_array(cam, what), int(r.episode_starts[ep]), int(r.episode_ends[ep]))


@pytest.mark.slow
def test_base_jitter_moves_static_cameras_in_a_scene_fixed_frame(jittered):
    store = jittered / "j.zarr"
    assert validate_store(store) == []
    r = StoreReader(store)
    assert r.num_episodes == 2 and r.info["world_frame"] == "table"
    source = r.info["source"]
    offsets = [np.array(source["base_offsets"][s]) for s in r.read(fmt.EPISODE_SOURCE, 0, 2)]
    # Static rays: constant within an episode, different between episodes.
    rays = [_episode(r, "agentview", "rays", ep) for ep in range(2)]
    for ep_rays in rays:
        np.testing.assert_array_equal(ep_rays, np.broadcast_to(ep_rays[0], ep_rays.shape))
    assert np.stack([rays[0][0], rays[1][0]]).std(axis=0).max() > 1e-3
    # Rigidly attached: the camera centre (table frame) moves exactly by the base offset, no rotation.
    poses = [_episode(r, "agentview", "cam_from_world", ep)[0].astype(np.float64) for ep in range(2)]
    centres = [invert_transform(p)[:3, 3] for p in poses]
    np.testing.assert_allclose(centres[1] - centres[0], np.r_[offsets[1] - offsets[0], 0.0], atol=1e-5)
    np.testing.assert_allclose(poses[1][:3, :3], poses[0][:3, :3], atol=1e-6)
    # The wider placement: the series records it, and the store says which frame its poses are in.
    (config,) = source["collections"].values()
    assert config["scene"] == {"base_jitter_m": [0.15, 0.05], "placement_range_m": 0.15}
    out = CliRunner().invoke(main, ["info", str(store), "--json"])
    assert out.exit_code == 0, out.output
    d = json.loads(out.output)
    assert d["world_frame"] == "table" and d["world_frame_fixed_to"] == "scene"
    text = CliRunner().invoke(main, ["info", str(store)], terminal_width=120).output
    assert "world frame table (poses and rays; fixed to the scene)" in text


@pytest.mark.slow
def test_rays_and_images_agree_with_the_stored_poses(jittered):
    """Stored rays are ``patch_rays`` of the stored K and poses; the red cube, whose position comes from
    the HDF5 states, renders where the stored K and pose project it, and the HDF5 model replays the poses."""
    r = StoreReader(jittered / "j.zarr")
    world_from_table = np.asarray(r.info["source"]["scene_variation"]["world_from_frame"])
    table_from_world = invert_transform(world_from_table)
    with h5py.File(jittered / "j.hdf5", "r") as f:
        demos = [(f["data"][k]["states"][0], f["data"][k].attrs["model_file"]) for k in sorted(f["data"])]
    errors = []
    for ep, (state, xml) in enumerate(demos):
        for cam in CAMS:
            K, T = _episode(r, cam, "intrinsics", ep), _episode(r, cam, "cam_from_world", ep)
            np.testing.assert_allclose(_episode(r, cam, "rays", ep), patch_rays(K, T, SIZE, SIZE, 16), atol=1e-4)
        model = compile_model(xml)
        data = mujoco.MjData(model)
        set_flat_state(model, data, state)
        rig = CameraRig(model, ["agentview"], SIZE, SIZE, frame="table")
        try:
            (_, replayed), = rig.geometry(data).values()
        finally:
            rig.close()
        stored = _episode(r, "agentview", "cam_from_world", ep)[0].astype(np.float64)
        np.testing.assert_allclose(replayed, stored, atol=1e-5)
        joint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "cube_joint0")
        adr = model.jnt_qposadr[joint]
        cube = table_from_world[:3, :3] @ data.qpos[adr:adr + 3] + table_from_world[:3, 3]
        rgb = _episode(r, "agentview", "rgb", ep)[0].astype(np.int32)
        red = (rgb[..., 0] > rgb[..., 1] + 60) & (rgb[..., 0] > rgb[..., 2] + 60)
        assert red.sum() >= 3, f"episode {ep}: no cube in agentview"
        v, u = np.nonzero(red)
        seen = np.array([u.mean(), v.mean()])
        K0 = _episode(r, "agentview", "intrinsics", ep)[0].astype(np.float64)
        other = _episode(r, "agentview", "cam_from_world", 1 - ep)[0].astype(np.float64)
        errors.append([np.linalg.norm(project_points(K0, pose, cube[None])[0][0] - seen) for pose in (stored, other)])
    errors_arr = np.array(errors)
    assert errors_arr[:, 0].max() < 2.0, errors  # where the stored pose says
    assert errors_arr[:, 1].min() > 2 * errors_arr[:, 0].max(), errors  # and not where the other episode's does


def test_perturbation_applies_on_top_of_the_base_offset():
    sim = SimEnv(get_task("Lift"), CAMS, (16, 16), scene=SceneVariation(base_jitter_m=(0.15, 0.05)),
                 perturb=PerturbRanges())
    try:
        assert sim.rig.frame == "table" and sim.proprio.frame == "table"
        base = sim.base_poses["agentview"]
        look_at = sim.look_at["agentview"]
        for k in range(2):
            sim.reset(np.random.default_rng([3, k]))
            offset = sim.last_base_offset
            assert abs(offset[0]) <= 0.15 and abs(offset[1]) <= 0.05 and np.abs(offset[:2]).min() > 0
            shift = make_transform(np.eye(3), offset)
            want = orbit_camera(shift @ base, look_at + offset, sim.last_perturbation["agentview"])
            cid = mujoco.mj_name2id(sim.model, mujoco.mjtObj.mjOBJ_CAMERA, "agentview")
            got = make_transform(sim.data.cam_xmat[cid].reshape(3, 3), sim.data.cam_xpos[cid])
            np.testing.assert_allclose(got, want, atol=1e-9)
            base_id = mujoco.mj_name2id(sim.model, mujoco.mjtObj.mjOBJ_BODY, ROBOT_BASE)
            np.testing.assert_allclose(sim.data.xpos[base_id], [-0.56 + offset[0], offset[1], 0.912], atol=1e-9)
            # A demo file gets the moved base and cameras, so its replay renders the same scene.
            assert repr(float(sim.model.body_pos[base_id][0])) in sim.model_xml()
    finally:
        sim.close()


def test_without_the_options_collection_is_unchanged():
    """The recorded series settings, the stored frame and every perturbation draw are as before."""
    config = collection_config(CAMS, (64, 64), 16, None, PerturbRanges(), None, None)
    assert config == {"cameras": CAMS, "size": [64, 64], "patch_size": 16, "max_steps": None,
                      "perturb": {"azimuth_deg": 20.0, "elevation_deg": 10.0, "distance_frac": 0.1},
                      "extra_cameras": []}
    rng, old = np.random.default_rng(7), np.random.default_rng(7)
    for _ in range(5):  # the draw of stores collected before rings existed, bit for bit
        p = sample_perturbation(rng)
        assert (p.azimuth_deg, p.elevation_deg, p.distance_scale) == (
            old.uniform(-20, 20), old.uniform(-10, 10), 1.0 + old.uniform(-0.1, 0.1))
    sim = SimEnv(get_task("Lift"), CAMS, (16, 16))
    try:
        assert sim.rig.frame == ROBOT_BASE and sim.model_xml() == sim.base_xml and not sim.moves_base
        sim.reset()  # no rng needed, nothing drawn
    finally:
        sim.close()


def test_held_out_ring_draws_only_the_ring():
    ring = PerturbRanges(azimuth_deg=30.0, azimuth_min_deg=20.0)
    rng = np.random.default_rng(0)
    az = np.array([sample_perturbation(rng, ring).azimuth_deg for _ in range(400)])
    assert np.all((np.abs(az) >= 20.0) & (np.abs(az) <= 30.0)) and (az > 0).any() and (az < 0).any()
    assert ring.config()["azimuth_min_deg"] == 20.0
    with pytest.raises(SimError, match=r"ring inner edge must be a number in \[0, azimuth 20\]"):
        PerturbRanges(azimuth_min_deg=25.0)


def test_bad_scene_options_are_refused():
    for bad in ((0.5, 0.0), (float("nan"), 0.0), (-0.1, 0.0)):
        with pytest.raises(SimError, match="base jitter must be two half-ranges"):
            SceneVariation(base_jitter_m=bad)
    with pytest.raises(SimError, match="placement range must be a half-width"):
        SceneVariation(placement_range_m=0.0)
    for args, message in ((["--base-jitter", "0.15"], "give two half-ranges X,Y"),
                          (["--base-jitter", "a,b"], "is not X,Y in metres"),
                          (["--placement-range", "0.5"], "--placement-range")):
        out = CliRunner().invoke(main, ["sim", "collect", "Lift", "-o", "/nonexistent/x.zarr", *args])
        assert out.exit_code == 2 and message in out.output, out.output
    with pytest.raises(SimError, match="--placement-range needs a task with one uniform placement on a table"):
        SimEnv(get_task("PickPlaceCan"), ["agentview"], (16, 16), scene=SceneVariation(placement_range_m=0.1))
