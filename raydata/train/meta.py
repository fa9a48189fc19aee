"""What a rollout needs to rebuild a trained policy without its store: :class:`CheckpointMeta`.

A checkpoint's ``meta`` entry is this record as plain data (:meth:`CheckpointMeta.to_plain`), since
checkpoints are read with ``torch.load(weights_only=True)``, which refuses any class of ours. Its keys
are spelled here and nowhere else in raydata. :meth:`CheckpointMeta.from_plain` reads every layout
raydata has written: a key added later (``ray_quantum``, ``world_frame``, ``store``,
``weights_info``) gets the value older checkpoints imply, and a missing or mistyped field is one
:class:`~raydata.train.errors.CheckpointError` line naming the file and the field.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from raydata.geometry import Distortion, GeometryError
from raydata.train.errors import CheckpointError


def field_error(path: str | Path, name: str, what: str, value: Any) -> CheckpointError:
    """The error of checkpoint field ``name`` (e.g. ``meta.image_size``) holding ``value``, not ``what``.

    Args:
        path: the checkpoint file, which starts the message.
        name: the field's dotted name.
        what: what the field must be, e.g. ``"a positive integer"``.
        value: what it holds; containers and arrays are shown by type name only.

    Returns:
        A :class:`CheckpointError` of one line, for the caller to raise.
    """
    shown = type(value).__name__ if isinstance(value, (dict, list, tuple, torch.Tensor, np.ndarray)) else repr(value)
    return CheckpointError(f"{path}: checkpoint field {name} must be {what}, got {shown[:80]}")


def _count(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value > 0


@dataclass(frozen=True)
class CheckpointCamera:
    """How the rays of one training camera were made: ``patch_size`` (the backbone's, whatever the
    store pooled its rays at), the lens, and ``ray_quantum``, the rounding step of the store's compact
    rays, so a rollout feeds bit-identical rays (None: exact rays, and checkpoints older than compact rays)."""

    patch_size: int
    distortion: Distortion | None = None
    ray_quantum: float | None = None

    def to_plain(self) -> dict[str, Any]:
        """The camera's entry of ``meta.camera_info`` as stored (plain data).

        Returns:
            ``{"patch_size", "distortion" (a mapping or None), "ray_quantum"}``.
        """
        return {"patch_size": self.patch_size, "distortion": self.distortion.to_dict() if self.distortion else None,
                "ray_quantum": self.ray_quantum}

    @classmethod
    def from_plain(cls, entry: Any, path: str | Path, where: str) -> CheckpointCamera:
        """Read one ``meta.camera_info`` entry.

        Args:
            entry: the stored entry.
            path: the checkpoint file, for errors.
            where: the entry's dotted name, e.g. ``meta.camera_info.agentview``.

        Returns:
            The camera record.

        Raises:
            CheckpointError: the entry is not a mapping with a positive patch size, or its lens or
                rounding step is unusable.
        """
        if not isinstance(entry, Mapping) or not _count(entry.get("patch_size")):
            raise field_error(path, where, "a mapping with a positive patch_size", entry)
        lens = entry.get("distortion")
        if not (lens is None or isinstance(lens, Mapping)):
            raise field_error(path, f"{where}.distortion", "null or a mapping", lens)
        try:
            distortion = Distortion.from_dict(dict(lens or {}))
        except (GeometryError, TypeError, ValueError) as exc:
            raise CheckpointError(f"{path}: checkpoint field {where}.distortion: {exc}") from None
        q = entry.get("ray_quantum")
        if not (q is None or (isinstance(q, float) and 0 < q < 1)):
            raise field_error(path, f"{where}.ray_quantum", "null or a rounding step in (0, 1)", q)
        return cls(entry["patch_size"], distortion, q)


@dataclass(frozen=True)
class CheckpointMeta:
    """The rollout metadata of a checkpoint: the training cameras and image size, the action size,
    the tasks and their language embeddings, and where the rays' world frame came from.

    ``task_embedding`` is ``(len(tasks), D)`` float32, one row per task; None only while training
    has not loaded its data yet. It takes no part in ``==`` (an array has no single truth value).
    """

    cameras: tuple[str, ...]
    anchor: str | None  # the cross-view loss's eye-in-hand camera, if any
    image_size: tuple[int, int]  # (height, width)
    action_dim: int
    camera_info: Mapping[str, CheckpointCamera]
    tasks: tuple[str, ...]
    store: str | None = None  # the training store's URL (the ray probes read its poses)
    # Rollouts must express camera poses in the frame the rays were trained in.
    world_frame: str | None = None
    weights_info: str | None = None  # where the backbone's initial weights came from
    task_embedding: np.ndarray | None = field(default=None, compare=False)

    def replace(self, **changes: Any) -> CheckpointMeta:
        """A copy with ``changes`` (field names), e.g. ``meta.replace(task_embedding=table)``."""
        return dataclasses.replace(self, **changes)

    def to_plain(self) -> dict[str, Any]:
        """The record as a checkpoint stores it: lists, dicts, str, numbers, None and one array
        (:func:`raydata.train.checkpoint.save_checkpoint` turns it into a tensor).

        Returns:
            The ``meta`` mapping, in the key order raydata has always written.
        """
        return {
            "cameras": list(self.cameras), "anchor": self.anchor, "image_size": list(self.image_size),
            "action_dim": self.action_dim,
            "camera_info": {c: info.to_plain() for c, info in self.camera_info.items()},
            "tasks": list(self.tasks), "store": self.store, "world_frame": self.world_frame,
            "weights_info": self.weights_info, "task_embedding": self.task_embedding,
        }

    @classmethod
    def from_plain(cls, meta: Any, path: str | Path = "checkpoint") -> CheckpointMeta:
        """Read a checkpoint's ``meta`` entry (any layout raydata has written), every field a policy
        is rebuilt from checked for presence and type.

        Args:
            meta: the stored entry (the task embedding a NumPy array or a tensor).
            path: the checkpoint file, which starts every error.

        Returns:
            The record; entries of ``camera_info`` for cameras not in ``cameras`` are dropped.

        Raises:
            CheckpointError: one line naming the file and the field that is missing or mistyped.
        """
        if not isinstance(meta, Mapping):
            raise field_error(path, "meta", "a mapping", meta)

        def get(name: str, ok: Callable[[Any], bool], what: str) -> Any:
            if name not in meta:
                raise CheckpointError(f"{path}: checkpoint lacks meta.{name}")
            if not ok(meta[name]):
                raise field_error(path, f"meta.{name}", what, meta[name])
            return meta[name]

        def names(v: Any) -> bool:
            return isinstance(v, (list, tuple)) and all(isinstance(s, str) for s in v)

        cameras: Sequence[str] = get("cameras", lambda v: names(v) and len(v) > 0, "a non-empty list of camera names")
        image_size = get("image_size", lambda v: isinstance(v, (list, tuple)) and len(v) == 2 and all(map(_count, v)),
                         "[height, width]")
        action_dim = get("action_dim", _count, "a positive integer")
        anchor = get("anchor", lambda v: v is None or v in cameras, f"null or one of {list(cameras)}")
        tasks: Sequence[str] = get("tasks", names, "a list of task strings")
        table = get("task_embedding", lambda v: isinstance(v, (np.ndarray, torch.Tensor)) and v.ndim == 2
                    and v.shape[0] == len(tasks), f"a ({len(tasks)}, D) array, one row per task")
        info = get("camera_info", lambda v: isinstance(v, Mapping) and all(c in v for c in cameras),
                   f"a mapping with an entry for each of {list(cameras)}")
        camera_info = {c: CheckpointCamera.from_plain(info[c], path, f"meta.camera_info.{c}") for c in cameras}
        for key, what in (("world_frame", "null or a frame name"), ("store", "null or a store URL")):
            if not (meta.get(key) is None or isinstance(meta[key], str)):
                raise field_error(path, f"meta.{key}", what, meta[key])
        weights = meta.get("weights_info")
        return cls(
            cameras=tuple(cameras), anchor=anchor, image_size=(int(image_size[0]), int(image_size[1])),
            action_dim=action_dim, camera_info=camera_info,
            tasks=tuple(tasks), store=meta.get("store"), world_frame=meta.get("world_frame"),
            weights_info=None if weights is None else str(weights),
            task_embedding=np.asarray(table.numpy() if isinstance(table, torch.Tensor) else table, dtype=np.float32),
        )
