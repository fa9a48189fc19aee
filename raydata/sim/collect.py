"""Collecting scripted-expert demos: render every step, keep the successful ones, store and HDF5."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import mujoco
import numpy as np

from raydata.sim.env import DEFAULT_CAMERAS, SimEnv
from raydata.sim.frames import ROBOT_BASE
from raydata.sim.hdf5 import RobomimicWriter
from raydata.sim.modelxml import CameraSpec
from raydata.sim.perturb import PerturbRanges
from raydata.sim.record import EpisodeRecorder
from raydata.sim.tasks import get_task
from raydata.store import Episode, StoreWriter

SUCCESS_HOLD_STEPS = 5  # an attempt ends once the task has stayed solved this many control steps


@dataclass
class Attempt:
    """One expert attempt; ``seconds`` covers the rollout and, if kept, writing the store and HDF5."""

    index: int
    success: bool
    steps: int
    seconds: float
    render_seconds: float  # of which rendering
    store_seconds: float = 0.0  # of which writing the episode (rays, zarr, HDF5)


@dataclass
class Rollout:
    """What one attempt recorded: per control step an instant, the expert's action and a sparse
    reward (1.0 while the task's success check holds, robosuite's unshaped reward)."""

    recorder: EpisodeRecorder
    actions: np.ndarray  # (T, A)
    rewards: np.ndarray  # (T,)
    success: bool
    render_seconds: float


@dataclass
class CollectSummary:
    task: str
    store: str
    hdf5: str | None
    attempts: list[Attempt] = field(default_factory=list)
    frames: int = 0

    @property
    def successes(self) -> int:
        return sum(a.success for a in self.attempts)

    @property
    def success_rate(self) -> float:
        return self.successes / len(self.attempts) if self.attempts else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "task": self.task, "store": self.store, "hdf5": self.hdf5, "episodes": self.successes,
            "attempts": len(self.attempts), "expert_success_rate": self.success_rate, "frames": self.frames,
            "seconds": sum(a.seconds for a in self.attempts),
            "render_seconds": sum(a.render_seconds for a in self.attempts),
            "store_seconds": sum(a.store_seconds for a in self.attempts),
        }


class _TimedRig:
    """Wraps a rig's ``capture`` to account the time spent rendering."""

    def __init__(self, rig: Any) -> None:
        self.rig = rig
        self.seconds = 0.0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.rig, name)

    def capture(self, data: mujoco.MjData) -> Any:
        t0 = time.perf_counter()
        try:
            return self.rig.capture(data)
        finally:
            self.seconds += time.perf_counter() - t0


def run_attempt(sim: SimEnv, rng: np.random.Generator, max_steps: int | None = None) -> Rollout:
    """Reset (perturbing cameras if configured) and let the expert act until the task has stayed
    solved for ``SUCCESS_HOLD_STEPS`` steps or ``max_steps`` (default: the task's limit) ran out."""
    obs = sim.reset(rng)
    expert = sim.task.expert(sim.env)
    rig = _TimedRig(sim.rig)
    rec = EpisodeRecorder(rig, sim.proprio)  # type: ignore[arg-type]
    actions: list[np.ndarray] = []
    rewards: list[float] = []
    solved = 0
    for _ in range(max_steps or sim.task.max_steps):
        mujoco.mj_forward(sim.model, sim.data)  # robosuite leaves positions one integration step stale
        rec.add(sim.data)
        actions.append(expert(obs))
        obs = sim.step(actions[-1])
        rewards.append(float(sim.success()))
        solved = solved + 1 if rewards[-1] else 0
        if solved >= SUCCESS_HOLD_STEPS:
            break
    return Rollout(rec, np.asarray(actions), np.asarray(rewards), solved >= SUCCESS_HOLD_STEPS, rig.seconds)


def collect(
    task_name: str,
    episodes: int,
    out: str | Path,
    *,
    cameras: list[str] | tuple[str, ...] = DEFAULT_CAMERAS,
    size: tuple[int, int] = (128, 128),
    seed: int = 0,
    hdf5: str | Path | None = None,
    perturb: PerturbRanges | None = None,
    extra_cameras: list[CameraSpec] | None = None,
    patch_size: int = 16,
    max_attempts: int | None = None,
    max_steps: int | None = None,
    on_attempt: Callable[[Attempt], None] | None = None,
) -> CollectSummary:
    """Collect ``episodes`` successful demos of ``task_name`` into the store ``out`` (and ``hdf5``).

    Failed attempts are dropped and counted in the success rate; at most ``max_attempts`` (default
    ``3 * episodes``) are made. Attempt ``k`` is seeded from ``(seed, k)``, so runs are reproducible.
    """
    task = get_task(task_name)
    sim = SimEnv(task, cameras, size, seed=seed, extra_cameras=extra_cameras, perturb=perturb)
    summary = CollectSummary(task=task.name, store=str(out), hdf5=str(hdf5) if hdf5 else None)
    h5 = RobomimicWriter(hdf5, sim.env_args()) if hdf5 else None
    try:
        source = {"simulator": "robosuite", "task": task.name, "seed": seed,
                  "world_from_base": sim.world_from_base().tolist(), "perturbations": {}}
        with StoreWriter(out, fps=sim.control_freq, world_frame=ROBOT_BASE, source=source) as writer:
            k = 0
            while summary.successes < episodes and k < (max_attempts or 3 * episodes):
                t0 = time.perf_counter()
                rollout = run_attempt(sim, np.random.default_rng([seed, k]), max_steps)
                rec, actions = rollout.recorder, rollout.actions
                t_store = time.perf_counter()
                if rollout.success:
                    perturbation = {n: vars(p) for n, p in sim.last_perturbation.items()}
                    source_id = f"sim:{task.name}:seed{seed}:attempt{k}"
                    if perturbation:
                        # Keyed by source id (meta/episode_source), not position: written with the
                        # episode's attrs, so a crash before its commit leaves no misaligned entry.
                        writer.info["source"].setdefault("perturbations", {})[source_id] = perturbation
                    episode = Episode(
                        source_id=source_id,
                        frames=rec.frames(actions, sim.control_freq),
                        cameras=rec.camera_infos(patch_size, {n: {"perturbation": p} for n, p in perturbation.items()}),
                        task=task.instruction,
                        report={"attempt": k, "perturbation": perturbation},
                    )
                    writer.append_episode(episode)
                    summary.frames += len(actions)
                    if h5 is not None:
                        obs = {k2: np.stack(v) for k2, v in rec.state.items()}
                        obs.update({f"{n}_image": np.stack(rec.rgb[n]) for n in rec.rig.names})
                        h5.add_demo(np.stack(rec.states), actions, obs, sim.model_xml(), rollout.rewards)
                done = time.perf_counter()
                attempt = Attempt(k, rollout.success, len(actions), done - t0, rollout.render_seconds, done - t_store)
                summary.attempts.append(attempt)
                if on_attempt:
                    on_attempt(attempt)
                k += 1
    finally:
        if h5 is not None:
            h5.close()
        sim.close()
    return summary
