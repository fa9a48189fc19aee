"""Closed-loop evaluation on robosuite: success under the training cameras (Default) and under
perturbed static cameras (Variant), the RayViT paper's protocol (docs/eval.md).

Any object satisfying :class:`ChunkPolicy` can be evaluated: the trained
:class:`raydata.train.rollout.Policy` (through :class:`TrainedPolicy`) and the scripted experts
(:class:`ExpertPolicy`, which validates the harness itself). Each observation carries every
camera's *current* K and ``cam_from_world`` in the policy's world frame, so a ray-conditioned
policy computes its rays from the cameras it actually sees.

Episode ``i`` of every condition starts from the same object placement (robosuite draws placements
from numpy's global generator, seeded per episode), so the drop Default − Variant measures the
cameras, not the luck of the draw. Variant cameras are drawn with :func:`raydata.sim.perturb.perturb_cameras`
after each ``reset`` (the environment never hard-resets, which would reload the XML and drop the edit).
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

os.environ.setdefault("MUJOCO_GL", "egl")  # mujoco picks its GL backend at import: headless EGL unless MUJOCO_GL is set

import mujoco
import numpy as np

from raydata.errors import EvalError as EvalError
from raydata.geometry import DEFAULT_PATCH_SIZE
from raydata.sim.cameras import CameraRig
from raydata.sim.env import DEFAULT_CAMERAS, SimEnv
from raydata.sim.errors import SimError
from raydata.sim.frames import MUJOCO_WORLD, ROBOT_BASE, frame_body, frame_from_world
from raydata.sim.perturb import PerturbRanges
from raydata.sim.tasks import SimTask, get_task

if TYPE_CHECKING:  # torch loads only with a checkpoint: the scripted expert runs without it
    from raydata.train.meta import CheckpointMeta
    from raydata.train.rollout import Policy

CONDITIONS = ("default", "variant")
# Where a ray-conditioned policy's rays come from (docs/eval.md, "Ray-use probes"):
# observed: the cameras the images come from; training: the ray ablation (Variant images, rays of the
# unperturbed training cameras); wrist-shuffle: cameras that move within an episode (eye-in-hand) get
# the K and pose of a random frame of the training store; training-pose: static cameras get the K and
# pose of a random training frame, one per episode (detects ray use only where static poses varied in
# training: :attr:`TrainingPoses.static_constant`).
RAY_MODES = ("observed", "training", "wrist-shuffle", "training-pose")
PROBE_MODES = ("wrist-shuffle", "training-pose")  # draw from the training store's poses


@dataclass
class Observation:
    """What a policy sees at a re-planning step. Poses are OpenCV ``cam_from_world`` (4x4, metres)
    in the policy's world frame; ``env_obs`` is robosuite's observation dict (for scripted experts)."""

    images: dict[str, np.ndarray]  # (H, W, 3) uint8, row 0 at the top; {} if the policy uses no images
    intrinsics: dict[str, np.ndarray]  # (3, 3) K of that image, pixels
    cam_from_world: dict[str, np.ndarray]  # (4, 4)
    task: str  # the language instruction
    env_obs: dict[str, Any]
    step: int  # control steps executed so far in the episode
    # The K / poses a ray-conditioned policy computes its rays from: the observed ones, unless the
    # ray ablation (``rays="training"``) substitutes the training (unperturbed) cameras' geometry.
    ray_intrinsics: dict[str, np.ndarray] | None = None
    ray_cam_from_world: dict[str, np.ndarray] | None = None


@dataclass
class TrainingPoses:
    """The cameras' K and ``cam_from_world`` of every frame of a training store, for the ray probes.

    ``moving``: cameras whose pose changes within an episode (eye-in-hand); ``static_std``: for the
    other cameras, the largest standard deviation of a pose or K entry over all training frames. Where
    it is 0 (``static_constant``) the static rays never varied in training, so no probe that swaps
    them can tell "rays unused" from "rays never informative".
    """

    intrinsics: dict[str, np.ndarray]      # (N, 3, 3)
    cam_from_world: dict[str, np.ndarray]  # (N, 4, 4)
    moving: list[str]
    static_std: dict[str, float]

    @property
    def static_constant(self) -> bool:
        return all(v == 0.0 for v in self.static_std.values())

    @classmethod
    def from_store(cls, url: str, cameras: Sequence[str],
                   storage_options: dict[str, Any] | None = None) -> TrainingPoses:
        """Read the poses of ``cameras`` from the store (or dataset) at ``url``."""
        from raydata.dataset import open_store
        from raydata.store import format as fmt

        try:
            reader = open_store(url, storage_options)
            n = reader.num_frames
            K = {c: np.asarray(reader.lowdim(fmt.camera_array(c, "intrinsics")))[:n].reshape(n, 3, 3) for c in cameras}
            T = {c: np.asarray(reader.lowdim(fmt.camera_array(c, "cam_from_world")))[:n].reshape(n, 4, 4)
                 for c in cameras}
            ends = np.asarray(reader.episode_ends, dtype=np.int64)
        except Exception as exc:  # moved, deleted, uncalibrated: the probe cannot run without it
            raise EvalError(f"ray probes need the training store's camera poses: {url}: {exc}") from None
        starts = np.concatenate([[0], ends[:-1]])
        first = starts[np.searchsorted(ends, np.arange(n), side="right")]
        moving = [c for c in cameras if n and bool(np.any(np.abs(T[c] - T[c][first]) > 1e-9))]
        static_std = {c: _largest_std(K[c], T[c]) for c in cameras if c not in moving}
        return cls(K, T, moving, static_std)

    def summary(self) -> dict[str, Any]:
        return {"moving": list(self.moving), "static_std": dict(self.static_std),
                "static_constant": self.static_constant}


def _largest_std(*arrays: np.ndarray) -> float:
    """The largest per-entry std over frames, exactly 0 for identical frames (float32 std is not)."""
    values = [np.asarray(a, dtype=np.float64) for a in arrays if len(a)]
    if not values or all(np.ptp(a, axis=0).max() == 0 for a in values):
        return 0.0
    return float(max(a.std(axis=0).max() for a in values))


class ChunkPolicy(Protocol):
    """Observation -> action chunk ``(H, A)``; the harness executes it open-loop, then re-plans."""

    name: str
    cameras: Sequence[str]  # cameras to render for it
    image_size: tuple[int, int]  # (H, W) to render at
    world_frame: str  # frame of the poses it expects: a body name (e.g. robot0_base) or "mujoco_world"
    uses_images: bool  # False: render only each episode's first frame (rendering is ~85 % of CPU time)

    def reset(self, sim: SimEnv, seed: int) -> None: ...

    def __call__(self, obs: Observation) -> np.ndarray: ...


class ExpertPolicy:
    """A task's scripted expert as a policy: chunks of one action, i.e. closed loop. It acts on
    robosuite's object observations, so it needs no images (camera geometry still comes every step)."""

    uses_images = False

    def __init__(self, cameras: Sequence[str] = DEFAULT_CAMERAS, image_size: tuple[int, int] = (128, 128),
                 world_frame: str = ROBOT_BASE) -> None:
        self.name = "scripted expert"
        self.cameras: Sequence[str] = list(cameras)
        self.image_size = image_size
        self.world_frame = world_frame
        self._expert: Callable[[dict[str, Any]], np.ndarray] | None = None

    def reset(self, sim: SimEnv, seed: int) -> None:
        self._expert = sim.task.expert(sim.env)  # the plan reads the freshly placed objects

    def __call__(self, obs: Observation) -> np.ndarray:
        assert self._expert is not None, "reset() first"
        return self._expert(obs.env_obs)[None]


