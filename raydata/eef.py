"""End-effector state by name: which state arrays hold the end effector's position or whole pose.

State arrays carry no semantic type, only names; converters (a LeRobot wrist camera's
``cam_from_ee``), the contact sheet and the Rerun view all need the same guess, so it lives here.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

#: State keys taken as an end-effector position (the first 3 values), in this order of preference.
EEF_KEYS = ("robot0_eef_pos", "eef_pos", "ee_pos", "tcp_pos", "eef")

#: State keys taken as a whole end-effector pose ``x y z qx qy qz qw`` (a ROS PoseStamped state).
EEF_POSE_KEYS = ("robot0_eef_pose", "eef_pose", "ee_pose", "tcp_pose")


def eef_position_key(dims: Mapping[str, int]) -> str | None:
    """Of state keys with their widths, the one holding end-effector positions in the world frame, if any."""
    for key in EEF_KEYS:
        if dims.get(key, 0) >= 3:
            return key
    return next((k for k in sorted(dims) if "eef_pos" in k and dims[k] >= 3), None)


def eef_pose_keys(dims: Mapping[str, int]) -> tuple[str, ...] | None:
    """The state keys of the end-effector's whole pose in the world frame, when their names say so.

    ``(key,)`` for a 7-wide :data:`EEF_POSE_KEYS` array, or ``(position, quaternion)``: an
    :data:`EEF_KEYS` position beside the same name with ``quat`` for ``pos`` holding 4 values
    (robosuite's ``robot0_eef_pos`` / ``robot0_eef_quat``, x y z w). ``None`` when only a position,
    or nothing, is known.
    """
    whole = next((k for k in EEF_POSE_KEYS if dims.get(k) == 7), None)
    if whole is not None:
        return (whole,)
    pos = eef_position_key(dims)
    if pos is None or "pos" not in pos:
        return None
    quat = pos.replace("pos", "quat")
    return (pos, quat) if dims.get(quat) == 4 else None


def eef_poses(state: Mapping[str, np.ndarray], keys: tuple[str, ...]) -> np.ndarray:
    """``world_from_ee (N, 4, 4)`` from the state arrays :func:`eef_pose_keys` named.

    Raises :class:`raydata.geometry.GeometryError` for a zero or non-finite quaternion.
    """
    from raydata.geometry import transform_from_xyz_quat

    if len(keys) == 1:
        pose = np.asarray(state[keys[0]], dtype=np.float64)
        return transform_from_xyz_quat(pose[:, :3], pose[:, 3:7])
    pos, quat = (np.asarray(state[k], dtype=np.float64) for k in keys)
    return transform_from_xyz_quat(pos[:, :3], quat)
