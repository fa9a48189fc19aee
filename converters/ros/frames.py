"""The decoded images of one topic of a recording, with their times, camera_info and TF.

For tools that need the pictures of one camera rather than a whole episode (``raydata calibrate
--recording``). Reading and decoding go through :mod:`converters.ros.sources` and
:mod:`converters.ros.messages`, so every format and image encoding the converter reads is read here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from converters.ros import messages as M
from converters.ros.cameras import detect_cameras, image_topic_problem
from converters.ros.sources import Recording
from raydata.errors import ConversionError
from raydata.tf_tree import TFBuffer

__all__ = ["TopicImages", "read_image_topic"]


@dataclass
class TopicImages:
    """Every ``stride``-th image of ``topic`` and what the recording says about its camera.

    ``stamps_ns`` are header stamps (the log time where a message has none), ``indices`` the
    position of each image among all of the topic's messages. ``info`` is the first message of
    the camera_info topic of the same namespace (``None`` when the recording has none). ``tf``
    holds every ``/tf`` and ``/tf_static`` transform of the recording.
    """

    path: Path
    topic: str
    camera: str
    stamps_ns: np.ndarray  # (N,) int64 ns
    indices: list[int]
    images: list[np.ndarray]  # (H, W, 3) uint8 RGB
    info_topic: str | None
    info: M.CameraInfoRecord | None
    tf: TFBuffer


def read_image_topic(recording: Recording, topic: str, *, stride: int = 1) -> TopicImages:
    """Decode every ``stride``-th image of ``topic`` in one pass that also reads camera_info and TF.

    Raises :class:`ConversionError` naming the recording when ``topic`` is missing or not an image
    topic (listing the image topics), or holds no messages.
    """
    if stride < 1:
        raise ConversionError(f"stride must be >= 1, got {stride}")
    path = recording.path
    problem = image_topic_problem(recording.topics, topic)
    if problem:
        raise ConversionError(f"{path}: {problem}")
    camera = next(c for c in detect_cameras(recording.topics) if c.topic == topic)
    kind = camera.kind
    tf_topics = set(M.topics_of(recording.topics, M.TF))
    wanted = {topic, *tf_topics, *([camera.camera_info] if camera.camera_info else [])}
    out = TopicImages(path, topic, camera.name, np.zeros(0, np.int64), [], [], camera.camera_info, None, TFBuffer())
    stamps: list[int] = []
    seen = 0
    for m in recording.messages(wanted):
        where = f"{path}: topic {m.topic}"
        if m.topic == topic:
            if seen % stride == 0:
                out.images.append(M.decode_image(kind, m.msg, f"{where} message {seen}"))
                out.indices.append(seen)
                stamps.append(M.header_stamp_ns(m.msg) or m.log_time)
            seen += 1
        elif m.topic == camera.camera_info and out.info is None:
            out.info = M.camera_info(m.msg, where)
        if m.topic in tf_topics:
            M.add_transforms(out.tf, m, where)
    if not out.images:
        raise ConversionError(f"{path}: topic {topic}: no image messages")
    out.stamps_ns = np.asarray(stamps, dtype=np.int64)
    return out