class TrainedPolicy:
    """A :class:`raydata.train.rollout.Policy` checkpoint; its diffusion noise is seeded per episode."""

    uses_images = True

    def __init__(self, policy: Policy, world_frame: str, name: str = "policy") -> None:
        import torch

        self.policy = policy
        self.name = name
        self.cameras: Sequence[str] = list(policy.cameras)
        self.image_size: tuple[int, int] = policy.meta.image_size
        self.world_frame = world_frame
        self._generator = torch.Generator(device=policy.device)
        self._training_poses: TrainingPoses | None = None
        self.storage_options: dict[str, Any] | None = None

    def training_poses(self) -> TrainingPoses:
        """The poses of the store the checkpoint was trained on (read once), for the ray probes."""
        if self._training_poses is None:
            store = self.policy.meta.store
            if not store:
                raise EvalError(f"{self.name}: its metadata names no training store; the ray probes need its poses")
            self._training_poses = TrainingPoses.from_store(store, self.cameras, self.storage_options)
        return self._training_poses

    @classmethod
    def load(cls, checkpoint: str | Path, device: str | None = None, world_frame: str | None = None,
             storage_options: dict[str, Any] | None = None) -> TrainedPolicy:
        """Load ``checkpoint`` (a ``.pt`` file, a run folder or its ``checkpoints/`` folder).

        The world frame comes from ``world_frame``, else the checkpoint's metadata, else the attrs
        of the store it was trained on.
        """
        from raydata.train.rollout import Policy

        path = resolve_checkpoint(checkpoint)
        policy = Policy.load(path, device=device)
        frame = world_frame or policy.meta.world_frame or _store_world_frame(policy.meta, path, storage_options)
        loaded = cls(policy, frame, name=str(path))
        loaded.storage_options = storage_options
        return loaded

    def reset(self, sim: SimEnv, seed: int) -> None:
        action_dim = self.policy.meta.action_dim
        if action_dim != sim.env.action_dim:
            raise EvalError(f"{self.name}: policy outputs {action_dim}-D actions, {sim.task.name} takes "
                            f"{sim.env.action_dim}-D (robosuite OSC_POSE)")
        if sim.task.instruction not in self.policy.tasks:
            raise EvalError(f"{self.name}: task instruction {sim.task.instruction!r} of {sim.task.name} was not "
                            f"in the training store; its tasks are {self.policy.tasks}")
        self._generator.manual_seed(seed)

    @property
    def patch_size(self) -> int:
        """The ray patch size of its first camera (the figure draws ray maps at it)."""
        return self.policy.meta.camera_info[self.cameras[0]].patch_size

    def __call__(self, obs: Observation) -> np.ndarray:
        K = obs.ray_intrinsics if obs.ray_intrinsics is not None else obs.intrinsics
        T = obs.ray_cam_from_world if obs.ray_cam_from_world is not None else obs.cam_from_world
        return self.policy(obs.images, K, T, obs.task, generator=self._generator)


