"""Does camera geometry reach the policy? A synthetic pose task that only the rays can solve.

One camera looks at a ball on a uniform grey ground from a new azimuth per episode (uniform in
+-60 deg; elevation and distance fixed). The action is the ball's WORLD (x, y). The image shows
only where the ball is relative to the camera, so without the camera pose the action is
ambiguous: a policy must combine the image with the rays to solve it.

The store is written through :class:`raydata.store.StoreWriter` (real K, ``cam_from_world`` and
the writer's patch-pooled Plücker rays); each encoder (``rgb``, ``rayvit-cls``, ``rayvit``) is
trained with ``raydata train rayvit`` (the CLI itself, in-process, ``--preset tiny``, one torch
thread) on the same store, steps, seed and losses (no cosine loss: one camera). Evaluation goes
through :class:`raydata.train.rollout.Policy`, which recomputes the rays from each observation's
K and pose, as a rollout does, so the training and evaluation ray paths are both exercised.

Reported (nMSE: mean over x, y of MSE / the evaluation set's variance; the prediction is the mean
of ``--samples`` diffusion draws, an estimate of the policy's posterior mean):

- ``in_range``: new episodes with azimuths in +-60 deg; ``held_out``: azimuths 60-75 deg (either
  side), never seen in training;
- ``wrong_rays``: the ray models fed the rays of the azimuth-0 camera instead of the true one;
- ``bound``: the best pose-blind predictor. The image is a function of the ball's position in the
  camera's yaw-aligned frame ``p' = R(-az) p`` only (a sphere on a uniform ground: nothing else in
  view changes with the azimuth), and ``p`` is uniform on a disc, so ``p'`` is independent of the
  azimuth. Any predictor that sees no pose therefore does at best ``E[p | p'] = E[R(az)] p' =
  (sin a / a) p'`` for azimuths uniform in ``+-a``: an nMSE of ``1 - (sin a / a)^2`` = 0.316 at
  a = 60 deg, in expectation. It is evaluated on the very same samples (reading ``p'`` exactly:
  a perfect image reader), and checked against a least-squares fit from ``p'`` to ``p`` on the
  training frames (``bound_fitted``). Off the training range that predictor is not the best
  pose-blind one (azimuths 60-75 deg shrink ``E[R(az)]`` to about 0.38): ``bound`` is the lower of
  it and ``E[R(az)] p'`` with the set's own azimuths (``bound_set``), so no pose-blind predictor,
  trained in range or not, scores below it.

Pass: ray models <= 0.2x the bound (in range and held out), wrong rays >= 0.8x the bound, rgb >=
0.9x the bound (in range). ``--json`` prints one JSON line per arm and a summary line.

    python benchmarks/ray_pathway.py --json [--out DIR] [--workers 2] [--size full|quick]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

ENCODERS = ("rgb", "rayvit-cls", "rayvit")
RAY_ENCODERS = ("rayvit-cls", "rayvit")
CAMERA = "cam"
TASK = "report the ball's world position"
THRESHOLDS = {"ray_max": 0.2, "wrong_rays_min": 0.8, "rgb_min": 0.9}


@dataclass(frozen=True)
class Size:
    """One benchmark size: data, training and evaluation."""

    episodes: int = 400            # training episodes (one azimuth each)
    frames: int = 8                # frames per episode (one ball position each)
    image: int = 32                # square image side; the tiny backbone's patch is 16 (a 2x2 grid)
    steps: int = 2000              # optimiser steps of every arm
    batch: int = 32
    lr: float = 1e-3
    eval_episodes: int = 64        # per evaluation set
    eval_frames: int = 4
    samples: int = 4               # diffusion draws averaged per prediction
    max_azimuth: float = 60.0      # training azimuths U(-a, a), degrees
    held_out: tuple[float, float] = (60.0, 75.0)
    seed: int = 0


SIZES = {
    "full": Size(),
    # The test suite's: same task, a fraction of the data and steps (tests/test_ray_pathway.py).
    # Measured (tiny preset, 32 px): the diffusion loss sits on a plateau for ~500 steps before the
    # observation pathway kicks in; rayvit in-range nMSE 0.75 at 250 steps, 0.09 at 1000, 0.019 at 1500.
    "quick": Size(episodes=120, frames=8, image=32, steps=1200, batch=32, eval_episodes=32, eval_frames=4),
}

# Scene: a camera at fixed elevation and distance orbiting the origin; balls uniform on a disc.
ELEVATION_DEG, DISTANCE, FOVY_DEG = 40.0, 1.0, 45.0
BALL_RADIUS, DISC_RADIUS = 0.07, 0.25
GREY, BALL_RGB = 128.0, (220.0, 60.0, 40.0)


def camera_pose(azimuth_deg: float) -> np.ndarray:
    """``cam_from_world`` of the camera at ``azimuth_deg`` about the world z axis (looking at the origin)."""
    from raydata.geometry import look_at

    az, el = math.radians(azimuth_deg), math.radians(ELEVATION_DEG)
    eye = DISTANCE * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    return look_at(eye, np.zeros(3), up=(0.0, 0.0, 1.0))


def render(K: np.ndarray, cam_from_world: np.ndarray, ball: np.ndarray, size: int) -> np.ndarray:
    """(H, W, 3) uint8: uniform grey with the ball's disc, anti-aliased (so sub-pixel shifts show)."""
    from raydata.geometry import project_points

    uv, depth = project_points(K, cam_from_world, ball[None])
    radius = BALL_RADIUS * K[0, 0] / depth[0]
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    dist = np.hypot(u - uv[0, 0], v - uv[0, 1])
    cover = np.clip(radius + 0.5 - dist, 0.0, 1.0)[..., None]
    img = GREY * (1 - cover) + np.asarray(BALL_RGB) * cover
    return img.round().astype(np.uint8)


