"""The interface between format readers and raydata's conversion runner."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TypeVar, runtime_checkable

from raydata.errors import ConversionError, StoreInputError
from raydata.store import Episode, Frames, StoreLayout
from raydata.store.output import StoreOutput
from raydata.sync import fps_problem

F = TypeVar("F")


@dataclass(init=False)
class ConvertOptions:
    """Options of ``raydata convert``: the store output, what to take of each source, and each format's own.

    The options travel to worker processes, so every field is a plain picklable value, never a callback.

    Attributes:
        output: the stored images and rays (:class:`raydata.store.output.StoreOutput`: size, patch
            size, image codecs). Staging stores of parallel workers stay ``raw`` (lossless); only
            the output store encodes.
        fps: the frame clock in Hz (``None``: the source's or its reference camera's).
        task: the language instruction of every episode (``None``: the source's).
        world_frame: the frame poses are stored in (``None``: the converter's default).
        cameras: the cameras to store (``None``: all a source has).
        formats: options of single formats, one object per format, declared by its converter
            (:class:`converters.ros.options.RosOptions`, ``converters.robosuite.RobosuiteOptions``,
            :class:`converters.lerobot_options.LeRobotOptions`); a converter reads its own with
            :meth:`format_options`. An options object with a ``check(options)`` method is checked
            against the whole run when the options are made.

    Executor settings (Ray address, workers) are :class:`raydata.convert.ExecutorOptions`, not these.

    For callers written before :attr:`output` and :attr:`formats`, the keywords ``size``,
    ``patch_size``, ``image_codec``, ``jpeg_quality``, ``avif_quality``, ``camera_codecs`` (fields
    of the output) and ``recipe``, ``decode_threads`` (ROS) and ``calibration`` (LeRobot) are
    still accepted, and read back as attributes.
    """

    output: StoreOutput
    fps: float | None
    task: str | None
    world_frame: str | None
    cameras: list[str] | None
    formats: tuple[Any, ...]

    # The spelled-out output and format keywords are those of callers older than output/formats.
    def __init__(  # noqa: PLR0913
        self, *, output: StoreOutput | None = None, fps: float | None = None, task: str | None = None,
        world_frame: str | None = None, cameras: list[str] | None = None, formats: Iterable[Any] = (),
        size: tuple[int, int] | None = None, patch_size: int | None = None, image_codec: str | None = None,
        jpeg_quality: int | None = None, avif_quality: int | None = None,
        camera_codecs: Mapping[str, str] | None = None, recipe: Path | str | None = None,
        decode_threads: int | None = None, calibration: Mapping[str, Path | str] | None = None,
    ) -> None:
        spelled: dict[str, Any] = {
            k: v for k, v in (("size", size), ("patch_size", patch_size), ("image_codec", image_codec),
                              ("jpeg_quality", jpeg_quality), ("avif_quality", avif_quality),
                              ("camera_codecs", camera_codecs)) if v is not None}
        if output is not None and spelled:
            raise ConversionError(f"give the store output as output= or as {', '.join(spelled)}=, not both")
        try:
            self.output = output if output is not None else StoreOutput(**spelled)
        except StoreInputError as exc:
            raise ConversionError(str(exc)) from None
        if not isinstance(self.output, StoreOutput):
            raise ConversionError(f"output must be a StoreOutput, got {type(self.output).__name__}")
        self.fps, self.task, self.world_frame, self.cameras = fps, task, world_frame, cameras
        found = list(formats)
        if recipe is not None or decode_threads is not None:
            from converters.ros.options import DEFAULT_DECODE_THREADS, RosOptions

            threads = DEFAULT_DECODE_THREADS if decode_threads is None else decode_threads
            found.append(RosOptions(recipe=Path(recipe) if recipe is not None else None, decode_threads=threads))
        if calibration is not None:
            from converters.lerobot_options import LeRobotOptions

            found.append(LeRobotOptions(calibration=calibration))  # type: ignore[arg-type]  # LeRobotOptions makes them Paths
        self.formats = tuple(found)
        self._check()

    def _check(self) -> None:
        """Everything a run could get wrong before any source is read: one line, not one per worker."""
        kinds = [type(f) for f in self.formats]
        twice = next((k for k in kinds if kinds.count(k) > 1), None)
        if twice is not None:
            raise ConversionError(f"{twice.__name__} given twice; give each format's options once")
        # A codec for a camera --cameras leaves out would be ignored: a typo that silently keeps the default.
        unknown = self.output.unknown_cameras(self.cameras)
        if unknown:
            raise ConversionError(f"--camera-codec {unknown[0]}: not one of the cameras chosen with --cameras "
                                  f"({', '.join(self.cameras or [])})")
        # NaN, inf or 1e12 Hz would build an unallocatable clock.
        problem = fps_problem(self.fps) if self.fps is not None else None
        if problem:
            raise ConversionError(problem)
        for fmt in self.formats:
            check = getattr(fmt, "check", None)
            if callable(check):
                check(self)

    def format_options(self, kind: type[F]) -> F:
        """This run's options of one format: the ``kind`` object in :attr:`formats`, else ``kind()`` (its defaults)."""
        given = next((f for f in self.formats if isinstance(f, kind)), None)
        return kind() if given is None else given

    def store_layout(self) -> StoreLayout:
        """The output store's layout: the image codecs and shard length chosen here."""
        return StoreLayout.from_output(self.output)

    @property
    def size(self) -> tuple[int, int] | None:
        """``(height, width)`` of stored images, or ``None`` to keep each source's (:attr:`StoreOutput.size`)."""
        return self.output.size

    @property
    def patch_size(self) -> int:
        """The ray-map patch size (:attr:`StoreOutput.patch_size`)."""
        return self.output.patch_size

    @property
    def recipe(self) -> Path | None:
        """The ROS recipe file (:attr:`converters.ros.options.RosOptions.recipe`)."""
        from converters.ros.options import RosOptions

        return self.format_options(RosOptions).recipe

    @property
    def decode_threads(self) -> int:
        """Image decoding threads per ROS conversion (:attr:`converters.ros.options.RosOptions.decode_threads`)."""
        from converters.ros.options import RosOptions

        return self.format_options(RosOptions).decode_threads

    @property
    def calibration(self) -> dict[str, Path] | None:
        """LeRobot calibration files by camera (:attr:`converters.lerobot_options.LeRobotOptions.calibration`)."""
        from converters.lerobot_options import LeRobotOptions

        return self.format_options(LeRobotOptions).calibration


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

    A converter with options of its own declares them as a frozen dataclass beside it and reads
    them with :meth:`ConvertOptions.format_options` (callers pass them in
    :attr:`ConvertOptions.formats`).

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
