"""Rendered MuJoCo images agree with the stored K and cam_from_world to within half a pixel."""

from __future__ import annotations

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("robosuite")

from raydata.geometry import invert_transform, project_points  # noqa: E402
from raydata.sim.cameras import CameraRig, cam_from_world, camera_id, camera_mount, world_from_cam_gl  # noqa: E402
from raydata.sim.env import default_model_xml  # noqa: E402
from raydata.sim.frames import ROBOT_BASE, world_from_body  # noqa: E402
from raydata.sim.modelxml import CameraSpec, add_cameras, compile_model  # noqa: E402
from raydata.sim.perturb import Perturbation, axis_plane_point, look_at_pose, orbit_camera, set_camera_pose  # noqa: E402

SIZE = 128
# Emissive and unlit-looking, so shading does not pull its centroid towards the light.
MARKER_MATERIAL = '<material name="marker_mat" rgba="1 0 1 1" emission="1" specular="0" shininess="0"/>'
# Group 1: robosuite's visual group (the rig hides group 0, its collision hulls).
MARKER = ('<geom name="marker" type="sphere" size="0.008" pos="0 0 2" material="marker_mat" group="1" '
          'contype="0" conaffinity="0"/>')


def _quat_wxyz(world_from_cam: np.ndarray) -> tuple[float, ...]:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, world_from_cam[:3, :3].ravel())
    return tuple(q)


@pytest.fixture(scope="module")
def scene():
    """Lift's model with a marker sphere and an added camera; one renderer for all cameras."""
    added = look_at_pose(np.array([0.9, -0.6, 1.4]), np.array([0.0, 0.0, 0.85]))
    xml = add_cameras(default_model_xml("Lift"),
                      [CameraSpec("added_cam", tuple(added[:3, 3]), _quat_wxyz(added), fovy=50.0)])
    xml = xml.replace("<worldbody>", "<worldbody>" + MARKER, 1).replace("<asset>", "<asset>" + MARKER_MATERIAL, 1)
    model = compile_model(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    names = ["agentview", "sideview", "added_cam", "robot0_eye_in_hand"]
    rig = CameraRig(model, names, SIZE, SIZE)
    yield model, data, rig
    rig.close()


def _to_mujoco_world(model, data, point_base: np.ndarray) -> np.ndarray:
    """A point in the stored world frame (the robot base) in MuJoCo's world, where the marker lives."""
    T = world_from_body(model, data, ROBOT_BASE)
    return T[:3, :3] @ point_base + T[:3, 3]


def _marker_centroid(model, data, rig, cam: str, point: np.ndarray) -> np.ndarray:
    """Centroid of the pixels the marker changes (render with and without it); ``point`` in MuJoCo's world."""
    gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "marker")
    model.geom_pos[gid] = [0.0, 0.0, -5.0]
    mujoco.mj_forward(model, data)
    without = rig.render(data, cam).astype(np.float64)
    model.geom_pos[gid] = point
    mujoco.mj_forward(model, data)
    with_marker = rig.render(data, cam).astype(np.float64)
    weight = (np.abs(with_marker - without).sum(axis=-1) > 60).astype(np.float64)
    assert weight.sum() > 0, f"marker not visible in {cam}"
    assert without.std() > 10, f"{cam} renders a blank image"
    v, u = np.mgrid[0:SIZE, 0:SIZE]
    return np.array([(weight * u).sum(), (weight * v).sum()]) / weight.sum()


def _check_projection(model, data, rig, cam: str, pixels=((40.0, 85.0), (90.5, 30.25), (63.5, 63.5)),
                      depth: float = 0.35) -> None:
    gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "marker")
    model.geom_size[gid, 0] = 0.008 * depth / 0.35  # the same size in pixels at every depth
    view = rig.capture(data)[cam]
    world_from_cam = invert_transform(view.cam_from_world)
    for uv in pixels:
        # A point `depth` metres in front of the camera whose projection (stored K, pose) is uv;
        # the stored pose is cam_from_base, so the point is in the robot base frame.
        ray = np.linalg.solve(view.intrinsics, [uv[0], uv[1], 1.0])
        point = world_from_cam[:3, :3] @ (depth * ray) + world_from_cam[:3, 3]
        predicted, z = project_points(view.intrinsics, view.cam_from_world, point[None])
        assert z[0] == pytest.approx(depth)
        np.testing.assert_allclose(predicted[0], uv, atol=1e-9)
        rendered = _marker_centroid(model, data, rig, cam, _to_mujoco_world(model, data, point))
        assert np.abs(rendered - np.asarray(uv)).max() < 0.5, f"{cam}: rendered at {rendered}, K/pose say {uv}"


