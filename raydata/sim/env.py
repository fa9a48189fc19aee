"""A robosuite environment set up for recording: exact camera rig, added and perturbed cameras.

robosuite is created with ``hard_reset=False`` because a hard reset reloads the XML and drops
camera edits. The environment is reloaded once from its own saved XML (with any added cameras), so
the live simulation is compiled from exactly the XML that collected demo files store, and replaying
a file renders the same images.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from raydata.sim.cameras import CameraRig
from raydata.sim.errors import SimError
from raydata.sim.frames import ROBOT_BASE, world_from_body
from raydata.sim.modelxml import CameraSpec, add_cameras, set_camera_poses
from raydata.sim.perturb import Perturbation, PerturbRanges, camera_specs, perturb_cameras, static_cameras
from raydata.sim.state import Proprio
from raydata.sim.tasks import SimTask

DEFAULT_CAMERAS = ("agentview", "sideview", "robot0_eye_in_hand")


def _robosuite() -> Any:
    import robosuite
    import robosuite.macros as macros

    # Only robosuite's own camera observations depend on this (we render with mujoco.Renderer,
    # which is top-down already); set it so that any robosuite image obs are upright too.
    macros.IMAGE_CONVENTION = "opencv"
    return robosuite


class SimEnv:
    """A robosuite task with a camera rig; ``reset(rng)`` optionally perturbs the static cameras."""

    def __init__(
        self,
        task: SimTask,
        cameras: list[str] | tuple[str, ...] = DEFAULT_CAMERAS,
        size: tuple[int, int] = (128, 128),
        seed: int = 0,
        extra_cameras: list[CameraSpec] | None = None,
        perturb: PerturbRanges | None = None,
        control_freq: float = 20.0,
    ) -> None:
        robosuite = _robosuite()
        np.random.seed(seed)  # robosuite's placement samplers draw from numpy's global generator
        self.task = task
        self.control_freq = float(control_freq)
        self.env_kwargs = {
            "robots": "Panda", "has_renderer": False, "has_offscreen_renderer": False, "use_camera_obs": False,
            "hard_reset": False, "control_freq": int(control_freq), "ignore_done": True,
        }
        try:
            self.env = robosuite.make(task.name, **self.env_kwargs)
        except Exception as exc:  # robosuite raises bare exceptions for bad task settings
            raise SimError(f"robosuite cannot create task {task.name!r}: {exc}") from exc
        self.base_xml = add_cameras(self.env.sim.model.get_xml(), list(extra_cameras or []))
        self.env.reset_from_xml_string(self.base_xml)
        self.model = self.env.sim.model._model
        self.data = self.env.sim.data._data
        self.rig = CameraRig(self.model, list(cameras), *size)
        self.proprio = Proprio(self.model)
        self.perturb = perturb
        self.base_poses, self.look_at = static_cameras(self.model, self.data, self.rig.names) if perturb else ({}, {})
        self.perturbed = list(self.base_poses)
        self.last_perturbation: dict[str, Perturbation] = {}

    def reset(self, rng: np.random.Generator | None = None) -> dict[str, Any]:
        obs = self.env.reset()
        if self.perturb is not None:
            if rng is None:
                raise SimError("a perturbed environment needs an rng at reset")
            self.last_perturbation = perturb_cameras(self.model, self.data, self.perturbed, self.look_at, rng,
                                                     self.perturb, base_poses=self.base_poses)
        return obs

    def step(self, action: np.ndarray) -> dict[str, Any]:
        obs, _, _, _ = self.env.step(action)
        return obs

    def world_from_base(self) -> np.ndarray:
        """The robot base's pose in MuJoCo's world (4x4, metres): the stored world frame."""
        return world_from_body(self.model, self.data, ROBOT_BASE)

    def success(self) -> bool:
        return bool(self.env._check_success())

    def model_xml(self) -> str:
        """The XML of the current model, perturbed camera poses included (for demo files)."""
        return set_camera_poses(self.base_xml,
                                camera_specs(self.model, self.perturbed)) if self.perturbed else self.base_xml

    def env_args(self) -> dict[str, Any]:
        """robomimic's ``data.attrs["env_args"]``."""
        return {"env_name": self.task.name, "type": 1, "env_version": _robosuite().__version__,
                "env_kwargs": {**self.env_kwargs, "camera_names": list(self.rig.names),
                               "camera_heights": self.rig.height, "camera_widths": self.rig.width}}

    def close(self) -> None:
        self.rig.close()
        self.env.close()


@functools.lru_cache(maxsize=8)
def default_model_xml(env_name: str, robots: str | tuple[str, ...] = "Panda") -> str:
    """The MJCF XML that the installed robosuite builds for a task (for files that lack theirs)."""
    robosuite = _robosuite()
    try:
        env = robosuite.make(env_name, robots=list(robots) if isinstance(robots, tuple) else robots,
                             has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False)
    except Exception as exc:  # robosuite raises bare exceptions for unknown tasks and robots
        raise SimError(f"installed robosuite cannot build task {env_name!r} with robots {robots!r}: {exc}") from exc
    try:
        return env.sim.model.get_xml()
    finally:
        env.close()
