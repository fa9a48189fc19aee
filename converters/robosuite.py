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
is in each camera's calibration record and the episode report. ``RobosuiteOptions.perturbation``
(a :class:`raydata.sim.options.PerturbRequest`: half-ranges and a seed) re-renders a Variant: the
static cameras orbit their look-at points exactly as ``raydata sim collect --perturb`` does, demo
``N`` of a file seeded by ``(seed, N)``.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

os.environ.setdefault("MUJOCO_GL", "egl")  # mujoco picks its GL backend at import: headless EGL unless MUJOCO_GL is set

import h5py
import numpy as np

from converters.base import ConvertOptions, Source
from raydata.errors import ConversionError
from raydata.limits import MAX_CHUNK_BYTES_ENV, max_chunk_bytes
from raydata.optional import require_package
from raydata.sim.errors import SimError
from raydata.sim.options import DEFAULT_RENDER_SIZE, RENDER_QUALITIES, PerturbRequest
from raydata.store import Episode

if TYPE_CHECKING:  # MuJoCo is the [sim] extra: imported by convert(), so the registry loads without it
    import mujoco

DEFAULT_SIZE = DEFAULT_RENDER_SIZE
DEFAULT_CAMERAS = ("agentview", "robot0_eye_in_hand")
#: robosuite's default control_freq: the rate of demo files that do not record theirs (robosuite v1.0).
DEFAULT_FPS = 20.0
#: Bytes one read of an HDF5 dataset inflates at most (beyond the demo's own arrays): gzip chunks
#: declare no size, so datasets are bounded by their declared shape and read in slices.
_READ_BYTES = 16 << 20


@dataclass(frozen=True)
class RobosuiteOptions:
    """What a re-rendering of robosuite / robomimic demos takes beyond the store output and the cameras
    (a :attr:`ConvertOptions.formats` entry; the converter reads ``options.format_options(RobosuiteOptions)``).

    Attributes:
        perturbation: re-render a Variant, the static cameras orbiting as ``raydata sim collect
            --perturb`` does (:class:`raydata.sim.options.PerturbRequest`); ``None`` renders the
            recorded cameras.
        render_quality: one of :data:`raydata.sim.options.RENDER_QUALITIES`.
    """

    perturbation: PerturbRequest | None = None
    render_quality: str = "fast"

    def __post_init__(self) -> None:
        # Checked once here so a typo fails before any source is read, not in every worker.
        if self.render_quality not in RENDER_QUALITIES:
            raise ConversionError(f"unknown render quality {self.render_quality!r}; "
                                  f"expected one of {', '.join(RENDER_QUALITIES)}")
        if self.perturbation is not None and not isinstance(self.perturbation, PerturbRequest):
            raise ConversionError("perturbation must be a PerturbRequest or None, got "
                                  f"{type(self.perturbation).__name__}")


def _world_body(world_frame: str | None) -> str | None:
    """The MuJoCo body poses are stored in: the robot base unless another frame is named."""
    from raydata.sim.frames import ROBOT_BASE, frame_body

    return ROBOT_BASE if world_frame in (None, "", "world", "base") else frame_body(world_frame)


def _demo_number(key: str) -> int:
    m = re.search(r"\d+", key)
    return int(m.group()) if m else 0


def _demo_keys(data: h5py.Group) -> list[str]:
    keys = [k for k in data if k.startswith("demo") and isinstance(data.get(k), h5py.Group)]
    return sorted(keys, key=lambda k: (_demo_number(k), k))


def _attr_str(value: Any) -> str:
    if isinstance(value, np.ndarray) and value.size == 1:  # h5py returns 1-element string arrays as arrays
        value = value.reshape(-1)[0]
    return value.decode(errors="replace") if isinstance(value, bytes) else str(value)


def _json_attr(path: Path, data: h5py.Group, name: str) -> dict[str, Any]:
    """``data.attrs[name]`` parsed as the JSON object robomimic / robosuite write there."""
    text = _attr_str(data.attrs[name])
    try:
        value = json.loads(text)
    except (ValueError, RecursionError) as exc:
        shown = text if len(text) <= 60 else text[:57] + "..."
        raise ConversionError(f"{path}: data.attrs[{name!r}] is not JSON ({exc}): {shown!r}") from None
    if not isinstance(value, dict):
        raise ConversionError(f"{path}: data.attrs[{name!r}] is JSON {type(value).__name__}, expected an object")
    return value


