"""``raydata convert`` and ``raydata inspect``: recordings and demo files in, stores out."""

from __future__ import annotations

import sys
from pathlib import Path

import click
from rich.markup import escape
from rich.progress import TaskID
from rich.table import Table

from converters import ConvertOptions, Source, converter_for
from raydata.cli.common import (
    NAMES,
    POSITIVE,
    SEED,
    camera_files,
    console,
    console_err,
    image_codec_options,
    parse_size,
    perturb_range_options,
    perturb_ranges,
    print_json,
    progress_bar,
    storage_options_option,
)
from raydata.convert import DEFAULT_RETRIES, ExecutorOptions, SourceResult, plan_sources
from raydata.convert import convert as run_convert
from raydata.errors import ConversionError, StoreInputError, one_line, plural
from raydata.store.group import check_reachable
from raydata.store.output import DEFAULT_PATCH_SIZE, StoreOutput


@click.command()
@click.argument("paths", nargs=-1, required=True)
@click.option("-o", "--out", required=True,
              help="Output store, or dataset folder/prefix with --executor/--workers (path or fsspec URL).")
@click.option("--recipe", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="Recipe YAML (see docs/convert.md).")
@click.option("--fps", type=click.FloatRange(min=0, min_open=True),
              help="Frame clock in Hz (default: the source's / reference camera's).")
@click.option("--size", help="Stored image size HxW, e.g. 256x256 (centre crop + resize, K updated).")
@click.option("--patch-size", type=POSITIVE, default=DEFAULT_PATCH_SIZE, show_default=True, help="Ray-map patch size.")
@click.option("--world-frame", help="World frame for extrinsics (default: the TF root / robot base).")
@click.option("--task", help="Language instruction stored with every episode.")
@click.option("--cameras", type=NAMES, help="Comma-separated camera names to store (default: all detected).")
@click.option("--calibration", "calibration", multiple=True, metavar="CAM=FILE", callback=camera_files,
              help="LeRobot input: K, distortion and pose of camera CAM (the name after observation.images.) from a "
                   "calibration file (ROS, Kalibr, OpenCV, easy_handeye, DROID or raydata YAML), repeatable; it "
                   "replaces the dataset's camera_intrinsics/extrinsics columns. See docs/convert.md.")
@click.option("--workers", type=POSITIVE, default=1, show_default=True,
              help="Parallel shard writers (more than 1: the output is a dataset of shards).")
@click.option("--executor", type=click.Choice(["process", "ray"]), default=None,
              help="Write a dataset of shards with local processes or Ray tasks (default: one store, serially; "
                   "process with --workers > 1).")
@click.option("--address", "--ray-address", "ray_address",
              help="Ray cluster for --executor ray (auto, HOST:PORT, ray://HOST:10001; default: RAY_ADDRESS or a local "
                   "one).")
@click.option("--shard-episodes", type=POSITIVE, default=None,
              help="Sources per shard of a dataset (default: about 4 shards per worker, at most 64).")
@click.option("--retries", type=click.IntRange(min=0), default=DEFAULT_RETRIES, show_default=True,
              help="Tries again for a shard task whose worker died or failed.")
