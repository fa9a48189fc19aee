"""Records handed to the store writer and returned by the reader."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from raydata.geometry import DEFAULT_PATCH_SIZE, Distortion


@dataclass
class CameraInfo:
    """What is constant for one camera over an episode.

    ``calibration`` is provenance, recorded in the attrs: e.g. ``{"method": "apriltag",
    "reprojection_rms_px": 0.31, "date": "2026-12-01", "source": "camera_info topic"}``.
    ``mount`` is ``"static"`` or ``"eye_in_hand"`` (informational; poses are stored per frame anyway).
    """

    height: int
    width: int
    patch_size: int = DEFAULT_PATCH_SIZE
    distortion: Distortion | None = None
    calibration: dict[str, Any] = field(default_factory=dict)
    frame_id: str | None = None
    mount: str | None = None


@dataclass
class CameraFrames:
    """Per-frame data of one camera. ``intrinsics`` / ``cam_from_world`` of ``None`` mean uncalibrated.

    A single ``(3, 3)`` K or ``(4, 4)`` pose is broadcast over the frames of the batch.
    """

    rgb: np.ndarray
    intrinsics: np.ndarray | None = None
    cam_from_world: np.ndarray | None = None


@dataclass
class Frames:
    """A batch of ``T`` consecutive frames: timestamps in ns, actions, state vectors and cameras."""

    timestamp: np.ndarray
    action: np.ndarray
    state: dict[str, np.ndarray] = field(default_factory=dict)
    cameras: dict[str, CameraFrames] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(np.asarray(self.timestamp).shape[0])


@dataclass
class Episode:
    """One demonstration. ``source_id`` identifies where it came from (resume skips known ids).

    ``frames`` is one :class:`Frames` batch or an iterable of consecutive batches, so a long recording
    can be streamed into the store without holding it in memory. ``report`` carries what a converter
    wants in the conversion summary (``dropped_frames``, ``calibration`` source per camera, notes).
    ``world_frame`` names the frame its poses map from; all episodes of a store must agree.
    ``action_names`` / ``state_names`` name the dimensions of ``action`` and of each ``state`` key
    (joint names, ``x y z qx qy qz qw``); the store records them with the first episode that has them.
    ``fps`` is the source's frame rate when its frames are on a uniform clock (a LeRobot dataset, a
    simulator's control rate): the first episode of a store opened without ``fps`` records it, and an
    episode at another rate makes the store's ``fps`` null (irregular).
    """

    source_id: str
    frames: Frames | Iterable[Frames]
    cameras: dict[str, CameraInfo] = field(default_factory=dict)
    task: str = ""
    report: dict[str, Any] = field(default_factory=dict)
    world_frame: str | None = None
    action_names: list[str] | None = None
    state_names: dict[str, list[str]] = field(default_factory=dict)
    fps: float | None = None
