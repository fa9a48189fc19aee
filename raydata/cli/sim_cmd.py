"""``raydata sim collect`` (scripted-expert demos) and ``raydata demo`` (the built-in pipeline run)."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import click
from rich.markup import escape

from raydata.cli.common import (
    NAMES,
    POSITIVE,
    SEED,
    console,
    image_codec_options,
    parse_size,
    perturb_range_options,
    perturb_ranges,
    print_json,
    progress_bar,
    storage_options_option,
)
from raydata.errors import plural
from raydata.sim.options import DEFAULT_RENDER_SIZE, MAX_BASE_JITTER_M, MAX_PLACEMENT_RANGE_M
from raydata.store.output import DEFAULT_PATCH_SIZE

#: ``--size`` default of the simulator commands.
DEFAULT_SIZE_TEXT = f"{DEFAULT_RENDER_SIZE[0]}x{DEFAULT_RENDER_SIZE[1]}"


def _base_jitter(ctx: click.Context, param: click.Parameter, value: str | None) -> tuple[float, float] | None:
    """``--base-jitter X,Y`` (metres) -> ``(X, Y)``; checked against the same bounds as ``SceneVariation``."""
    if value is None:
        return None
    try:
        parts = tuple(float(p) for p in value.split(","))
    except ValueError:
        raise click.BadParameter(f"{value!r} is not X,Y in metres (e.g. 0.15,0.05)", ctx, param) from None
    if len(parts) != 2 or not all(math.isfinite(p) and 0.0 <= p <= MAX_BASE_JITTER_M for p in parts):
        raise click.BadParameter(f"{value!r}: give two half-ranges X,Y in [0, {MAX_BASE_JITTER_M:g}] m "
                                 "(e.g. 0.15,0.05)", ctx, param)
    return parts[0], parts[1]


def store_output(size: str, patch_size: int, image_codec: str, jpeg_quality: int, avif_quality: int,
                 camera_codecs: dict[str, str] | None) -> Any:
    """The :class:`raydata.store.output.StoreOutput` of ``--size --patch-size --image-codec --jpeg-quality
    --avif-quality --camera-codec``."""
    from raydata.store.output import StoreOutput

    return StoreOutput(size=parse_size(size) or DEFAULT_RENDER_SIZE, patch_size=patch_size, image_codec=image_codec,
                       jpeg_quality=jpeg_quality, avif_quality=avif_quality,
                       camera_codecs=tuple((camera_codecs or {}).items()))


def scene_variation(base_jitter: tuple[float, float] | None, placement_range: float | None) -> Any:
    """The :class:`SceneVariation` of ``--base-jitter --placement-range``; ``None`` when neither is given."""
    from raydata.sim.options import SceneVariation

    if base_jitter is None and placement_range is None:
        return None
    return SceneVariation(base_jitter_m=base_jitter or (0.0, 0.0), placement_range_m=placement_range)


@click.group()
def sim() -> None:
    """Simulated demonstrations (robosuite): scripted experts, camera perturbation."""


@sim.command()
@click.argument("task")
@click.option("--episodes", type=POSITIVE, default=10, show_default=True,
              help="Successful demos of this task and seed the store should hold (earlier runs' count).")
@click.option("-o", "--out", required=True,
              help="Output store (path or zarr URL); if it exists, collection resumes (attempts already done are "
                   "skipped).")
@click.option("--cameras", type=NAMES,
              help="Comma-separated MuJoCo camera names [default: agentview,sideview,robot0_eye_in_hand].")
@click.option("--size", default=DEFAULT_SIZE_TEXT, show_default=True, help="Rendered image size HxW.")
@click.option("--seed", type=SEED, default=0, show_default=True, help="Seed of placements and perturbations.")
@click.option("--hdf5", type=click.Path(dir_okay=False, path_type=Path),
              help="Also write robomimic-compatible HDF5 here (appended to; demos not in the store are dropped).")
@click.option("--perturb", is_flag=True,
              help="Orbit the static cameras per episode within --azimuth, --elevation, --distance.")
@perturb_range_options
@click.option("--base-jitter", callback=_base_jitter, metavar="X,Y",
              help="Offset the robot base per episode, uniform within +-X, +-Y metres (RoboCasa: 0.15,0.05); the "
                   "static cameras move with it and poses are stored in the scene-fixed 'table' frame.")
@click.option("--placement-range", type=click.FloatRange(0.0, MAX_PLACEMENT_RANGE_M, min_open=True), metavar="M",
              help="Place the objects uniformly within +-M metres in x and y [default: the task's, Lift +-0.03].")
@click.option("--patch-size", type=POSITIVE, default=DEFAULT_PATCH_SIZE, show_default=True, help="Ray-map patch size.")
@click.option("--max-attempts", type=POSITIVE,
              help="Give up after this many attempts, earlier runs' included [default: 3 x episodes].")
@storage_options_option
@image_codec_options()
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def collect(task: str, episodes: int, out: str, cameras: list[str] | None, size: str, seed: int, hdf5: Path | None,
            perturb: bool, azimuth: float, elevation: float, distance: float,
            base_jitter: tuple[float, float] | None, placement_range: float | None, patch_size: int,
            max_attempts: int | None, storage_options: dict, image_codec: str, jpeg_quality: int,
            avif_quality: int, camera_codecs: dict[str, str] | None, as_json: bool) -> None:
    """Run TASK's scripted expert (Lift, Stack, PickPlaceCan) and keep the successful demos.

    Resumable: rerun the same command after a crash or kill, or with a larger --episodes, and it
    collects only what is missing. --base-jitter and --placement-range vary the scene per episode
    (RoboCasa-style); --perturb then orbits the moved cameras. Prints the expert's success rate
    over all attempts of this task and seed (earlier runs included); exits 1 if the store holds
    fewer than --episodes of its demos.
    """
    from raydata.sim.collect import Attempt
    from raydata.sim.collect import collect as run_collect
    from raydata.sim.env import DEFAULT_CAMERAS
    from raydata.sim.options import collection_output
    from raydata.sim.tasks import get_task
    from raydata.store.group import check_reachable

    get_task(task)  # fail fast on an unknown task, before robosuite loads
    cameras = cameras or list(DEFAULT_CAMERAS)
    # and on a bad size or codec, or a --camera-codec for a camera not rendered
    output = collection_output(store_output(size, patch_size, image_codec, jpeg_quality, avif_quality, camera_codecs),
                               cameras)
    check_reachable(out, storage_options)  # and on a wrong endpoint, credentials or bucket
    with progress_bar() as bar:
        tid = bar.add_task(f"{task} demos", total=episodes)

        def on_start(already: int) -> None:
            bar.advance(tid, min(already, episodes))

        def on_attempt(a: Attempt) -> None:
            if a.success:
                bar.advance(tid)
            else:
                bar.console.print(f"[yellow]attempt {a.index} failed[/] after {a.steps} steps", markup=True,
                                  highlight=False)

        summary = run_collect(
            task, episodes, out, cameras=cameras, seed=seed, hdf5=hdf5,
            perturb=perturb_ranges(azimuth, elevation, distance) if perturb else None,
            max_attempts=max_attempts, on_attempt=on_attempt, on_start=on_start,
            storage_options=storage_options, output=output, scene=scene_variation(base_jitter, placement_range),
        )
    d = summary.to_dict()
    if as_json:
        print_json(d)
    else:
        console.print(f"{out}: {d['episodes']} demos of {task} seed {seed} ({d['already_stored']} already there, "
                      f"{d['collected']} new, {d['frames']} new frames); expert success rate "
                      f"{d['expert_success_rate']:.0%} "
                      f"over {d['attempts']} attempts (all runs)" + (f"; HDF5: {hdf5}" if hdf5 else ""))
        if d["hdf5_missing"]:
            console.print(f"[yellow]{escape(str(hdf5))} lacks {d['hdf5_missing']} of the store's demos "
                          "(collected without --hdf5, or the file was replaced)[/]", markup=True)
    sys.exit(0 if summary.stored >= episodes else 1)


@click.command()
@click.option("-o", "--out", "out_dir", default="raydata-demo", show_default=True,
              type=click.Path(file_okay=False, path_type=Path),
              help="Folder for demo.zarr, demo.hdf5 and contact_sheet.png.")
@click.option("--episodes", type=POSITIVE, default=2, show_default=True, help="Scripted Lift demos to collect.")
@click.option("--size", default=DEFAULT_SIZE_TEXT, show_default=True, help="Rendered image size HxW.")
@click.option("--seed", type=SEED, default=0, show_default=True)
@image_codec_options()
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def demo(out_dir: Path, episodes: int, size: str, seed: int, image_codec: str, jpeg_quality: int,
         avif_quality: int, camera_codecs: dict[str, str] | None, as_json: bool) -> None:
    """The whole pipeline, no data needed: scripted Lift demos (agentview, sideview, eye-in-hand) ->
    store with K, per-frame poses and rays -> validation -> summary and contact sheet PNG."""
    from raydata.sim.demo import run_demo

    with progress_bar() as bar:
        tid = bar.add_task("Lift demos", total=episodes)
        output = store_output(size, DEFAULT_PATCH_SIZE, image_codec, jpeg_quality, avif_quality, camera_codecs)
        result = run_demo(out_dir, episodes=episodes, output=output, seed=seed,
                          on_attempt=lambda a: bar.advance(tid) if a.success else None)
    s = result.summary
    if as_json:
        print_json({**s, "problems": result.problems, "contact_sheet": str(result.contact_sheet),
                    "seconds": result.seconds})
    else:
        console.print(f"[bold]raydata demo[/] ({result.seconds:.1f} s)", markup=True)
        console.print(f"  expert: {s['episodes']}/{s['attempts']} Lift attempts succeeded "
                      f"({s['expert_success_rate']:.0%})")
        console.print(f"  store:  {result.store}: {s['store_episodes']} episodes, {s['store_frames']} frames, "
                      f"{s['stored_mb']} MB")
        for cam, info in s["cameras"].items():
            console.print(f"          {cam}: {info['height']}x{info['width']}, {info['mount']}, rays "
                          f"{info['height'] // info['patch_size']}x{info['width'] // info['patch_size']}x6")
        console.print(f"  hdf5:   {result.hdf5} (robomimic layout; `raydata convert` re-renders it)")
        console.print("  validate: " + ("[green]valid[/]" if not result.problems
                                        else f"[red]{plural(len(result.problems), 'problem')}[/]"), markup=True)
        for p in result.problems:
            console.print(f"    {p}", highlight=False)
        console.print(f"  contact sheet: {result.contact_sheet}")
    sys.exit(1 if any(p.startswith("error") for p in result.problems) else 0)


COMMANDS = [sim, demo]