def _file_meta(path: Path, data: h5py.Group) -> dict[str, Any]:
    """Task name, robots and control rate from robomimic ``env_args`` or robosuite ``env``/``env_info``."""
    meta: dict[str, Any] = {"env_name": None, "robots": "Panda", "fps": None}
    if "env_args" in data.attrs:
        args = _json_attr(path, data, "env_args")
        kwargs = args.get("env_kwargs", {})
        if not isinstance(kwargs, dict):
            raise ConversionError(f"{path}: data.attrs['env_args'] env_kwargs is {type(kwargs).__name__}, expected an "
                                  "object")
        meta.update(env_name=args.get("env_name"), robots=kwargs.get("robots", "Panda"), fps=kwargs.get("control_freq"))
    if "env_info" in data.attrs:
        info = _json_attr(path, data, "env_info")
        meta["robots"] = info.get("robots", meta["robots"])
        meta["fps"] = meta["fps"] or info.get("control_freq")
        meta["env_name"] = meta["env_name"] or info.get("env_name")
    if "env" in data.attrs:
        meta["env_name"] = meta["env_name"] or _attr_str(data.attrs["env"])
    if not meta["env_name"]:
        raise ConversionError(f"{path}: data has neither attrs['env_args'] (robomimic) nor attrs['env'] (robosuite); "
                              "cannot tell which task was recorded")
    if not isinstance(meta["env_name"], str):
        raise ConversionError(f"{path}: env_name is {meta['env_name']!r}, expected a task name")
    robots = meta["robots"]
    if isinstance(robots, list) and robots and all(isinstance(r, str) for r in robots):
        meta["robots"] = tuple(robots) if len(robots) > 1 else robots[0]
    elif not isinstance(robots, str):
        raise ConversionError(f"{path}: robots is {robots!r}, expected a robot name or a list of names")
    fps = meta["fps"]
    if fps is not None and not (isinstance(fps, (int, float)) and not isinstance(fps, bool) and 0 < fps < 1e6):
        raise ConversionError(f"{path}: control_freq is {fps!r}, expected a positive rate in Hz")
    return meta


def _dataset(where: str, demo: h5py.Group, name: str) -> h5py.Dataset:
    """``demo[name]`` as a numeric dataset of at least one axis, or one line naming what it is."""
    ds = demo[name]
    if not isinstance(ds, h5py.Dataset):
        raise ConversionError(f"{where}: {name!r} is a {type(ds).__name__}, not a dataset")
    if ds.dtype.kind not in "biuf" or ds.ndim == 0:
        raise ConversionError(f"{where}: {name!r} is {ds.dtype} of shape {ds.shape}, expected an array of numbers")
    return ds


