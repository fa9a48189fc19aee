"""Camera perturbation: orbit a static camera about a look-at point, scale its distance, add cameras.

The default ranges are azimuth ±20°, elevation ±10° and distance ±10 % (:class:`PerturbRanges`, defined
with the other MuJoCo-free settings in :mod:`raydata.sim.options`).
Azimuth is measured about the world z axis, elevation from the horizontal plane, both for the vector
from the look-at point to the camera centre. The camera is rotated rigidly with that vector, so a
look-at point on its optical axis stays on it (it projects to the principal point) and the roll
about the axis is kept. The same :func:`perturb_cameras` drives Variant datasets
(``raydata sim collect --perturb``) and evaluation environments.

Edits act on the compiled model (``model.cam_pos`` / ``cam_quat``) and survive ``reset()`` only with
``hard_reset=False``: robosuite's hard reset reloads the XML. :func:`camera_specs` turns the edited
poses back into XML edits so that a demo file replays with the cameras it was recorded with.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from raydata.geometry import CV_FROM_GL, GeometryError, invert_transform, look_at, make_transform
from raydata.sim.cameras import camera_id, camera_mount, world_from_cam_gl
from raydata.sim.errors import SimError
from raydata.sim.modelxml import CameraSpec
from raydata.sim.options import Perturbation, PerturbRanges, sample_perturbation


def azimuth_elevation_distance(offset: np.ndarray) -> tuple[float, float, float]:
    """Spherical coordinates (degrees, degrees, metres) of a look-at -> camera vector."""
    x, y, z = np.asarray(offset, dtype=np.float64)
    return (float(np.degrees(np.arctan2(y, x))), float(np.degrees(np.arctan2(z, np.hypot(x, y)))),
            float(np.linalg.norm(offset)))


def _axis_angle(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle_rad).as_matrix()


def aim_at(world_from_cam: np.ndarray, look_at: np.ndarray) -> np.ndarray:
    """The pose turned by the smallest rotation that puts ``look_at`` on its optical axis (-z, MuJoCo)."""
    T = np.asarray(world_from_cam, dtype=np.float64)
    forward = -T[:3, 2]
    want = np.asarray(look_at, dtype=np.float64) - T[:3, 3]
    want /= np.linalg.norm(want)
    axis = np.cross(forward, want)
    s, c = np.linalg.norm(axis), float(forward @ want)
    R = np.eye(3) if s < 1e-12 else _axis_angle(axis, np.arctan2(s, c))
    return make_transform(R @ T[:3, :3], T[:3, 3])


def orbit_camera(world_from_cam: np.ndarray, look_at: np.ndarray, change: Perturbation) -> np.ndarray:
    """``world_from_cam`` (MuJoCo/OpenGL axes) after orbiting about ``look_at`` by ``change``.

    The camera is first aimed at ``look_at`` if it is not on its axis. Raises if the resulting
    elevation leaves (-90°, 90°) or the camera sits straight above/below the point.
    """
    T = aim_at(world_from_cam, look_at)
    p = np.asarray(look_at, dtype=np.float64)
    v = T[:3, 3] - p
    _, elevation, _ = azimuth_elevation_distance(v)
    if not -89.0 < elevation + change.elevation_deg < 89.0:
        raise SimError(f"perturbed elevation {elevation + change.elevation_deg:.1f}° leaves (-89°, 89°)")
    if change.distance_scale <= 0:
        raise SimError(f"distance scale must be positive, got {change.distance_scale}")
    tilt_axis = np.cross(v, [0.0, 0.0, 1.0])  # rotating about v × z by +θ raises the elevation
    if np.linalg.norm(tilt_axis) < 1e-9:
        raise SimError("camera is straight above or below the look-at point: azimuth is undefined")
    R = _axis_angle(np.array([0.0, 0.0, 1.0]), np.radians(change.azimuth_deg)) @ _axis_angle(
        tilt_axis, np.radians(change.elevation_deg)
    )
    return make_transform(R @ T[:3, :3], p + change.distance_scale * (R @ v))


def look_at_pose(position: np.ndarray, target: np.ndarray, up: Any = (0.0, 0.0, 1.0)) -> np.ndarray:
    """``world_from_cam`` (MuJoCo axes) of a camera at ``position`` looking at ``target``, no roll."""
    try:
        cam_from_world = look_at(position, target, up)
    except GeometryError as exc:
        raise SimError(str(exc)) from None
    return invert_transform(cam_from_world) @ CV_FROM_GL  # OpenCV camera axes -> MuJoCo's (y up, looking along -z)


def axis_plane_point(world_from_cam: np.ndarray, plane_z: float) -> np.ndarray:
    """Where the optical axis meets the horizontal plane ``z = plane_z`` (a default look-at point)."""
    T = np.asarray(world_from_cam, dtype=np.float64)
    forward = -T[:3, 2]
    if forward[2] > -1e-6:
        raise SimError("camera does not look down at the plane; give the look-at point explicitly")
    return T[:3, 3] + forward * ((plane_z - T[2, 3]) / forward[2])


def set_camera_pose(model: mujoco.MjModel, data: mujoco.MjData, name: str, world_from_cam: np.ndarray) -> None:
    """Move a static camera to a world pose (MuJoCo axes) in the compiled model, then ``mj_forward``."""
    cid = camera_id(model, name)
    if camera_mount(model, cid) != "static" or model.cam_mode[cid] != mujoco.mjtCamLight.mjCAMLIGHT_FIXED:
        raise SimError(f"camera {name!r} is not a fixed static camera; only those can be perturbed")
    body = int(model.cam_bodyid[cid])
    world_from_body = make_transform(data.xmat[body].reshape(3, 3), data.xpos[body])
    body_from_cam = invert_transform(world_from_body) @ np.asarray(world_from_cam, dtype=np.float64)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, body_from_cam[:3, :3].ravel())
    model.cam_pos[cid] = body_from_cam[:3, 3]
    model.cam_quat[cid] = quat
    mujoco.mj_forward(model, data)


def surface_height(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    """Height (metres, MuJoCo world z) of the work surface: robosuite's table top or the bins' floor."""
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "table_top")
    if site >= 0:
        return float(data.site_xpos[site][2])
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "bin1")
    return float(data.xpos[body][2]) if body >= 0 else 0.8


def static_cameras(model: mujoco.MjModel, data: mujoco.MjData,
                   names: list[str]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The unperturbed poses (``world_from_cam``, MuJoCo axes) of the named static cameras and their
    default look-at points (where each optical axis meets the work surface)."""
    ids = {n: camera_id(model, n) for n in names}
    poses = {n: world_from_cam_gl(data, c) for n, c in ids.items() if camera_mount(model, c) == "static"}
    z = surface_height(model, data)
    return poses, {n: axis_plane_point(T, z) for n, T in poses.items()}


