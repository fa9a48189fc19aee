"""Training checkpoints that cannot run code when loaded.

A checkpoint is a ``torch.save`` of tensors and plain containers only (dicts, lists, tuples, str,
int, float, bool, None): model / EMA / optimiser state dicts, the step, RNG states and the resolved
config and rollout metadata as plain data. It is loaded with ``torch.load(weights_only=True)``,
whose unpickler refuses every other object, so a crafted ``.pt`` file (``__reduce__`` payloads) is
rejected instead of executed. NumPy arrays (the task-embedding table, NumPy's RNG state) are stored
as tensors and turned back on load.
"""

from __future__ import annotations

import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from raydata.train.errors import CheckpointError as CheckpointError

FORMAT = "raydata-checkpoint"
VERSION = 1


def _plain_numpy_state(state: tuple[Any, ...]) -> dict[str, Any]:
    name, keys, pos, has_gauss, cached = state
    return {"name": name, "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
            "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}


def _numpy_state(plain: dict[str, Any]) -> tuple[Any, ...]:
    return (plain["name"], plain["keys"].numpy().astype(np.uint32), plain["pos"], plain["has_gauss"],
            plain["cached_gaussian"])


def _saveable(value: Any) -> Any:
    """``value`` with NumPy arrays / scalars turned into tensors / Python numbers, recursively."""
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(value))
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {k: _saveable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_saveable(v) for v in value)
    return value


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` atomically (temp file + rename: a kill mid-save keeps the previous file).

    ``payload["rng"]["numpy"]``, if present, is NumPy's legacy ``get_state()`` tuple.
    """
    path = Path(path)
    data = dict(payload)
    rng = data.get("rng")
    if isinstance(rng, dict) and "numpy" in rng:
        data["rng"] = {**rng, "numpy": _plain_numpy_state(rng["numpy"])}
    data = _saveable(data)
    data["format"], data["version"] = FORMAT, VERSION
    tmp = path.with_suffix(".tmp")
    torch.save(data, tmp)
    os.replace(tmp, path)


def safe_torch_load(path: str | Path, what: str = "file") -> Any:
    """``torch.load(path, weights_only=True)`` with every failure as one :class:`CheckpointError` line.

    ``weights_only=True`` makes torch's unpickler refuse any global other than tensors, storages and
    plain containers, so a hostile file is refused before any of its code can run.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: {what} not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # weights_only's unpickler names the global it refused: that is the foreign or hostile object.
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        why = next((line for line in lines if "GLOBAL" in line or "Unsupported" in line), lines[0] if lines else "")
        raise CheckpointError(f"{path}: refused to load this {what}: it holds objects other than tensors and plain "
                              f"data (a foreign or hostile file): {why[:200]}") from None
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile, KeyError, AttributeError,
            IndexError, TypeError) as exc:
        first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"{path}: not a readable {what} (truncated or corrupt): {first}") from None


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`, refusing anything that is not plain data.

    Raises :class:`CheckpointError` (one line naming the file) for a missing, truncated, garbage or
    hostile file, or one of another program.
    """
    data = safe_torch_load(path, "checkpoint")
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a raydata checkpoint (no 'format': '{FORMAT}' entry)")
    if data.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {data.get('version')}, this raydata reads {VERSION}")
    missing = [k for k in ("model", "config", "meta") if k not in data]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks {missing}")
    rng = data.get("rng")
    if isinstance(rng, dict) and isinstance(rng.get("numpy"), dict):
        data["rng"] = {**rng, "numpy": _numpy_state(rng["numpy"])}
    meta = data["meta"]
    if isinstance(meta, dict) and isinstance(meta.get("task_embedding"), torch.Tensor):
        meta["task_embedding"] = meta["task_embedding"].numpy()
    return data


def _fail(path: str | Path, field: str, what: str, value: Any) -> CheckpointError:
    shown = type(value).__name__ if isinstance(value, (dict, list, tuple, torch.Tensor, np.ndarray)) else repr(value)
    return CheckpointError(f"{path}: checkpoint field {field} must be {what}, got {shown[:80]}")


def policy_fields(data: dict[str, Any], path: str | Path, weights: str = "ema") -> tuple[Any, dict[str, Any]]:
    """The config (a :class:`~raydata.train.config.TrainConfig`) and rollout metadata of a loaded
    checkpoint, every field a policy is rebuilt from checked for presence and type.

    A plain-data checkpoint passes :func:`load_checkpoint` whatever its fields hold; without this a
    missing ``meta.cameras`` or a string ``image_size`` became a KeyError or TypeError traceback deep
    in model set-up. Raises :class:`CheckpointError` naming the file and the field.
    """
    import dataclasses

    from raydata.train.config import ConfigError, TrainConfig, set_field

    raw = data["config"]
    if not isinstance(raw, dict) or not all(isinstance(v, dict) for k, v in raw.items() if k != "preset"):
        raise _fail(path, "config", "a mapping of sections", raw)
    try:
        cfg = TrainConfig.from_dict(raw)
        for section in dataclasses.fields(cfg):  # from_dict keeps any value: check each against its field type
            if section.name == "preset":
                continue
            for f in dataclasses.fields(getattr(cfg, section.name)):
                set_field(cfg, f"{section.name}.{f.name}", getattr(getattr(cfg, section.name), f.name))
    except (ConfigError, TypeError) as exc:
        raise CheckpointError(f"{path}: checkpoint config: {exc}") from None
    meta = data["meta"]
    if not isinstance(meta, dict):
        raise _fail(path, "meta", "a mapping", meta)

    def field(name: str, ok: Any, what: str) -> Any:
        if name not in meta:
            raise CheckpointError(f"{path}: checkpoint lacks meta.{name}")
        if not ok(meta[name]):
            raise _fail(path, f"meta.{name}", what, meta[name])
        return meta[name]

    def count(v: Any) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and v > 0

    cameras = field("cameras", lambda v: isinstance(v, (list, tuple)) and v and all(isinstance(c, str) for c in v),
                    "a non-empty list of camera names")
    field("image_size", lambda v: isinstance(v, (list, tuple)) and len(v) == 2 and all(map(count, v)),
          "[height, width]")
    field("action_dim", count, "a positive integer")
    field("anchor", lambda v: v is None or v in cameras, f"null or one of {list(cameras)}")
    tasks = field("tasks", lambda v: isinstance(v, (list, tuple)) and all(isinstance(t, str) for t in v),
                  "a list of task strings")
    field("task_embedding", lambda v: isinstance(v, (np.ndarray, torch.Tensor)) and v.ndim == 2
          and v.shape[0] == len(tasks), f"a ({len(tasks)}, D) array, one row per task")
    info = field("camera_info", lambda v: isinstance(v, dict) and all(c in v for c in cameras),
                 f"a mapping with an entry for each of {list(cameras)}")
    for cam in cameras:
        entry = info[cam]
        if not isinstance(entry, dict) or not count(entry.get("patch_size")):
            raise _fail(path, f"meta.camera_info.{cam}", "a mapping with a positive patch_size", entry)
        if not (entry.get("distortion") is None or isinstance(entry["distortion"], dict)):
            raise _fail(path, f"meta.camera_info.{cam}.distortion", "null or a mapping", entry["distortion"])
        q = entry.get("ray_quantum")
        if not (q is None or (isinstance(q, float) and 0 < q < 1)):
            raise _fail(path, f"meta.camera_info.{cam}.ray_quantum", "null or a rounding step in (0, 1)", q)
    if not (meta.get("world_frame") is None or isinstance(meta["world_frame"], str)):
        raise _fail(path, "meta.world_frame", "null or a frame name", meta["world_frame"])
    state = data.get(weights)
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                              for k, v in state.items()):
        raise _fail(path, weights, "a state dict of tensors", state)
    return cfg, meta
