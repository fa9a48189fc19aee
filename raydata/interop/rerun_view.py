"""One episode of a store as a rerun recording (``.rrd``), for the rerun viewer.

Entities (world = the store's world frame, e.g. the robot base; z up as robosuite and ROS have it):

    world                          ViewCoordinates RIGHT_HAND_Z_UP, and the world frame's name
                                   (AnyValues world_frame), static
    world/axes                     the world frame's x y z arrows, static
    world/end_effector             Transform3D world_from_ee every frame when the state names a whole
                                   pose (robot0_eef_pos + robot0_eef_quat, or a 7-wide ee_pose:
                                   raydata.eef.eef_pose_keys), with its axes below it (static); when
                                   only a position is known (robot0_eef_pos), Points3D of it
    world/cameras/<cam>            Transform3D from cam_from_world, every frame (child-from-parent),
                                   and the camera's frame id, mount and calibration provenance
                                   (AnyValues, static)
    world/cameras/<cam>/image      Pinhole (K of the stored image, resolution, camera_xyz RDF = OpenCV
                                   axes) and the rgb frames
    rays/<cam>                     the patch-pooled ray directions coloured as (d + 1) / 2
    action/<name>, state/<key>/<name>   Scalars series

Timelines: ``frame`` (index within the episode) and ``time`` (seconds since the episode's first
frame). Uncalibrated cameras get images only. rerun's Pinhole has no lens distortion: for a camera
with distortion the overlay of 3D content on the image is approximate. A store keeps no TF tree (the
converters resolve TF into each camera's cam_from_world), so no other frames are logged.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from raydata.dataset import open_store
from raydata.eef import eef_pose_keys, eef_poses, eef_position_key
from raydata.errors import RaydataError
from raydata.interop import InteropError
from raydata.optional import require_package
from raydata.store import StoreReader
from raydata.store import format as fmt
from raydata.viz import ray_map_rgb

BLOCK = 64  # frames read from the store at a time
AXIS_M = 0.1  # world axes arrows, metres
EE_AXIS_M = 0.05  # end-effector axes arrows, metres
AXIS_COLORS = [[230, 40, 40], [40, 200, 40], [40, 90, 230]]


def _names(names: list[str] | None, dim: int) -> list[str]:
    return [str(n) for n in names] if names and len(names) == dim else [str(i) for i in range(dim)]


def _entity(name: str) -> str:
    """An entity path part: rerun splits paths at '/', so it may not appear inside a name."""
    return name.replace("/", "_").strip() or "_"


def write_rrd(url: str | os.PathLike[str], out: str | os.PathLike[str], episode: int = 0,
              on_progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Write ``episode`` of the store at ``url`` to the rerun recording ``out``; returns a summary.

    The recording is written beside ``out`` and renamed onto it when complete; a failed write (a
    full disk) removes it, so neither ``out`` nor a partial file is left.
    """
    out = Path(out)
    tmp = out.with_name(f".{out.name}.partial")
    try:
        return _write_rrd(url, out, tmp, episode, on_progress)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        code = re.search(r"\(os error (\d+)\)", str(exc)) if isinstance(exc, RuntimeError) else None
        if code:  # rerun reports the system's refusal as a RuntimeError: give it back as the OSError it was
            raise OSError(int(code.group(1)), os.strerror(int(code.group(1))), str(out)) from None
        if isinstance(exc, RuntimeError) and "writer" in str(exc).lower():
            # rerun's file-writer thread stops on a failed write and says only that it stopped
            raise InteropError(f"{out}: cannot write the recording: rerun's file writer stopped ({exc}); the disk "
                               "may be full or the file not writable, write elsewhere with -o") from None
        raise


