"""The RayViT paper's viewpoint-robustness table, end to end, at a size this machine can run.

Collects scripted Lift demos (``raydata.sim.collect``), trains ``rgb``, ``rayvit-cls``, ``rayvit``
and ``campose`` with the same seed and data, and evaluates each under Default and Variant cameras,
plus the ray ablation (Variant images, rays of the training cameras), with ``raydata eval
--compare``'s machinery. Two training protocols:

- ``a``: the paper's: demos from the default cameras only (the moving wrist camera is then the
  only source of varied rays during training);
- ``b``: demos collected with perturbed static cameras (``collect --perturb``: camera diversity);
  with ``--ring`` its Variant is a held-out ring (train ``|azimuth| <= 20°``, test 20-30°);
- ``c``: RoboCasa-like: default camera offsets, but the robot base (with the static cameras attached)
  jittered per episode by ``BASE_JITTER`` and the cube placed within ``PLACEMENT_RANGE``; poses in the
  scene-fixed ``table`` frame, so the static rays vary over training episodes. Variant on top.

Sizes: ``smoke`` proves the pipeline in minutes (its numbers are not a result); ``cpu`` is sized
for about an hour on 2 quiet cores (72 minutes measured at load average 3-5); ``gpu`` is the paper
preset (random init and placeholder language: no DINOv3 / CLIP weights can be fetched offline) sized
for ~10 minutes per run on one H100.

    python benchmarks/viewpoint_table.py --size smoke --out /tmp/vt [--workers 2] [--docs docs/results.md]
    python benchmarks/viewpoint_table.py --size cpu --protocols c --encoders rgb,rayvit --seeds 0,1,2 --episodes 34 ...

``--seeds`` trains every arm once per seed (run folders ``OUT/PROTOCOL/ENCODER/sSEED``); the table
pools an arm's seeds into one row, with the std over training seeds. The demos and the evaluation
episodes stay those of ``--seed``, so seeds differ only in initialisation and batch order.
Interrupted, the same command continues: collection and training resume, and finished rollout
jobs are kept under ``OUT/table_PROTOCOL/jobs``.

Prints one JSON line per phase (collect, train, eval: seconds) and writes ``OUT/results.md``; with
``--docs`` the section of this size in that file is replaced by it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

# "X+cos": encoder X with the cosine loss (PAPER_COS at the intermediate block), as in the paper's Fig. 2.
ENCODERS = ("rgb", "rgb+cos", "rayvit-cls", "rayvit", "campose")
PAPER_COS = 0.01
# Ray-use probes beside the Variant ablation: wrist rays of another training frame; static rays of another
# training pose (reported as unable to detect ray use where static rays were constant in training).
RAY_PROBES = ("observed", "training", "wrist-shuffle", "training-pose")
CAMERAS = ("agentview", "robot0_eye_in_hand")


@dataclass(frozen=True)
class Size:
    demos: int
    image: int              # square image side
    steps: int
    batch: int
    episodes: int           # evaluation episodes per condition
    width: int              # backbone and decoder width
    depth: int              # backbone blocks
    blocks: int             # decoder blocks
    lr: float
    preset: str = "tiny"
    max_steps: int | None = None  # evaluation control steps [default: 2x the task's expert limit]


SIZES = {
    "smoke": Size(demos=4, image=32, steps=60, batch=16, episodes=2, width=64, depth=2, blocks=2, lr=1e-3,
                  max_steps=60),
    # Measured 1.65 s/step at width 96 / depth 3 on the loaded 2-core VM: the tiny widths keep 8 runs in budget.
    # Data, not width or patch size, limited Lift success (docs/results.md): 40 demos / 1500 steps reached 42 %,
    # 160 demos / 6000 steps 80 % (rgb, same seed, 50 episodes).
    "cpu": Size(demos=160, image=64, steps=6000, batch=32, episodes=50, width=64, depth=2, blocks=2, lr=1e-3),
    "gpu": Size(demos=200, image=224, steps=6000, batch=256, episodes=50, width=768, depth=12, blocks=8, lr=1e-4,
                preset="paper"),
}


def jsonl(**row: Any) -> None:
    print(json.dumps(row), flush=True)


PROTOCOLS = ("a", "b", "c")
BASE_JITTER = (0.15, 0.05)   # RoboCasa's robot_spawn_deviation_pos_x / _y (metres)
PLACEMENT_RANGE = 0.15       # cube x/y half-width (metres); Lift's own is 0.03
RING = {"azimuth_min_deg": 20.0, "azimuth_deg": 30.0}  # protocol (b)'s held-out Variant with --ring


def eval_ranges(protocol: str, ring: bool) -> Any:
    """The Variant cameras of ``protocol``'s evaluation: the default ranges, or (b)'s held-out ring."""
    from raydata.sim.perturb import PerturbRanges

    return PerturbRanges(**RING) if ring and protocol == "b" else PerturbRanges()


def collect_store(out: Path, size: Size, protocol: str, seed: int) -> Path:
    """Collect (or resume collecting) ``protocol``'s training demos."""
    from raydata.sim.collect import collect
    from raydata.sim.options import SceneVariation
    from raydata.sim.perturb import PerturbRanges

    store = out / f"lift_{protocol}.zarr"
    t0 = time.perf_counter()
    scene = SceneVariation(base_jitter_m=BASE_JITTER, placement_range_m=PLACEMENT_RANGE) if protocol == "c" else None
    summary = collect("Lift", size.demos, store, cameras=list(CAMERAS), size=(size.image, size.image), seed=seed,
                      perturb=PerturbRanges() if protocol == "b" else None, patch_size=16, scene=scene)
    jsonl(phase="collect", protocol=protocol, demos=size.demos, frames=summary.frames,
          seconds=round(time.perf_counter() - t0, 1))
    return store


