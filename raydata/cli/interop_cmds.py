"""``raydata export``, ``raydata sheet`` and ``raydata view``: stores out to other tools' formats and pictures."""

from __future__ import annotations

from pathlib import Path

import click

from raydata.cli.common import console, print_json, progress_bar, writes_to


@click.command()
@click.argument("store")
@click.option("--format", "fmt_name", type=click.Choice(["lerobot-v3", "robomimic", "diffusion-policy"]),
              default="lerobot-v3", show_default=True,
              help="lerobot-v3: a dataset directory; robomimic: an HDF5 file; diffusion-policy: a zarr v2 "
                   "ReplayBuffer.")
@click.option("-o", "--out", required=True, type=click.Path(path_type=Path),
              help="New output directory (or .hdf5 file).")
@click.option("--fps", type=click.IntRange(min=1),
              help="Integer frame rate (default: the store's; required if it is not an integer).")
@click.option("--vcodec", type=click.Choice(["libsvtav1", "libaom-av1", "h264", "hevc"]),
              help="Video encoder (default libsvtav1 as LeRobot, falling back to libaom-av1 or h264 if this PyAV lacks "
                   "it).")
@click.option("--crf", type=click.IntRange(0, 63), default=30, show_default=True,
              help="Encoder quality (lower is better).")
@click.option("--episodes", help="Episodes to export, e.g. 0,2,5-7 (default: all).")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def export(store: str, fmt_name: str, out: Path, fps: int | None, vcodec: str | None, crf: int,
           episodes: str | None, as_json: bool) -> None:
    """Write STORE as a LeRobot v3.0 dataset (parquet + mp4), a robomimic HDF5 file or a
    diffusion_policy ReplayBuffer, with per-frame K and poses (docs/interop.md)."""
    if fmt_name != "lerobot-v3" and (fps is not None or vcodec is not None):
        raise click.UsageError(f"--fps and --vcodec apply to --format lerobot-v3 only, not {fmt_name}")
    writes_to(out)
    with progress_bar(transient=True) as bar:
        task = bar.add_task("frames", total=None)

        def progress(done: int, total: int | None) -> None:
            bar.update(task, completed=done, total=total)

        if fmt_name == "lerobot-v3":
            from raydata.interop.lerobot import export_lerobot

            summary = export_lerobot(store, out, fps=fps, vcodec=vcodec, crf=crf, episodes=episodes,
                                     on_progress=progress)
        else:
            from raydata.interop import replay

            write = replay.export_robomimic if fmt_name == "robomimic" else replay.export_diffusion_policy
            summary = write(store, out, episodes=episodes, on_progress=progress)
    if as_json:
        print_json(summary)
        return
    if fmt_name != "lerobot-v3":
        console.print(f"{out}: {fmt_name}, {summary['episodes']} episodes, {summary['frames']} frames", highlight=False)
        return
    console.print(f"{out}: LeRobot v3.0, {summary['episodes']} episodes, {summary['frames']} frames at "
                  f"{summary['fps']} fps, cameras {', '.join(summary['cameras'])} ({summary['vcodec']}, crf "
                  f"{summary['crf']})",
                  highlight=False)
    for note in summary["notes"]:
        console.print(f"note: {note}", highlight=False)


@click.command()
@click.argument("store")
@click.option("--episode", type=click.IntRange(min=0), default=0, show_default=True, help="Episode to draw.")
@click.option("--frames", type=click.IntRange(min=1), default=3, show_default=True, help="Frames shown per camera.")
@click.option("-o", "--out", required=True, type=click.Path(dir_okay=False, path_type=Path), help="PNG to write.")
@click.option("--json", "as_json", is_flag=True, help="Print the output path as JSON.")
def sheet(store: str, episode: int, frames: int, out: Path, as_json: bool) -> None:
    """Contact sheet of STORE: frames, ray maps, a projection check and camera frustums (PNG)."""
    from raydata.optional import require_package

    require_package("matplotlib", "viz", "drawing contact sheets")
    from matplotlib.figure import Figure

    from raydata.dataset import open_store
    from raydata.inputs import check_new_output
    from raydata.viz import contact_sheet

    check_new_output(out, directory=False)
    writes_to(out)
    formats = Figure().canvas.get_supported_filetypes()
    if out.suffix.lower().lstrip(".") not in formats:
        raise click.BadParameter(f"{out}: name an image file ending in one of "
                                 f"{', '.join('.' + f for f in sorted(formats))}", param_hint="-o")
    reader = open_store(store)
    if reader.num_episodes and not 0 <= episode < reader.num_episodes:
        raise click.BadParameter(f"the store has episodes 0..{reader.num_episodes - 1}", param_hint="--episode")
    path = contact_sheet(store, out, episode=episode, frames_per_camera=frames)
    if as_json:
        print_json({"out": str(path), "episode": episode})
    else:
        console.print(f"wrote {path}", highlight=False)


@click.command()
@click.argument("store")
@click.option("--episode", type=click.IntRange(min=0), default=0, show_default=True, help="Episode to record.")
@click.option("-o", "--out", required=True, type=click.Path(dir_okay=False, path_type=Path), help=".rrd file to write.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def view(store: str, episode: int, out: Path, as_json: bool) -> None:
    """Write one episode of STORE as a rerun recording (open it with `rerun FILE.rrd`).

    Logs the world frame, each camera's pose, pinhole, images and ray maps, the end effector where
    the state names it (robot0_eef_pos + robot0_eef_quat: its pose), and actions and states as
    scalars. A store keeps no TF tree, so no other frames are logged (docs/interop.md).
    """
    from raydata.inputs import check_new_output
    from raydata.interop.rerun_view import write_rrd

    check_new_output(out, directory=False)
    writes_to(out)
    with progress_bar(transient=True) as bar:
        task = bar.add_task("frames", total=None)
        summary = write_rrd(store, out, episode, on_progress=lambda d, t: bar.update(task, completed=d, total=t))
    if as_json:
        print_json(summary)
    else:
        ee = f", end effector: {summary['end_effector']}" if summary.get("end_effector") else ""
        console.print(f"wrote {out}: episode {episode}, {summary['frames']} frames, cameras "
                      f"{', '.join(summary['cameras'])}{ee}; open with `rerun {out}`", highlight=False)


COMMANDS = [export, sheet, view]
