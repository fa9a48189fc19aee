"""``raydata inspect`` for recordings: topics, cameras, TF tree and a suggested recipe."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import yaml

from converters.ros import messages as M
from converters.ros.cameras import detect_cameras
from converters.ros.recipe import default_signal_topics, signal_key
from converters.ros.sources import Recording, open_recording
from raydata.tf_tree import TFBuffer


def describe(path: Path, states_left_out: Callable[[Recording], Iterable[str]]) -> dict[str, Any]:
    """A JSON-able summary. Reads TF, camera_info and the first message of each image topic.

    ``states_left_out`` names the state keys a conversion of the recording leaves out
    (:func:`converters.ros.converter.states_left_out`, passed in: the converter imports this module).
    """
    with open_recording(path) as rec:
        span_s = max(rec.end_ns - rec.start_ns, 0) / 1e9
        topics = [{"topic": t.topic, "type": t.msgtype, "encoding": t.encoding, "count": t.count,
                   "rate_hz": round((t.count - 1) / span_s, 3) if span_s > 0 and t.count > 1 else None,
                   "kind": M.kind_of(t.msgtype)} for t in rec.topics]
        cams = detect_cameras(rec.topics)
        tf_topics = set(M.topics_of(rec.topics, M.TF))
        want = tf_topics | {c.topic for c in cams} | {c.camera_info for c in cams if c.camera_info}
        tf = TFBuffer()
        first: dict[str, Any] = {}
        for m in rec.messages(want):
            if m.topic in tf_topics:
                M.add_transforms(tf, m, f"{path}: topic {m.topic}")
            elif m.topic not in first:
                first[m.topic] = m.msg
        cameras = []
        for c in cams:
            image = first.get(c.topic)
            info = first.get(c.camera_info) if c.camera_info else None
            entry: dict[str, Any] = {"name": c.name, "topic": c.topic, "camera_info": c.camera_info,
                                     "frame_id": M.frame_id(image) if image is not None else None}
            if info is not None:
                rec_info = M.camera_info(info, f"{path}: topic {c.camera_info}")
                entry.update(width=rec_info.width, height=rec_info.height, K=rec_info.K.tolist(),
                             distortion=rec_info.distortion.to_dict() if rec_info.distortion else None)
            frame = entry["frame_id"]
            entry["tf_root"] = tf.root_of(frame) if frame and frame in tf else None
            cameras.append(entry)
        joints = M.topics_of(rec.topics, M.JOINTS)
        roots = tf.roots()
        recipe: dict[str, Any] = {
            "world_frame": roots[0] if len(roots) == 1 else None,
            "time_source": "header",
            "cameras": {c["name"]: {k: v for k, v in (("topic", c["topic"]), ("camera_info", c["camera_info"])) if v}
                        for c in cameras},
        }
        action, state = default_signal_topics(joints)
        if action:
            recipe["action"] = [{"topic": action, "field": "position"}]
        # A recipe's states are required: one whose messages cover no frame would make convert fail.
        left_out = set(states_left_out(rec)) if state else set()
        kept = {signal_key(t): t for t in state if signal_key(t) not in left_out}
        if kept:
            recipe["state"] = {key: {"topic": t, "field": "position"} for key, t in kept.items()}
        suggested = yaml.safe_dump(recipe, sort_keys=False)
        suggested += "".join(f"# state {signal_key(t)} ({t}) left out: its messages cover none of the image frames\n"
                             for t in state if signal_key(t) in left_out)
        return {
            "path": str(path),
            "start_ns": rec.start_ns, "end_ns": rec.end_ns, "duration_s": span_s,
            "topics": topics,
            "cameras": cameras,
            "tf": {"roots": roots, "frames": tf.tree()},
            "suggested_recipe": suggested,
        }
