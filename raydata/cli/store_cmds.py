"""``raydata info``, ``raydata validate`` and ``raydata rays``: looking after existing stores."""

from __future__ import annotations

import sys
from typing import Any

import click
from rich.table import Table

from raydata.cli.common import console, print_json, progress_bar
from raydata.store import StoreReader, recompute_rays, validate_store
from raydata.store import format as fmt


def describe_store(url: str) -> dict[str, Any]:
    r = StoreReader(url)
    lengths = r.episode_ends - r.episode_starts
    cams = {}
    for cam, c in r.cameras.items():
        ray_shape = r.array(fmt.camera_array(cam, "rays")).shape[1:] if r.has_array(fmt.camera_array(cam, "rays")) else None
        cams[cam] = {
            "height": c["height"], "width": c["width"], "patch_size": c["patch_size"],
            "distortion_model": c.get("distortion_model", "none"), "calibrated": c["calibrated"],
            "has_intrinsics": c["has_intrinsics"], "has_extrinsics": c["has_extrinsics"],
            "rays": list(ray_shape) if ray_shape else None, "mount": c.get("mount"),
            "frame_id": c.get("frame_id"), "calibration": c.get("calibration") or {},
            "rgb_bytes": r.array(fmt.camera_array(cam, "rgb")).nbytes_stored(),
        }
    return {
        "store": url,
        "format": f"{r.info['format']} v{r.info['version']}",
        "episodes": r.num_episodes,
        "frames": r.num_frames,
        "episode_length": {"min": int(lengths.min()), "mean": float(lengths.mean()), "max": int(lengths.max())} if r.num_episodes else None,
        "fps": r.fps,
        "world_frame": r.info.get("world_frame"),
        "tasks": r.tasks,
        "action_dim": r.info.get("action", {}).get("dim"),
        "action_names": r.info.get("action", {}).get("names"),
        "state": {k: v.get("dim") for k, v in r.info.get("state", {}).items()},
        "cameras": cams,
        "task_embedding": r.has_array(fmt.TASK_EMBEDDING),
        "bytes_stored": r.nbytes_stored(),
        "source": r.info.get("source", {}),
    }


@click.command()
@click.argument("store")
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON.")
def info(store: str, as_json: bool) -> None:
    """Episodes, frames, cameras, calibration provenance and sizes of STORE."""
    d = describe_store(store)
    if as_json:
        print_json(d)
        return
    console.print(f"[bold]{d['store']}[/]  {d['format']}  {d['episodes']} episodes, {d['frames']} frames, "
                  f"fps {d['fps']}, world frame {d['world_frame']!r}, {d['bytes_stored'] / 1e6:.1f} MB stored")
    if d["episode_length"]:
        el = d["episode_length"]
        console.print(f"episode length min {el['min']} / mean {el['mean']:.1f} / max {el['max']} frames")
    console.print(f"tasks: {d['tasks']}")
    console.print(f"action dim {d['action_dim']}, state {d['state']}")
    table = Table("camera", "size (HxW)", "patch", "rays", "distortion", "calibration", "mount", "MB")
    for cam, c in d["cameras"].items():
        calib = c["calibration"]
        how = ", ".join(f"{k}={v}" for k, v in calib.items()) if calib else ("calibrated" if c["calibrated"] else "[yellow]uncalibrated[/]")
        table.add_row(cam, f"{c['height']}x{c['width']}", str(c["patch_size"]),
                      "x".join(map(str, c["rays"])) if c["rays"] else "-", c["distortion_model"], how,
                      str(c["mount"] or "-"), f"{c['rgb_bytes'] / 1e6:.1f}")
    console.print(table)


@click.command()
@click.argument("store")
@click.option("--no-rays", is_flag=True, help="Skip recomputing ray maps (faster on huge stores).")
@click.option("--json", "as_json", is_flag=True, help="Print problems as JSON.")
def validate(store: str, no_rays: bool, as_json: bool) -> None:
    """Check STORE against format v1; one line per problem, exit 1 on any error."""
    problems = validate_store(store, check_rays=not no_rays)
    errors = [p for p in problems if p.severity == "error"]
    if as_json:
        print_json({"store": store, "valid": not errors,
                    "problems": [{"severity": p.severity, "where": p.where, "message": p.message} for p in problems]})
    else:
        for p in problems:
            click.echo(str(p), err=p.severity == "error")
        if not errors:
            click.echo(f"{store}: valid" + (f" ({len(problems)} warnings)" if problems else ""))
    sys.exit(1 if errors else 0)


@click.command()
@click.argument("store")
@click.option("--patch-size", "-p", type=int, default=None, help="New patch size (default: keep each camera's).")
@click.option("--camera", "cameras", multiple=True, help="Only these cameras (repeatable).")
@click.option("--json", "as_json", is_flag=True, help="Print frames recomputed per camera as JSON.")
def rays(store: str, patch_size: int | None, cameras: tuple[str, ...], as_json: bool) -> None:
    """Recompute ray maps of STORE in place from its stored K and poses."""
    reader = StoreReader(store)
    names = list(cameras) or [c for c, v in reader.cameras.items() if v["calibrated"]]
    with progress_bar() as bar:
        task = bar.add_task("rays", total=reader.num_frames * len(names))
        done = recompute_rays(store, names, patch_size, progress=lambda n: bar.advance(task, n))
    if as_json:
        print_json({"store": store, "frames_recomputed": done})
        return
    for cam, n in done.items():
        console.print(f"{cam}: {n} frames of rays recomputed")


COMMANDS = [info, validate, rays]
