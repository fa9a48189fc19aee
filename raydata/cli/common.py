"""Shared CLI helpers: consoles, JSON output, progress bars, size, name-list and count parsing."""

from __future__ import annotations

import errno
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from raydata.jsonutil import dumps
from raydata.sim.options import PerturbRanges

# markup=False: what raydata prints is mostly user text (paths, task names, table.md lines with
# [brackets]) that rich would eat as markup; a styled line passes markup=True and escapes its parts.
console = Console(soft_wrap=True, markup=False)
console_err = Console(stderr=True, soft_wrap=True, markup=False)

#: Width of output that is not a terminal (a pipe, a CI log): wide enough that no table cuts a path.
UNLIMITED_WIDTH = 100_000


def fit_consoles() -> None:
    """Size both consoles for the output at hand, when a command starts.

    A terminal keeps its width (``COLUMNS`` overrides it, as for rich); a pipe or a file gets no
    limit, so tables print whole names (a log must name a failed file) instead of rich's 80 columns.
    """
    columns = os.environ.get("COLUMNS", "")
    for c in (console, console_err):
        c.width = (int(columns) if columns.isdigit() and int(columns) > 0
                   else None if c.is_terminal else UNLIMITED_WIDTH)  # type: ignore[assignment]


def print_json(data: Any) -> None:
    click.echo(dumps(data))


def progress_bar(transient: bool = False) -> Progress:
    """A rich progress bar on stderr, so ``--json`` output on stdout stays clean."""
    return Progress(
        TextColumn("{task.description}", style="bold", markup=False), BarColumn(), MofNCompleteColumn(),
        TimeElapsedColumn(), TimeRemainingColumn(), console=console_err, transient=transient,
    )


#: option name -> (PerturbRanges field, largest value, unit)
_PERTURB_OPTIONS = {"azimuth": ("azimuth_deg", 180.0, "degrees"), "elevation": ("elevation_deg", 89.0, "degrees"),
                    "distance": ("distance_frac", 0.99, "fraction of the distance")}


def perturb_range_options(command: Any) -> Any:
    """``--azimuth --elevation --distance``: the half-ranges of the camera perturbation, one definition for all CLIs."""
    defaults = PerturbRanges()
    for name, (attr, top, unit) in reversed(list(_PERTURB_OPTIONS.items())):
        command = click.option(f"--{name}", type=click.FloatRange(0.0, top), default=getattr(defaults, attr),
                               show_default=True, help=f"Camera perturbation {name} half-range ({unit}).")(command)
    return command


class ImageCodecChoice(click.Choice[str]):
    """``click.Choice`` of the image codec table's names, read when used (a codec registered after the
    CLI is imported, or a plugin's, is a choice too)."""

    def __init__(self) -> None:
        super().__init__(())

    @property
    def choices(self) -> tuple[str, ...]:
        from raydata.store.codec_registry import image_codec_names

        return image_codec_names()

    @choices.setter
    def choices(self, value: Any) -> None:
        pass  # click.Choice.__init__ sets it; the table is the authority


