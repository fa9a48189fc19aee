"""Is a recorded simulator state physically consistent with the model it is replayed through?

A demo replays exactly only through the model it was recorded with. Through another one (an old
robosuite file whose XML was not saved, replayed through the model today's robosuite builds) the
state vector can fit in size and still put the arm inside the table. After each ``set_state`` the
replay is checked for:

* **contact penetration**: MuJoCo's ``data.contact[i].dist`` after ``mj_forward`` (negative is
  overlap). Soft contacts overlap by a few millimetres in recorded robosuite demos (3.3 mm at most
  in robosuite's own v1.0 Lift demo); centimetres mean the bodies are not where the recording had them.
* **state error**: how far the state MuJoCo holds after ``set_state`` (free-joint and ball-joint
  quaternions normalised, as stepping does) is from the recorded one; non-zero when the recorded
  quaternions are not unit or the layout of ``qpos`` differs.
* **joint limits**: recorded joint positions beyond the model's limited ranges.

:class:`ReplayCheck` holds the worst value of each, where it happened, and the lines that say what
is wrong; the robosuite converter labels such a replay inconsistent instead of exact.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import mujoco
import numpy as np

from raydata.sim.state import set_flat_state

#: Deepest contact overlap (metres) a consistent replay shows; robosuite's soft contacts stay in millimetres.
PENETRATION_LIMIT_M = 0.01
#: Largest difference between the recorded state and the state MuJoCo holds after loading it.
STATE_ERROR_LIMIT = 1e-3
#: How far (radians or metres) a recorded joint may sit beyond its limit (soft limits give a little).
JOINT_LIMIT_EXCESS = 0.02


@dataclass(frozen=True)
class ReplayCheck:
    """Worst values over a replay, each with the frame (and bodies / joint) where it occurred."""

    frames: int
    max_penetration_m: float = 0.0
    penetration_frame: int | None = None
    penetration_bodies: tuple[str, str] | None = None
    max_state_error: float = 0.0
    state_error_frame: int | None = None
    max_joint_limit_excess: float = 0.0
    joint_limit_frame: int | None = None
    joint_limit_joint: str | None = None

    def problems(self) -> list[str]:
        """One line per check over its limit (empty: the replay is consistent)."""
        out = []
        if self.max_penetration_m > PENETRATION_LIMIT_M:
            a, b = self.penetration_bodies or ("?", "?")
            out.append(f"{a} is {100 * self.max_penetration_m:.1f} cm inside {b} at frame {self.penetration_frame} "
                       f"(consistent replays overlap by < {100 * PENETRATION_LIMIT_M:.0f} cm)")
        if self.max_state_error > STATE_ERROR_LIMIT:
            out.append(f"the state MuJoCo holds after set_state differs from the recorded one by "
                       f"{self.max_state_error:.3g} at frame {self.state_error_frame} (unit quaternions expected)")
        if self.max_joint_limit_excess > JOINT_LIMIT_EXCESS:
            out.append(f"joint {self.joint_limit_joint} is {self.max_joint_limit_excess:.3g} beyond its limit "
                       f"at frame {self.joint_limit_frame}")
        return out

    @property
    def consistent(self) -> bool:
        return not self.problems()

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["penetration_bodies"] = list(self.penetration_bodies) if self.penetration_bodies else None
        d["consistent"] = self.consistent
        d["problems"] = self.problems()
        return d


def _body_name(model: mujoco.MjModel, geom: int) -> str:
    # Geoms of the world body (robosuite's table and floor) are named by geom: "world" says nothing.
    body = int(model.geom_bodyid[geom])
    name = model.body(body).name if body else ""
    return name or model.geom(geom).name or f"geom {geom}"


def deepest_contact(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[float, tuple[str, str] | None]:
    """Overlap (metres, >= 0) of the deepest contact after ``mj_forward``, and the two bodies."""
    if data.ncon == 0:
        return 0.0, None
    dist = data.contact.dist[: data.ncon]
    i = int(np.argmin(dist))
    if dist[i] >= 0:
        return 0.0, None
    g1, g2 = int(data.contact.geom1[i]), int(data.contact.geom2[i])
    return float(-dist[i]), (_body_name(model, g1), _body_name(model, g2))


def _limited_joints(model: mujoco.MjModel) -> list[tuple[str, int, float, float]]:
    """(name, qpos address, low, high) of every limited hinge or slide joint."""
    out = []
    for j in range(model.njnt):
        if model.jnt_limited[j] and model.jnt_type[j] in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
            lo, hi = model.jnt_range[j]
            out.append((model.joint(j).name, int(model.jnt_qposadr[j]), float(lo), float(hi)))
    return out


def check_replay(model: mujoco.MjModel, data: mujoco.MjData, states: np.ndarray) -> ReplayCheck:
    """Load every state (``(T, 1 + nq + nv)``, robosuite's flattening) and measure its consistency.

    Leaves ``data`` at the last state. Costs one ``mj_forward`` per frame (well under a millisecond
    for robosuite's tasks), far less than rendering it.
    """
    worst: dict[str, Any] = {"frames": len(states)}
    limited = _limited_joints(model)
    pen = err = excess = 0.0
    for t, state in enumerate(states):
        set_flat_state(model, data, state)
        depth, bodies = deepest_contact(model, data)
        if depth > pen:
            pen = depth
            worst.update(max_penetration_m=depth, penetration_frame=t, penetration_bodies=bodies)
        held = data.qpos.copy()
        mujoco.mj_normalizeQuat(model, held)
        e = float(np.abs(held - state[1:1 + model.nq]).max()) if model.nq else 0.0
        if e > err:
            err = e
            worst.update(max_state_error=e, state_error_frame=t)
        for name, adr, lo, hi in limited:
            beyond = max(lo - held[adr], held[adr] - hi)
            if beyond > excess:
                excess = float(beyond)
                worst.update(max_joint_limit_excess=excess, joint_limit_frame=t, joint_limit_joint=name)
    return ReplayCheck(**worst)
