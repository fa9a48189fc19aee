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

from raydata.geometry import make_transform
from raydata.sim.cameras import CameraRig
from raydata.sim.errors import SimError
from raydata.sim.frames import ROBOT_BASE, scene_frame, world_from_body
from raydata.sim.modelxml import CameraSpec, add_cameras, set_body_positions, set_camera_poses
from raydata.sim.options import SceneVariation
from raydata.sim.perturb import (
    Perturbation,
    PerturbRanges,
    camera_specs,
    perturb_cameras,
    set_camera_pose,
    static_cameras,
)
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
    """A robosuite task with a camera rig; ``reset(rng)`` optionally perturbs the static cameras.

    ``scene`` varies the scene per episode: the robot base is offset (the rig's static cameras move
    with it, rigidly) and poses and proprio are then in a scene-fixed frame (:func:`scene_frame`);
    a wider object placement range. Camera perturbation (``perturb``) applies on top of the offset.
    """

    def __init__(
        self,
        task: SimTask,
        cameras: list[str] | tuple[str, ...] = DEFAULT_CAMERAS,
        size: tuple[int, int] = (128, 128),
        seed: int = 0,
        extra_cameras: list[CameraSpec] | None = None,
        perturb: PerturbRanges | None = None,
        control_freq: float = 20.0,
        scene: SceneVariation | None = None,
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
        self.scene = scene
        self.moves_base = bool(scene and scene.moves_base)
        frame = scene_frame(self.model) if self.moves_base else ROBOT_BASE
        self.rig = CameraRig(self.model, list(cameras), *size, frame=frame)
        self.proprio = Proprio(self.model, frame=frame)
        self.perturb = perturb
        moved = perturb is not None or self.moves_base
        self.base_poses, self.look_at = static_cameras(self.model, self.data, self.rig.names) if moved else ({}, {})
        self.perturbed = list(self.base_poses)  # the cameras whose poses may differ from base_xml's
        self.last_perturbation: dict[str, Perturbation] = {}
        self.last_base_offset = np.zeros(3)
        if self.moves_base:
            self._base_body = _root_body(self.model, ROBOT_BASE)
            self._base_pos = self.model.body_pos[self._base_body].copy()
        if scene is not None and scene.placement_range_m is not None:
            _set_placement_range(self.env, task.name, scene.placement_range_m)

    def reset(self, rng: np.random.Generator | None = None) -> dict[str, Any]:
        if (self.perturb is not None or self.moves_base) and rng is None:
            raise SimError("a perturbed or varied environment needs an rng at reset")
        poses, look_at = self.base_poses, self.look_at
        if self.moves_base:
            assert rng is not None
            offset = self.scene.draw_base_offset(rng) if self.scene else np.zeros(3)
            # Before robosuite's reset, so its robot reset, controllers and placements see the moved base.
            self.model.body_pos[self._base_body] = self._base_pos + offset
            shift = make_transform(np.eye(3), offset)
            poses = {n: shift @ T for n, T in self.base_poses.items()}
            look_at = {n: p + offset for n, p in self.look_at.items()}
            for name, pose in poses.items():
                set_camera_pose(self.model, self.data, name, pose)
            self.last_base_offset = offset
        obs = self.env.reset()
        if self.perturb is not None:
            assert rng is not None
            self.last_perturbation = perturb_cameras(self.model, self.data, self.perturbed, look_at, rng,
                                                     self.perturb, base_poses=poses)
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
        """The XML of the current model, moved base and camera poses included (for demo files)."""
        xml = self.base_xml
        if self.moves_base:
            xml = set_body_positions(xml, {ROBOT_BASE: self.model.body_pos[self._base_body]})
        return set_camera_poses(xml, camera_specs(self.model, self.perturbed)) if self.perturbed else xml

    def env_args(self) -> dict[str, Any]:
        """robomimic's ``data.attrs["env_args"]``."""
        return {"env_name": self.task.name, "type": 1, "env_version": _robosuite().__version__,
                "env_kwargs": {**self.env_kwargs, "camera_names": list(self.rig.names),
                               "camera_heights": self.rig.height, "camera_widths": self.rig.width}}

    def close(self) -> None:
        self.rig.close()
        self.env.close()


def _root_body(model: Any, name: str) -> int:
    """The id of body ``name``, which must hang from the world (its ``body_pos`` is then a world position)."""
    import mujoco

    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if bid < 0 or int(model.body_parentid[bid]) != 0:
        raise SimError(f"cannot move the robot base: body {name!r} is missing or not a child of the world")
    return int(bid)


def _set_placement_range(env: Any, task: str, half_width: float) -> None:
    """Widen (or narrow) the task's uniform object placement on the table to ``±half_width`` metres in x and y."""
    from robosuite.utils.placement_samplers import UniformRandomSampler

    sampler = getattr(env, "placement_initializer", None)
    if not isinstance(sampler, UniformRandomSampler):
        raise SimError(f"--placement-range needs a task with one uniform placement on a table (Lift, Stack); {task} "
                       f"places its objects with {type(sampler).__name__}")
    sampler.x_range = [-half_width, half_width]
    sampler.y_range = [-half_width, half_width]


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