class LazyHelpOption(click.Option):
    """An option whose help is written when shown, by ``help_fn()``: help that lists a registry
    (image codecs, encoders) then names what was registered after import, and costs nothing otherwise."""

    def __init__(self, *args: Any, help_fn: Callable[[], str], **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.help_fn = help_fn

    def get_help_record(self, ctx: click.Context) -> tuple[str, str] | None:
        self.help = self.help_fn()
        return super().get_help_record(ctx)


def _image_codec_help() -> str:
    from raydata.store.codec_registry import image_codec_specs

    codecs = ", ".join(spec.help_phrase() for spec in image_codec_specs())
    return f"Store codec of camera images: {codecs}. See docs/format.md."


def image_codec_options(default: str = "jpeg", with_camera_codecs: bool = True) -> Any:
    """``--image-codec --jpeg-quality --avif-quality [--camera-codec]``: the store codec of camera images, for
    every writing CLI."""
    from raydata.store.codecs import DEFAULT_AVIF_QUALITY, DEFAULT_JPEG_QUALITY

    def add(command: Any) -> Any:
        if with_camera_codecs:
            command = click.option("--camera-codec", "camera_codecs", multiple=True, metavar="CAM=CODEC",
                                   callback=_camera_codecs,
                                   help="Another codec for one camera (repeatable), e.g. wrist=png.")(command)
        command = click.option("--avif-quality", type=click.IntRange(0, 100), default=DEFAULT_AVIF_QUALITY,
                               show_default=True, help="AVIF quality (0..100) of --image-codec avif.")(command)
        command = click.option("--jpeg-quality", type=click.IntRange(1, 100), default=DEFAULT_JPEG_QUALITY,
                               show_default=True, help="JPEG quality of --image-codec jpeg.")(command)
        return click.option("--image-codec", cls=LazyHelpOption, help_fn=_image_codec_help, type=ImageCodecChoice(),
                            default=default, show_default=True)(command)
    return add


def camera_pairs(values: tuple[str, ...], metavar: str, check: Any = None) -> dict[str, str] | None:
    """Repeated ``CAM=VALUE`` options -> ``{cam: value}`` (``None`` if none); each camera once.

    ``check(value)`` returns why a value is wrong, or ``None``; every problem is a usage error naming the option value.
    """
    out: dict[str, str] = {}
    for raw in values:
        cam, sep, value = (part.strip() for part in raw.partition("="))
        problem = check(value) if check is not None and sep and cam and value else None
        if not sep or not cam or not value or problem:
            raise click.BadParameter(f"{raw!r}: expected {metavar}" + (f" ({problem})" if problem else ""))
        if cam in out:
            raise click.BadParameter(f"{raw!r}: camera {cam} given twice")
        out[cam] = value
    return out or None


def _camera_codecs(ctx: click.Context, param: click.Parameter, values: tuple[str, ...]) -> dict[str, str] | None:
    from raydata.store.codec_registry import image_codec_names

    names = image_codec_names()
    return camera_pairs(values, f"CAM=CODEC with CODEC one of {', '.join(names)}",
                        lambda codec: None if codec in names else f"unknown codec {codec!r}")


def camera_files(ctx: click.Context, param: click.Parameter, values: tuple[str, ...]) -> dict[str, Path] | None:
    """Click callback of a repeatable ``CAM=FILE`` option (``--calibration``): ``{cam: Path}``, or ``None``."""
    pairs = camera_pairs(values, "CAM=FILE")
    return {cam: Path(path) for cam, path in pairs.items()} if pairs else None


def perturb_ranges(azimuth: float, elevation: float, distance: float) -> PerturbRanges:
    """The :class:`PerturbRanges` of the ``--azimuth --elevation --distance`` values."""
    return PerturbRanges(azimuth_deg=azimuth, elevation_deg=elevation, distance_frac=distance)


def parse_size(value: str | None) -> tuple[int, int] | None:
    """``"256x256"`` or ``"240x320"`` (height x width) -> ``(H, W)``; one number means square."""
    if value is None:
        return None
    parts = value.lower().replace(",", "x").split("x")
    try:
        nums = [int(p) for p in parts]
    except ValueError:
        raise click.BadParameter(f"{value!r}: expected HxW, e.g. 256x256") from None
    if len(nums) == 1:
        nums *= 2
    if len(nums) != 2 or min(nums) <= 0:
        raise click.BadParameter(f"{value!r}: expected HxW with positive numbers, e.g. 256x256")
    return nums[0], nums[1]


class NameList(click.ParamType):
    """``"agentview,sideview"`` -> ``["agentview", "sideview"]``: every comma-separated option of every command.

    Each name must be non-empty and listed once. With ``multiple=True, callback=joined_names`` the
    option is also repeatable and the command gets one list (``--camera a --camera b,c``).
    """

    name = "NAME[,NAME...]"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> list[str]:
        if isinstance(value, list):
            return value
        names = [n.strip() for n in str(value).split(",")]
        if not all(names):
            self.fail(f"{value!r}: empty name in the comma-separated list", param, ctx)
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            self.fail(f"{value!r}: {', '.join(twice)} listed twice", param, ctx)
        return names


#: The one comma-list parameter type (``type=NAMES``).
NAMES = NameList()


def joined_names(ctx: click.Context, param: click.Parameter, values: tuple[list[str], ...]) -> list[str] | None:
    """Click callback of a repeatable ``NAMES`` option: the repeats joined into one list; ``None`` if not given."""
    if not values:
        return None
    joined = [n for v in values for n in v]
    twice = sorted({n for n in joined if joined.count(n) > 1})
    if twice:
        raise click.BadParameter(f"{', '.join(twice)} listed twice", ctx, param)
    return joined


#: A positive count: ``--episodes``, ``--workers``, ``--patch-size``, ``--stride``.
POSITIVE = click.IntRange(min=1)
#: Every --seed: numpy seeds (and robosuite's global np.random.seed([seed, k])) take 0 .. 2**32 - 1.
SEED = click.IntRange(0, 2**32 - 1)


class PositiveFloat(click.ParamType):
    """A finite number above zero (a length in metres, a pixel threshold); rejects nan and inf."""

    name = "FLOAT>0"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> float:
        try:
            number = float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not a number", param, ctx)
        if not math.isfinite(number) or number <= 0:
            self.fail(f"{value!r}: must be a finite number above 0", param, ctx)
        return number


#: ``--spacing``, ``--marker``, ``--max-rms``: lengths and thresholds (FloatRange lets nan through).
LENGTH = PositiveFloat()


def storage_options_option(command: Any) -> Any:
    """``--storage-option KEY=VALUE`` (repeatable) -> the ``storage_options`` parameter, a dict for fsspec."""

    def parse(ctx: click.Context, param: click.Parameter, value: tuple[str, ...]) -> dict[str, Any]:
        from raydata.errors import StoreError
        from raydata.store.group import parse_storage_options

        try:
            return parse_storage_options(value)
        except StoreError as exc:
            raise click.BadParameter(str(exc)) from None

    return click.option(
        "--storage-option", "storage_options", multiple=True, callback=parse, metavar="KEY=VALUE",
        help="fsspec option for s3:// (or other URL) stores, repeatable; values are JSON when they parse, "
             "e.g. endpoint_url=http://127.0.0.1:9000, key=..., secret=..., anon=true. "
             "Default: the AWS_* environment variables.")(command)


#: errno values of a write the machine refused: a full disk, a file size limit, a quota, no
#: permission, a read-only file system. The user's environment, not a bug: one line, not a traceback.
WRITE_REFUSED = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EACCES, errno.EPERM, errno.EROFS)
_TARGET = "raydata.writes_to"