@pytest.mark.parametrize("cam", ["agentview", "sideview", "added_cam", "robot0_eye_in_hand"])
def test_marker_renders_where_K_and_pose_project_it(scene, cam):
    # The wrist camera sees the table ~0.2 m away and its fingers below the centre: stay close and high.
    if cam == "robot0_eye_in_hand":
        _check_projection(*scene, cam, pixels=((40.0, 50.0), (90.5, 30.25), (63.5, 63.5)), depth=0.08)
    else:
        _check_projection(*scene, cam)


def test_perturbed_camera_projects_exactly(scene):
    model, data, rig = scene
    cid = camera_id(model, "agentview")
    base = world_from_cam_gl(data, cid)
    look_at = axis_plane_point(base, 0.8)
    try:
        set_camera_pose(model, data, "agentview", orbit_camera(base, look_at, Perturbation(15.0, -8.0, 1.08)))
        moved = cam_from_world(data, cid)
        assert np.linalg.norm(invert_transform(moved)[:3, 3] - base[:3, 3]) > 0.05
        uv, _ = project_points(rig.capture(data)["agentview"].intrinsics, moved, look_at[None])
        np.testing.assert_allclose(uv[0], [SIZE / 2 - 0.5, SIZE / 2 - 0.5], atol=1e-6)
        _check_projection(model, data, rig, "agentview")
    finally:
        set_camera_pose(model, data, "agentview", base)


def test_images_are_upright(scene):
    """A point above another renders on an earlier row (row 0 is the top of the image)."""
    model, data, rig = scene
    view = rig.capture(data)["agentview"]
    low = axis_plane_point(world_from_cam_gl(data, camera_id(model, "agentview")), 0.82)
    high = low + [0.0, 0.0, 0.12]
    v_low = _marker_centroid(model, data, rig, "agentview", low)[1]
    v_high = _marker_centroid(model, data, rig, "agentview", high)[1]
    assert v_high < v_low - 10
    base_from_world = np.linalg.inv(world_from_body(model, data, ROBOT_BASE))
    points = np.stack([low, high]) @ base_from_world[:3, :3].T + base_from_world[:3, 3]
    uv, _ = project_points(view.intrinsics, view.cam_from_world, points)
    assert uv[1, 1] < uv[0, 1]


def test_poses_are_in_the_robot_base_frame(scene):
    """cam_from_base = cam_from_world @ world_from_base; the base is not MuJoCo's origin."""
    model, data, rig = scene
    world_from_base = world_from_body(model, data, ROBOT_BASE)
    assert np.linalg.norm(world_from_base[:3, 3]) > 0.3
    mujoco_rig = CameraRig(model, rig.names, 16, 16, frame=None)
    try:
        in_world, in_base = mujoco_rig.capture(data), rig.capture(data)
    finally:
        mujoco_rig.close()
    for cam in rig.names:
        np.testing.assert_allclose(in_world[cam].cam_from_world, cam_from_world(data, camera_id(model, cam)),
                                   atol=1e-12)
        np.testing.assert_allclose(in_base[cam].cam_from_world, in_world[cam].cam_from_world @ world_from_base,
                                   atol=1e-12)


def test_mounts(scene):
    model, _, _ = scene
    assert camera_mount(model, camera_id(model, "agentview")) == "static"
    assert camera_mount(model, camera_id(model, "added_cam")) == "static"
    assert camera_mount(model, camera_id(model, "robot0_eye_in_hand")) == "eye_in_hand"
