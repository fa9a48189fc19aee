"""``raydata eval --compare``: the RayViT paper's Table 1 for any set of runs.

Per task and run: the Default and Variant success rates, their drop, and (with the ray ablation)
the Variant rate with the training cameras' rays, and the ray-use probes (Default with the wrist
rays of another training frame; Default with the static rays of another training pose, flagged as
unable to detect ray use where the static rays were constant in training); the average row over
tasks; each as mean ± std
over seeds, with the binomial standard error of the pooled rate beside it. Rollouts run in
parallel processes (spawned: robosuite, MuJoCo's EGL context and torch do not survive a fork),
one torch thread each, one job per (run, checkpoint, task, seed, condition). A job's episodes
depend only on (seed, episode), so splitting the work by condition changes no result.

Runs given one row name (``rows``) are replicates, e.g. the same arm trained with several seeds:
their rows pool into one, whose spread is over (training run, evaluation seed) pairs. Each job's
result is kept under ``OUT/jobs/``, so an interrupted comparison continues where it stopped.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

EXPERT = "expert"
# Table columns: (key, condition, ray mode, header)
CELLS = {
    "default": ("default", "observed", "Default"),
    "variant": ("variant", "observed", "Variant"),
    "variant_training_rays": ("variant", "training", "Variant, training rays"),
    "default_wrist_shuffle": ("default", "wrist-shuffle", "Default, wrist rays shuffled"),
    "default_training_pose": ("default", "training-pose", "Default, static rays of another training pose"),
}
# Ray-use columns: (cell, the drop key of aggregate(), the drop's header, reference cell, static probe?)
PROBES = (
    ("variant_training_rays", "ray_ablation_drop", "Variant − ablation", "variant", True),
    ("default_wrist_shuffle", "wrist_shuffle_drop", "Default − wrist shuffle", "default", False),
    ("default_training_pose", "training_pose_drop", "Default − static pose swap", "default", True),
)
STATIC_CONSTANT_NOTE = ("† static rays constant over the training store (std 0): a static-ray ablation cannot "
                        "detect ray use (a network learns nothing from an input that never varies), so its "
                        "drop is not evidence either way.")


@dataclass(frozen=True)
class Job:
    """One rollout batch: a picklable description, rebuilt into a policy inside the worker."""

    run: str
    checkpoint: str | None  # None: the task's scripted expert
    task: str
    seed: int
    cell: str
    episodes: int
    ranges: dict[str, float]
    max_steps: int | None = None
    device: str | None = None
    world_frame: str | None = None
    expert_cameras: tuple[str, ...] = ()
    expert_size: tuple[int, int] = (128, 128)


def _init_worker() -> None:
    import torch

    os.environ.setdefault("MUJOCO_GL", "egl")
    torch.set_num_threads(1)  # W workers on W cores: intra-op threads would only contend


def run_job(job: Job) -> dict[str, Any]:
    """Evaluate one job; returns its counts (picklable)."""
    from raydata.evaluate import ExpertPolicy, TrainedPolicy, evaluate
    from raydata.sim.env import DEFAULT_CAMERAS
    from raydata.sim.perturb import PerturbRanges

    condition, rays, _ = CELLS[job.cell]
    if job.checkpoint is None:
        frame = {"world_frame": job.world_frame} if job.world_frame else {}
        policy: Any = ExpertPolicy(job.expert_cameras or DEFAULT_CAMERAS, job.expert_size, **frame)
    else:
        policy = TrainedPolicy.load(job.checkpoint, device=job.device, world_frame=job.world_frame)
    result = evaluate(policy, job.task, job.episodes, [condition], PerturbRanges(**job.ranges), job.seed,
                      job.max_steps, rays=rays)
    records = result.records
    return {"job": asdict(job), "successes": sum(r.success for r in records), "episodes": len(records),
            "ray_probe": result.ray_probe,
            "mean_steps": float(np.mean([r.steps for r in records])),
            "episode_seconds": float(sum(r.seconds for r in records))}


def run_jobs(jobs: Sequence[Job], workers: int, on_done: Callable[[Job, dict[str, Any]], None] | None = None
             ) -> list[dict[str, Any]]:
    """Run ``jobs`` (in ``workers`` spawned processes when > 1); results in job order."""
    if workers <= 1:
        _init_worker()
        out = []
        for job in jobs:
            out.append(run_job(job))
            if on_done:
                on_done(job, out[-1])
        return out
    os.environ.setdefault("MUJOCO_GL", "egl")  # children inherit the environment
    results: dict[int, dict[str, Any]] = {}
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"), initializer=_init_worker) as pool:
        futures = {pool.submit(run_job, job): i for i, job in enumerate(jobs)}
        from concurrent.futures import as_completed

        for fut in as_completed(futures):
            i = futures[fut]
            results[i] = fut.result()  # a worker's RaydataError re-raises here, one line at the CLI
            if on_done:
                on_done(jobs[i], results[i])
    return [results[i] for i in range(len(jobs))]


def job_key(job: Job) -> str:
    """A job's identity for the result cache: its fields and its checkpoint's size and mtime, so a
    retrained checkpoint is evaluated again."""
    stamp: list[int] = []
    if job.checkpoint is not None:
        st = Path(job.checkpoint).stat()
        stamp = [st.st_size, st.st_mtime_ns]
    text = json.dumps([asdict(job), stamp], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def run_cached(jobs: Sequence[Job], workers: int, cache: Path,
               on_done: Callable[[Job, dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """:func:`run_jobs`, keeping each result in ``cache/<job_key>.json`` as it finishes and reusing
    those already there; results in job order."""
    cache.mkdir(parents=True, exist_ok=True)
    keys = [job_key(j) for j in jobs]
    have: dict[int, dict[str, Any]] = {}
    for i, k in enumerate(keys):
        f = cache / f"{k}.json"
        if f.exists():
            with contextlib.suppress(OSError, ValueError):  # unreadable: run the job again
                have[i] = json.loads(f.read_text())
    todo = [i for i in range(len(jobs)) if i not in have]

    def keep(job: Job, result: dict[str, Any]) -> None:
        path = cache / f"{job_key(job)}.json"
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
        tmp.write_text(json.dumps(result))
        os.replace(tmp, path)  # a job killed mid-write leaves no half result to reuse
        if on_done:
            on_done(job, result)

    for i, r in zip(todo, run_jobs([jobs[i] for i in todo], workers, keep), strict=True):
        have[i] = r
    return [have[i] for i in range(len(jobs))]


def run_names(runs: Sequence[str | Path]) -> list[str]:
    """Table names of run folders: their folder names, with parents added until they are unique."""
    paths = [Path(r) for r in runs]
    depth = 1
    while True:
        names = ["/".join(p.resolve().parts[-depth:]) if str(p) != EXPERT else EXPERT for p in paths]
        if len(set(names)) == len(names) or depth > 8:
            return names
        depth += 1


@dataclass
class Stat:
    """A success rate over seeds: per-seed rates, their mean and std, and the pooled binomial SE."""

    per_seed: list[float]
    successes: int
    episodes: int
    mean: float = field(init=False)
    std: float = field(init=False)
    se: float = field(init=False)

    def __post_init__(self) -> None:
        a = np.asarray(self.per_seed, dtype=float)
        self.mean = float(a.mean())
        self.std = float(a.std(ddof=1)) if len(a) > 1 else 0.0  # sample std over seeds
        p = self.successes / self.episodes
        self.se = math.sqrt(p * (1 - p) / self.episodes)

    def to_dict(self) -> dict[str, Any]:
        return {"mean": self.mean, "std": self.std, "se": self.se, "per_seed": self.per_seed,
                "successes": self.successes, "episodes": self.episodes}


def _diff(a: Stat, b: Stat) -> dict[str, Any]:
    d = np.asarray(a.per_seed) - np.asarray(b.per_seed)
    return {"mean": float(d.mean()), "std": float(d.std(ddof=1)) if len(d) > 1 else 0.0,
            "se": math.sqrt(a.se ** 2 + b.se ** 2), "per_seed": d.tolist()}


def aggregate(results: list[dict[str, Any]], runs: list[str], tasks: list[str], seeds: list[int],
              cells: list[str], rows: dict[str, str] | None = None) -> dict[str, Any]:
    """``{row: {task | "average": {cell: Stat dict, "drop": ...}}}`` from job results. ``rows`` maps a
    run to its table row [default: its own]; the runs of one row are pooled as replicates, each
    (run, seed) pair one entry of ``per_seed``."""
    rows = rows or {r: r for r in runs}
    counts: dict[tuple[str, str, str, str, int], tuple[int, int]] = {}
    probes: dict[str, dict[str, Any]] = {}
    for r in results:
        j = r["job"]
        counts[(j["run"], j["task"], j["cell"], j["run"], j["seed"])] = (r["successes"], r["episodes"])
        if r.get("ray_probe"):
            probes[rows.get(j["run"], j["run"])] = r["ray_probe"]
    table: dict[str, Any] = {}
    for name in dict.fromkeys(rows[r] for r in runs):
        reps = [(r, s) for r in runs if rows[r] == name for s in seeds]
        out: dict[str, Any] = {}
        for task in [*tasks, "average"]:
            row: dict[str, Any] = {}
            stats: dict[str, Stat] = {}
            for cell in cells:
                keys = [(r, t, cell, r, s) for t in (tasks if task == "average" else [task]) for r, s in reps]
                if not all(k in counts for k in keys):
                    continue  # e.g. the ray ablation of the expert, which has no rays
                per_seed = []
                for rep in reps:
                    ks = [k for k in keys if k[3:] == rep]
                    per_seed.append(float(np.mean([counts[k][0] / counts[k][1] for k in ks])))
                stats[cell] = Stat(per_seed, sum(counts[k][0] for k in keys), sum(counts[k][1] for k in keys))
                row[cell] = stats[cell].to_dict()
            if "default" in stats and "variant" in stats:
                row["drop"] = _diff(stats["default"], stats["variant"])
            for cell, drop, _, ref, _static in PROBES:
                if ref in stats and cell in stats:
                    row[drop] = _diff(stats[ref], stats[cell])
            if name in probes:
                row["ray_probe"] = probes[name]
            out[task] = row
        table[name] = out
    return table


def _fmt(stat: dict[str, Any] | None, seeds: int) -> str:
    if stat is None:
        return "n/a"
    text = f"{100 * stat['mean']:.1f}"
    if seeds > 1:
        text += f" ± {100 * stat['std']:.1f}"
    return text + f" [{100 * stat['se']:.1f}]"


def _replicates(report: dict[str, Any]) -> int:
    """Entries per cell's ``per_seed``: evaluation seeds times the most runs pooled into one row."""
    pooled = report.get("replicates") or {}
    return len(report["seeds"]) * max([len(v) for v in pooled.values()] or [1])