def perturb_cameras(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    names: list[str],
    look_at: np.ndarray | dict[str, np.ndarray],
    rng: np.random.Generator,
    ranges: PerturbRanges = PerturbRanges(),
    base_poses: dict[str, np.ndarray] | None = None,
) -> dict[str, Perturbation]:
    """Draw and apply one perturbation per named static camera, in order (seeded by ``rng``).

    ``look_at`` is one point or one per camera. ``base_poses`` (``world_from_cam``, MuJoCo axes)
    are the unperturbed poses; without them the current poses are used, so pass them when
    perturbing again in a later episode.
    """
    drawn: dict[str, Perturbation] = {}
    for name in names:
        base = base_poses[name] if base_poses else world_from_cam_gl(data, camera_id(model, name))
        point = look_at[name] if isinstance(look_at, dict) else look_at
        drawn[name] = sample_perturbation(rng, ranges)
        set_camera_pose(model, data, name, orbit_camera(base, point, drawn[name]))
    return drawn


def camera_specs(model: mujoco.MjModel, names: list[str]) -> list[CameraSpec]:
    """The current local poses of the named cameras as XML edits."""
    specs = []
    for name in names:
        cid = camera_id(model, name)
        specs.append(CameraSpec(name, tuple(model.cam_pos[cid]), tuple(model.cam_quat[cid])))
    return specs
