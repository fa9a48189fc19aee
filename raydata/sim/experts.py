"""Scripted experts for robosuite tasks: pick (and place) with an OSC_POSE arm, gripper held level.

Each expert is a small state machine over waypoints computed from the environment's object
observations. Actions are robosuite's 7-D OSC_POSE deltas (``[dx, dy, dz, dax, day, daz, grip]``,
each in [-1, 1]; +1 closes the gripper). The gripper keeps the orientation it had at reset, turned
about z to line its fingers up with the object's faces.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

OPEN, CLOSE = -1.0, 1.0


def _gripper_rotation(obs: dict[str, Any]) -> Rotation:
    """The gripper's orientation: ``robot0_eef_quat_site`` where robosuite provides it, else ``robot0_eef_quat``."""
    return Rotation.from_quat(obs["robot0_eef_quat_site"] if "robot0_eef_quat_site" in obs else obs["robot0_eef_quat"])


@dataclass(frozen=True)
class PickPlacePlan:
    """Where to grasp and where to put down; ``place_key`` None means lift and hold (Lift)."""

    object_key: str  # observation key of the object position, e.g. "cube_pos"
    quat_key: str | None  # observation key of the object's quaternion (xyzw) for yaw alignment
    grasp_dz: float = 0.0  # grasp height relative to the object's centre, metres
    lift_height: float = 0.15
    place_key: str | None = None  # observation key of the target position
    place_target: np.ndarray | None = None  # or a fixed target position (world, metres)
    release_dz: float = 0.05  # gripper height above the target when releasing
    place_tol: float = 0.01  # horizontal distance to the target (metres) at which lowering starts


class PickPlaceExpert:
    """Pick the object and lift it, or carry it to the target and release it."""

    pos_gain = 12.0  # action per metre of error (OSC input 1 = 5 cm per step)
    rot_gain = 2.0  # action per radian of error (OSC input 1 = 0.5 rad)

    def __init__(self, plan: PickPlacePlan) -> None:
        self.plan = plan
        self.reset()

    def reset(self) -> None:
        self.phase = "approach"
        self.timer = 0
        self.target_rot: Rotation | None = None
        self.grasp_at: np.ndarray | None = None

    def _target_rotation(self, obs: dict[str, Any]) -> Rotation:
        start = _gripper_rotation(obs)
        if self.plan.quat_key is None:
            return start
        # The object's yaw modulo 90° (box-like objects), as a turn of the gripper about world z.
        obj_yaw = Rotation.from_quat(obs[self.plan.quat_key]).as_euler("xyz")[2]
        grip_yaw = start.as_euler("xyz")[2]
        turn = (obj_yaw - grip_yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4
        return Rotation.from_euler("z", turn) * start

    def _move(self, obs: dict[str, Any], target: np.ndarray, grip: float) -> tuple[np.ndarray, float]:
        eef = np.asarray(obs["robot0_eef_pos"])
        rot_err = (self.target_rot * _gripper_rotation(obs).inv()).as_rotvec()
        action = np.concatenate([np.clip(self.pos_gain * (target - eef), -1, 1),
                                 np.clip(self.rot_gain * rot_err, -1, 1), [grip]])
        return action, float(np.linalg.norm(target - eef))

    def __call__(self, obs: dict[str, Any]) -> np.ndarray:
        if self.target_rot is None:
            self.target_rot = self._target_rotation(obs)
        grasp = np.asarray(obs[self.plan.object_key]) + [0.0, 0.0, self.plan.grasp_dz]
        self.timer += 1
        if self.phase in ("approach", "descend", "grasp", "lift"):
            return self._pick(obs, grasp)
        return self._place(obs)

    def _pick(self, obs: dict[str, Any], grasp: np.ndarray) -> np.ndarray:
        """The action of the phases up to holding the object lifted: approach, descend, grasp, lift."""
        plan = self.plan
        if self.phase == "approach":
            action, err = self._move(obs, grasp + [0.0, 0.0, 0.08], OPEN)
            if err < 0.012:
                self.phase, self.timer = "descend", 0
        elif self.phase == "descend":
            action, err = self._move(obs, grasp, OPEN)
            if err < 0.006 or self.timer > 40:
                self.phase, self.timer = "grasp", 0
        elif self.phase == "grasp":
            action, _ = self._move(obs, grasp, CLOSE)
            if self.timer >= 8:
                self.phase, self.timer, self.grasp_at = "lift", 0, np.asarray(obs["robot0_eef_pos"]).copy()
        else:
            assert self.grasp_at is not None  # set on leaving "grasp"
            above = self.grasp_at + [0.0, 0.0, plan.lift_height]
            action, err = self._move(obs, above, CLOSE)
            if err < 0.02 and (plan.place_key is not None or plan.place_target is not None):
                self.phase, self.timer = "carry", 0
        return action

    def _place(self, obs: dict[str, Any]) -> np.ndarray:
        """The action of the phases that put the object down: carry, lower, release, retreat."""
        plan = self.plan
        place = np.asarray(obs[plan.place_key]) if plan.place_key else np.asarray(plan.place_target)
        carry = place + [0.0, 0.0, max(plan.lift_height, plan.release_dz + 0.05)]
        if self.phase == "carry":
            assert self.grasp_at is not None  # set on leaving "grasp"
            action, _ = self._move(obs, np.array([carry[0], carry[1], self.grasp_at[2] + plan.lift_height]), CLOSE)
            if np.linalg.norm((carry - obs["robot0_eef_pos"])[:2]) < plan.place_tol:
                self.phase, self.timer = "lower", 0
        elif self.phase == "lower":
            action, err = self._move(obs, place + [0.0, 0.0, plan.release_dz], CLOSE)
            if err < 0.008 or self.timer > 40:
                self.phase, self.timer = "release", 0
        elif self.phase == "release":
            action, _ = self._move(obs, place + [0.0, 0.0, plan.release_dz], OPEN)
            if self.timer >= 6:
                self.phase, self.timer = "retreat", 0
        else:
            action, _ = self._move(obs, place + [0.0, 0.0, plan.release_dz + 0.1], OPEN)
        return action