def cos_layer(depth: int) -> int:
    """The cosine loss's block: the paper's 10 of 12, scaled to ``depth`` and kept below the last block
    (at the last block the loss shapes the observation token itself)."""
    return max(1, min(depth - 1, round(depth * 10 / 12)))


def train_config(store: Path, run: Path, encoder: str, size: Size, seed: int, device: str,
                 cos: float = 0.0) -> Any:
    """The run of one table arm. Every arm gets the same cosine setting (``cos`` at :func:`cos_layer`),
    except an ``X+cos`` arm, which gets :data:`PAPER_COS` there."""
    from raydata.train.config import preset

    cfg = preset(size.preset)
    name, plus, _ = encoder.partition("+")
    cfg.encoder.name = name
    cfg.encoder.cos_weight = PAPER_COS if plus else cos
    cfg.encoder.cos_layer = cos_layer(size.depth)
    cfg.data.store, cfg.run.out, cfg.run.device = str(store), str(run), device
    if size.preset == "tiny":
        cfg.data.num_workers = 0  # the decoded cache is memory-mapped: workers only add processes on 2 cores
    cfg.optim.steps, cfg.optim.epochs, cfg.optim.batch_size = size.steps, None, size.batch
    cfg.optim.lr, cfg.optim.seed = size.lr, seed
    cfg.run.keep_epochs, cfg.run.tensorboard, cfg.run.log_every = [], False, 50
    cfg.run.ckpt_every = size.steps
    cfg.encoder.allow_random_init = True         # offline: no DINOv3 weights (the paper's scratch ablation)
    cfg.policy.allow_placeholder_language = True  # one task: the instruction embedding is a constant anyway
    if size.preset == "tiny":
        heads = max(1, size.width // 32)
        cfg.encoder.backbone_kwargs = {"embed_dim": size.width, "depth": size.depth, "num_heads": heads}
        cfg.encoder.ray_heads = heads
        cfg.policy.embed_dim, cfg.policy.num_blocks, cfg.policy.num_heads = size.width, size.blocks, heads
    return cfg


def train_one(args: tuple[Path, Path, str, Size, int, str, int, float]) -> dict[str, Any]:
    import torch

    from raydata.train.loop import train

    store, run, encoder, size, seed, device, threads, cos = args
    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    # resume=True: an interrupted table continues from each run's last checkpoint (a finished run is skipped).
    result = train(train_config(store, run, encoder, size, seed, device, cos), resume=True)
    tail = result.losses[-50:]
    return {"phase": "train", "encoder": encoder, "run": str(run), "steps": result.step,
            "seconds": round(time.perf_counter() - t0, 1),
            "final_loss": sum(tail) / len(tail) if tail else None}  # None: resumed a finished run


def run_folder(out: Path, protocol: str, encoder: str, seed: int, n_seeds: int) -> Path:
    """An arm's run folder: ``OUT/PROTOCOL/ENCODER``, with a ``sSEED`` level when several seeds train."""
    run = out / protocol / encoder
    return run / f"s{seed}" if n_seeds > 1 else run


def machine() -> str:
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return (f"{cpu}, {os.cpu_count()} logical cores, {gpu}; Python {platform.python_version()}, "
            f"torch {torch.__version__}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", choices=sorted(SIZES), default="smoke")
    ap.add_argument("--out", type=Path, required=True, help="work folder: stores, runs, tables")
    ap.add_argument("--protocols", default="a,b", help="comma-separated: a (default cameras), b (perturbed demos), "
                                                       "c (RoboCasa-like base jitter and wide placement)")
    ap.add_argument("--ring", action="store_true",
                    help="protocol b: evaluate Variant on the held-out ring |azimuth| 20-30 deg (trained within 20)")
    ap.add_argument("--encoders", default=",".join(ENCODERS))
    ap.add_argument("--workers", type=int, default=2, help="parallel trainings and rollout processes")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads per training process")
    ap.add_argument("--seed", type=int, default=0, help="seed of the demos and of the evaluation episodes")
    ap.add_argument("--seeds", help="comma-separated training seeds, pooled per arm [default: --seed]")
    ap.add_argument("--episodes", type=int, help="evaluation episodes per condition and training seed "
                                                 "[default: the size's]")
    ap.add_argument("--cos", type=float, default=0.0,
                    help="cosine-loss weight for EVERY encoder, at the intermediate block [default: 0, none]; "
                         "the rgb+cos arm always has 0.01")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--docs", type=Path, help="replace this size's section of this Markdown file (docs/results.md)")
    a = ap.parse_args()
    size = SIZES[a.size] if a.episodes is None else replace(SIZES[a.size], episodes=a.episodes)
    try:
        seeds = [int(x) for x in a.seeds.split(",")] if a.seeds else [a.seed]
    except ValueError:
        ap.error(f"--seeds {a.seeds!r}: comma-separated integers")
    if len(set(seeds)) != len(seeds):
        ap.error(f"--seeds {a.seeds!r}: repeated seed")
    protocols = a.protocols.split(",")
    if unknown := [p for p in protocols if p not in PROTOCOLS]:
        ap.error(f"--protocols: unknown {', '.join(unknown)}; choose from {', '.join(PROTOCOLS)}")
    encoders = a.encoders.split(",")
    a.out.mkdir(parents=True, exist_ok=True)
    from raydata.eval_compare import compare

    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    tables: dict[str, str] = {}
    for protocol in protocols:
        t0 = time.perf_counter()
        store = collect_store(a.out, size, protocol, a.seed)
        timings[f"collect {protocol}"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        arms = [(e, s, run_folder(a.out, protocol, e, s, len(seeds))) for s in seeds for e in encoders]
        jobs = [(store, run, e, size, s, a.device, a.threads, a.cos) for e, s, run in arms]
        if a.workers > 1:
            with ProcessPoolExecutor(max_workers=a.workers, mp_context=get_context("spawn")) as pool:
                for row in pool.map(train_one, jobs):
                    jsonl(protocol=protocol, **row)
        else:
            for job in jobs:
                jsonl(protocol=protocol, **train_one(job))
        timings[f"train {protocol}"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        runs = [run for _, _, run in arms]
        done = []

        def on_done(job: Any, result: dict[str, Any], done: list[Any] = done, protocol: str = protocol) -> None:
            # progress on stderr; stdout stays JSON lines
            done.append(job)
            print(f"eval {protocol}: {len(done)} jobs done ({job.run} {job.cell}: {result['successes']}/"
                  f"{result['episodes']})", file=sys.stderr, flush=True)

        report = compare(runs, ["Lift"], [a.seed], size.episodes, a.out / f"table_{protocol}",
                         asdict(eval_ranges(protocol, a.ring)),
                         a.workers, "last", list(RAY_PROBES), size.max_steps, a.device, on_done=on_done,
                         rows=[e for e, _, _ in arms])  # one row per encoder, pooling its training seeds
        timings[f"eval {protocol}"] = time.perf_counter() - t0
        # cells are {"mean", "se", ...}; ray_probe (what the static ablation can detect) is not a rate
        means = {r: {k: v["mean"] for k, v in report["table"][r]["Lift"].items() if isinstance(v, dict) and "mean" in v}
                 for r in report["runs"]}
        jsonl(phase="eval", protocol=protocol, episodes=size.episodes, seconds=round(timings[f"eval {protocol}"], 1),
              table=means)
        tables[protocol] = Path(report["markdown"]).read_text()
    total = time.perf_counter() - t_start
    jsonl(phase="total", size=a.size, seconds=round(total, 1))
    command = "python benchmarks/viewpoint_table.py " + " ".join(sys.argv[1:])
    text = section(a.size, size, command, tables, timings, total, a.ring, seeds)
    (a.out / "results.md").write_text(text)
    if a.docs:
        replace_section(a.docs, a.size, text)


def section(name: str, size: Size, command: str, tables: dict[str, str], timings: dict[str, float],
            total: float, ring: bool = False, seeds: list[int] | None = None) -> str:
    ring_text = (f"; Variant on the held-out ring |azimuth| {RING['azimuth_min_deg']:g}-{RING['azimuth_deg']:g}°"
                 if ring else "")
    title = {"a": "Protocol (a): demos from the default cameras only",
             "b": "Protocol (b): demos from perturbed static cameras" + ring_text,
             "c": f"Protocol (c): RoboCasa-like: robot base with its static cameras jittered ±{BASE_JITTER[0]:g} m x "
                  f"±{BASE_JITTER[1]:g} m per episode, cube within ±{PLACEMENT_RANGE:g} m, default camera offsets; "
                  "poses in the scene-fixed table frame"}
    lines = [f"<!-- viewpoint_table:{name} -->", f"### `--size {name}`", "",
             f"Command: `{command}`", "", f"Machine: {machine()}", "",
             f"Settings: {size.demos} Lift demos at {size.image}x{size.image}, cameras {', '.join(CAMERAS)}; "
             f"{size.preset} preset, width {size.width}, backbone depth {size.depth}, decoder blocks {size.blocks}; "
             f"{size.steps} steps of batch {size.batch}, lr {size.lr}; "
             + (f"training seeds {', '.join(map(str, seeds))}, each arm " if seeds and len(seeds) > 1 else "")
             + f"{size.episodes} evaluation episodes per condition"
             + (f" and training seed ({size.episodes * len(seeds)} per cell)." if seeds and len(seeds) > 1 else "."),
             ""]
    for p, table in tables.items():
        lines += [f"#### {title[p]}", "", table.strip(), ""]
    phases = ", ".join(f"{k} {v:.0f}" for k, v in timings.items())
    lines += [f"Wall time per phase (s): {phases}; total {total:.0f}.",
              f"<!-- /viewpoint_table:{name} -->", ""]
    return "\n".join(lines)


def replace_section(path: Path, name: str, text: str) -> None:
    old = path.read_text() if path.exists() else ""
    pattern = re.compile(rf"<!-- viewpoint_table:{re.escape(name)} -->.*?<!-- /viewpoint_table:{re.escape(name)} "
                         r"-->\n?", re.S)
    path.write_text(pattern.sub(lambda m: text, old) if pattern.search(old) else old.rstrip() + "\n\n" + text)


if __name__ == "__main__":
    main()