def resolve_checkpoint(path: str | Path) -> Path:
    """The ``.pt`` file for a file, a run folder (``checkpoints/last.pt``) or a checkpoints folder."""
    p = Path(path)
    for candidate in (p, p / "checkpoints" / "last.pt", p / "last.pt"):
        if candidate.is_file():
            return candidate
    raise EvalError(f"checkpoint {p} not found (looked for {p}, {p / 'checkpoints' / 'last.pt'}, {p / 'last.pt'})")


def _checkpoint_folder(run: Path) -> Path:
    return run / "checkpoints" if (run / "checkpoints").is_dir() else run


def kept_checkpoints(run: str | Path) -> list[Path]:
    """A run's kept epoch checkpoints (``checkpoints/epoch_NNN.pt``, by epoch), else its ``last.pt``;
    a ``.pt`` file is itself."""
    run = Path(run)
    if run.is_file():
        return [run]
    epochs = sorted(_checkpoint_folder(run).glob("epoch_*.pt"), key=lambda f: _epoch_of(f) or 0)
    return epochs or [resolve_checkpoint(run)]


def _epoch_of(path: Path) -> int | None:
    stem = path.stem
    return int(stem[6:]) if stem.startswith("epoch_") and stem[6:].isdigit() else None


SELECTIONS = "last, best-of or epoch:N"


