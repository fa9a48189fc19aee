"""Calibration inputs from a recording topic (MCAP, ROS 1 bag, ROS 2 bag directory).

Images are decoded by the ROS converter's own readers (:func:`converters.ros.frames.read_image_topic`);
intrinsics come from the topic's camera_info, and robot poses ``base_from_ee`` from the recording's
TF, interpolated at each image's header stamp (:class:`raydata.tf_tree.TFBuffer`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from raydata.calib.errors import CalibrationError
from raydata.geometry import Distortion

if TYPE_CHECKING:
    from converters.ros.messages import CameraInfoRecord
    from raydata.tf_tree import TFBuffer

__all__ = ["RecordingCamera", "load_recording_camera"]


@dataclass
class RecordingCamera:
    """The calibration views of one recording topic; frame names are ``image N`` (N = message index)."""

    path: Path
    topic: str
    camera: str  # from the topic's namespace: /wrist/image_raw -> wrist
    frames: list[tuple[str, np.ndarray]]
    stamps_ns: np.ndarray  # (N,) int64, header stamps
    info_topic: str | None
    info: CameraInfoRecord | None
    tf: TFBuffer

    def intrinsics(self) -> tuple[np.ndarray, Distortion | None, str]:
        """``K``, distortion and where they came from: the topic's camera_info."""
        if self.info is None:
            raise CalibrationError(
                f"{self.path}: no camera_info topic for {self.topic} (camera_info topics are matched by namespace, "
                f"e.g. /cam/image_raw -> /cam/camera_info); give --intrinsics FILE")
        height, width = self.frames[0][1].shape[:2]
        if (self.info.height, self.info.width) != (height, width):
            raise CalibrationError(f"{self.path}: topic {self.info_topic}: camera_info is for {self.info.width}x"
                                   f"{self.info.height} images but {self.topic} images are {width}x{height}; "
                                   "give --intrinsics FILE")
        return self.info.K, self.info.distortion, f"camera_info {self.info_topic} in {self.path}"

    def base_from_ee(self, base_frame: str, ee_frame: str) -> tuple[dict[str, np.ndarray], dict[str, str]]:
        """``{frame name: base_from_ee}`` from TF at each image's stamp, and the frames TF does not cover.

        Dynamic TF is interpolated (lerp + slerp) between its samples; an image outside a dynamic
        edge's recorded span gets no pose rather than an extrapolated one.
        """
        from raydata.tf_tree import TFError

        if not self.tf.frames:
            raise CalibrationError(f"{self.path}: no TF (/tf, /tf_static) for the robot poses {base_frame} -> "
                                   f"{ee_frame}; "
                                   "give --poses FILE instead")
        try:
            poses, ok = self.tf.lookup(base_frame, ee_frame, self.stamps_ns)
        except TFError as exc:
            raise CalibrationError(f"{self.path}: robot poses --base-frame {base_frame} --ee-frame {ee_frame}: "
                                   f"{exc}") from None
        names = [name for name, _ in self.frames]
        covered = {n: T for n, T, good in zip(names, poses, ok, strict=True) if good}
        missing = {n: f"TF {base_frame} -> {ee_frame} not recorded at t = {t} ns"
                   for n, t, good in zip(names, self.stamps_ns, ok, strict=True) if not good}
        if not covered:
            raise CalibrationError(f"{self.path}: TF {base_frame} -> {ee_frame} covers none of the {len(names)} images "
                                   f"of {self.topic} (image stamps {self.stamps_ns[0]}..{self.stamps_ns[-1]} ns)")
        return covered, missing


def load_recording_camera(path: str | os.PathLike[str], topic: str, stride: int = 1) -> RecordingCamera:
    """Every ``stride``-th image of ``topic`` in the recording at ``path``, with its camera_info and TF."""
    from converters.ros.frames import read_image_topic
    from converters.ros.sources import open_recording

    with open_recording(Path(path)) as recording:
        got = read_image_topic(recording, topic, stride=stride)
    frames = [(f"image {i}", image) for i, image in zip(got.indices, got.images, strict=True)]
    return RecordingCamera(got.path, topic, got.camera, frames, got.stamps_ns, got.info_topic, got.info, got.tf)
