"""``raydata eval``: success rates under Default and Variant cameras on a robosuite task; ``--compare``
builds the paper's Table 1 for several runs, tasks and seeds."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import click

from raydata.cli.common import (
    NAMES,
    POSITIVE,
    console,
    parse_size,
    perturb_range_options,
    perturb_ranges,
    print_json,
    progress_bar,
    storage_options_option,
)


def _seeds(ctx: click.Context, param: click.Parameter, value: str | None) -> list[int] | None:
    if value is None:
        return None
    try:
        seeds = [int(s) for s in value.split(",")]
    except ValueError:
        raise click.BadParameter(f"{value!r}: expected comma-separated integers, e.g. 0,1,2") from None
    if len(set(seeds)) != len(seeds):
        raise click.BadParameter(f"{value!r}: a seed is listed twice")
    return seeds


@click.command("eval")
@click.argument("runs", nargs=-1, type=click.Path(path_type=Path))
@click.option("--checkpoint", type=click.Path(path_type=Path),
              help="Checkpoint .pt or run folder (uses checkpoints/last.pt).")
@click.option("--expert", is_flag=True, help="Evaluate the task's scripted expert instead (validates the harness); "
              "with --compare, adds it as the run named 'expert'.")
@click.option("--compare", is_flag=True, help="Evaluate every RUNS folder (and --expert) on every --task and --seeds; "
              "write table.md, table.json and table.png to --out.")
@click.option("--select", default="last", show_default=True,
              help="Which checkpoint of a run: last, epoch:N (checkpoints/epoch_NNN.pt), or best-of (evaluate every "
                   "kept epoch checkpoint, keep the highest Default success; ties go to the later epoch).")
@click.option("--task", type=NAMES, default="Lift", show_default=True,
              help="robosuite task: Lift, Stack, PickPlaceCan, ... (--compare: comma-separated).")
@click.option("--episodes", type=POSITIVE, default=10, show_default=True, help="Episodes per condition (and seed).")
@click.option("--conditions", type=NAMES, default="default,variant", show_default=True,
              help="Comma-separated: default, variant.")
@click.option("--rays", type=NAMES, default="observed", show_default=True,
              help="observed: rays from the cameras the images come from; training: the ray ablation (Variant images, "
                   "rays of the training cameras); wrist-shuffle: moving (eye-in-hand) cameras get the rays of a "
                   "random training frame; training-pose: static cameras get the rays of a random training pose "
                   "(cannot detect ray use where static poses never varied in training: reported). --compare takes "
                   "several, e.g. observed,training,wrist-shuffle,training-pose (one column each).")
@perturb_range_options
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of placements, perturbations and policy noise.")
@click.option("--seeds", callback=_seeds, help="--compare: comma-separated seeds, e.g. 0,1,2 [default: --seed].")
@click.option("--workers", type=POSITIVE, default=1, show_default=True,
              help="--compare: rollout processes (spawned, one torch thread each).")
@click.option("--max-steps", type=POSITIVE, help="Control steps per episode [default: 2 x the task's expert limit].")
@click.option("--cameras", type=NAMES,
              help="--expert only: cameras to render [default: agentview,sideview,robot0_eye_in_hand].")
@click.option("--size", help="--expert only: image size HxW [default: 128x128].")
@click.option("--world-frame", help="Override the checkpoint's world frame (a body name, or mujoco_world).")
@click.option("--device", help="cpu, cuda [default: cuda when available].")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path),
              help="Write eval.json and eval_cameras.png here (--compare: table.md, table.json, table.png).")
@storage_options_option
@click.option("--json", "as_json", is_flag=True, help="Print rates, the drop and per-episode records as JSON.")
def eval_cmd(runs: tuple[Path, ...], checkpoint: Path | None, expert: bool, compare: bool, select: str, task: list[str],
             episodes: int, conditions: list[str], rays: list[str], azimuth: float, elevation: float, distance: float,
             seed: int, seeds: list[int] | None, workers: int, max_steps: int | None, cameras: list[str] | None,
             size: str | None, world_frame: str | None, device: str | None, out: Path | None, storage_options: dict,
             as_json: bool) -> None:
    """Success rate of a policy on --task under the training cameras (default) and under static cameras
    orbited by random azimuth/elevation and shifted in distance (variant); reports the drop.

    \b
    raydata eval --checkpoint runs/rayvit --episodes 50
    raydata eval --checkpoint runs/rayvit --select best-of
    raydata eval --compare runs/rgb runs/rayvit --expert --task Lift,Stack --seeds 0,1,2 --episodes 50 \\
        --rays observed,training --workers 2 --out table/
    """
    from raydata.evaluate import EvalError
    from raydata.sim.tasks import get_task

    for t in task:
        get_task(t, need_expert=False)  # fail fast, before a model or robosuite loads
    if device is not None:
        from raydata.train.device import resolve_device

        resolve_device(device)  # --compare would otherwise fail in each rollout worker
    ranges = perturb_ranges(azimuth, elevation, distance)
    if compare:
        if checkpoint is not None:
            raise click.UsageError("--compare takes run folders as arguments, not --checkpoint")
        if not runs and not expert:
            raise click.UsageError("--compare needs run folders (and/or --expert)")
        if out is None:
            raise click.UsageError("--compare needs --out DIR")
        _compare(list(runs) + (["expert"] if expert else []), task, seeds or [seed], episodes, out, asdict(ranges),
                 workers, select, rays, max_steps, device, world_frame, cameras, parse_size(size), as_json)
        return
    if runs:
        raise click.UsageError(f"unexpected argument(s) {' '.join(map(str, runs))}: run folders go with --compare")
    if len(task) != 1:
        raise click.UsageError("--task takes one task without --compare")
    if len(rays) != 1:
        raise click.UsageError("--rays takes one mode without --compare (observed, training, wrist-shuffle or "
                               "training-pose)")
    if seeds is not None:
        raise click.UsageError("--seeds goes with --compare; use --seed")
    if expert == (checkpoint is not None):
        raise click.UsageError("give exactly one of --checkpoint DIR and --expert")
    if expert and select != "last":
        raise click.UsageError("--select applies to --checkpoint")
    if not expert and (cameras or size):
        raise EvalError("--cameras and --size apply to --expert only: a checkpoint observes the cameras "
                        "it was trained on, at its training size")
    _single(checkpoint, expert, select, task[0], episodes, conditions, rays[0], ranges, seed, max_steps, cameras, size,
            world_frame, device, out, storage_options, as_json)


def _single(checkpoint: Path | None, expert: bool, select: str, task: str, episodes: int, conditions: list[str],
            rays: str, ranges, seed: int, max_steps: int | None, cameras: list[str] | None, size: str | None,
            world_frame: str | None, device: str | None, out: Path | None, storage_options: dict,
            as_json: bool) -> None:
    from raydata.evaluate import (
        EpisodeRecord,
        EvalResult,
        ExpertPolicy,
        TrainedPolicy,
        eval_figure,
        evaluate,
        evaluate_selected,
    )
    from raydata.sim.env import DEFAULT_CAMERAS

    if not expert and checkpoint is None:
        raise click.UsageError("give exactly one of --checkpoint DIR and --expert")
    with progress_bar() as bar:

        def on_episodes(label: str) -> Callable[[EpisodeRecord], None]:
            tids = {c: bar.add_task(f"{label} {c}", total=episodes) for c in conditions}
            return lambda r: bar.advance(tids[r.condition])

        policy: ExpertPolicy | TrainedPolicy
        result: EvalResult
        if checkpoint is None:
            frame = {"world_frame": world_frame} if world_frame else {}
            policy = ExpertPolicy(cameras or DEFAULT_CAMERAS, parse_size(size) or (128, 128), **frame)
            result = evaluate(policy, task, episodes, conditions, ranges, seed, max_steps, on_episodes(task), rays=rays)
            report = result.to_dict()
        else:
            selection = evaluate_selected(
                checkpoint, task, select, episodes, conditions, ranges, seed, max_steps, rays=rays, device=device,
                world_frame=world_frame, storage_options=storage_options,
                on_candidate=lambda ck, n: on_episodes(f"{task} {ck.name}" if n > 1 else task))
            policy, result = selection.picked.policy, selection.picked.result
            report = selection.to_dict()
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "eval.json").write_text(json.dumps(report, indent=2))
        patch = policy.patch_size if isinstance(policy, TrainedPolicy) else 16
        report["figure"] = str(eval_figure(result, out / "eval_cameras.png", patch))
    if as_json:
        print_json(report)
        return
    if "selection" in report:
        for cand in report["selection"]["candidates"]:
            cand_rates = ", ".join(f"{c} {v:.0%}" for c, v in cand.items() if c != "checkpoint")
            console.print(f"{Path(cand['checkpoint']).name}: {cand_rates}")
        console.print(f"selected {Path(report['selection']['selected']).name} (highest Default success; ties: "
                      "the later epoch)")
    for c, s in report["conditions"].items():
        note = {"training": " [rays of the training cameras]",
                "wrist-shuffle": " [wrist rays of random training frames]",
                "training-pose": " [static rays of a random training pose]"}.get(rays, "")
        console.print(f"{task} {c:>7}: {s['successes']}/{s['episodes']} = {s['success_rate']:.0%} "
                      f"(mean {s['mean_steps']:.0f} steps){note}")
    if report["drop"] is not None:
        console.print(f"drop default - variant: {100 * report['drop']:+.1f} points")
    probe = report.get("ray_probe") or {}
    if rays in ("training", "training-pose") and probe.get("static_constant"):
        console.print("[yellow]static rays were constant over the training store (std 0): this ablation cannot "
                      "detect ray use[/]", markup=True)
    if rays == "wrist-shuffle" and probe and not probe.get("moving"):
        console.print("[yellow]no camera moved within a training episode: the wrist shuffle changed nothing[/]",
                      markup=True)
    if "figure" in report:
        console.print(f"figure: {report['figure']}")


def _compare(runs: list, tasks: list[str], seeds: list[int], episodes: int, out: Path, ranges: dict, workers: int,
             select: str, rays: list[str], max_steps: int | None, device: str | None, world_frame: str | None,
             cameras: list[str] | None, size: tuple[int, int] | None, as_json: bool) -> None:
    from raydata.eval_compare import compare

    with progress_bar() as bar:
        state: dict = {}

        def on_plan(n: int) -> None:
            state["tid"] = bar.add_task("rollout jobs" if not state else "rollout jobs (selected checkpoints)", total=n)

        report = compare(runs, tasks, seeds, episodes, out, ranges, workers, select, rays, max_steps, device,
                         world_frame,
                         cameras or (), size or (128, 128), on_done=lambda job, r: bar.advance(state["tid"]),
                         on_plan=on_plan)
    if as_json:
        print_json({k: v for k, v in report.items() if k != "jobs"})
        return
    console.print(Path(report["markdown"]).read_text())
    console.print(f"table: {report['markdown']}, figure: {report['figure']}")


COMMANDS = [eval_cmd]
