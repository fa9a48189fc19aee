"""Exact MuJoCo camera geometry and rendering: K, ``cam_from_world`` in OpenCV axes, images.

One place derives camera geometry from a MuJoCo model, so the collector, the HDF5 converter and the
tests agree bit for bit. MuJoCo cameras look along their local -z with y up (OpenGL axes) and
``data.cam_xpos`` / ``data.cam_xmat`` give ``world_from_cam_gl`` after ``mj_forward``; hence
``cam_from_world = CV_FROM_GL @ inverse(world_from_cam_gl)``. ``mujoco.Renderer`` returns images with
row 0 at the top, so no flip is needed (robosuite's raw camera observations are bottom-up).
A :class:`CameraRig` reports poses in a chosen frame (default: the robot base, :mod:`raydata.sim.frames`).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from raydata.geometry import CV_FROM_GL, intrinsics_from_fovy, invert_transform, make_transform
from raydata.sim.errors import SimError
from raydata.sim.frames import ROBOT_BASE, frame_from_world
from raydata.sim.options import RENDER_QUALITIES


def camera_names(model: mujoco.MjModel) -> list[str]:
    return [model.camera(i).name for i in range(model.ncam)]


def camera_id(model: mujoco.MjModel, name: str) -> int:
    """The id of camera ``name``; the error lists the model's cameras."""
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if cid < 0:
        raise SimError(f"unknown camera {name!r}; the model has cameras: {', '.join(camera_names(model))}")
    return int(cid)


def camera_mount(model: mujoco.MjModel, cid: int) -> str:
    """``"static"`` for a camera welded to the world, else ``"eye_in_hand"`` (it moves with a body)."""
    return "static" if int(model.body_weldid[model.cam_bodyid[cid]]) == 0 else "eye_in_hand"


def camera_intrinsics(model: mujoco.MjModel, cid: int, height: int, width: int) -> np.ndarray:
    """K (3x3, pixels, pixel-centre convention) of camera ``cid`` rendered at ``height x width``."""
    return intrinsics_from_fovy(float(model.cam_fovy[cid]), height, width)


def world_from_cam_gl(data: mujoco.MjData, cid: int) -> np.ndarray:
    """The camera's pose in the world in MuJoCo/OpenGL axes (valid after ``mj_forward``)."""
    return make_transform(data.cam_xmat[cid].reshape(3, 3), data.cam_xpos[cid])


def cam_from_world(data: mujoco.MjData, cid: int) -> np.ndarray:
    """``cam_from_world`` (4x4, metres) in OpenCV axes of camera ``cid`` (valid after ``mj_forward``)."""
    return CV_FROM_GL @ invert_transform(world_from_cam_gl(data, cid))



@dataclass
class CameraView:
    """One rendered camera at one instant."""

    rgb: np.ndarray  # (H, W, 3) uint8, row 0 at the top
    intrinsics: np.ndarray  # (3, 3)
    cam_from_world: np.ndarray  # (4, 4) OpenCV axes; "world" is the rig's frame (the robot base by default)


class CameraRig:
    """Renders a fixed list of the model's cameras at one size; geometry comes with every image.

    ``quality="fast"`` (the default) renders without multisampling, shadows and reflections: about
    5x faster on a CPU (Mesa llvmpipe: ~13 ms instead of ~70 ms per 128x128 image) and geometry
    is unchanged. ``"full"`` keeps the model's settings. Collection and replay must use the same.
    Poses are ``cam_from_<frame>`` for the body ``frame`` (``None``: MuJoCo's world).
    """

    def __init__(self, model: mujoco.MjModel, names: list[str], height: int, width: int,
                 quality: str = "fast", frame: str | None = ROBOT_BASE) -> None:
        if quality not in RENDER_QUALITIES:
            raise SimError(f"unknown render quality {quality!r}; expected one of {', '.join(RENDER_QUALITIES)}")
        if not names:
            raise SimError("no cameras requested")
        self.model = model
        self.frame = frame
        self.names = list(names)
        self.ids = [camera_id(model, n) for n in self.names]
        self.height, self.width = int(height), int(width)
        # The offscreen framebuffer bounds the render size; enlarge it rather than fail.
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), self.width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), self.height)
        self.quality = quality
        if quality == "fast":
            model.vis.quality.offsamples = 0
        self._renderer = mujoco.Renderer(model, self.height, self.width)
        # Sites are visual aids (robosuite hides them at reset, a bare replay would not): never draw them.
        self._options = mujoco.MjvOption()
        self._options.sitegroup[:] = 0
        # robosuite puts collision geoms in group 0 (drawn green) under the visual meshes of group 1;
        # its own renderer hides them, and so must we or the robot looks like its collision hull.
        self._options.geomgroup[0] = 0
        if quality == "fast":
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False

    def mounts(self) -> dict[str, str]:
        return {n: camera_mount(self.model, c) for n, c in zip(self.names, self.ids, strict=True)}

    def render(self, data: mujoco.MjData, name: str) -> np.ndarray:
        """Camera ``name``'s image (H, W, 3) uint8, row 0 at the top; a new array each call."""
        self._renderer.update_scene(data, camera=self.ids[self.names.index(name)], scene_option=self._options)
        return self._renderer.render()

    def geometry(self, data: mujoco.MjData) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per camera ``(K, cam_from_<frame>)`` without rendering (``mj_forward`` must have run)."""
        world_from_frame = np.linalg.inv(frame_from_world(self.model, data, self.frame))
        return {name: (camera_intrinsics(self.model, cid, self.height, self.width),
                       cam_from_world(data, cid) @ world_from_frame)
                for name, cid in zip(self.names, self.ids, strict=True)}

    def capture(self, data: mujoco.MjData) -> dict[str, CameraView]:
        """Render every camera of the rig from ``data`` (``mj_forward`` must have run on it)."""
        return {name: CameraView(self.render(data, name), K, pose) for name, (K, pose) in self.geometry(data).items()}

    def close(self) -> None:
        self._renderer.close()
