"""``raydata convert`` and ``raydata inspect``: recordings and demo files in, stores out."""

from __future__ import annotations

import sys
from pathlib import Path

import click
from rich.progress import TaskID
from rich.table import Table

from converters import ConvertOptions, Source, converter_for
from raydata.cli.common import console, parse_size, perturb_range_options, print_json, progress_bar
from raydata.convert import SourceResult, convert as run_convert, plan_sources


@click.command()
@click.argument("paths", nargs=-1, required=True)
@click.option("-o", "--out", required=True, help="Output store (path or zarr/fsspec URL).")
@click.option("--recipe", type=click.Path(exists=True, dir_okay=False, path_type=Path), help="Recipe YAML (see docs/convert.md).")
@click.option("--fps", type=click.FloatRange(min=0, min_open=True), help="Frame clock in Hz (default: the source's / reference camera's).")
@click.option("--size", help="Stored image size HxW, e.g. 256x256 (centre crop + resize, K updated).")
@click.option("--patch-size", type=int, default=16, show_default=True, help="Ray-map patch size.")
@click.option("--world-frame", help="World frame for extrinsics (default: the TF root / robot base).")
@click.option("--task", help="Language instruction stored with every episode.")
@click.option("--cameras", help="Comma-separated camera names to store (default: all detected).")
@click.option("--workers", type=int, default=1, show_default=True, help="Parallel worker processes.")
@click.option("--executor", type=click.Choice(["process", "ray"]), default="process", show_default=True,
              help="Parallel engine: local processes, or a Ray cluster (--ray-address).")
@click.option("--ray-address", help="Ray cluster address for --executor ray (default: start a local one).")
@click.option("--perturb", is_flag=True, help="Simulator demos: re-render with perturbed static cameras (a Variant).")
@perturb_range_options
@click.option("--seed", type=int, default=0, show_default=True, help="--perturb seed (demo N draws from (seed, N)).")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def convert(paths: tuple[str, ...], out: str, recipe: Path | None, fps: float | None, size: str | None,
            patch_size: int, world_frame: str | None, task: str | None, cameras: str | None, workers: int,
            executor: str, ray_address: str | None, perturb: bool, azimuth: float, elevation: float,
            distance: float, seed: int, as_json: bool) -> None:
    """Convert recordings (MCAP, ROS 1/2 bags, robosuite/robomimic HDF5) in PATHS into a store.

    Sources already in the store are skipped, so rerunning after a failure resumes. A source that
    fails is reported and the others still convert; the exit status is 1 if any failed.
    """
    options = ConvertOptions(
        size=parse_size(size), patch_size=patch_size, fps=fps, task=task, world_frame=world_frame,
        cameras=[c.strip() for c in cameras.split(",")] if cameras else None, recipe=recipe,
        extra={**({"ray_address": ray_address} if ray_address else {}),
               **({"perturb": {"azimuth": azimuth, "elevation": elevation, "distance": distance, "seed": seed}}
                  if perturb else {})},
    )
    with progress_bar() as bar:
        # Listing can take a pass over split recordings: the bar spins until the count is known.
        sources_bar = bar.add_task("sources", total=None)
        plan = plan_sources(paths, options)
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
                bar.console.print(f"[red]failed[/] {result.source.id}: {result.error}", highlight=False)

        summary = run_convert(plan, out, options, workers=workers, executor=executor, on_source=on_source,
                              on_frames=on_frames)
    d = summary.to_dict()
    if as_json:
        print_json(d)
    else:
        table = Table("source", "status", "frames", "dropped", "cameras / calibration")
        for s in d["sources"]:
            calib = s.get("calibration") or {}
            table.add_row(s["id"], s["status"], str(s["frames"]), str(s.get("dropped_frames", "")),
                          ", ".join(f"{k}: {v}" for k, v in calib.items()))
        console.print(table)
        console.print(f"{out}: {d['converted']} converted, {d['skipped']} skipped (already in store), "
                      f"{d['failed']} failed, {d['frames']} frames written")
    sys.exit(1 if summary.failed else 0)


@click.command()
@click.argument("path", type=click.Path(exists=True, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON.")
def inspect(path: Path, as_json: bool) -> None:
    """Topics, cameras, TF tree and a suggested recipe for a recording or demo file."""
    described = converter_for(path).inspect(path)
    if as_json:
        print_json(described)
        return
    from rich.pretty import Pretty

    console.print(Pretty(described))


COMMANDS = [convert, inspect]