def select_checkpoints(run: str | Path, select: str = "last") -> list[Path]:
    """The checkpoints ``select`` names: ``last`` (``last.pt``), ``epoch:N`` (``epoch_NNN.pt``) or
    ``best-of`` (every kept checkpoint: the caller evaluates each and keeps :func:`best_of`'s pick)."""
    run = Path(run)
    if select == "last":
        return [resolve_checkpoint(run)]
    if select == "best-of":
        return kept_checkpoints(run)
    if select.startswith("epoch:") and select[6:].isdigit():
        from raydata.train.loop import epoch_checkpoint_name

        target = _checkpoint_folder(run) / epoch_checkpoint_name(int(select[6:]))
        if not target.is_file():
            kept = [f.name for f in sorted(_checkpoint_folder(run).glob("epoch_*.pt"))]
            raise EvalError(f"{run}: no checkpoint {target.name}; kept: "
                            f"{', '.join(kept) or 'none (train with --keep-epochs)'}")
        return [target]
    raise EvalError(f"--select {select!r}: choose {SELECTIONS}")


def best_of(default_rates: dict[Path, float]) -> Path:
    """The selection rule of ``--select best-of``: the highest Default success rate; a tie goes to the
    later checkpoint (more training, as the paper's best of epochs 30/40/50 would read it)."""
    order = list(default_rates)  # in epoch order, as kept_checkpoints lists them
    return max(order, key=lambda p: (default_rates[p], order.index(p)))


def _store_world_frame(meta: CheckpointMeta, checkpoint: Path, storage_options: dict[str, Any] | None = None) -> str:
    from raydata.dataset import open_store

    store = meta.store
    if store is None:
        raise EvalError(f"{checkpoint}: its metadata has no world_frame and names no training store; pass "
                        f"--world-frame (e.g. {ROBOT_BASE} or {MUJOCO_WORLD})")
    try:
        return str(open_store(store, storage_options).info.world_frame)
    except Exception as exc:  # gone, moved or unreadable: the user must say which frame
        raise EvalError(f"{checkpoint}: its metadata has no world_frame and its training store {store!r} cannot "
                        f"be read ({exc}); pass --world-frame (e.g. {ROBOT_BASE} or {MUJOCO_WORLD})") from None


@dataclass
class EpisodeRecord:
    """One evaluation episode. ``perturbation``: per perturbed camera, the drawn change;
    ``look_at``: the orbit centre in the policy's world frame (metres); ``cam_from_world``: the poses
    of the first observation."""

    condition: str
    episode: int
    seed: int
    success: bool
    steps: int
    replans: int
    seconds: float
    perturbation: dict[str, dict[str, float]] = field(default_factory=dict)
    look_at: dict[str, list[float]] = field(default_factory=dict)
    cam_from_world: dict[str, list[list[float]]] = field(default_factory=dict)


@dataclass
class EvalResult:
    task: str
    policy: str
    episodes: int
    conditions: list[str]
    ranges: PerturbRanges
    seed: int
    max_steps: int
    world_frame: str
    rays: str = "observed"
    ray_probe: dict[str, Any] | None = None  # TrainingPoses.summary() of the probe modes
    records: list[EpisodeRecord] = field(default_factory=list)
    first_observation: dict[str, Observation] = field(default_factory=dict)  # condition -> episode 0, step 0

    def success_rate(self, condition: str) -> float | None:
        rows = [r for r in self.records if r.condition == condition]
        return sum(r.success for r in rows) / len(rows) if rows else None

    @property
    def drop(self) -> float | None:
        """Default − Variant success rate (fraction); None unless both ran."""
        d, v = self.success_rate("default"), self.success_rate("variant")
        return None if d is None or v is None else d - v

    def to_dict(self) -> dict[str, Any]:
        summary = {}
        for c in self.conditions:
            rows = [r for r in self.records if r.condition == c]
            summary[c] = {"success_rate": self.success_rate(c), "successes": sum(r.success for r in rows),
                          "episodes": len(rows),
                          "mean_steps": float(np.mean([r.steps for r in rows])) if rows else None}
        return {"task": self.task, "policy": self.policy, "episodes": self.episodes, "seed": self.seed,
                "max_steps": self.max_steps, "world_frame": self.world_frame, "rays": self.rays,
                "ray_probe": self.ray_probe, "ranges": asdict(self.ranges),
                "conditions": summary, "drop": self.drop, "records": [asdict(r) for r in self.records]}


