"""Exception types. Every message names the file, topic, camera, field, episode or frame at fault."""

from __future__ import annotations

import re


class RaydataError(Exception):
    """Base class of raydata's own errors; the CLI prints these as one line and exits non-zero."""


class StoreError(RaydataError):
    """A store that cannot be opened, is not a raydata store, or was written inconsistently."""


class StoreInputError(StoreError, ValueError):
    """Data handed to the writer that would break the format (wrong shape, NaN pose, bad K...)."""


class ConversionError(RaydataError):
    """A source recording that cannot be converted; names the file and, where known, the topic."""


class InputError(RaydataError):
    """An input path that cannot be read safely: missing, a symlink loop, a FIFO or device, too large."""


class DatasetError(StoreError):
    """A dataset manifest that cannot be read, names a missing shard, or joins incompatible shards."""


class TFError(ConversionError):
    """No path between two frames, or a lookup outside the recorded time span."""


class GeometryError(RaydataError, ValueError):
    """A camera or transform that violates the conventions (bad rotation, bad K, bad shape)."""


class EvalError(RaydataError):
    """An evaluation that cannot run: unknown task or condition, missing checkpoint, camera or frame mismatch."""


class CalibrationError(RaydataError, ValueError):
    """A calibration that cannot be computed or trusted from the inputs given."""


class CalibrationFileError(CalibrationError):
    """A calibration, tag layout or poses file that cannot be read or has the wrong content."""


class MissingDependencyError(RaydataError):
    """An optional package a feature needs is not installed (the message says which extra brings it)."""


_POSITION = re.compile(r"line \d+, column \d+")
_WORKER = re.compile(r"Caught \w+ in DataLoader worker process \d+")
_QUALIFIED = re.compile(r"^[\w.]+(Error|Exception): ")


def one_line(text: str) -> str:
    """``text`` as the one line an error may take: its first line, plus the first ``line N, column M``
    the rest gives (a YAML parser's multi-line report keeps where it stopped, drops its caret art)."""
    lines = [line.strip() for line in str(text).strip().splitlines() if line.strip()]
    if len(lines) > 1 and _WORKER.match(lines[0]):
        # torch re-raises a DataLoader worker's error with the worker's whole traceback as its
        # message; the error's own line is the last one, after the exception's qualified name.
        return _QUALIFIED.sub("", lines[-1], count=1)
    if len(lines) <= 1:
        return lines[0] if lines else ""
    first, rest = lines[0], " ".join(lines[1:])
    where = _POSITION.search(rest)
    return f"{first} ({where.group(0)})" if where and not _POSITION.search(first) else first


def plural(count: int, noun: str, nouns: str | None = None) -> str:
    """``count`` and ``noun``, plural unless ``count`` is 1: every count a message or summary prints.

    >>> plural(1, "shard"), plural(3, "error"), plural(0, "episode"), plural(2, "entry", "entries")
    ('1 shard', '3 errors', '0 episodes', '2 entries')
    """
    return f"{count} {noun if count == 1 else (nouns or noun + 's')}"
