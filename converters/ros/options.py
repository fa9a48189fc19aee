"""Options of the ROS/MCAP converter (``raydata convert --recipe``); plain values that pickle into workers."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from raydata.errors import ConversionError

#: Image decoding threads per ROS/MCAP conversion.
DEFAULT_DECODE_THREADS = 2


@dataclass(frozen=True)
class RosOptions:
    """What a conversion of ROS/MCAP recordings takes beyond the store output and the cameras; the
    converter reads it with ``options.format_options(RosOptions)`` (the defaults where a run gave none).

    Attributes:
        recipe: a recipe YAML (docs/convert.md) naming camera topics, action and state signals, the
            time source, world frame and calibration files; ``None`` auto-detects them.
        decode_threads: image decoding threads per conversion.
    """

    recipe: Path | None = None
    decode_threads: int = DEFAULT_DECODE_THREADS

    def __post_init__(self) -> None:
        if self.recipe is not None and not isinstance(self.recipe, Path):
            object.__setattr__(self, "recipe", Path(self.recipe))
        # Checked once here so a typo fails before any source is read, not in every worker.
        if isinstance(self.decode_threads, bool) or not isinstance(self.decode_threads, int) or self.decode_threads < 1:
            raise ConversionError(f"decode_threads must be a positive integer, got {self.decode_threads!r}")