class _Session:
    """One condition's environment and camera rig, built for a policy."""

    def __init__(self, task: SimTask, policy: ChunkPolicy, condition: str, ranges: PerturbRanges, seed: int,
                 rays: str = "observed") -> None:
        try:
            height, width = policy.image_size
            self.sim = SimEnv(task, list(policy.cameras), (height, width), seed=seed,
                              perturb=ranges if condition == "variant" else None)
        except SimError as exc:
            raise EvalError(f"{policy.name} cannot observe {task.name}: {exc}") from None
        frame = frame_body(policy.world_frame)
        try:
            frame_from_world(self.sim.model, self.sim.data, frame)
        except SimError:
            self.sim.close()
            raise EvalError(f"{policy.name} expects poses in world frame {policy.world_frame!r}, which {task.name} "
                            f"lacks (use a body name such as {ROBOT_BASE} or {MUJOCO_WORLD})") from None
        self.frame = frame
        self.rig = self.sim.rig if self.sim.rig.frame == frame else CameraRig(
            self.sim.model, list(policy.cameras), *policy.image_size, frame=frame)
        # Ray ablation: the geometry of the cameras the Variant perturbs, as built (no reset has
        # perturbed them yet). Static cameras: fixed for the whole session.
        self.training_geometry: dict[str, tuple[np.ndarray, np.ndarray]] | None = None
        self.rays = rays
        self.probe: TrainingPoses | None = None
        self._probe_rng = np.random.default_rng(seed)
        self._static_frame = 0
        if rays in PROBE_MODES:
            poses = getattr(policy, "training_poses", None)
            if poses is None:
                self.sim.close()
                raise EvalError(f"--rays {rays}: {policy.name} has no training store poses (it uses no rays)")
            self.probe = poses()
        if rays == "training" and self.sim.perturbed:
            mujoco.mj_forward(self.sim.model, self.sim.data)
            geometry = self.rig.geometry(self.sim.data)
            self.training_geometry = {n: geometry[n] for n in self.sim.perturbed}

    def observe(self, env_obs: dict[str, Any], step: int, render: bool) -> Observation:
        model, data = self.sim.model, self.sim.data
        mujoco.mj_forward(model, data)  # robosuite leaves positions one integration step stale
        geometry = self.rig.geometry(data)
        images = {n: self.rig.render(data, n) for n in self.rig.names} if render else {}
        obs = Observation(images=images, intrinsics={n: g[0] for n, g in geometry.items()},
                          cam_from_world={n: g[1] for n, g in geometry.items()},
                          task=self.sim.task.instruction, env_obs=env_obs, step=step)
        if self.training_geometry is not None:
            obs.ray_intrinsics = {**obs.intrinsics, **{n: g[0] for n, g in self.training_geometry.items()}}
            obs.ray_cam_from_world = {**obs.cam_from_world, **{n: g[1] for n, g in self.training_geometry.items()}}
        if self.probe is not None:
            p = self.probe
            n = len(next(iter(p.cam_from_world.values())))
            if self.rays == "wrist-shuffle":  # a fresh random training frame at every re-plan
                frame, swapped = int(self._probe_rng.integers(n)), p.moving
            else:  # one training pose per episode, as a static camera has
                frame, swapped = self._static_frame, [c for c in p.cam_from_world if c not in p.moving]
            obs.ray_intrinsics = {**obs.intrinsics, **{c: p.intrinsics[c][frame] for c in swapped}}
            obs.ray_cam_from_world = {**obs.cam_from_world, **{c: p.cam_from_world[c][frame] for c in swapped}}
        return obs

    def start_episode(self, seed: int) -> None:
        """Seed the probes' draws from the episode's seed (same draws whatever ran before)."""
        self._probe_rng = np.random.default_rng([seed, 7])
        if self.probe is not None:
            self._static_frame = int(self._probe_rng.integers(len(next(iter(self.probe.cam_from_world.values())))))

    def look_at(self) -> dict[str, list[float]]:
        """The orbit centres of the perturbed cameras in the rig's frame."""
        T = frame_from_world(self.sim.model, self.sim.data, self.frame)
        return {n: (T[:3, :3] @ p + T[:3, 3]).tolist() for n, p in self.sim.look_at.items()}

    def close(self) -> None:
        if self.rig is not self.sim.rig:
            self.rig.close()
        self.sim.close()


