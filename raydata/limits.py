"""Bounds on how far untrusted compressed data may inflate (decompression bombs).

One limit, ``RAYDATA_MAX_CHUNK_BYTES`` (default 1 GiB), serves every reader of untrusted bytes: the
compressed chunks of recordings (``converters/ros/chunks.py``), the chunks of a store's arrays
(``raydata/store/codecs.py``: checked from each codec's header against the array's chunk shape before
decoding) and the datasets of HDF5 demo files (checked from their declared shape before reading).
"""

from __future__ import annotations

import os

from raydata.errors import ConversionError, RaydataError

#: Far above any real chunk (MCAP writers default to 1-4 MiB chunks, ROS 1 bags to 768 KiB, a raydata
#: image shard to a few MiB).
DEFAULT_MAX_CHUNK_BYTES = 1 << 30
MAX_CHUNK_BYTES_ENV = "RAYDATA_MAX_CHUNK_BYTES"


def max_chunk_bytes(error: type[RaydataError] = ConversionError) -> int:
    """The most bytes one chunk may inflate to: ``RAYDATA_MAX_CHUNK_BYTES`` if set, else 1 GiB.

    A value that is not a positive whole number raises ``error`` (one line naming the variable).
    """
    text = os.environ.get(MAX_CHUNK_BYTES_ENV, "").strip()
    if not text:
        return DEFAULT_MAX_CHUNK_BYTES
    try:
        limit = int(text)
    except ValueError:
        limit = 0
    if limit <= 0:
        raise error(f"{MAX_CHUNK_BYTES_ENV}={text!r}: must be a positive whole number of bytes")
    return limit