def sample_balls(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) ball centres uniform on the disc (rotation-invariant: see the module docstring)."""
    r = DISC_RADIUS * np.sqrt(rng.uniform(0, 1, n))
    t = rng.uniform(0, 2 * np.pi, n)
    return np.stack([r * np.cos(t), r * np.sin(t), np.full(n, BALL_RADIUS)], axis=1)


@dataclass
class Split:
    """Frames of one set: images, the true pose per frame, the ball and the azimuth."""

    images: np.ndarray      # (N, H, W, 3) uint8
    poses: np.ndarray       # (N, 4, 4)
    balls: np.ndarray       # (N, 3)
    azimuths: np.ndarray    # (N,) degrees

    @property
    def actions(self) -> np.ndarray:
        return self.balls[:, :2]


def make_split(rng: np.random.Generator, azimuths: np.ndarray, frames: int, size: int) -> Split:
    """``frames`` balls per azimuth (one episode each), rendered from that azimuth's camera."""
    from raydata.geometry import intrinsics_from_fovy

    K = intrinsics_from_fovy(FOVY_DEG, size, size)
    az = np.repeat(azimuths, frames)
    balls = sample_balls(rng, len(az))
    poses = np.stack([camera_pose(a) for a in az])
    images = np.stack([render(K, T, b, size) for T, b in zip(poses, balls, strict=True)])
    return Split(images, poses, balls, az)


