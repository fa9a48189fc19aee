"""Opening zarr groups at any URL, and walking their arrays."""

from __future__ import annotations

import os
from typing import Any

import zarr

from raydata.errors import StoreError


def open_group(url: str | os.PathLike[str], mode: str, storage_options: dict[str, Any] | None = None) -> zarr.Group:
    """Open a zarr v3 group at a local path or any fsspec URL (``memory://``, ``s3://``...)."""
    try:
        return zarr.open_group(store=str(url), mode=mode, storage_options=storage_options, zarr_format=3)
    except FileNotFoundError as exc:
        raise StoreError(f"{url}: no zarr store here") from exc
    except (ValueError, TypeError) as exc:
        raise StoreError(f"{url}: cannot open as a zarr v3 group: {exc}") from exc


def walk_arrays(group: zarr.Group) -> list[zarr.Array]:
    """Every array below ``group``, depth first."""
    out = [array for _, array in group.arrays()]
    for _, sub in group.groups():
        out.extend(walk_arrays(sub))
    return out


def is_local(url: str) -> bool:
    return "://" not in url or url.startswith("file://")
