"""The stored world frame of simulator data: the robot base (the project's default world frame).

MuJoCo's world origin is an arena detail (robosuite puts it under the table); the robot base is
what real datasets are expressed in. Stores therefore hold ``cam_from_base = cam_from_world @
world_from_base`` and proprio in the base frame, and record ``world_from_base`` so users can go
back to MuJoCo's world.
"""

from __future__ import annotations

import mujoco
import numpy as np

from raydata.geometry import invert_transform, make_transform
from raydata.sim.errors import SimError

ROBOT_BASE = "robot0_base"  # robosuite's body name of the first robot's base (1.0 to 1.5)
MUJOCO_WORLD = "mujoco_world"  # the world_frame name of poses in MuJoCo's own world (no body)
#: Scene-fixed frames of stores whose robot base moves per episode, by preference: robosuite's table
#: (TableArena: Lift, Stack; its body sits at the table's centre with MuJoCo's world axes), else the
#: first bin (BinsArena: PickPlace).
SCENE_FRAMES = ("table", "bin1")


def frame_body(world_frame: str) -> str | None:
    """The MuJoCo body a stored ``world_frame`` name refers to; ``None`` for :data:`MUJOCO_WORLD`."""
    return None if world_frame == MUJOCO_WORLD else world_frame


def frame_name(body: str | None) -> str:
    """The stored ``world_frame`` name of poses in body ``body``'s frame (``None``: MuJoCo's world)."""
    return body or MUJOCO_WORLD


def world_from_body(model: mujoco.MjModel, data: mujoco.MjData, name: str) -> np.ndarray:
    """The pose (4x4, metres) of body ``name`` in MuJoCo's world (valid after ``mj_forward``)."""
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if bid < 0:
        raise SimError(f"model has no body {name!r} to use as the world frame (not a robosuite robot?)")
    return make_transform(data.xmat[bid].reshape(3, 3), data.xpos[bid])


def frame_from_world(model: mujoco.MjModel, data: mujoco.MjData, frame: str | None) -> np.ndarray:
    """``frame_from_world`` for a body name; identity for ``None`` (MuJoCo's world)."""
    return np.eye(4) if frame is None else invert_transform(world_from_body(model, data, frame))


def scene_frame(model: mujoco.MjModel) -> str:
    """The scene-fixed body (:data:`SCENE_FRAMES`) that stores with a moving robot base use as world frame."""
    for name in SCENE_FRAMES:
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) >= 0:
            return name
    raise SimError(f"model has none of the scene bodies {', '.join(SCENE_FRAMES)} to use as a scene-fixed world frame")