def write_store(path: Path, split: Split, frames: int, size: int) -> Path:
    """The training store: one episode per azimuth, through the project's writer (it pools the rays)."""
    from raydata.geometry import intrinsics_from_fovy
    from raydata.store import CameraFrames, CameraInfo, Episode, Frames, StoreWriter

    K = intrinsics_from_fovy(FOVY_DEG, size, size)
    info = {CAMERA: CameraInfo(height=size, width=size, patch_size=16, mount="static",
                               calibration={"method": "synthetic"})}
    with StoreWriter(path, fps=10, world_frame="ground", source={"generator": "benchmarks/ray_pathway.py"}) as w:
        for e in range(len(split.images) // frames):
            sl = slice(e * frames, (e + 1) * frames)
            w.append_episode(Episode(
                source_id=f"pose-{e}", task=TASK, cameras=info, action_names=["ball_x", "ball_y"],
                frames=Frames(timestamp=(np.arange(frames) * 100_000_000).astype(np.int64),
                              action=split.actions[sl].astype(np.float32),
                              cameras={CAMERA: CameraFrames(rgb=split.images[sl], intrinsics=K,
                                                            cam_from_world=split.poses[sl])}),
            ))
    return path


def train_args(store: Path, run: Path, encoder: str, size: Size) -> list[str]:
    """The ``raydata train rayvit`` command line of one arm: identical for every encoder but the name."""
    return ["train", "rayvit", "--store", str(store), "--preset", "tiny", "--encoder", encoder,
            "--steps", str(size.steps), "--batch-size", str(size.batch), "--lr", str(size.lr),
            "--seed", str(size.seed), "--cos-weight", "0", "--workers", "0", "--cache", "off",
            "--device", "cpu", "--out", str(run), "--ckpt-every", str(size.steps),
            "--log-every", "10", "--allow-placeholder-language", "--set", "policy.horizon=1"]


def train_arm(job: tuple[Path, Path, str, Size, int]) -> dict[str, Any]:
    """Train one encoder with the CLI, in this process; returns wall and CPU seconds."""
    import csv

    import torch

    from raydata.cli import main as cli

    store, run, encoder, size, threads = job
    torch.set_num_threads(threads)
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        cli.main(train_args(store, run, encoder, size), prog_name="raydata", standalone_mode=False)
    except SystemExit as exc:  # the CLI's one-line errors exit; name the arm
        raise RuntimeError(f"raydata train rayvit --encoder {encoder} exited {exc.code}") from None
    with open(run / "metrics.csv") as f:
        losses = [float(r["loss"]) for r in csv.DictReader(f)]
    return {"encoder": encoder, "train_seconds": round(time.perf_counter() - t0, 1),
            "train_cpu_seconds": round(time.process_time() - c0, 1),
            "final_loss": float(np.mean(losses[-5:])) if losses else None}


def predict(policy: Any, split: Split, ray_poses: np.ndarray, samples: int, seed: int) -> np.ndarray:
    """(N, 2) first action of the chunk, the mean of ``samples`` draws; rays from ``ray_poses``."""
    import torch

    from raydata.geometry import intrinsics_from_fovy

    size = split.images.shape[1]
    K = intrinsics_from_fovy(FOVY_DEG, size, size)
    g = torch.Generator().manual_seed(seed)
    draws = [policy({CAMERA: split.images}, {CAMERA: K}, {CAMERA: ray_poses}, TASK, generator=g)[:, 0, :2]
             for _ in range(samples)]
    return np.mean(draws, axis=0)


def nmse(pred: np.ndarray, target: np.ndarray) -> float:
    """Mean over dimensions of MSE / the target's variance."""
    return float(np.mean(np.mean((pred - target) ** 2, axis=0) / target.var(axis=0)))


def nmse_se(pred: np.ndarray, target: np.ndarray) -> float:
    """Standard error of :func:`nmse` over the samples (frames of one episode share a camera, so
    it is a slight underestimate)."""
    per_sample = np.mean((pred - target) ** 2 / target.var(axis=0), axis=1)
    return float(per_sample.std(ddof=1) / math.sqrt(len(per_sample)))


def camera_frame_xy(split: Split) -> np.ndarray:
    """``p' = R(-az) p``: what a perfect image reader recovers without the pose."""
    a = np.radians(split.azimuths)
    x, y = split.actions.T
    return np.stack([np.cos(a) * x + np.sin(a) * y, -np.sin(a) * x + np.cos(a) * y], axis=1)


def pose_blind(train: Split, sets: dict[str, Split], max_azimuth: float) -> dict[str, dict[str, Any]]:
    """The pose-blind predictors of the module docstring (``bound``, ``bound_training_range``,
    ``bound_set``, ``bound_fitted``), each scored on every evaluation set."""
    a = math.radians(max_azimuth)
    c = math.sin(a) / a
    X = camera_frame_xy(train)
    W, *_ = np.linalg.lstsq(X, train.actions, rcond=None)
    out: dict[str, dict[str, Any]] = {}
    for name, s in sets.items():
        az = np.radians(s.azimuths)
        mc, ms = float(np.mean(np.cos(az))), float(np.mean(np.sin(az)))
        M = np.array([[mc, -ms], [ms, mc]])  # E[R(az)] over this set's azimuths
        trained_range = nmse(c * camera_frame_xy(s), s.actions)
        own = nmse(camera_frame_xy(s) @ M.T, s.actions)
        out[name] = {"bound": min(trained_range, own), "bound_training_range": trained_range, "bound_set": own,
                     "bound_fitted": nmse(camera_frame_xy(s) @ W, s.actions),
                     "bound_expected": 1 - c * c if name == "in_range" else None}
    return out


def evaluate_arm(run: Path, encoder: str, sets: dict[str, Split], size: Size) -> dict[str, float]:
    """nMSE of one trained arm on every set, and with the azimuth-0 camera's rays (ray models)."""
    from raydata.train.rollout import Policy

    policy = Policy.load(run / "checkpoints" / "last.pt", device="cpu")
    scores: dict[str, float] = {}
    for name, s in sets.items():
        pred = predict(policy, s, s.poses, size.samples, size.seed)
        scores[name], scores[f"{name}_se"] = nmse(pred, s.actions), nmse_se(pred, s.actions)
        if encoder in RAY_ENCODERS:
            wrong = np.broadcast_to(camera_pose(0.0), s.poses.shape)
            scores[f"{name}_wrong_rays"] = nmse(predict(policy, s, wrong, size.samples, size.seed), s.actions)
    return scores


def verdict(arms: dict[str, dict[str, float]], bounds: dict[str, dict[str, float]],
            encoders: tuple[str, ...] = ENCODERS) -> dict[str, Any]:
    """Ratios to the bound and the pass/fail of each threshold (module docstring)."""
    checks: dict[str, dict[str, Any]] = {}
    for enc in encoders:
        for name in bounds:
            b = bounds[name]["bound"]
            if enc in RAY_ENCODERS:
                checks[f"{enc} {name}"] = {"ratio": arms[enc][name] / b, "max": THRESHOLDS["ray_max"]}
                checks[f"{enc} {name} wrong rays"] = {"ratio": arms[enc][f"{name}_wrong_rays"] / b,
                                                       "min": THRESHOLDS["wrong_rays_min"]}
            elif name == "in_range":  # rgb held out: no claim (pose-blind, and off the training range)
                checks[f"{enc} {name}"] = {"ratio": arms[enc][name] / b, "min": THRESHOLDS["rgb_min"]}
    for c in checks.values():
        c["pass"] = bool(c["ratio"] <= c["max"]) if "max" in c else bool(c["ratio"] >= c["min"])
        c["ratio"] = round(c["ratio"], 4)
    return {"checks": checks, "pass": all(c["pass"] for c in checks.values())}


def run(out: Path, size: Size, workers: int = 1, threads: int = 1,
        encoders: tuple[str, ...] = ENCODERS) -> dict[str, Any]:
    """Build the data, train every arm, evaluate; returns the report (see the module docstring)."""
    import torch

    torch.set_num_threads(threads)
    t0, c0 = time.perf_counter(), time.process_time()
    rng = np.random.default_rng(size.seed)
    a = size.max_azimuth
    train = make_split(rng, rng.uniform(-a, a, size.episodes), size.frames, size.image)
    lo, hi = size.held_out
    sets = {
        "in_range": make_split(rng, rng.uniform(-a, a, size.eval_episodes), size.eval_frames, size.image),
        "held_out": make_split(rng, rng.choice([-1, 1], size.eval_episodes) * rng.uniform(lo, hi, size.eval_episodes),
                               size.eval_frames, size.image),
    }
    store = write_store(out / "pose.zarr", train, size.frames, size.image)
    data_seconds = time.perf_counter() - t0
    jobs = [(store, out / "runs" / e, e, size, threads) for e in encoders]
    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
            trained = list(pool.map(train_arm, jobs))
    else:
        trained = [train_arm(j) for j in jobs]
    arms = {r["encoder"]: {**r, **evaluate_arm(out / "runs" / r["encoder"], r["encoder"], sets, size)}
            for r in trained}
    bounds = pose_blind(train, sets, a)
    report = {"size": asdict(size), "bounds": bounds, "arms": arms, **verdict(arms, bounds, encoders),
              "data_seconds": round(data_seconds, 1), "wall_seconds": round(time.perf_counter() - t0, 1),
              # this process (data, evaluation; training too with one worker) plus spawned trainers
              "cpu_seconds": round(time.process_time() - c0
                                   + (sum(r["train_cpu_seconds"] for r in trained) if workers > 1 else 0.0), 1)}
    return report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", choices=sorted(SIZES), default="full")
    ap.add_argument("--out", type=Path, help="work folder for the store and runs [default: a temporary one]")
    ap.add_argument("--workers", type=int, default=2, help="arms trained in parallel (spawned processes)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per training")
    ap.add_argument("--steps", type=int, help="override the size's training steps")
    ap.add_argument("--seed", type=int, help="override the size's seed")
    ap.add_argument("--json", action="store_true", help="print JSON lines: one per arm, then the summary")
    a = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(a.threads))
    size = SIZES[a.size]
    if a.steps is not None:
        size = replace(size, steps=a.steps)
    if a.seed is not None:
        size = replace(size, seed=a.seed)
    with tempfile.TemporaryDirectory(prefix="ray_pathway_") as tmp:
        out = a.out or Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        report = run(out, size, a.workers, a.threads)
    if a.json:
        for enc, row in report["arms"].items():
            print(json.dumps({"arm": enc, **{k: (round(v, 4) if isinstance(v, float) else v)
                                              for k, v in row.items()}}))
        print(json.dumps({k: v for k, v in report.items() if k != "arms"}))
    else:
        for name, b in report["bounds"].items():
            print(f"{name}: pose-blind bound {b['bound']:.3f} (fitted {b['bound_fitted']:.3f})")
        for enc, row in report["arms"].items():
            cells = ", ".join(f"{k} {v:.3f}" + (f" +- {row[k + '_se']:.3f}" if k + "_se" in row else "")
                              for k, v in row.items() if k in ("in_range", "held_out") or k.endswith("wrong_rays"))
            print(f"{enc:>10}: {cells}")
        for name, c in report["checks"].items():
            bar = f"<= {c['max']}" if "max" in c else f">= {c['min']}"
            print(f"{'PASS' if c['pass'] else 'FAIL'} {name}: {c['ratio']:.3f} x bound ({bar})")
        print(f"wall {report['wall_seconds']} s, CPU {report['cpu_seconds']} s")
    sys.exit(0 if report["pass"] else 1)


if __name__ == "__main__":
    main()
