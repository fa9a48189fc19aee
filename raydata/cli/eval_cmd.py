"""``raydata eval``: success rates under Default and Variant cameras on a robosuite task."""

from __future__ import annotations

import json
from pathlib import Path

import click

from raydata.cli.common import console, parse_size, perturb_range_options, print_json, progress_bar


def _names(value: str | None) -> list[str]:
    return [c.strip() for c in value.split(",") if c.strip()] if value else []


@click.command("eval")
@click.option("--checkpoint", type=click.Path(path_type=Path), help="Checkpoint .pt or run folder (uses checkpoints/last.pt).")
@click.option("--expert", is_flag=True, help="Evaluate the task's scripted expert instead (validates the harness).")
@click.option("--task", default="Lift", show_default=True, help="robosuite task: Lift, Stack, PickPlaceCan, ...")
@click.option("--episodes", type=int, default=10, show_default=True, help="Episodes per condition.")
@click.option("--conditions", default="default,variant", show_default=True, help="Comma-separated: default, variant.")
@perturb_range_options
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of placements, perturbations and policy noise.")
@click.option("--max-steps", type=int, help="Control steps per episode [default: 2 x the task's expert limit].")
@click.option("--cameras", help="--expert only: cameras to render [default: agentview,sideview,robot0_eye_in_hand].")
@click.option("--size", help="--expert only: image size HxW [default: 128x128].")
@click.option("--world-frame", help="Override the checkpoint's world frame (a body name, or mujoco_world).")
@click.option("--device", help="cpu, cuda [default: cuda when available].")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), help="Write eval.json and eval_cameras.png here.")
@click.option("--json", "as_json", is_flag=True, help="Print rates, the drop and per-episode records as JSON.")
def eval_cmd(checkpoint: Path | None, expert: bool, task: str, episodes: int, conditions: str, azimuth: float,
             elevation: float, distance: float, seed: int, max_steps: int | None, cameras: str | None, size: str | None,
             world_frame: str | None, device: str | None, out: Path | None, as_json: bool) -> None:
    """Success rate of a policy on --task under the training cameras (default) and under static cameras
    orbited by random azimuth/elevation and shifted in distance (variant); reports the drop."""
    from raydata.evaluate import EvalError, EpisodeRecord, ExpertPolicy, TrainedPolicy, eval_figure, evaluate
    from raydata.sim.env import DEFAULT_CAMERAS
    from raydata.sim.perturb import PerturbRanges
    from raydata.sim.tasks import get_task

    if expert == (checkpoint is not None):
        raise click.UsageError("give exactly one of --checkpoint DIR and --expert")
    get_task(task, need_expert=False)  # fail fast, before a model or robosuite loads
    if expert:
        frame = {"world_frame": world_frame} if world_frame else {}
        policy = ExpertPolicy(_names(cameras) or DEFAULT_CAMERAS, parse_size(size) or (128, 128), **frame)
    else:
        if cameras or size:
            raise EvalError("--cameras and --size apply to --expert only: a checkpoint observes the cameras "
                            "it was trained on, at its training size")
        policy = TrainedPolicy.load(checkpoint, device=device, world_frame=world_frame)
    conds = _names(conditions)
    with progress_bar() as bar:
        tids = {c: bar.add_task(f"{task} {c}", total=episodes) for c in conds}

        def on_episode(r: EpisodeRecord) -> None:
            bar.advance(tids[r.condition])

        result = evaluate(policy, task, episodes, conds, PerturbRanges(azimuth, elevation, distance), seed,
                          max_steps, on_episode)
    report = result.to_dict()
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "eval.json").write_text(json.dumps(report, indent=2))
        patch = policy.policy.meta["camera_info"][policy.cameras[0]]["patch_size"] if isinstance(policy, TrainedPolicy) else 16
        report["figure"] = str(eval_figure(result, out / "eval_cameras.png", patch))
    if as_json:
        print_json(report)
        return
    for c, s in report["conditions"].items():
        console.print(f"{task} {c:>7}: {s['successes']}/{s['episodes']} = {s['success_rate']:.0%} "
                      f"(mean {s['mean_steps']:.0f} steps)")
    if report["drop"] is not None:
        console.print(f"drop default - variant: {100 * report['drop']:+.1f} points")
    if "figure" in report:
        console.print(f"figure: {report['figure']}")


COMMANDS = [eval_cmd]