def episode_seed(seed: int, episode: int) -> int:
    """The seed of episode ``episode``'s placement, perturbation and policy noise (same in every condition)."""
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])


def run_episode(session: _Session, policy: ChunkPolicy, condition: str, episode: int, seed: int,
                max_steps: int) -> tuple[EpisodeRecord, Observation]:
    """Reset, perturb (Variant), then alternate: observe, predict a chunk, execute it open-loop.
    Ends at the first step the task's success check holds, or after ``max_steps`` control steps."""
    sim = session.sim
    t0 = time.perf_counter()
    s = episode_seed(seed, episode)
    np.random.seed(s)  # robosuite's placement samplers draw from numpy's global generator
    env_obs = sim.reset(np.random.default_rng(s))
    policy.reset(sim, s)
    session.start_episode(s)
    steps = replans = 0
    success = False
    first: Observation | None = None
    while steps < max_steps and not success:
        obs = session.observe(env_obs, steps, render=policy.uses_images or first is None)
        first = first or obs
        chunk = np.asarray(policy(obs), dtype=np.float64)
        replans += 1
        if chunk.ndim != 2 or chunk.shape[1] != sim.env.action_dim or len(chunk) == 0:
            raise EvalError(f"{policy.name} returned an action chunk of shape {chunk.shape}; "
                            f"expected (H, {sim.env.action_dim})")
        for action in chunk:
            env_obs = sim.step(action)
            steps += 1
            success = sim.success()
            if success or steps >= max_steps:
                break
    assert first is not None
    record = EpisodeRecord(
        condition=condition, episode=episode, seed=s, success=success, steps=steps, replans=replans,
        seconds=time.perf_counter() - t0,
        perturbation={n: asdict(p) for n, p in sim.last_perturbation.items()} if condition == "variant" else {},
        look_at=session.look_at() if condition == "variant" else {},
        cam_from_world={n: T.tolist() for n, T in first.cam_from_world.items()},
    )
    return record, first