@click.option("--perturb", is_flag=True, help="Simulator demos: re-render with perturbed static cameras (a Variant).")
@perturb_range_options
@click.option("--seed", type=SEED, default=0, show_default=True, help="--perturb seed (demo N draws from (seed, N)).")
@image_codec_options()
@storage_options_option
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def convert(paths: tuple[str, ...], out: str, recipe: Path | None, fps: float | None, size: str | None,
            patch_size: int, world_frame: str | None, task: str | None, cameras: list[str] | None,
            calibration: dict[str, Path] | None, workers: int,
            executor: str | None, ray_address: str | None, shard_episodes: int | None, retries: int, perturb: bool,
            azimuth: float, elevation: float,
            distance: float, seed: int, image_codec: str, jpeg_quality: int, avif_quality: int,
            camera_codecs: dict[str, str] | None, storage_options: dict, as_json: bool) -> None:
    """Convert recordings (MCAP, ROS 1/2 bags, robosuite/robomimic HDF5, LeRobot datasets) in PATHS into a store.

    With --workers N or --executor process|ray, parallel shard writers make a dataset of shards
    (docs/convert.md). PATHS may also be s3:// (fsspec) URLs of .mcap/.bag files. Sources
    already converted are skipped, so rerunning after a failure or a kill resumes. A source that
    fails is reported and the others still convert; the exit status is 1 if any failed.
    """
    from converters.lerobot import LeRobotOptions
    from converters.robosuite import RobosuiteOptions
    from converters.ros.options import RosOptions
    from raydata.sim.options import PerturbRequest

    try:
        output = StoreOutput(size=parse_size(size), patch_size=patch_size, image_codec=image_codec,
                             jpeg_quality=jpeg_quality, avif_quality=avif_quality,
                             camera_codecs=tuple((camera_codecs or {}).items()))
    except StoreInputError as exc:
        raise ConversionError(str(exc)) from None
    formats = (RosOptions(recipe=recipe), LeRobotOptions(calibration=calibration),
               RobosuiteOptions(perturbation=PerturbRequest(perturb_ranges(azimuth, elevation, distance), seed)
                                if perturb else None))
    options = ConvertOptions(output=output, fps=fps, task=task, world_frame=world_frame, cameras=cameras,
                             formats=formats)
    run = ExecutorOptions(executor, workers, shard_episodes, retries, ray_address)
    check_reachable(out, storage_options)  # a wrong endpoint, credentials or bucket: one line, before any input is read
    with progress_bar() as bar:
        # Listing can take a pass over split recordings: the bar spins until the count is known.
        sources_bar = bar.add_task("sources", total=None)
        plan = plan_sources(paths, options, storage_options)
        bar.update(sources_bar, total=len(plan))
        recording_bars: dict[str, TaskID] = {}  # the recordings being appended now: one bar each

        def on_frames(source: Source, frames: int, total: int | None) -> None:
            if source.id not in recording_bars:
                # Ids are paths, "#episode_<k>" for a stretch of a split recording: the name shows both.
                recording_bars[source.id] = bar.add_task(Path(source.id).name, total=total)
            bar.update(recording_bars[source.id], completed=frames)

        def on_source(result: SourceResult) -> None:
            bar.advance(sources_bar)
            if result.source.id in recording_bars:
                bar.remove_task(recording_bars.pop(result.source.id))
            if result.status == "failed":
                bar.console.print(f"[red]failed[/] {escape(_without_path(result))}", markup=True, highlight=False)
            # skipped_state: topics the auto-detection dropped, said here and not only in --json
            for warning in [*result.report.get("warnings", ()), *result.report.get("skipped_state", ())]:
                bar.console.print(f"[yellow]warning[/] {escape(result.source.id)}: {escape(str(warning))}",
                                  markup=True, highlight=False)

        summary = run_convert(plan, out, options, executor=run, on_source=on_source, on_frames=on_frames,
                              storage_options=storage_options)
    d = summary.to_dict()
    # --camera-codec is matched against camera names only as episodes are written: one that no
    # converted recording has (a typo) changed nothing, which the user should hear about.
    seen = {cam for s in d["sources"] if s["status"] == "converted" for cam in (s.get("calibration") or {})}
    unused = sorted(set(camera_codecs or {}) - seen) if d["converted"] else []
    if unused:
        d.setdefault("warnings", []).append(f"--camera-codec {unused[0]}: no converted recording has a camera "
                                            f"{unused[0]!r} (cameras: {', '.join(sorted(seen))}); it was not used")
        console_err.print(f"[yellow]warning[/] {escape(d['warnings'][-1])}", markup=True, highlight=False)
    if as_json:
        print_json(d)
    else:
        table = Table("source", "status", "frames", "dropped", "cameras / calibration")
        # A narrow terminal folds a long path over lines rather than cutting it: a failure stays named.
        table.columns[0].overflow = "fold"
        for s in d["sources"]:
            calib = s.get("calibration") or {}
            table.add_row(s["id"], s["status"], str(s["frames"]), str(s.get("dropped_frames", "")),
                          ", ".join(f"{k}: {v}" for k, v in calib.items()))
        console.print(table)
        where = f" in {plural(d['shards'], 'shard')}" if "shards" in d else ""
        console.print(f"{out}: {d['converted']} converted, {d['skipped']} skipped (already in store), "
                      f"{d['failed']} failed, {plural(d['frames'], 'frame')} written{where}", highlight=False)
    sys.exit(1 if summary.failed else 0)


@click.command()
# No `exists=True`: click calls a symlink loop "does not exist"; converter_for checks the path and says
# what is wrong with it in one line (missing, symlink loop, FIFO, device).
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON.")
def inspect(path: Path, as_json: bool) -> None:
    """Topics, cameras, TF tree and a suggested recipe for a recording or demo file."""
    described = converter_for(path).inspect(path)
    if as_json:
        print_json(described)
        return
    import yaml

    from raydata.jsonutil import plain

    recipe = described.pop("suggested_recipe", None)
    # YAML, not a Python repr: the summary reads as a document and the recipe can be pasted as is.
    click.echo(yaml.safe_dump(plain(described), sort_keys=False, allow_unicode=True, default_flow_style=None,
                              width=100),
               nl=False)
    if recipe:
        click.echo("\n# Suggested recipe: save the lines below as recipe.yaml, edit, and pass --recipe recipe.yaml")
        click.echo(recipe, nl=False)


def _without_path(result: SourceResult) -> str:
    """``<source id>: <error>``, the error's own leading path removed (errors name their file, and the
    id is that file: the line would say it twice)."""
    error, source = one_line(result.error or "failed"), result.source
    for prefix in dict.fromkeys((source.id, str(source.path), str(Path(source.path).absolute()))):
        if error.startswith(prefix + ": "):
            error = error[len(prefix) + 2:]
            break
    return f"{source.id}: {error}"


COMMANDS = [convert, inspect]
