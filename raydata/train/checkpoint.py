"""Training checkpoints that cannot run code when loaded.

A checkpoint is a ``torch.save`` of tensors and plain containers only (dicts, lists, tuples, str,
int, float, bool, None): model / EMA / optimiser state dicts, the step, RNG states and the resolved
config and rollout metadata (:meth:`raydata.train.meta.CheckpointMeta.to_plain`) as plain data. It is
loaded with ``torch.load(weights_only=True)``, whose unpickler refuses every other object, so a
crafted ``.pt`` file (``__reduce__`` payloads) is rejected instead of executed. NumPy arrays (the
task-embedding table, NumPy's RNG state) are stored as tensors and turned back on load.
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
from raydata.train.meta import CheckpointMeta, field_error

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
    data["meta"] = _numpy_arrays(data["meta"])
    return data


def _numpy_arrays(value: Any) -> Any:
    """The inverse of :func:`_saveable` for the metadata: its tensors (the task-embedding table) back
    to the NumPy arrays it was given as."""
    if isinstance(value, torch.Tensor):
        return value.numpy()
    if isinstance(value, dict):
        return {k: _numpy_arrays(v) for k, v in value.items()}
    return value


def policy_fields(data: dict[str, Any], path: str | Path, weights: str = "ema") -> tuple[Any, CheckpointMeta]:
    """The config and rollout metadata of a loaded checkpoint, every field a policy is rebuilt from
    checked for presence and type.

    A plain-data checkpoint passes :func:`load_checkpoint` whatever its fields hold; without this a
    missing ``meta.cameras`` or a string ``image_size`` became a KeyError or TypeError traceback deep
    in model set-up.

    Args:
        data: what :func:`load_checkpoint` returned.
        path: the checkpoint file, which starts every error.
        weights: the state dict to check, ``"ema"`` or ``"model"``.

    Returns:
        ``(config, meta)``: a :class:`~raydata.train.config.TrainConfig` and a :class:`CheckpointMeta`.

    Raises:
        CheckpointError: one line naming the file and the field.
    """
    cfg = _checked_config(data["config"], path)
    meta = CheckpointMeta.from_plain(data["meta"], path)
    state = data.get(weights)
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                              for k, v in state.items()):
        raise field_error(path, weights, "a state dict of tensors", state)
    return cfg, meta


def _checked_config(raw: Any, path: str | Path) -> Any:
    """``raw`` as a :class:`~raydata.train.config.TrainConfig`, each field checked against its type."""
    import dataclasses

    from raydata.train.config import ConfigError, TrainConfig, set_field

    if not isinstance(raw, dict) or not all(isinstance(v, dict) for k, v in raw.items() if k != "preset"):
        raise field_error(path, "config", "a mapping of sections", raw)
    try:
        cfg = TrainConfig.from_dict(raw)
        for section in dataclasses.fields(cfg):  # from_dict keeps any value: check each against its field type
            if section.name == "preset":
                continue
            for f in dataclasses.fields(getattr(cfg, section.name)):
                set_field(cfg, f"{section.name}.{f.name}", getattr(getattr(cfg, section.name), f.name))
    except (ConfigError, TypeError) as exc:
        raise CheckpointError(f"{path}: checkpoint config: {exc}") from None
    return cfg
