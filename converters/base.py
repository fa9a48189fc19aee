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
from raydata.store.codecs import check_avif_quality, check_image_codec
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
    - ``image_codec`` / ``jpeg_quality`` / ``avif_quality`` / ``camera_codecs``: the store codec of camera ``rgb``
      arrays (:data:`raydata.store.codecs.IMAGE_CODECS`; ``camera_codecs`` maps a camera to another
      codec than ``image_codec``). Staging stores of parallel workers stay ``raw`` (lossless); only
      the output store encodes.
    - ``calibration``: camera name -> calibration file (``--calibration CAM=FILE``; any format
      :func:`raydata.calibration_files.load_calibration_file` reads). LeRobot input only: K,
      distortion and ``cam_from_world`` (or ``cam_from_ee`` composed with the end-effector pose
      state) for cameras without geometry columns, replacing those columns where they exist.
      Each file is checked (readable, a calibration file) when the options are made.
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
    avif_quality: int = 60
    camera_codecs: dict[str, str] | None = None
    calibration: dict[str, Path] | None = None

    def store_layout(self) -> StoreLayout:
        """The output store's layout: the image codecs chosen here."""
        return StoreLayout(rgb_codec=self.image_codec, jpeg_quality=self.jpeg_quality, avif_quality=self.avif_quality,
                           camera_codecs=tuple(sorted((self.camera_codecs or {}).items())))

    def __post_init__(self) -> None:
        for cam, codec in [("", self.image_codec), *(self.camera_codecs or {}).items()]:
            try:
                check_image_codec(codec, self.jpeg_quality, f"camera {cam}" if cam else "")
                if codec == "avif":
                    check_avif_quality(self.avif_quality, f"camera {cam}" if cam else "")
            except StoreInputError as exc:
                raise ConversionError(str(exc)) from None
        # A codec for a camera --cameras leaves out would be ignored: a typo that silently keeps the default.
        unknown = sorted(set(self.camera_codecs or {}) - set(self.cameras)) if self.cameras else []
        if unknown:
            raise ConversionError(f"--camera-codec {unknown[0]}: not one of the cameras chosen with --cameras "
                                  f"({', '.join(self.cameras or [])})")
        self._check_calibration()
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

    def _check_calibration(self) -> None:
        """Each ``calibration`` file readable as a calibration file: one line naming it, before any source is read."""
        if not self.calibration:
            return
        if not isinstance(self.calibration, dict):
            raise ConversionError(f"calibration must map camera names to files, got {type(self.calibration).__name__}")
        self.calibration = {str(cam): Path(path) for cam, path in self.calibration.items()}
        unknown = sorted(set(self.calibration) - set(self.cameras)) if self.cameras else []
        if unknown:
            raise ConversionError(f"--calibration {unknown[0]}: not one of the cameras chosen with --cameras "
                                  f"({', '.join(self.cameras or [])})")
        from raydata.calibration_files import load_calibration_file
        from raydata.errors import RaydataError

        # Parsed here only to fail before any source is read (a few kB each); the converter reads them again.
        for cam, path in self.calibration.items():
            try:
                load_calibration_file(path)
            except RaydataError as exc:
                raise ConversionError(f"--calibration {cam}: {exc}") from None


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
    """What a format reader implements for ``raydata convert`` (:func:`raydata.convert.convert`) to use it.

    A converter only reads: the runner writes the store. One instance per process serves every
    input and run (:mod:`converters.registry` builds them once, also in each worker process), so
    it keeps no per-run state; everything a run chooses arrives in :class:`ConvertOptions`.

    Lifecycle, per input path:

    1. **probe**: :meth:`claims` says, cheaply (a name, a header, a metadata file), whether
       ``path`` is in this format. :func:`converters.converter_for` asks the converters in
       registry order and takes the first that claims it, after
       :func:`raydata.inputs.check_input` has refused paths that cannot be read safely.
    2. **plan**: :meth:`sources` lists the episodes in ``path`` as :class:`Source` records, before
       any frame is read: small, picklable (they travel to worker processes) and with ids stable
       across runs (resume skips ids the store already has).
    3. **stream**: :meth:`convert` reads one source into an :class:`Episode` whose frames are one
       :class:`Frames` batch or an iterable of batches; a :class:`FrameStream` adds the frame count
       (a progress total) and a close hook for the open file, and keeps memory bounded. The
       runner appends the episode to a :class:`raydata.store.StoreWriter` (which checks it,
       computes the rays and commits it atomically) and closes the frames however that ends.

    :meth:`inspect` describes a path for ``raydata inspect``.

    Attributes:
        name: the converter's name, recorded in :attr:`Source.converter`
            (:func:`converters.converter_named` finds it again in a worker).
        description: one phrase, listed when no converter claims a path.
        takes_calibration_files: optional; ``True`` when the converter reads
            :attr:`ConvertOptions.calibration` (``--calibration CAM=FILE``). The runner refuses
            that option for inputs of converters without it.

    Errors: every method raises :class:`raydata.errors.RaydataError` subclasses with one line
    naming the file (and topic, demo, episode or frame), never a traceback: ``ConversionError``
    for a file that cannot be converted, ``InputError`` for a path that cannot be read safely
    (:func:`raydata.inputs.check_input`, :func:`raydata.inputs.read_small`),
    ``MissingDependencyError`` for an absent optional package
    (:func:`raydata.optional.require_package` names the extra). The runner records the line as
    that source's failure and converts the other sources; any other exception counts as a bug
    in the reader and fails the source with its type and message.

    Registering: built-in converters are listed in :data:`converters.registry.BUILTIN`. Another
    package registers one with an entry point in the ``raydata.converters`` group naming a
    zero-argument callable that returns the converter (tried after the built-ins)::

        [project.entry-points."raydata.converters"]
        myformat = "my_package.converter:MyConverter"

    Example (a converter of made-up ``*.still`` files, written to an in-memory store as the
    runner would):

    >>> import numpy as np
    >>> from raydata.store import CameraFrames, CameraInfo, StoreReader, StoreWriter
    >>> class Still:
    ...     name, description = "still", "example: ten grey frames per *.still file"
    ...     def claims(self, path):
    ...         return Path(path).suffix == ".still"
    ...     def sources(self, path, options):
    ...         return [Source(str(Path(path).resolve()), Path(path), self.name)]
    ...     def convert(self, source, options):  # a real converter reads source.path here
    ...         rgb = np.full((10, 32, 32, 3), 128, np.uint8)
    ...         frames = Frames(timestamp=np.arange(10) * 50_000_000, action=np.zeros((10, 2)),
    ...                         cameras={"front": CameraFrames(rgb)})
    ...         return Episode(source.id, frames, {"front": CameraInfo(height=32, width=32)}, task="look")
    ...     def inspect(self, path):
    ...         return {"format": "still"}
    >>> still, options = Still(), ConvertOptions()
    >>> isinstance(still, Converter), still.claims(Path("take1.still"))
    (True, True)
    >>> [source] = still.sources(Path("take1.still"), options)
    >>> with StoreWriter("memory://converter-docstring.zarr", fps=20) as writer:
    ...     episode_index = writer.append_episode(still.convert(source, options))
    >>> StoreReader("memory://converter-docstring.zarr").num_frames
    10
    """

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