def evaluate(policy: ChunkPolicy, task_name: str, episodes: int = 10, conditions: Sequence[str] = CONDITIONS,
             ranges: PerturbRanges = PerturbRanges(), seed: int = 0, max_steps: int | None = None,
             on_episode: Callable[[EpisodeRecord], None] | None = None, rays: str = "observed") -> EvalResult:
    """Evaluate ``policy`` on ``task_name`` for ``episodes`` episodes per condition.

    ``max_steps`` defaults to twice the task's expert attempt limit (control steps at 20 Hz).
    ``rays="training"`` is the ray ablation: the images come from the (perturbed) cameras, the
    rays from the training cameras' K and poses, so a policy that ignores geometry scores the same.
    ``rays="wrist-shuffle"`` / ``"training-pose"`` are the ray-use probes of :data:`RAY_MODES`
    (rays of another training frame for the moving / the static cameras); ``result.ray_probe``
    says which cameras moved and whether the static ones ever varied in training.
    """
    if rays not in RAY_MODES:
        raise EvalError(f"unknown ray mode {rays!r}; choose from {', '.join(RAY_MODES)}")
    task = get_task(task_name, need_expert=False)
    unknown = [c for c in conditions if c not in CONDITIONS]
    if unknown or not conditions:
        raise EvalError(f"unknown condition(s) {unknown or list(conditions)}; choose from {', '.join(CONDITIONS)}")
    if episodes < 1:
        raise EvalError(f"episodes must be >= 1, got {episodes}")
    limit = max_steps or 2 * task.max_steps
    result = EvalResult(task=task.name, policy=policy.name, episodes=episodes, conditions=list(conditions),
                        ranges=ranges, seed=seed, max_steps=limit, world_frame=policy.world_frame, rays=rays)
    for condition in conditions:
        session = _Session(task, policy, condition, ranges, seed, rays)
        if session.probe is not None:
            result.ray_probe = session.probe.summary()
        elif rays == "training" and hasattr(policy, "training_poses"):
            # Qualifies the ablation (did the static rays ever vary in training?); with the training
            # store gone it still runs, unqualified.
            with contextlib.suppress(EvalError):
                result.ray_probe = policy.training_poses().summary()
        try:
            for e in range(episodes):
                record, first = run_episode(session, policy, condition, e, seed, limit)
                result.records.append(record)
                result.first_observation.setdefault(condition, first)
                if on_episode:
                    on_episode(record)
        finally:
            session.close()
    return result


SELECTION_RULE = "highest Default success rate; ties go to the later epoch"


@dataclass
class Candidate:
    """One checkpoint of a ``--select`` and its evaluation."""

    checkpoint: Path
    policy: TrainedPolicy
    result: EvalResult


@dataclass
class Selection:
    """What ``--select`` evaluated (in epoch order) and the candidate it keeps (:func:`best_of`'s pick
    when there are several)."""

    candidates: list[Candidate]
    picked: Candidate

    def to_dict(self) -> dict[str, Any]:
        """The picked result's :meth:`EvalResult.to_dict`; with several candidates, ``selection``
        adds the rule, the pick and every candidate's success rates."""
        report = self.picked.result.to_dict()
        if len(self.candidates) > 1:
            report["selection"] = {
                "rule": SELECTION_RULE, "selected": str(self.picked.checkpoint),
                "candidates": [{"checkpoint": str(c.checkpoint), **{k: c.result.success_rate(k)
                                                                    for k in c.result.conditions}}
                               for c in self.candidates]}
        return report


