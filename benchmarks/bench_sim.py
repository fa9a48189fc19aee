"""Rendered-and-stored frames/s of scripted Lift collection (3 cameras, 128x128), and where time goes.

Episode time is every attempt's rollout plus, for kept demos, writing them (rays, zarr), as
``raydata sim collect`` measures it. Baseline (same run): rendering alone, the same 3 cameras and
size, on a static scene. The ratio pipeline / baseline says how much the rest (physics, expert,
geometry, rays, zarr writes) costs. Prints JSON lines. ``--episodes`` and ``--size`` make it bigger.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--size", type=int, default=128)
    args = ap.parse_args()

    import mujoco

    from raydata.sim.collect import collect
    from raydata.sim.env import DEFAULT_CAMERAS, SimEnv
    from raydata.sim.tasks import get_task

    size = (args.size, args.size)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        summary = collect("Lift", args.episodes, Path(tmp) / "bench.zarr", cameras=DEFAULT_CAMERAS, size=size, seed=0)
        wall = time.perf_counter() - t0
    d = summary.to_dict()
    episode_s = d["seconds"]
    frames = d["frames"]

    sim = SimEnv(get_task("Lift"), DEFAULT_CAMERAS, size, seed=0)
    sim.reset()
    mujoco.mj_forward(sim.model, sim.data)
    sim.rig.capture(sim.data)
    n = max(frames // 2, 20)
    t0 = time.perf_counter()
    for _ in range(n):
        sim.rig.capture(sim.data)
    render_only_fps = n / (time.perf_counter() - t0)
    sim.close()

    pipeline_fps = frames / episode_s
    print(json.dumps({"bench": "sim_collect", "cameras": len(DEFAULT_CAMERAS), "size": args.size, "frames": frames,
                      "pipeline_frames_per_s": round(pipeline_fps, 2),
                      "pipeline_frames_per_s_incl_env_setup": round(frames / wall, 2),
                      "render_share": round(d["render_seconds"] / episode_s, 3),
                      "store_share": round(d["store_seconds"] / episode_s, 3),
                      "rest_share": round(1 - d["render_seconds"] / episode_s, 3),
                      "baseline_render_only_frames_per_s": round(render_only_fps, 2),
                      "ratio_pipeline_vs_render_only": round(pipeline_fps / render_only_fps, 3),
                      "wall_s": round(wall, 2)}))


if __name__ == "__main__":
    main()
