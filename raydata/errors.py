"""Exception types. Every message names the file, topic, camera, field, episode or frame at fault."""

from __future__ import annotations


class RaydataError(Exception):
    """Base class of raydata's own errors; the CLI prints these as one line and exits non-zero."""


class StoreError(RaydataError):
    """A store that cannot be opened, is not a raydata store, or was written inconsistently."""


class StoreInputError(StoreError, ValueError):
    """Data handed to the writer that would break the format (wrong shape, NaN pose, bad K...)."""


class ConversionError(RaydataError):
    """A source recording that cannot be converted; names the file and, where known, the topic."""