def evaluate_selected(run: str | Path, task_name: str, select: str = "last", episodes: int = 10,
                      conditions: Sequence[str] = CONDITIONS, ranges: PerturbRanges = PerturbRanges(),
                      seed: int = 0, max_steps: int | None = None, rays: str = "observed", device: str | None = None,
                      world_frame: str | None = None, storage_options: dict[str, Any] | None = None,
                      on_candidate: Callable[[Path, int], Callable[[EpisodeRecord], None] | None] | None = None,
                      ) -> Selection:
    """Evaluate the checkpoints of ``run`` that ``select`` names (:func:`select_checkpoints`) and
    keep one: the only one, or for ``best-of`` the highest Default success (:func:`best_of`).

    Args:
        run: a ``.pt`` file, a run folder or its ``checkpoints/`` folder.
        task_name, episodes, conditions, ranges, seed, max_steps, rays: as for :func:`evaluate`.
        select: ``last``, ``epoch:N`` or ``best-of``.
        device, world_frame, storage_options: as for :meth:`TrainedPolicy.load` (the options reach
            the training store, read when the checkpoint names no world frame).
        on_candidate: called with each checkpoint and the number of candidates before it is
            evaluated; returns the ``on_episode`` callback of its evaluation, or None.

    Returns:
        The :class:`Selection`.

    Raises:
        EvalError: no such checkpoint, an unknown selection, or ``best-of`` without the default condition.
    """
    paths = select_checkpoints(run, select)
    if len(paths) > 1 and "default" not in conditions:
        raise EvalError("--select best-of picks by Default success: include default in --conditions")
    candidates = []
    for path in paths:
        policy = TrainedPolicy.load(path, device=device, world_frame=world_frame, storage_options=storage_options)
        on_episode = on_candidate(path, len(paths)) if on_candidate is not None else None
        result = evaluate(policy, task_name, episodes, conditions, ranges, seed, max_steps, on_episode, rays=rays)
        candidates.append(Candidate(path, policy, result))
    if len(candidates) == 1:
        return Selection(candidates, candidates[0])
    # every candidate ran Default (checked above), so each has a rate
    rates = {c.checkpoint: c.result.success_rate("default") or 0.0 for c in candidates}
    best = best_of(rates)
    return Selection(candidates, next(c for c in candidates if c.checkpoint == best))


def eval_figure(result: EvalResult, out: str | Path, patch_size: int = DEFAULT_PATCH_SIZE) -> Path:
    """A PNG: per camera, the first frame of episode 0 under each condition with its ray-direction
    map, and every camera's frustum per condition in the world frame (one colour per camera, the
    Variant dashed). Returns ``out``."""
    from raydata.geometry import patch_rays
    from raydata.viz import CAMERA_COLORS, image_panel, new_figure, plot_frustums, ray_map_rgb, save_figure

    conds = [c for c in result.conditions if c in result.first_observation]
    cams = list(result.first_observation[conds[0]].images)
    cols, rows = 2 * len(conds), max(len(cams), 2)
    fig = new_figure((2.0 * cols + 2.3 * rows, 2.1 * rows))
    grid = fig.add_gridspec(rows, cols + rows)
    frustums: dict[str, tuple[np.ndarray, np.ndarray, int, int]] = {}
    styles: dict[str, dict[str, str]] = {}
    for row, cam in enumerate(cams):
        distinct: dict[str, tuple[np.ndarray, np.ndarray, int, int]] = {}  # condition -> a pose not seen before
        for i, cond in enumerate(conds):
            obs = result.first_observation[cond]
            rgb, K, pose = obs.images[cam], obs.intrinsics[cam], obs.cam_from_world[cam]
            h, w = rgb.shape[:2]
            p = patch_size if h % patch_size == 0 and w % patch_size == 0 else 1
            image_panel(fig, grid[row, 2 * i], rgb, f"{cam}\n{cond}")
            image_panel(fig, grid[row, 2 * i + 1], ray_map_rgb(patch_rays(K, pose, h, w, p), (h, w)), f"{cond} rays")
            if not any(np.allclose(pose, g[1]) for g in distinct.values()):
                distinct[cond] = (K, pose, h, w)
        # A camera no condition moved (eye-in-hand, same placement) is drawn once, under its own name.
        for cond, geometry in distinct.items():
            label = cam if len(distinct) == 1 else f"{cam} ({cond})"
            frustums[label] = geometry
            styles[label] = {"color": CAMERA_COLORS[row % len(CAMERA_COLORS)], "ls": "--" if cond == "variant" else "-"}
    ax3 = fig.add_subplot(grid[:, cols:], projection="3d")
    plot_frustums(ax3, frustums, styles=styles, world_name=result.world_frame)
    ax3.set_title(f"cameras at episode 0, world frame {result.world_frame}", fontsize=8)
    rates = ", ".join(f"{c} {result.success_rate(c):.0%}" for c in result.conditions)
    fig.suptitle(f"{result.task}: {result.policy} — {rates}", fontsize=9)
    return save_figure(fig, out)