def markdown(report: dict[str, Any]) -> str:
    cells, seeds = report["cells"], _replicates(report)
    probes = [p for p in PROBES if p[0] in cells]
    headers = [CELLS[c][2] for c in cells if c in ("default", "variant")] + ["Drop"]
    for cell, _, drop_header, _, _ in probes:
        headers += [CELLS[cell][2], drop_header]
    flagged = False
    lines = [
        f"Success rate (%) over {report['episodes']} episodes per task, condition and seed; seeds "
        f"{', '.join(map(str, report['seeds']))}" + _pooled_text(report) + ". Cells: mean"
        + (" ± std over " + ("training runs x seeds" if report.get("replicates") else "seeds") if seeds > 1 else "")
        + " [binomial standard error of the pooled rate]. Drop = Default − Variant.",
        "",
        "| Task | Run | " + " | ".join(headers) + " |",
        "|" + "---|" * (len(headers) + 2),
    ]
    for task in [*report["tasks"], "average"]:
        for run in report["runs"]:
            row = report["table"][run][task]
            vals = [_fmt(row.get(c), seeds) for c in cells if c in ("default", "variant")] + [_fmt(row.get("drop"),
                                                                                                     seeds)]
            probe = row.get("ray_probe") or {}
            for cell, drop, _, _, static in probes:
                if static and probe.get("static_constant") and cell in row:
                    vals += [_fmt(row.get(cell), seeds) + " †", "cannot detect †"]
                    flagged = True
                elif not static and probe and not probe.get("moving") and cell in row:
                    vals += [_fmt(row.get(cell), seeds), "n/a: no moving camera"]
                else:
                    vals += [_fmt(row.get(cell), seeds), _fmt(row.get(drop), seeds)]
            name = "**Average**" if task == "average" else task
            lines.append(f"| {name} | {run} | " + " | ".join(vals) + " |")
    if flagged:
        lines += ["", STATIC_CONSTANT_NOTE]
    if report.get("selected"):
        lines += ["", "Checkpoints: " + "; ".join(f"{r}: {Path(p).name}" for r, p in report["selected"].items())]
    return "\n".join(lines) + "\n"


