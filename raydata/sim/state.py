"""MuJoCo simulator state as robosuite/robomimic record it, and the proprioceptive state we store.

robosuite's flattened state is ``[time, qpos (nq), qvel (nv)]`` (mujoco-py's layout, no actuator
state). Proprio vectors are computed from the model and the state alone, so a collected demo and the
same demo re-rendered from its HDF5 store identical values.
"""

from __future__ import annotations

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from raydata.sim.errors import SimError
from raydata.sim.frames import ROBOT_BASE
from raydata.sim.frames import frame_from_world as frame_from_world_of

# Grip site of the first robot's gripper: robosuite 1.5 names, then 1.0 names.
_GRIP_SITES = ("gripper0_right_grip_site", "gripper0_grip_site")


def flat_state(data: mujoco.MjData) -> np.ndarray:
    return np.concatenate([[data.time], data.qpos, data.qvel])


def state_size(model: mujoco.MjModel) -> int:
    return 1 + model.nq + model.nv


def set_flat_state(model: mujoco.MjModel, data: mujoco.MjData, state: np.ndarray) -> None:
    """Load a flattened state and recompute positions, cameras and contacts (``mj_forward``)."""
    state = np.asarray(state, dtype=np.float64)
    if state.shape != (state_size(model),):
        raise SimError(
            f"state has {state.shape[-1] if state.ndim else 0} values, the model needs 1 + nq + nv = "
            f"1 + {model.nq} + {model.nv} = {state_size(model)}"
        )
    data.time = state[0]
    data.qpos[:] = state[1 : 1 + model.nq]
    data.qvel[:] = state[1 + model.nq :]
    mujoco.mj_forward(model, data)


def _joint_qpos_indices(model: mujoco.MjModel, prefix: str) -> list[int]:
    idx = []
    for j in range(model.njnt):
        if model.joint(j).name.startswith(prefix) and model.jnt_type[j] in (mujoco.mjtJoint.mjJNT_HINGE,
                                                                            mujoco.mjtJoint.mjJNT_SLIDE):
            idx.append(int(model.jnt_qposadr[j]))
    return idx


class Proprio:
    """Robot 0's proprioception: joint positions, grip-site position and quaternion (xyzw), gripper.

    Poses are expressed in the body ``frame`` (default the robot base; ``None``: MuJoCo's world).
    """

    def __init__(self, model: mujoco.MjModel, frame: str | None = ROBOT_BASE) -> None:
        self.model = model
        self.frame = frame
        self.arm = _joint_qpos_indices(model, "robot0_")
        self.gripper = _joint_qpos_indices(model, "gripper0_")
        sites = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, s) for s in _GRIP_SITES]
        self.site = next((s for s in sites if s >= 0), -1)
        if not self.arm or self.site < 0:
            raise SimError(f"model has no robot0_ joints or grip site ({' / '.join(_GRIP_SITES)}); not a robosuite "
                           "robot")

    def names(self) -> dict[str, list[str]]:
        return {
            "robot0_joint_pos": [f"joint{i}" for i in range(len(self.arm))],
            "robot0_eef_pos": ["x", "y", "z"],
            "robot0_eef_quat": ["qx", "qy", "qz", "qw"],
            "robot0_gripper_qpos": [f"finger{i}" for i in range(len(self.gripper))],
        }

    def __call__(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """Vectors (float64) of the current state; the rig's frame, metres, radians."""
        frame_from_world = frame_from_world_of(self.model, data, self.frame)
        R, t = frame_from_world[:3, :3], frame_from_world[:3, 3]
        return {
            "robot0_joint_pos": data.qpos[self.arm].copy(),
            "robot0_eef_pos": R @ data.site_xpos[self.site] + t,
            "robot0_eef_quat": Rotation.from_matrix(R @ data.site_xmat[self.site].reshape(3, 3)).as_quat(),
            "robot0_gripper_qpos": data.qpos[self.gripper].copy(),
        }