def read_bounded(where: str, datasets: dict[str, h5py.Dataset], rows: int) -> dict[str, np.ndarray]:
    """The first ``rows`` rows of each dataset as float64, after checking from the declared shapes
    (nothing inflated yet) that together, and per stored chunk, they stay within
    :func:`raydata.limits.max_chunk_bytes`; read in slices of :data:`_READ_BYTES`.

    A small file can declare terabytes (gzip chunks of zeros, or chunks never written), and h5py
    allocates the whole selection before inflating anything.
    """
    limit = max_chunk_bytes()

    def refuse(what: str, size: int) -> ConversionError:
        return ConversionError(f"{where}: {what} declares {size:,} bytes (> limit {limit:,}); a decompression bomb "
                               f"or a corrupt file ({MAX_CHUNK_BYTES_ENV} raises the limit)")

    total = 0
    for name, ds in datasets.items():
        row = int(np.prod(ds.shape[1:], dtype=np.int64))
        total += rows * row * 8
        if total > limit:
            raise refuse(f"{name!r} of shape {ds.shape}" if len(datasets) == 1 else
                         f"{', '.join(map(repr, datasets))} ({rows:,} rows)", total)
        if ds.chunks is not None and (chunk := int(np.prod(ds.chunks, dtype=np.int64)) * ds.dtype.itemsize) > limit:
            raise refuse(f"{name!r}'s chunk {ds.chunks}", chunk)
    out = {}
    for name, ds in datasets.items():
        values = np.empty((rows,) + tuple(ds.shape[1:]), np.float64)
        step = max(1, _READ_BYTES // max(1, values[:1].nbytes))
        for a in range(0, rows, step):
            values[a:a + step] = ds[a:min(rows, a + step)]
        out[name] = values
    return out


class RobosuiteConverter:
    """robosuite / robomimic HDF5 demo files, re-rendered from their simulator states.

    The :class:`converters.base.Converter` registered as ``robosuite``. ``claims`` opens the file
    (``.hdf5`` / ``.h5`` with a ``data`` group); ``sources`` lists one source per ``data/demo_N``
    (id ``<file>#demo_N``) after checking the file names its task; ``convert`` compiles the demo's
    model, loads every state into MuJoCo and renders every camera at each frame, returning the
    episode as one in-memory :class:`Frames` batch with exact K and ``cam_from_world``, the
    proprio state and the recorded actions; ``inspect`` lists the task, robots, demos, frames,
    observation keys and the model's cameras. The report says whether the replay matched the
    recording (an inconsistent replay is converted with a warning, its cameras labelled so).

    The :class:`ConvertOptions` it reads: ``cameras`` (default ``agentview`` and
    ``robot0_eye_in_hand`` where the model has them), ``size`` (default 128x128, rendered at that
    size), ``patch_size``, ``fps`` (default the file's control rate, else 20), ``task`` (default
    the task's instruction), ``world_frame`` (default the robot base), and its
    :class:`RobosuiteOptions`: ``render_quality`` and ``perturbation`` (re-render a Variant: static
    cameras orbit their look-at points as ``raydata sim collect --perturb`` does, demo ``N`` seeded
    by ``(seed, N)``).

    Raises:
        ConversionError: one line naming the file (and demo): not readable HDF5, no demos, no
            task name, no states or actions, states of another model's size, NaN states, a model
            XML that cannot be repaired, a camera the model lacks, ``--perturb`` without a static
            camera.
        MissingDependencyError: ``convert`` and ``inspect`` without MuJoCo or robosuite (the
            ``raydata[sim]`` extra); the registry loads this converter without them.

    Example (needs a demo file and the ``sim`` extra; ``raydata convert demo.hdf5 -o demos.zarr``
    is the same with progress and resume)::

        from pathlib import Path
        from converters import ConvertOptions, converter_named
        from raydata.store import StoreWriter

        robosuite = converter_named("robosuite")
        options = ConvertOptions(size=(128, 128), cameras=["agentview", "robot0_eye_in_hand"])
        with StoreWriter("demos.zarr", fps=20) as writer:
            for source in robosuite.sources(Path("demo.hdf5"), options):
                writer.append_episode(robosuite.convert(source, options))
    """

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
        mujoco = require_package("mujoco", "sim", "rendering robosuite demos")
        require_package("robosuite", "sim", "rendering robosuite demos")
        from raydata.sim.cameras import CameraRig, camera_names
        from raydata.sim.frames import frame_name
        from raydata.sim.modelxml import compile_model
        from raydata.sim.record import EpisodeRecorder
        from raydata.sim.replay import check_replay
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
            if "actions" not in demo:
                raise ConversionError(f"{where}: no 'actions' dataset")
            states_ds, actions_ds = _dataset(where, demo, "states"), _dataset(where, demo, "actions")
            xml, model_source = self._model_xml(path, demo, meta)
            try:
                model = compile_model(xml)
            except SimError as exc:
                raise ConversionError(f"{where}: model XML cannot be repaired: {exc}") from None
            # From the declared shapes, before anything is read: only what the model can replay.
            if states_ds.ndim != 2 or states_ds.shape[1] != state_size(model):
                raise ConversionError(
                    f"{where}: states have shape {states_ds.shape} but the model ({model_source}) needs "
                    f"(T, 1 + nq + nv) = (T, {state_size(model)}); the recorded model cannot be reproduced"
                )
            n_states, n_actions = states_ds.shape[0], actions_ds.shape[0]
            T = min(n_states, n_actions)
            if T == 0:
                raise ConversionError(f"{where}: no frames ({n_states} states, {n_actions} actions)")
            read = read_bounded(where, {"states": states_ds, "actions": actions_ds}, T)
            states, actions = read["states"], read["actions"]
        bad = np.flatnonzero(~np.isfinite(states[:T]).all(axis=1))
        if len(bad):
            raise ConversionError(f"{where}: states hold NaN or inf at frame {int(bad[0])} ({len(bad)} frames)")
        names = list(options.cameras) if options.cameras else [c for c in DEFAULT_CAMERAS if c in camera_names(model)]
        height, width = options.size or DEFAULT_SIZE
        fps = float(options.fps or meta["fps"] or DEFAULT_FPS)
        frame = _world_body(options.world_frame)
        sim_options = options.format_options(RobosuiteOptions)
        try:
            rig = CameraRig(model, names or camera_names(model), height, width,
                            quality=sim_options.render_quality, frame=frame)
            proprio = Proprio(model, frame=frame)
        except SimError as exc:
            raise ConversionError(f"{where}: {exc}") from None
        try:
            sim_data = mujoco.MjData(model)
            replay = check_replay(model, sim_data, states[:T])
            provenance = self._perturb(model, sim_data, rig.names, states[0], sim_options.perturbation,
                                       _demo_number(source.key or ""), where)
            rec = EpisodeRecorder(rig, proprio)
            for t in range(T):
                set_flat_state(model, sim_data, states[t])
                rec.add(sim_data)
            frames = rec.frames(actions[:T], fps)
        finally:
            rig.close()
        problems = replay.problems()
        # The cameras are exact for the rendered scene, but a scene the recording never had is not the demo.
        label = "simulator (exact)" if not problems else f"simulator (replay inconsistent: {problems[0]})"
        assert rec.world_from_frame is not None  # set by the first recorded frame
        report = {"calibration": {n: label for n in rig.names}, "model": model_source,
                  "world_frame": frame_name(frame), "world_from_frame": rec.world_from_frame.tolist(),
                  "replay": replay.to_dict()}
        if problems:
            # The runner prints these after the source id, so they do not repeat it.
            report["warnings"] = [f"replay is not consistent with the recording: {p}; model: {model_source}"
                                  for p in problems]
        if provenance:
            report["perturbation"] = {n: p["perturbation"] for n, p in provenance.items()}
        replay_note = {"exact": not problems, "replay": replay.to_dict()}
        provenance = {n: {**provenance.get(n, {}), **replay_note} for n in rig.names}
        if n_states != n_actions:
            report["dropped_frames"] = abs(n_states - n_actions)
        return Episode(
            source_id=source.id, frames=frames,
            cameras=rec.camera_infos(options.patch_size, provenance),
            task=options.task or instruction_for(meta["env_name"]), report=report,
            world_frame=frame_name(frame), fps=fps,  # the frames are one per control step
        )

    @staticmethod
    def _perturb(model: mujoco.MjModel, data: mujoco.MjData, names: list[str], state: np.ndarray,
                 request: PerturbRequest | None, demo: int, where: str) -> dict[str, dict[str, Any]]:
        """Orbit the rig's static cameras as collection does; returns per-camera provenance."""
        from raydata.sim.perturb import perturb_cameras, static_cameras
        from raydata.sim.state import set_flat_state

        if not request:
            return {}
        set_flat_state(model, data, state)
        bases, look_at = static_cameras(model, data, names)
        if not bases:
            raise ConversionError(f"{where}: --perturb needs a static camera; {', '.join(names)} all move with the "
                                  "robot")
        try:
            drawn = perturb_cameras(model, data, list(bases), look_at, np.random.default_rng([request.seed, demo]),
                                    request.ranges, base_poses=bases)
        except SimError as exc:
            raise ConversionError(f"{where}: {exc}") from None
        return {n: {"perturbation": {**vars(p), "look_at_mujoco_world": look_at[n].tolist()}} for n, p in drawn.items()}

    def inspect(self, path: Path) -> dict[str, Any]:
        require_package("mujoco", "sim", "listing a robosuite demo's cameras")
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
                out["obs"] = sorted(first["obs"].keys()) if isinstance(first.get("obs"), h5py.Group) else []
                xml, out["model"] = self._model_xml(path, first, meta)
        try:
            out["cameras"] = camera_names(compile_model(xml)) if demos else []
        except SimError as exc:
            out["cameras_error"] = str(exc)
        return out