def _pooled_text(report: dict[str, Any]) -> str:
    pooled = report.get("replicates") or {}
    if not pooled:
        return ""
    return "; each row pools " + "; ".join(f"{row}: {len(runs)} training runs ({', '.join(runs)})"
                                            for row, runs in pooled.items())


def bar_chart(report: dict[str, Any], out: Path) -> Path:
    """Grouped bars: one panel per task (and the average), one group per run, one bar per column;
    error bars are the std over seeds (several seeds) or the binomial standard error (one)."""
    from raydata.viz import new_figure, save_figure

    groups = [*report["tasks"], "average"]
    cells, runs = report["cells"], report["runs"]
    fig = new_figure(((1.2 + 0.3 * len(runs) * len(cells)) * len(groups), 3.4))
    colors = {"default": "tab:blue", "variant": "tab:orange", "variant_training_rays": "tab:gray",
              "default_wrist_shuffle": "tab:green", "default_training_pose": "tab:purple"}
    width = 0.8 / len(cells)
    for g, task in enumerate(groups):
        ax = fig.add_subplot(1, len(groups), g + 1)
        for k, cell in enumerate(cells):
            xs, ys, errs = [], [], []
            for i, run in enumerate(runs):
                stat = report["table"][run][task].get(cell)
                if stat is None:
                    continue
                xs.append(i + (k - (len(cells) - 1) / 2) * width)
                ys.append(100 * stat["mean"])
                errs.append(100 * (stat["std"] if len(stat["per_seed"]) > 1 else stat["se"]))
            ax.bar(xs, ys, width, yerr=errs, capsize=2, color=colors[cell], label=CELLS[cell][2])
        ax.set_xticks(range(len(runs)), runs, rotation=30, ha="right", fontsize=7)
        ax.set_ylim(0, 105)
        ax.set_title("Average" if task == "average" else task, fontsize=9)
        if g == 0:
            ax.set_ylabel("success rate (%)")
            ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(f"{report['episodes']} episodes x {_replicates(report)} seed(s) per bar", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, out)


