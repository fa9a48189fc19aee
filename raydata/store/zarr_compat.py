"""The only place raydata reaches below zarr-python's public API.

Two things the writer needs have no public spelling in zarr 3.1: writing past an array's end
without persisting a larger shape first (the episode commit point), and growing and filling many
arrays in one event-loop pass (a batch of camera frames). Both use ``zarr.Array._async_array``,
``zarr.core.array.AsyncArray`` and ``ArrayV3Metadata.update_shape``; tests/test_store_safety.py pins
their behaviour against the zarr range declared in pyproject.toml, so an upgrade that changes them
fails there, not in a user's store.
"""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from typing import Any

import numpy as np
import zarr
from zarr.core.array import AsyncArray
from zarr.core.sync import sync


def append_then_grow(array: zarr.Array[Any], index: int, value: Any) -> None:
    """Write ``array[index] = value`` past the end, then grow the shape to ``index + 1``.

    ``resize`` followed by a write would publish the new length before the value exists, so a kill
    in between shows a bogus trailing entry. Writing the chunk through a view with the larger shape
    (nothing persisted) and then persisting the new shape makes the metadata write the single atomic
    step that makes the entry visible.
    """
    inner = array._async_array
    grown = inner.metadata.update_shape((index + 1,))
    view = zarr.Array(AsyncArray(grown, inner.store_path, inner.config))
    view[index] = value
    array.resize((index + 1,))


def grow_and_write(writes: Sequence[tuple[zarr.Array[Any], int, np.ndarray]]) -> None:
    """For each ``(array, first, values)``: grow ``array`` to ``first + len(values)`` frames and write
    ``values`` there, all arrays concurrently (one event-loop pass instead of one per array)."""

    async def run() -> None:
        await asyncio.gather(*(a._async_array.resize((first + len(v),) + a.shape[1:]) for a, first, v in writes))
        await asyncio.gather(*(a._async_array.setitem(slice(first, first + len(v)), v) for a, first, v in writes))

    sync(run())
