"""The interface between format readers and raydata's conversion runner."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from raydata.errors import ConversionError, StoreInputError
from raydata.imageops import size_problem
from raydata.sim.options import RENDER_QUALITIES, PerturbRequest
from raydata.store import Episode, Frames, StoreLayout
from raydata.store.codecs import check_image_codec
from raydata.sync import fps_problem


@dataclass
class ConvertOptions:
    """Options of ``raydata convert``; each converter uses those that apply to its format.

    ``size`` is ``(height, width)`` of stored images (centre crop + resize, K updated); ``None`` keeps
    the source size. The options travel to worker processes, so every field is a plain picklable
    value, never a callback.

    Format- and engine-specific fields:

    - ``perturbation``: simulator demos re-render a Variant, the static cameras orbiting as
      ``raydata sim collect --perturb`` does (:class:`raydata.sim.options.PerturbRequest`); ``None``
      renders the recorded cameras.
    - ``render_quality``: simulator rendering, one of :data:`raydata.sim.options.RENDER_QUALITIES`.
    - ``decode_threads``: image decoding threads per ROS/MCAP conversion.
    - ``ray_address``: the Ray cluster of ``--executor ray`` (default: start a local one).
    - ``image_codec`` / ``jpeg_quality`` / ``camera_codecs``: the store codec of camera ``rgb``
      arrays (:data:`raydata.store.codecs.IMAGE_CODECS`; ``camera_codecs`` maps a camera to another
      codec than ``image_codec``). Staging stores of parallel workers stay ``raw`` (lossless); only
      the output store encodes.
    """

    size: tuple[int, int] | None = None
    patch_size: int = 16
    fps: float | None = None
    task: str | None = None
    world_frame: str | None = None
    cameras: list[str] | None = None
    recipe: Path | None = None
    perturbation: PerturbRequest | None = None
    render_quality: str = "fast"
    decode_threads: int = 2
    ray_address: str | None = None
    image_codec: str = "jpeg"
    jpeg_quality: int = 90
    camera_codecs: dict[str, str] | None = None

    def store_layout(self) -> StoreLayout:
        """The output store's layout: the image codecs chosen here."""
        return StoreLayout(rgb_codec=self.image_codec, jpeg_quality=self.jpeg_quality,
                           camera_codecs=tuple(sorted((self.camera_codecs or {}).items())))

    def __post_init__(self) -> None:
        for cam, codec in [("", self.image_codec), *(self.camera_codecs or {}).items()]:
            try:
                check_image_codec(codec, self.jpeg_quality, f"camera {cam}" if cam else "")
            except StoreInputError as exc:
                raise ConversionError(str(exc)) from None
        # A codec for a camera --cameras leaves out would be ignored: a typo that silently keeps the default.
        unknown = sorted(set(self.camera_codecs or {}) - set(self.cameras)) if self.cameras else []
        if unknown:
            raise ConversionError(f"--camera-codec {unknown[0]}: not one of the cameras chosen with --cameras "
                                  f"({', '.join(self.cameras or [])})")
        # Checked once here so a typo fails before any source is read, not in every worker.
        if self.render_quality not in RENDER_QUALITIES:
            raise ConversionError(f"unknown render quality {self.render_quality!r}; "
                                  f"expected one of {', '.join(RENDER_QUALITIES)}")
        if isinstance(self.decode_threads, bool) or not isinstance(self.decode_threads, int) or self.decode_threads < 1:
            raise ConversionError(f"decode_threads must be a positive integer, got {self.decode_threads!r}")
        if self.perturbation is not None and not isinstance(self.perturbation, PerturbRequest):
            raise ConversionError("perturbation must be a PerturbRequest or None, got "
                                  f"{type(self.perturbation).__name__}")
        # NaN, inf or 1e12 Hz would build an unallocatable clock; 100000x100000 an unallocatable image.
        problem = ((fps_problem(self.fps) if self.fps is not None else None)
                   or size_problem(self.size, self.patch_size))
        if problem:
            raise ConversionError(problem)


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
