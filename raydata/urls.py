"""Where data lives: a local path or an fsspec URL (``s3://bucket/x.zarr``, ``memory://x``), told apart here only.

A location with a scheme is a URL except ``file://``, which names a local path (stripped by
:func:`local_path`). Everything that opens stores, datasets or inputs decides "local or not" with
:func:`is_url` so that a ``file://`` location is local everywhere alike.

>>> is_url("s3://bucket/demo.zarr"), is_url("file:///data/demo.zarr"), is_url("demo.zarr")
(True, False, False)
>>> local_path("file:///data/demo.zarr"), scheme("S3://bucket/x"), scheme("demo.zarr")
('/data/demo.zarr', 's3', 'file')
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

from raydata.errors import RaydataError, StoreError

# "s3://b/x" as a pathlib path becomes "s3:/b/x": its first part is then a bare scheme.
_MANGLED_SCHEME = re.compile(r"[A-Za-z][A-Za-z0-9+.-]+:")


def is_url(location: str | os.PathLike[str]) -> bool:
    """Whether ``location`` is reached through fsspec (it has a scheme other than ``file://``)."""
    text = str(location)
    return "://" in text and not text.startswith("file://")


def is_local(location: str | os.PathLike[str]) -> bool:
    """Whether ``location`` is a local path (plain, or ``file://``): the opposite of :func:`is_url`."""
    return not is_url(location)


def scheme(location: str | os.PathLike[str]) -> str:
    """The lower-case scheme of ``location``; ``"file"`` for a plain path."""
    text = str(location)
    return text.split("://", 1)[0].lower() if "://" in text else "file"


def local_path(location: str | os.PathLike[str]) -> str:
    """The filesystem path of a local location, as typed (``file://`` stripped, nothing resolved)."""
    return str(location).removeprefix("file://")


def names_scheme(location: str | os.PathLike[str]) -> bool:
    """Whether ``location`` carries any scheme, ``file://`` included, or one that pathlib has mangled
    (``Path("s3://b/x")`` is ``s3:/b/x``): such a location must not become a local folder named ``s3:``."""
    parts = Path(location).parts
    return "://" in str(location) or bool(parts and _MANGLED_SCHEME.fullmatch(parts[0]))


def filesystem(url: str, storage_options: dict[str, Any] | None = None,
               error: type[RaydataError] = StoreError) -> tuple[Any, str]:
    """The fsspec filesystem serving ``url`` and the path on it, built with ``storage_options``.

    A scheme without its fsspec backend installed, or options the backend refuses, raise ``error``
    in one line naming ``url``. Nothing is contacted: reachability of an object store is checked by
    :func:`raydata.store.group.check_reachable`.
    """
    import fsspec

    try:
        fs, path = fsspec.core.url_to_fs(url, **(storage_options or {}))
    except (ImportError, ValueError, TypeError) as exc:
        raise error(f"{url}: {exc}") from None
    return fs, str(path)
