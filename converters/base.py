"""The interface between format readers and raydata's conversion runner."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Protocol, runtime_checkable

from raydata.store import Episode, Frames


@dataclass
class ConvertOptions:
    """Options of ``raydata convert``; each converter uses those that apply to its format.

    ``size`` is ``(height, width)`` of stored images (centre crop + resize, K updated); ``None`` keeps
    the source size. ``extra`` holds format- or engine-specific options (``ray_address``,
    ``staging_dir``, ``decode_threads``, ``perturb``); it travels to worker processes, so it holds
    plain picklable values, never callbacks.
    """

    size: tuple[int, int] | None = None
    patch_size: int = 16
    fps: float | None = None
    task: str | None = None
    world_frame: str | None = None
    cameras: list[str] | None = None
    recipe: Path | None = None
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Source:
    """One unit of conversion, normally one episode: a recording, or one demo inside an HDF5 file.

    ``id`` must be stable across runs (resume skips ids already in the store).
    """

    id: str
    path: Path
    converter: str
    key: str | None = None


@dataclass
class FrameStream:
    """An episode's frame batches with the number of frames they hold, known before they are read.

    A converter that knows its frame count up front (after planning, before decoding) returns one
    as ``Episode.frames``, so the runner can show a progress bar with a total. ``on_close`` releases
    what the batches read from (an open recording); whoever takes the episode calls :meth:`close`
    once done with it, read fully, partly or not at all (the runner does, also on errors).
    """

    batches: Iterable[Frames]
    num_frames: int
    on_close: Callable[[], None] | None = None

    def __iter__(self) -> Iterator[Frames]:
        return iter(self.batches)

    def __len__(self) -> int:
        """Frames, as ``len(Frames)`` counts them (not batches)."""
        return self.num_frames

    def close(self) -> None:
        """Stop the batches (a suspended generator runs its cleanup) and release the source. Idempotent."""
        stop = getattr(self.batches, "close", None)
        try:
            if stop is not None:
                stop()
        finally:
            if self.on_close is not None:
                self.on_close()


def close_frames(frames: Frames | Iterable[Frames]) -> None:
    """Release an episode's frames if they hold a source open (a :class:`FrameStream`)."""
    if isinstance(frames, FrameStream):
        frames.close()


@runtime_checkable
class Converter(Protocol):
    name: str
    description: str

    def claims(self, path: Path) -> bool:
        """Whether ``path`` (a file or directory) is in this converter's format."""

    def sources(self, path: Path, options: ConvertOptions) -> list[Source]:
        """The episodes in ``path``. Raises :class:`raydata.errors.ConversionError` if unreadable."""

    def convert(self, source: Source, options: ConvertOptions) -> Episode:
        """Read one source into an episode. Raises ``ConversionError`` naming the file and topic.

        When ``Episode.frames`` is a :class:`FrameStream`, the caller owns it and closes it.
        """

    def inspect(self, path: Path) -> dict[str, Any]:
        """A JSON-able description of ``path`` for ``raydata inspect``."""