def compare(runs: Sequence[str | Path], tasks: Sequence[str], seeds: Sequence[int], episodes: int, out: Path,
            ranges: dict[str, float], workers: int = 1, select: str = "last", rays: Sequence[str] = ("observed",),
            max_steps: int | None = None, device: str | None = None, world_frame: str | None = None,
            expert_cameras: Sequence[str] = (), expert_size: tuple[int, int] = (128, 128),
            on_done: Callable[[Job, dict[str, Any]], None] | None = None,
            on_plan: Callable[[int], None] | None = None, rows: Sequence[str] | None = None) -> dict[str, Any]:
    """Evaluate every run (a run folder, a ``.pt`` file, or ``"expert"``) and write ``table.md``,
    ``table.json`` and ``table.png`` under ``out``. ``select`` picks each run's checkpoint as in
    :func:`raydata.evaluate.select_checkpoints`; ``best-of`` first evaluates Default for every kept
    checkpoint (all tasks and seeds) and keeps :func:`raydata.evaluate.best_of`'s pick, whose
    Default results are then reused. ``on_plan(n)`` is told each batch's number of jobs. ``rows``
    (one per run) names each run's table row; runs with one row name are pooled as replicates.
    Finished jobs are kept under ``out/jobs`` and not run again (a changed checkpoint is a new job)."""
    from raydata.evaluate import EvalError, best_of, select_checkpoints
    from raydata.sim.tasks import get_task

    for t in tasks:
        get_task(t, need_expert=False)
    from raydata.evaluate import RAY_MODES

    unknown = [r for r in rays if r not in RAY_MODES]
    if unknown:
        raise EvalError(f"--rays {unknown}: choose from {', '.join(RAY_MODES)}")
    names = run_names(runs)
    if len(set(names)) != len(names):
        raise EvalError(f"runs {list(runs)} do not have distinct names")
    if rows is not None and len(rows) != len(names):
        raise EvalError(f"{len(rows)} row names for {len(names)} runs")
    row_of = dict(zip(names, rows or names, strict=True))
    cache = out / "jobs"
    cells = ["default", "variant"] + [c for c, (_, mode, _) in CELLS.items() if mode != "observed" and mode in rays]
    candidates = {n: (None if str(r) == EXPERT else select_checkpoints(r, select))
                  for n, r in zip(names, runs, strict=True)}
    common: dict[str, Any] = dict(episodes=episodes, ranges=dict(ranges), max_steps=max_steps, device=device,
                                  world_frame=world_frame, expert_cameras=tuple(expert_cameras),
                                  expert_size=tuple(expert_size))

    def jobs_for(run: str, ckpt: Path | None, cell_names: list[str]) -> list[Job]:
        return [Job(run, None if ckpt is None else str(ckpt), t, s, c, **common)
                for t in tasks for s in seeds for c in cell_names]

    results: list[dict[str, Any]] = []
    selected: dict[str, str] = {}
    selection: dict[str, dict[str, float]] = {}
    # Pass 1 (best-of with several kept checkpoints): Default of each candidate.
    first = [j for n, c in candidates.items() if c is not None and len(c) > 1 for ck in c for j in jobs_for(n, ck,
                                                                                                            ["default"])]
    if first:
        if on_plan:
            on_plan(len(first))
        done = run_cached(first, workers, cache, on_done)
        for n, c in candidates.items():
            if c is None or len(c) == 1:
                continue
            rates = {}
            for ck in c:
                mine = [r for r in done if r["job"]["run"] == n and r["job"]["checkpoint"] == str(ck)]
                rates[ck] = sum(r["successes"] for r in mine) / sum(r["episodes"] for r in mine)
            best = best_of(rates)
            selection[n] = {str(k): v for k, v in rates.items()}
            candidates[n] = [best]
            results += [r for r in done if r["job"]["checkpoint"] == str(best)]
    second: list[Job] = []
    for n, c in candidates.items():
        ckpt = None if c is None else c[0]
        if ckpt is not None:
            selected[n] = str(ckpt)
        wanted = [x for x in cells if not (ckpt is None and CELLS[x][1] != "observed")]  # the expert has no rays
        if n in selection:
            wanted = [x for x in wanted if x != "default"]
        second += jobs_for(n, ckpt, wanted)
    if on_plan:
        on_plan(len(second))
    results += run_cached(second, workers, cache, on_done)

    pooled = {r: [n for n in names if row_of[n] == r] for r in dict.fromkeys(row_of.values())}
    report: dict[str, Any] = {
        "runs": list(pooled), "tasks": list(tasks), "seeds": list(seeds), "episodes": episodes, "cells": cells,
        "ranges": dict(ranges), "select": select, "selected": selected, "selection": selection,
        "selection_rule": "best-of: highest Default success rate over all tasks and seeds; ties go to the later epoch",
        "replicates": {r: v for r, v in pooled.items() if len(v) > 1},
        "table": aggregate(results, names, list(tasks), list(seeds), cells, row_of),
        "jobs": results,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(markdown(report))
    (out / "table.json").write_text(json.dumps(report, indent=2))
    report["figure"] = str(bar_chart(report, out / "table.png"))
    report["markdown"] = str(out / "table.md")
    return report
