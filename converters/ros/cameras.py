"""Which topics are cameras, what they are called, and which camera_info belongs to each."""

from __future__ import annotations

from dataclasses import dataclass

from converters.ros import messages as M
from converters.ros.sources import TopicInfo

# Trailing topic components that name the image stream rather than the camera.
_IMAGE_SUFFIXES = {"image_raw", "image_rect", "image_color", "image_rect_color", "image_mono", "image_rect_raw",
                   "image", "compressed", "compresseddepth", "theora", "rgb", "color"}


def namespace(topic: str) -> str:
    """``/cam_left/image_raw/compressed`` -> ``/cam_left``; ``/image`` -> ``/``."""
    parts = [p for p in topic.split("/") if p]
    while parts and parts[-1].lower() in _IMAGE_SUFFIXES:
        parts.pop()
    return "/" + "/".join(parts)


def camera_name(topic: str) -> str:
    """The camera's name from its topic namespace (``/cam_left/image_raw`` -> ``cam_left``)."""
    ns = namespace(topic)
    return ns.rstrip("/").rsplit("/", 1)[-1] or topic.strip("/").replace("/", "_")


@dataclass(frozen=True)
class DetectedCamera:
    name: str
    topic: str
    kind: str  # messages.IMAGE or messages.COMPRESSED
    camera_info: str | None


def detect_cameras(topics: list[TopicInfo]) -> list[DetectedCamera]:
    """Every image topic, named by namespace, with the camera_info topic of the same namespace.

    Two topics of one camera (``image_raw`` and ``image_raw/compressed``) are both kept, told apart
    by a suffix, because a recording rarely has both and dropping one silently would surprise.
    """
    infos = {namespace(t.topic.rsplit("/", 1)[0] + "/image"): t.topic
             for t in topics if M.kind_of(t.msgtype) == M.CAMERA_INFO}
    single_info = next(iter(infos.values())) if len(infos) == 1 else None
    images = [t for t in topics if M.kind_of(t.msgtype) in (M.IMAGE, M.COMPRESSED)]
    out: list[DetectedCamera] = []
    used: set[str] = set()
    for t in images:
        name = camera_name(t.topic)
        if name in used:
            name = t.topic.strip("/").replace("/", "_")
        used.add(name)
        info = infos.get(namespace(t.topic), single_info)
        out.append(DetectedCamera(name, t.topic, M.kind_of(t.msgtype) or M.IMAGE, info))
    return out


def image_topic_problem(topics: list[TopicInfo], topic: str) -> str | None:
    """Why ``topic`` cannot be read as a camera, listing the image topics there are; ``None`` if it can."""
    info = next((t for t in topics if t.topic == topic), None)
    if info is not None and M.kind_of(info.msgtype) in (M.IMAGE, M.COMPRESSED):
        return None
    what = "is not in the recording" if info is None else f"has type {info.msgtype}, not an image"
    return f"topic {topic} {what}; image topics: {', '.join(M.topics_of(topics, M.IMAGE, M.COMPRESSED)) or 'none'}"