def _write_rrd(url: str | os.PathLike[str], out: Path, tmp: Path, episode: int,
               on_progress: Callable[[int, int], None] | None) -> dict[str, Any]:
    require_package("rerun", "viz", "writing rerun recordings")  # one line naming the extra if absent
    import rerun as rr

    reader = open_store(str(url))
    if not 0 <= episode < reader.num_episodes:
        raise InteropError(f"{reader.url}: no episode {episode} (the store has {reader.num_episodes})")
    out.parent.mkdir(parents=True, exist_ok=True)
    start, stop = reader.episode_range(episode)
    n = stop - start
    rec = rr.RecordingStream("raydata", recording_id=f"{Path(reader.url).name}#episode_{episode}")
    rec.save(str(tmp))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    world_frame = str(reader.info.world_frame or "world")
    rec.log("world", rr.AnyValues(world_frame=world_frame), static=True)
    rec.log("world/axes", rr.Arrows3D(origins=np.zeros((3, 3)), vectors=np.eye(3) * AXIS_M, colors=AXIS_COLORS,
                                      labels=[f"{world_frame} {a}" for a in "xyz"]), static=True)
    ts = np.asarray(reader.lowdim(fmt.TIMESTAMP)[start:stop], dtype=np.int64)
    seconds = (ts - ts[0]) / 1e9
    frame_col = rr.TimeColumn("frame", sequence=np.arange(n))
    time_col = rr.TimeColumn("time", duration=seconds)
    action = reader.lowdim(fmt.ACTION)[start:stop]
    action_names = _names(reader.info.action_names, action.shape[1])
    series = {f"action/{_entity(nm)}": action[:, i] for i, nm in enumerate(action_names)}
    for key in reader.state_keys:
        values = reader.lowdim(fmt.state_array(key))[start:stop]
        for i, nm in enumerate(_names(reader.info.state_names(key), values.shape[1])):
            series[f"state/{_entity(key)}/{_entity(nm)}"] = values[:, i]
    for path, values in series.items():
        rec.send_columns(path, indexes=[frame_col, time_col],
                         columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64)))
    end_effector = _log_end_effector(rec, rr, reader, start, stop, [frame_col, time_col])
    cams = _log_cameras(rec, rr, reader, (start, stop), [frame_col, time_col], seconds)
    done = 0
    for a in range(start, stop, BLOCK):
        b = min(a + BLOCK, stop)
        for cam, c in reader.cameras.items():
            rgb = reader.read(fmt.camera_array(cam, "rgb"), a, b)
            rays = reader.rays(cam, a, b) if c.calibrated else None
            for i in range(b - a):
                f = a - start + i
                rec.set_time("frame", sequence=f)
                rec.set_time("time", duration=float(seconds[f]))
                rec.log(f"{cams[cam]}/image", rr.Image(rgb[i]))
                if rays is not None:
                    rec.log(f"rays/{_entity(cam)}", rr.Image(ray_map_rgb(rays[i])))
        done = b - start
        if on_progress is not None:
            on_progress(done, n)
    rec.flush()
    rec.disconnect()
    os.replace(tmp, out)
    return {"out": str(out), "episode": episode, "frames": n, "cameras": {c: p for c, p in cams.items()},
            "series": sorted(series), "world_frame": world_frame, "end_effector": end_effector}


def _log_cameras(rec: Any, rr: Any, reader: StoreReader, span: tuple[int, int], indexes: list[Any],
                 seconds: np.ndarray) -> dict[str, str]:
    """Each camera's facts, poses and pinhole over frames ``span``; returns its entity path by name."""
    start, stop = span
    n = stop - start
    cams = {}
    for cam, c in reader.cameras.items():
        base = f"world/cameras/{_entity(cam)}"
        cams[cam] = base
        calibration = c.calibration
        facts = {"frame_id": c.frame_id, "mount": c.mount,
                 "intrinsics_source": calibration.get("intrinsics"), "extrinsics_source": calibration.get("extrinsics")}
        known: dict[str, Any] = {k: str(v) for k, v in facts.items() if v}
        if known:
            rec.log(base, rr.AnyValues(drop_untyped_nones=True, **known), static=True)
        if c.has_extrinsics:
            poses = reader.lowdim(fmt.camera_array(cam, "cam_from_world"))[start:stop]
            rec.send_columns(base, indexes=indexes, columns=rr.Transform3D.columns(
                translation=poses[:, :3, 3], mat3x3=poses[:, :3, :3],
                relation=[rr.TransformRelation.ChildFromParent] * n))
        if c.has_intrinsics:
            K = reader.lowdim(fmt.camera_array(cam, "intrinsics"))[start:stop]
            static = bool(np.all(K[0] == K))
            if static:
                rec.log(f"{base}/image", rr.Pinhole(image_from_camera=K[0], resolution=[c.width, c.height],
                                                    camera_xyz=rr.ViewCoordinates.RDF), static=True)
            else:
                for i in range(n):
                    rec.set_time("frame", sequence=i)
                    rec.set_time("time", duration=float(seconds[i]))
                    rec.log(f"{base}/image", rr.Pinhole(image_from_camera=K[i], resolution=[c.width, c.height],
                                                        camera_xyz=rr.ViewCoordinates.RDF))
    return cams


def _log_end_effector(rec: Any, rr: Any, reader: StoreReader, start: int, stop: int, indexes: list[Any]) -> str | None:
    """The end effector, as far as the state names say: its pose (a Transform3D with axes), else its
    position (points); returns what was logged, or ``None`` when the store names neither."""
    dims = {k: int(v or 0) for k, v in reader.info.state_dims().items()}
    keys = eef_pose_keys(dims)
    if keys is not None:
        state = {k: reader.lowdim(fmt.state_array(k))[start:stop] for k in keys}
        try:
            poses = eef_poses(state, keys)
        except RaydataError as exc:
            raise InteropError(f"{reader.url}: end-effector pose {'+'.join(keys)}: {exc}") from None
        rec.send_columns("world/end_effector", indexes=indexes, columns=rr.Transform3D.columns(
            translation=poses[:, :3, 3], mat3x3=poses[:, :3, :3],
            relation=[rr.TransformRelation.ParentFromChild] * len(poses)))
        rec.log("world/end_effector/axes", rr.Arrows3D(origins=np.zeros((3, 3)), vectors=np.eye(3) * EE_AXIS_M,
                                                       colors=AXIS_COLORS), static=True)
        return f"pose from state {'+'.join(keys)}"
    key = eef_position_key(dims)
    if key is None:
        return None
    positions = np.asarray(reader.lowdim(fmt.state_array(key))[start:stop], np.float64)[:, :3]
    rec.send_columns("world/end_effector", indexes=indexes,
                     columns=rr.Points3D.columns(positions=positions).partition([1] * len(positions)))
    return f"position from state {key}"
