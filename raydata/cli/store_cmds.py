"""``raydata info``, ``raydata validate`` and ``raydata rays``: looking after existing stores."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable, Mapping
from typing import Any

import click
from rich import box
from rich.table import Table
from rich.text import Text

from raydata.cli.common import (
    NAMES,
    console,
    joined_names,
    print_json,
    progress_bar,
    storage_options_option,
    writes_to,
)
from raydata.dataset import is_dataset, open_store, recompute_dataset_rays, validate_any, writable_shards
from raydata.errors import StoreError, plural
from raydata.store import format as fmt
from raydata.store.spec import StoreInfo
from raydata.store.validate import QUICK_UNITS


def describe_store(url: str, storage_options: dict[str, Any] | None = None) -> dict[str, Any]:
    """What ``raydata info`` shows, as plain data. A damaged part is left out (None) and named, one
    line each, under ``"damaged"``: a damaged store is described as far as it can be read."""
    r = open_store(url, storage_options)
    damaged: list[str] = []

    def safe(read: Callable[[], Any], default: Any = None) -> Any:
        try:
            return read()
        except (StoreError, KeyError, TypeError, ValueError) as exc:  # attrs or arrays another tool broke
            damaged.append(str(exc).removeprefix(f"{url}: ").removesuffix("; run `raydata validate`"))
            return default

    lengths = r.episode_ends - r.episode_starts
    state_keys = safe(lambda: r.state_keys, [])
    for path in (fmt.TIMESTAMP, fmt.ACTION, fmt.EPISODE_TASK, fmt.EPISODE_SOURCE, *map(fmt.state_array, state_keys)):
        if r.has_array(path):  # opening reads only the metadata; a damaged zarr.json is worth a line
            safe(functools.partial(r.array, path))
    cams = {}
    def shape_of(path: str) -> list[int]:
        return list(r.array(path).shape[1:])

    def stored_bytes(path: str) -> int:
        return int(r.array(path).nbytes_stored())

    for cam, c in r.cameras.items():
        ray_path = fmt.camera_array(cam, "rays")
        ray_shape = safe(functools.partial(shape_of, ray_path)) if r.has_array(ray_path) else None
        cams[cam] = {**c.describe(), "rays": ray_shape,
                     "rgb_bytes": safe(functools.partial(stored_bytes, fmt.camera_array(cam, "rgb")))}
        # per committed frame, and against the decoded pixels (H x W x 3 bytes)
        stored, n = cams[cam]["rgb_bytes"], r.num_frames
        pixels = c.height * c.width * 3
        cams[cam]["rgb_bytes_per_frame"] = round(stored / n, 1) if stored is not None and n else None
        cams[cam]["compression_ratio"] = round(pixels * n / stored, 2) if stored and n and pixels else None
    action_info, state_info = r.info.action, r.info.state
    action: dict[str, Any] = action_info if isinstance(action_info, dict) else {}
    state: dict[str, Any] = state_info if isinstance(state_info, dict) else {}
    state = {k: v for k, v in state.items() if isinstance(v, dict)}
    return {
        "store": url,
        "shards": getattr(r, "num_shards", None),  # a dataset of shards (docs/format.md), else None
        "format": f"{fmt.FORMAT_NAME} v{r.info.version}",
        "episodes": r.num_episodes,
        "frames": r.num_frames,
        "episode_length": {"min": int(lengths.min()), "mean": float(lengths.mean()),
                           "max": int(lengths.max())} if r.num_episodes else None,
        "fps": r.fps,
        "world_frame": r.info.world_frame,
        "world_frame_fixed_to": _world_frame_fixed_to(r.info),
        "tasks": r.tasks,
        "action_dim": action.get("dim"),
        "action_names": action.get("names"),
        "state": {k: v.get("dim") for k, v in state.items()},
        "state_names": {k: v["names"] for k, v in state.items() if v.get("names")},
        "cameras": cams,
        "task_embedding": r.has_array(fmt.TASK_EMBEDDING),
        "bytes_stored": safe(r.nbytes_stored),
        "source": r.info.source,
        "damaged": damaged,
    }


def _world_frame_fixed_to(info: StoreInfo) -> str | None:
    """What the world frame (of every ``cam_from_world`` and ray) is fixed to, where the store says:
    ``"scene"`` for simulator stores whose robot base moved per episode, ``"robot base"`` for other
    simulator stores (robot0_base), else ``None`` (not recorded)."""
    raw = info.source
    source: Mapping[str, Any] = raw if isinstance(raw, Mapping) else {}
    scene = source.get("scene_variation")
    if isinstance(scene, dict) and isinstance(scene.get("world_frame_fixed_to"), str):
        return str(scene["world_frame_fixed_to"])
    if source.get("simulator") == "robosuite" and info.world_frame == "robot0_base":
        return "robot base"
    return None


def _listing(label: str, items: list[Any], width: int) -> str:
    """``label: a, b, c`` cut to ``width`` columns with a count of what did not fit (--json has all)."""
    text = f"{label}: " + ", ".join(map(str, items))
    if len(text) <= width:
        return text
    shown: list[str] = []
    for item in map(str, items):
        more = f", … (+{len(items) - len(shown) - 1})"
        if len(f"{label}: " + ", ".join([*shown, item])) + len(more) > width:
            break
        shown.append(item)
    return f"{label}: " + ", ".join(shown) + f", … (+{len(items) - len(shown)})"


_LENS = {"rational_polynomial": "rational", "equidistant": "fisheye"}  # short names for the table


def _calibration(c: dict[str, Any]) -> Text:
    label = c["calibration_status"]  # CameraMeta.calibration_label: the one wording of info, --json, convert, sheet
    return Text(label, style="yellow" if label.startswith("uncalibrated") else "")


@click.command()
@click.argument("store")
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON.")
@storage_options_option
def info(store: str, as_json: bool, storage_options: dict[str, Any]) -> None:
    """Episodes, frames, cameras, calibration provenance and sizes of STORE."""
    d = describe_store(store, storage_options)
    if as_json:
        print_json(d)
        return
    width = max(40, console.width)
    size = f"{d['bytes_stored'] / 1e6:.1f} MB stored" if d["bytes_stored"] is not None else "size unknown"
    fps = f"fps {d['fps']:g}" if isinstance(d["fps"], (int, float)) else "fps irregular (timestamps only)"
    world = f"world frame {d['world_frame']}" if d["world_frame"] else "world frame not set"
    if d["world_frame_fixed_to"]:
        world += f" (poses and rays; fixed to the {d['world_frame_fixed_to']})"
    console.print(Text(d["store"], style="bold") + (f" (dataset of {plural(d['shards'], 'shard')})"
                                                    if d["shards"] else ""), highlight=False)
    console.print(f"{d['format']} · {plural(d['episodes'], 'episode')} · {plural(d['frames'], 'frame')} · {size}",
                  highlight=False)
    console.print(f"{fps} · {world}", highlight=False)
    if d["episode_length"]:
        el = d["episode_length"]
        console.print(f"episode length {el['min']} / {el['mean']:.1f} / {el['max']} frames (min / mean / max)")
    # An episode converted without --task has the empty task: say so rather than print nothing.
    tasks = [task if task else "(empty: no --task given)" for task in d["tasks"]]
    console.print(_listing(f"tasks ({len(tasks)})", tasks, width), highlight=False, markup=False)
    console.print(_listing(f"action ({d['action_dim']})", d["action_names"] or ["unnamed"], width),
                  highlight=False, markup=False)
    for key, dim in sorted(d["state"].items()):
        console.print(_listing(f"state {key} ({dim})", d["state_names"].get(key) or ["unnamed"], width),
                      highlight=False, markup=False)
    # Six short columns fit 80 columns; per-camera MB and the compression ratio are in --json.
    table = Table("camera", "HxW/patch", "lens", "calibration", "mount", "rgb/frame", box=box.SIMPLE_HEAD,
                  pad_edge=False, show_edge=False)
    for cam, c in d["cameras"].items():
        per_frame = f"{c['rgb_bytes_per_frame'] / 1e3:.1f} kB" if c["rgb_bytes_per_frame"] is not None else "?"
        table.add_row(cam, f"{c['height']}x{c['width']}/{c['patch_size']}",
                      _LENS.get(c["distortion_model"], c["distortion_model"]), _calibration(c), str(c["mount"] or "-"),
                      f"{c['image_codec']}{c['jpeg_quality'] or c['avif_quality'] or ''} {per_frame}")  # jpeg90 12.3 kB
    # Names and `jpeg90 4.0 kB` stay on one line each; the lens and mount columns give way first.
    for column in (0, 3, 5):
        table.columns[column].no_wrap = True
    console.print(table)
    if d["damaged"]:
        more = f" (and {len(d['damaged']) - 1} more)" if len(d["damaged"]) > 1 else ""
        console.print(Text("damaged:", style="bold red") + f" {d['damaged'][0]}{more}; run `raydata validate`",
                      highlight=False)


@click.command()
@click.argument("store")
@click.option("--no-rays", is_flag=True, help="Skip recomputing ray maps (faster on huge stores).")
@click.option("--quick", is_flag=True,
              help=f"Read only {QUICK_UNITS} shards per image/ray array (all keys are still listed and all "
                   "low-dimensional arrays read); the default reads and checks every chunk.")
@click.option("--json", "as_json", is_flag=True, help="Print problems as JSON.")
@storage_options_option
def validate(store: str, no_rays: bool, quick: bool, as_json: bool, storage_options: dict[str, Any]) -> None:
    """Check STORE against format v1: every chunk present, decodable (checksums) and finite, and every
    contract of the format. One line per problem, exit 1 on any error."""
    with progress_bar(transient=True) as bar:
        tasks: dict[str, Any] = {}

        def progress(phase: str, advance: int, total: int) -> None:
            if phase not in tasks:
                tasks[phase] = bar.add_task({"chunks": "reading chunks", "rays": "comparing rays"}.get(phase, phase),
                                            total=total)
            if advance == 0:  # a phase starts again (the next camera, or the next shard of a dataset)
                bar.reset(tasks[phase], total=total)
            bar.update(tasks[phase], advance=advance)

        problems = validate_any(store, storage_options, check_rays=not no_rays, quick=quick, progress=progress)
    errors = [p for p in problems if p.severity == "error"]
    scope = f" (quick: up to {QUICK_UNITS} shards read per image/ray array)" if quick else ""
    if as_json:
        print_json({"store": store, "valid": not errors, "quick": quick,
                    "problems": [{"severity": p.severity, "where": p.where, "message": p.message} for p in problems]})
    else:
        for p in problems:
            click.echo(str(p), err=p.severity == "error")
        if errors:
            click.echo(f"{store}: {plural(len(errors), 'error')}{scope}", err=True)
        else:
            click.echo(f"{store}: valid" + (f" ({plural(len(problems), 'warning')})" if problems else "") + scope)
    sys.exit(1 if errors else 0)


@click.command()
@click.argument("store")
@click.option("--patch-size", "-p", type=click.IntRange(min=1), default=None,
              help="New patch size, dividing each camera's height and width (default: keep each camera's).")
@click.option("--cameras", "--camera", "cameras", type=NAMES, multiple=True, callback=joined_names,
              help="Only these cameras: comma-separated, like every command's --cameras (also repeatable).")
@click.option("--json", "as_json", is_flag=True, help="Print frames recomputed per camera as JSON.")
@storage_options_option
def rays(store: str, patch_size: int | None, cameras: list[str] | None, as_json: bool,
         storage_options: dict[str, Any]) -> None:
    """Recompute ray maps of STORE from its stored K and poses.

    Every argument is checked before anything is written. A local store changes in one atomic swap:
    killed at any moment, it holds the old rays or the new ones (see docs/format.md). A dataset's
    shards outside it, and its references to other stores (merge, filter), are refused, never written.
    """
    if is_dataset(store, storage_options):
        writable_shards(store, storage_options)  # before opening: the refusal, not the opt-in to read, is the answer
    reader = open_store(store, storage_options)
    names = cameras or [c for c, v in reader.cameras.items() if v.calibrated]
    if not names:
        # Exiting 0 here once looked like success while no ray was written.
        lacks = ", ".join(f"{c} (" + ", ".join(w for w, has in (("no K", v.has_intrinsics),
                                                              ("no pose", v.has_extrinsics)) if not has) + ")"
                          for c, v in reader.cameras.items()) or "none"
        raise StoreError(f"{store}: no camera has both K and a pose, so there are no rays to recompute (cameras: "
                         f"{lacks}); calibrate one first: raydata calibrate ... --store {store} --camera CAM")
    writes_to(store)
    with progress_bar() as bar:
        task = bar.add_task("rays", total=reader.num_frames * len(names))
        done = recompute_dataset_rays(store, names, patch_size, progress=lambda n: bar.advance(task, n),
                              storage_options=storage_options)
    if as_json:
        print_json({"store": store, "frames_recomputed": done})
        return
    for cam, n in done.items():
        console.print(f"{cam}: {plural(n, 'frame')} of rays recomputed", highlight=False)


COMMANDS = [info, validate, rays]
