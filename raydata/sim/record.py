"""Turning simulator instants into store frames: one recorder for live collection and HDF5 replay."""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from raydata.sim.cameras import CameraRig
from raydata.sim.frames import frame_from_world, frame_name
from raydata.sim.state import Proprio, flat_state
from raydata.store import CameraFrames, CameraInfo, Frames


class EpisodeRecorder:
    """Accumulates images, exact camera geometry, proprio and simulator states of one episode."""

    def __init__(self, rig: CameraRig, proprio: Proprio) -> None:
        self.rig = rig
        self.proprio = proprio
        self.states: list[np.ndarray] = []
        self.rgb: dict[str, list[np.ndarray]] = {n: [] for n in rig.names}
        self.K: dict[str, list[np.ndarray]] = {n: [] for n in rig.names}
        self.pose: dict[str, list[np.ndarray]] = {n: [] for n in rig.names}
        self.state: dict[str, list[np.ndarray]] = {}
        self.world_from_frame: np.ndarray | None = None  # MuJoCo world <- the rig's frame, at the first instant

    def __len__(self) -> int:
        return len(self.states)

    def add(self, data: mujoco.MjData) -> None:
        """Record the current instant (``mj_forward`` must have run on ``data``)."""
        if self.world_from_frame is None:
            self.world_from_frame = np.linalg.inv(frame_from_world(self.rig.model, data, self.rig.frame))
        self.states.append(flat_state(data))
        for name, view in self.rig.capture(data).items():
            self.rgb[name].append(view.rgb)
            self.K[name].append(view.intrinsics)
            self.pose[name].append(view.cam_from_world)
        for key, value in self.proprio(data).items():
            self.state.setdefault(key, []).append(value)

    def frames(self, actions: np.ndarray, fps: float) -> Frames:
        """The recorded instants as one batch; ``actions`` has one row per instant."""
        T = len(self)
        return Frames(
            timestamp=np.round(np.arange(T) * (1e9 / fps)).astype(np.int64),
            action=np.asarray(actions, dtype=np.float32)[:T],
            state={k: np.stack(v) for k, v in self.state.items()},
            cameras={
                n: CameraFrames(rgb=np.stack(self.rgb[n]), intrinsics=np.stack(self.K[n]),
                                cam_from_world=np.stack(self.pose[n]))
                for n in self.rig.names
            },
        )

    def camera_infos(self, patch_size: int,
                     provenance: dict[str, dict[str, Any]] | None = None) -> dict[str, CameraInfo]:
        """Camera records; ``provenance`` adds per-camera calibration notes (e.g. the perturbation)."""
        provenance = provenance or {}
        frame = {"world_frame": frame_name(self.rig.frame)}
        if self.world_from_frame is not None:
            frame["world_from_frame"] = self.world_from_frame.tolist()
        return {
            name: CameraInfo(
                height=self.rig.height, width=self.rig.width, patch_size=patch_size,
                calibration={"method": "simulator", "exact": True, "source": "MuJoCo camera fovy, cam_xpos, cam_xmat",
                             **frame, **provenance.get(name, {})},
                frame_id=name, mount=mount,
            )
            for name, mount in self.rig.mounts().items()
        }
