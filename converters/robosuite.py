"""robosuite / robomimic HDF5 demos: replay simulator states and render exact per-frame cameras.

Reads robomimic files (``data/demo_N/{states, actions, obs/*}``, ``data.attrs["env_args"]``,
per-demo ``attrs["model_file"]`` XML) and robosuite collection files (v1.0 and v1.5:
``data.attrs["env"]`` / ``env_info``, ``states``, ``actions``, ``model_file``). Each demo is one
source. Every state is loaded into MuJoCo, every requested camera rendered at ``--size`` (default
128x128) with K from its fovy and ``cam_from_world`` from the simulator, per frame. Asset paths of
the recording machine are remapped to the installed robosuite; a file whose ``model_file`` is only
a file name (robosuite v1.0 kept the XML beside the HDF5) is rendered with the model the installed
robosuite builds for the task, provided its state size matches.

Poses and proprio are stored in the robot base frame (``robot0_base``; ``--world-frame
mujoco_world`` keeps MuJoCo's world, any other name picks that MuJoCo body); ``world_from_base``
is in each camera's calibration record and the episode report. ``ConvertOptions.extra["perturb"]``
(``{"azimuth": deg, "elevation": deg, "distance": fraction, "seed": int}``, half-ranges) re-renders a Variant:
the static cameras orbit their look-at points exactly as ``raydata sim collect --perturb`` does,
demo ``N`` of a file seeded by ``(seed, N)``.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")  # mujoco picks its GL backend at import: headless EGL unless MUJOCO_GL is set

import h5py
import mujoco
import numpy as np

from converters.base import ConvertOptions, Source
from raydata.errors import ConversionError
from raydata.sim.errors import SimError
from raydata.store import Episode

DEFAULT_SIZE = (128, 128)
DEFAULT_CAMERAS = ("agentview", "robot0_eye_in_hand")
DEFAULT_FPS = 20.0


def _world_body(world_frame: str | None) -> str | None:
    """The MuJoCo body poses are stored in: the robot base unless another frame is named."""
    from raydata.sim.frames import ROBOT_BASE, frame_body

    return ROBOT_BASE if world_frame in (None, "", "world", "base") else frame_body(world_frame)


def _demo_number(key: str) -> int:
    m = re.search(r"\d+", key)
    return int(m.group()) if m else 0


def _demo_keys(data: h5py.Group) -> list[str]:
    keys = [k for k in data.keys() if k.startswith("demo")]
    return sorted(keys, key=lambda k: (_demo_number(k), k))


def _attr_str(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def _file_meta(path: Path, data: h5py.Group) -> dict[str, Any]:
    """Task name, robots and control rate from robomimic ``env_args`` or robosuite ``env``/``env_info``."""
    meta: dict[str, Any] = {"env_name": None, "robots": "Panda", "fps": None}
    if "env_args" in data.attrs:
        args = json.loads(_attr_str(data.attrs["env_args"]))
        kwargs = args.get("env_kwargs", {})
        meta.update(env_name=args.get("env_name"), robots=kwargs.get("robots", "Panda"), fps=kwargs.get("control_freq"))
    if "env_info" in data.attrs:
        info = json.loads(_attr_str(data.attrs["env_info"]))
        meta["robots"] = info.get("robots", meta["robots"])
        meta["fps"] = meta["fps"] or info.get("control_freq")
        meta["env_name"] = meta["env_name"] or info.get("env_name")
    if "env" in data.attrs:
        meta["env_name"] = meta["env_name"] or _attr_str(data.attrs["env"])
    if not meta["env_name"]:
        raise ConversionError(f"{path}: data has neither attrs['env_args'] (robomimic) nor attrs['env'] (robosuite); "
                              "cannot tell which task was recorded")
    if isinstance(meta["robots"], list):
        meta["robots"] = tuple(meta["robots"]) if len(meta["robots"]) > 1 else meta["robots"][0]
    return meta


class RobosuiteConverter:
    name = "robosuite"
    description = "robosuite / robomimic HDF5 demos (states re-rendered)"

    def claims(self, path: Path) -> bool:
        path = Path(path)
        if not path.is_file() or path.suffix.lower() not in (".hdf5", ".h5"):
            return False
        try:
            with h5py.File(path, "r") as f:
                return isinstance(f.get("data"), h5py.Group)
        except OSError:
            return False

    def _open(self, path: Path) -> h5py.File:
        try:
            return h5py.File(path, "r")
        except OSError as exc:
            raise ConversionError(f"{path}: not a readable HDF5 file ({exc})") from None

    def sources(self, path: Path, options: ConvertOptions) -> list[Source]:
        path = Path(path).resolve()
        with self._open(path) as f:
            data = f.get("data")
            demos = _demo_keys(data) if isinstance(data, h5py.Group) else []
            if not demos:
                raise ConversionError(f"{path}: no data/demo_* groups (not a robosuite/robomimic demo file)")
            _file_meta(path, data)
        return [Source(f"{path}#{d}", path, self.name, d) for d in demos]

    def _model_xml(self, path: Path, demo: h5py.Group, meta: dict[str, Any]) -> tuple[str, str]:
        """The demo's model XML (asset paths repaired) and where it came from."""
        from raydata.sim.env import default_model_xml
        from raydata.sim.modelxml import repair_asset_paths

        where = f"{path}#{demo.name.rsplit('/', 1)[-1]}"
        recorded = _attr_str(demo.attrs["model_file"]) if "model_file" in demo.attrs else ""
        try:
            if recorded.lstrip().startswith("<"):
                return repair_asset_paths(recorded), "model_file (asset paths remapped to the installed robosuite)"
            for candidate in (path.parent / "models" / recorded, path.parent / recorded) if recorded else ():
                if candidate.is_file():
                    return repair_asset_paths(candidate.read_text()), f"{candidate} (asset paths remapped)"
            xml = default_model_xml(meta["env_name"], meta["robots"])
        except SimError as exc:
            raise ConversionError(f"{where}: model XML cannot be repaired: {exc}") from None
        return xml, (f"rebuilt by the installed robosuite for {meta['env_name']} / {meta['robots']} "
                     f"(recorded model_file {recorded!r} is not in the file)")

    def convert(self, source: Source, options: ConvertOptions) -> Episode:
        from raydata.sim.cameras import CameraRig, camera_names
        from raydata.sim.frames import frame_name
        from raydata.sim.modelxml import compile_model
        from raydata.sim.record import EpisodeRecorder
        from raydata.sim.state import Proprio, set_flat_state, state_size
        from raydata.sim.tasks import instruction_for

        path, where = source.path, source.id
        with self._open(path) as f:
            data = f["data"]
            meta = _file_meta(path, data)
            demo = data.get(source.key)
            if not isinstance(demo, h5py.Group):
                raise ConversionError(f"{where}: no such demo group in the file")
            if "states" not in demo:
                raise ConversionError(f"{where}: no 'states' dataset (has {sorted(demo.keys())}); "
                                      "simulator states are needed to re-render the cameras")
            states = np.asarray(demo["states"][:], dtype=np.float64)
            actions = np.asarray(demo["actions"][:], dtype=np.float64) if "actions" in demo else None
            xml, model_source = self._model_xml(path, demo, meta)
        if actions is None:
            raise ConversionError(f"{where}: no 'actions' dataset")
        try:
            model = compile_model(xml)
        except SimError as exc:
            raise ConversionError(f"{where}: model XML cannot be repaired: {exc}") from None
        if states.ndim != 2 or states.shape[1] != state_size(model):
            raise ConversionError(
                f"{where}: states have shape {states.shape} but the model ({model_source}) needs "
                f"(T, 1 + nq + nv) = (T, {state_size(model)}); the recorded model cannot be reproduced"
            )
        T = min(len(states), len(actions))
        names = list(options.cameras) if options.cameras else [c for c in DEFAULT_CAMERAS if c in camera_names(model)]
        height, width = options.size or DEFAULT_SIZE
        fps = float(options.fps or meta["fps"] or DEFAULT_FPS)
        frame = _world_body(options.world_frame)
        try:
            rig = CameraRig(model, names or camera_names(model), height, width,
                            quality=options.extra.get("render_quality", "fast"), frame=frame)
            proprio = Proprio(model, frame=frame)
        except SimError as exc:
            raise ConversionError(f"{where}: {exc}") from None
        try:
            sim_data = mujoco.MjData(model)
            provenance = self._perturb(model, sim_data, rig.names, states[0], options.extra.get("perturb"),
                                       _demo_number(source.key), where)
            rec = EpisodeRecorder(rig, proprio)
            for t in range(T):
                set_flat_state(model, sim_data, states[t])
                rec.add(sim_data)
            frames = rec.frames(actions[:T], fps)
        finally:
            rig.close()
        report = {"calibration": {n: "simulator (exact)" for n in rig.names}, "model": model_source,
                  "world_frame": frame_name(frame), "world_from_frame": rec.world_from_frame.tolist()}
        if provenance:
            report["perturbation"] = {n: p["perturbation"] for n, p in provenance.items()}
        if len(states) != len(actions):
            report["dropped_frames"] = abs(len(states) - len(actions))
        return Episode(
            source_id=source.id, frames=frames,
            cameras=rec.camera_infos(options.patch_size, provenance),
            task=options.task or instruction_for(meta["env_name"]), report=report,
            world_frame=frame_name(frame),
        )

    @staticmethod
    def _perturb(model: mujoco.MjModel, data: mujoco.MjData, names: list[str], state: np.ndarray,
                 request: dict[str, Any] | None, demo: int, where: str) -> dict[str, dict[str, Any]]:
        """Orbit the rig's static cameras as collection does; returns per-camera provenance."""
        from raydata.sim.perturb import PerturbRanges, perturb_cameras, static_cameras
        from raydata.sim.state import set_flat_state

        if not request:
            return {}
        set_flat_state(model, data, state)
        bases, look_at = static_cameras(model, data, names)
        if not bases:
            raise ConversionError(f"{where}: --perturb needs a static camera; {', '.join(names)} all move with the robot")
        ranges = PerturbRanges(request["azimuth"], request["elevation"], request["distance"])
        try:
            drawn = perturb_cameras(model, data, list(bases), look_at, np.random.default_rng([request["seed"], demo]),
                                    ranges, base_poses=bases)
        except SimError as exc:
            raise ConversionError(f"{where}: {exc}") from None
        return {n: {"perturbation": {**vars(p), "look_at_mujoco_world": look_at[n].tolist()}} for n, p in drawn.items()}

    def inspect(self, path: Path) -> dict[str, Any]:
        from raydata.sim.cameras import camera_names
        from raydata.sim.modelxml import compile_model

        path = Path(path).resolve()
        with self._open(path) as f:
            data = f["data"]
            meta = _file_meta(path, data)
            demos = _demo_keys(data)
            out: dict[str, Any] = {
                "format": "robosuite/robomimic hdf5", "env": meta["env_name"], "robots": meta["robots"],
                "fps": meta["fps"], "demos": len(demos),
                "frames": int(sum(data[d]["states"].shape[0] for d in demos if "states" in data[d])),
                "without_states": [d for d in demos if "states" not in data[d]],
            }
            if demos:
                first = data[demos[0]]
                out["obs"] = sorted(first["obs"].keys()) if "obs" in first else []
                xml, out["model"] = self._model_xml(path, first, meta)
        try:
            out["cameras"] = camera_names(compile_model(xml)) if demos else []
        except SimError as exc:
            out["cameras_error"] = str(exc)
        return out