def writes_to(path: str | os.PathLike[str]) -> None:
    """Record what the running command writes (its ``-o``, or the store it rewrites), so that a refused
    write whose error names no file (a zarr chunk, an encoder's buffer) is still reported against it."""
    ctx = click.get_current_context(silent=True)
    if ctx is not None:
        ctx.meta[_TARGET] = str(path)


def os_error_line(exc: BaseException, ctx: click.Context) -> str | None:
    """The one line for an :class:`OSError` the system raised (found along ``exc``'s causes), naming
    its file, else the path the command recorded with :func:`writes_to`; None for anything else."""
    seen: set[int] = set()
    found: BaseException | None = exc
    while found is not None and not isinstance(found, OSError) and id(found) not in seen:
        seen.add(id(found))
        found = found.__cause__ or found.__context__
    if not isinstance(found, OSError):
        return None
    refused = found.errno in WRITE_REFUSED
    if found is not exc and not refused:  # a bug while handling some OSError stays a traceback
        return None
    path = found.filename if found.filename is not None else ctx.meta.get(_TARGET) if refused else None
    if path is None:
        return None
    where = f"{path}" + (f" -> {found.filename2}" if found.filename2 else "")
    # h5py and pyarrow put pages of driver detail in strerror; the errno's own words are the line
    why = os.strerror(found.errno) if refused and found.errno is not None else found.strerror or type(found).__name__
    if found.errno in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT):
        why += " (disk full or file size limit reached; free space, or write elsewhere with -o)"
    elif refused:
        why += " (not writable here; write elsewhere with -o)"
    return f"{where}: cannot write: {why}" if refused else f"{where}: {why}"
