"""Collecting scripted-expert demos: render every step, keep the successful ones, store and HDF5."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from raydata.errors import StoreInputError
from raydata.sim.env import DEFAULT_CAMERAS, SimEnv
from raydata.sim.frames import frame_from_world, frame_name
from raydata.sim.hdf5 import RobomimicWriter
from raydata.sim.modelxml import CameraSpec
from raydata.sim.options import DEFAULT_RENDER_SIZE, SceneVariation, collection_output
from raydata.sim.perturb import PerturbRanges
from raydata.sim.record import EpisodeRecorder
from raydata.sim.tasks import get_task
from raydata.store import Episode, StoreLayout, StoreWriter
from raydata.store.output import StoreOutput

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
    """One run of :func:`collect`. ``attempts`` are this run's; the ``series_*`` counts cover every
    attempt of this (task, seed) series recorded in the store, earlier (resumed) runs included."""

    task: str
    store: str
    hdf5: str | None
    attempts: list[Attempt] = field(default_factory=list)
    frames: int = 0
    already_stored: int = 0  # demos of the series in the store before this run
    series_attempts: int = 0
    series_successes: int = 0
    hdf5_missing: int = 0  # demos of the series in the store but not in the HDF5 file

    @property
    def successes(self) -> int:
        """Demos collected by this run."""
        return sum(a.success for a in self.attempts)

    @property
    def stored(self) -> int:
        """Demos of the series in the store after this run."""
        return self.already_stored + self.successes

    @property
    def success_rate(self) -> float:
        """The expert's success rate over all recorded attempts of the series."""
        return self.series_successes / self.series_attempts if self.series_attempts else 0.0

    def to_dict(self) -> dict[str, Any]:
        run_rate = self.successes / len(self.attempts) if self.attempts else None
        return {
            "task": self.task, "store": self.store, "hdf5": self.hdf5, "episodes": self.stored,
            "already_stored": self.already_stored, "collected": self.successes,
            "attempts": self.series_attempts, "expert_success_rate": self.success_rate,
            "run_attempts": len(self.attempts), "run_success_rate": run_rate,
            "hdf5_missing": self.hdf5_missing, "frames": self.frames,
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


def run_attempt(sim: SimEnv, seed: int, index: int, max_steps: int | None = None) -> Rollout:
    """Attempt ``index`` of series ``seed``: reset (perturbing cameras if configured) and let the
    expert act until the task has stayed solved for ``SUCCESS_HOLD_STEPS`` steps or ``max_steps``
    (default: the task's limit) ran out. Depends only on ``(seed, index)``, not on earlier attempts,
    so a resumed run can skip attempts and still reproduce the ones it makes."""
    np.random.seed([seed, index])  # robosuite's placement samplers draw from numpy's global generator
    obs = sim.reset(np.random.default_rng([seed, index]))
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


def collection_config(cameras: list[str] | tuple[str, ...], size: tuple[int, int], patch_size: int,
                      max_steps: int | None, perturb: PerturbRanges | None, extra_cameras: list[CameraSpec] | None,
                      scene: SceneVariation | None) -> dict[str, Any]:
    """The settings recorded per series in ``source.collections``; a resumed series must match them."""
    config: dict[str, Any] = {"cameras": list(cameras), "size": list(size), "patch_size": patch_size,
                              "max_steps": max_steps, "perturb": perturb.config() if perturb else None,
                              "extra_cameras": [repr(c) for c in extra_cameras or []]}
    if scene is not None:  # only then: series collected before scene variation existed resume unchanged
        config["scene"] = {"base_jitter_m": list(scene.base_jitter_m), "placement_range_m": scene.placement_range_m}
    return config


def scene_record(sim: SimEnv, scene: SceneVariation) -> dict[str, Any]:
    """``source.scene_variation``: the ranges, and which frame the store's poses and rays are in."""
    frame = frame_name(sim.rig.frame)
    return {"base_jitter_m": list(scene.base_jitter_m), "placement_range_m": scene.placement_range_m,
            "world_frame": frame, "world_frame_fixed_to": "scene" if sim.moves_base else "robot base",
            "world_from_frame": np.linalg.inv(frame_from_world(sim.model, sim.data, sim.rig.frame)).tolist()}


def series_id(task_name: str, seed: int) -> str:
    """The prefix of the source ids of one collection series; attempt ``k`` is ``<series>:attempt<k>``."""
    return f"sim:{task_name}:seed{seed}"


@dataclass(frozen=True)
class CollectRequest:
    """What :func:`run_collection` collects: ``episodes`` successful demos of ``task_name`` from series
    ``seed`` into the store ``out`` (and its HDF5 mirror ``hdf5``), and how they are rendered and stored.

    ``cameras``/``size``/``patch_size``/``extra_cameras`` are the rendered cameras; ``perturb`` orbits
    the static cameras per episode and ``scene`` varies the scene; ``max_steps`` cuts an attempt
    short (default: the task's limit) and ``max_attempts`` the series (default ``3 * episodes``).
    ``storage_options`` reach the store's filesystem; ``output`` is the image size, patch size and
    codecs of new camera arrays, or ``size`` / ``patch_size`` / ``image_codec`` / ``jpeg_quality`` /
    ``avif_quality`` spell them (not both; ``None``: :class:`StoreOutput`'s defaults).
    """

    task_name: str
    episodes: int
    out: str | Path
    cameras: list[str] | tuple[str, ...] = DEFAULT_CAMERAS
    size: tuple[int, int] = DEFAULT_RENDER_SIZE
    seed: int = 0
    hdf5: str | Path | None = None
    perturb: PerturbRanges | None = None
    extra_cameras: list[CameraSpec] | None = None
    patch_size: int | None = None
    max_attempts: int | None = None
    max_steps: int | None = None
    storage_options: dict[str, Any] | None = None
    image_codec: str | None = None
    jpeg_quality: int | None = None
    scene: SceneVariation | None = None
    avif_quality: int | None = None
    output: StoreOutput | None = None

    def store_output(self) -> StoreOutput:
        """The checked store output, with a size (see :func:`raydata.sim.options.collection_output`)."""
        return collection_output(self.output, [*self.cameras, *(c.name for c in self.extra_cameras or [])],
                                 size=self.size, patch_size=self.patch_size, image_codec=self.image_codec,
                                 jpeg_quality=self.jpeg_quality, avif_quality=self.avif_quality)


def collect(
    task_name: str,
    episodes: int,
    out: str | Path,
    *,
    on_attempt: Callable[[Attempt], None] | None = None,
    on_start: Callable[[int], None] | None = None,
    **settings: Any,
) -> CollectSummary:
    """Collect successful demos of ``task_name`` until the store ``out`` holds ``episodes`` of them
    from this ``(task, seed)`` series (and mirror them in ``hdf5``). Resumable: rerunning resumes.

    Attempt ``k`` depends only on ``(seed, k)`` and has source id ``sim:<task>:seed<seed>:attempt<k>``.
    Every attempt's outcome is recorded in ``attrs.raydata.source.attempts[<source id>]``; a rerun
    skips attempts already committed or recorded as failed (without simulating them), so the success
    rate covers all runs. Attempt indices stop at ``max_attempts`` (default ``3 * episodes``), counted
    over all runs. The collection settings are recorded per series in ``source.collections`` and a
    rerun with other settings is refused. HDF5 demos are written before their store commit; on open,
    demos not committed to the store are dropped (see :mod:`raydata.sim.hdf5`). ``on_start`` is
    called with the number of the series' demos already stored, ``on_attempt`` after each attempt.
    ``storage_options`` reach the store's filesystem (endpoint and credentials of an ``s3://`` store).
    ``output`` (a :class:`raydata.store.output.StoreOutput`) is the image size, patch size and codecs
    of new camera arrays, per camera too (the HDF5 mirror keeps exact rendered pixels whatever the
    codec); a resumed store keeps its own codecs. ``size`` / ``patch_size`` / ``image_codec`` /
    ``jpeg_quality`` / ``avif_quality`` are the same for callers that spell them (not with ``output``;
    ``None``: :class:`StoreOutput`'s defaults; see :func:`raydata.sim.options.collection_output`).
    ``scene`` varies the scene per episode (robot base offset with the static cameras attached,
    wider object placement); with a base offset the store's world frame is the scene-fixed
    :func:`raydata.sim.frames.scene_frame` (``table``) and each episode's offset is recorded in
    ``source.base_offsets[<source id>]``.

    Args:
        task_name: the task (Lift, Stack, PickPlaceCan).
        episodes: demos of the series the store should hold.
        out: the store.
        on_attempt: called with each attempt made.
        on_start: called with the number of the series' demos already stored.
        settings: the other :class:`CollectRequest` fields by name (``cameras``, ``size``, ``seed``, ``hdf5``, ...).

    Returns:
        This run's attempts and the series' counts.
    """
    return run_collection(CollectRequest(task_name, episodes, out, **settings), on_attempt=on_attempt,
                          on_start=on_start)


def run_collection(request: CollectRequest, on_attempt: Callable[[Attempt], None] | None = None,
                   on_start: Callable[[int], None] | None = None) -> CollectSummary:
    """Collect as ``request`` asks (see :func:`collect`, which builds the request from keywords).

    Args:
        request: what to collect, and how to render and store it.
        on_attempt: called with each attempt made.
        on_start: called with the number of the series' demos already stored.

    Returns:
        This run's attempts and the series' counts.
    """
    r = request
    output = r.store_output()
    assert output.size is not None  # collection_output gives every spec a size
    size, patch_size, layout = output.size, output.patch_size, StoreLayout.from_output(output)
    task = get_task(r.task_name)
    series = series_id(task.name, r.seed)
    config = collection_config(r.cameras, size, patch_size, r.max_steps, r.perturb, r.extra_cameras, r.scene)
    sim = SimEnv(task, r.cameras, size, seed=r.seed, extra_cameras=r.extra_cameras, perturb=r.perturb, scene=r.scene)
    summary = CollectSummary(task=task.name, store=str(r.out), hdf5=str(r.hdf5) if r.hdf5 else None)
    h5: RobomimicWriter | None = None
    try:
        source = {"simulator": "robosuite", "task": task.name, "seed": r.seed,
                  "world_from_base": sim.world_from_base().tolist(), "perturbations": {}}
        world_frame = frame_name(sim.rig.frame)
        if r.scene is not None:
            source["scene_variation"] = scene_record(sim, r.scene)
        with StoreWriter(r.out, fps=sim.control_freq, world_frame=world_frame, source=source,
                         storage_options=r.storage_options, layout=layout) as writer:
            info = _series_info(r, writer, source, world_frame, series, config)
            summary.already_stored = len(_in_series(writer, series))
            if on_start:
                on_start(summary.already_stored)
            if r.hdf5:
                h5 = RobomimicWriter(r.hdf5, sim.env_args(), keep=writer.has_source)
            run = _Run(r, task.instruction, patch_size, sim, writer, info, info.setdefault("attempts", {}), h5,
                       summary, series)
            run.attempts(on_attempt)
            run.count_series()
    finally:
        if h5 is not None:
            h5.close()
        sim.close()
    return summary


def _in_series(writer: StoreWriter, series: str) -> list[str]:
    """The series' committed source ids."""
    return [s for s in writer.committed_sources() if s.startswith(series + ":")]


def _series_info(r: CollectRequest, writer: StoreWriter, source: dict[str, Any], world_frame: str, series: str,
                 config: dict[str, Any]) -> dict[str, Any]:
    """The store's ``source`` attrs, once its world frame and this series' recorded settings match this run."""
    info = writer.provenance
    stored_frame = writer.store_info.world_frame
    if stored_frame not in (None, world_frame):
        raise StoreInputError(f"{r.out}: the store's poses are in frame {stored_frame!r}, this run's would be in "
                              f"{world_frame!r} (a moving robot base needs a scene-fixed frame); use another "
                              "store")
    if r.scene is not None:
        info.setdefault("scene_variation", source["scene_variation"])
    stored_config = info.setdefault("collections", {}).setdefault(series, config)
    if json.loads(json.dumps(stored_config)) != json.loads(json.dumps(config)):
        raise StoreInputError(f"{r.out}: series {series} was collected with {stored_config}, this run asks for "
                              f"{config}; use another --seed or store")
    return info


@dataclass
class _Run:
    """One run's attempts into an open store: which to skip, and what each kept one writes."""

    request: CollectRequest
    instruction: str  # the task's language instruction, stored with each demo
    patch_size: int  # the store output's
    sim: SimEnv
    writer: StoreWriter
    info: dict[str, Any]  # the store's source attrs
    record: dict[str, dict[str, Any]]  # source id -> the attempt's outcome (source.attempts)
    h5: RobomimicWriter | None
    summary: CollectSummary
    series: str

    def attempts(self, on_attempt: Callable[[Attempt], None] | None) -> None:
        """Make attempts until the store holds the series' ``episodes`` demos or the attempts run out."""
        r, summary = self.request, self.summary
        k = 0
        while summary.stored < r.episodes and k < (r.max_attempts or 3 * r.episodes):
            source_id = f"{self.series}:attempt{k}"
            done_before = self.record.get(source_id, {})
            if self.writer.has_source(source_id) or done_before.get("success") is False:
                k += 1  # deterministic: rerunning it would give the same outcome
                continue
            attempt = self._attempt(k, source_id)
            summary.attempts.append(attempt)
            if on_attempt:
                on_attempt(attempt)
            k += 1

    def _attempt(self, k: int, source_id: str) -> Attempt:
        t0 = time.perf_counter()
        rollout = run_attempt(self.sim, self.request.seed, k, self.request.max_steps)
        t_store = time.perf_counter()
        self.record[source_id] = {"success": rollout.success, "steps": len(rollout.actions)}
        if rollout.success:
            self._keep(k, source_id, rollout)
        else:
            self.writer.write_attrs()  # keep the failure on record even if the run dies next
        done = time.perf_counter()
        return Attempt(k, rollout.success, len(rollout.actions), done - t0, rollout.render_seconds, done - t_store)

    def _keep(self, k: int, source_id: str, rollout: Rollout) -> None:
        """Write a successful attempt: its HDF5 demo, then its store episode (whose commit writes the attrs)."""
        sim, info = self.sim, self.info
        rec, actions = rollout.recorder, rollout.actions
        perturbation = {n: vars(p) for n, p in sim.last_perturbation.items()}
        if perturbation:
            # Keyed by source id (meta/episode_source), not position: written with the
            # episode's attrs, so a crash before its commit leaves no misaligned entry.
            info.setdefault("perturbations", {})[source_id] = perturbation
        extra_report: dict[str, Any] = {}
        if sim.moves_base:
            offset = [float(v) for v in sim.last_base_offset[:2]]
            info.setdefault("base_offsets", {})[source_id] = offset
            extra_report["base_offset"] = offset
        if self.h5 is not None:  # before the store commit: a kill in between leaves an extra
            # HDF5 demo, which the next open drops, never a store demo missing from it
            obs = {k2: np.stack(v) for k2, v in rec.state.items()}
            obs.update({f"{n}_image": np.stack(rec.rgb[n]) for n in rec.rig.names})
            self.h5.add_demo(np.stack(rec.states), actions, obs, sim.model_xml(), rollout.rewards, source_id)
        self.writer.append_episode(Episode(
            source_id=source_id,
            frames=rec.frames(actions, sim.control_freq),
            cameras=rec.camera_infos(self.patch_size, {n: {"perturbation": p} for n, p in perturbation.items()}),
            task=self.instruction,
            report={"attempt": k, "perturbation": perturbation, **extra_report},
        ))  # its commit writes the attrs, attempt record included
        self.summary.frames += len(actions)

    def count_series(self) -> None:
        """The series' attempt and success counts over every run, and the demos the HDF5 file lacks."""
        in_series = _in_series(self.writer, self.series)
        # Stores written before attempts were recorded have committed demos without a record.
        tried = {s for s in self.record if s.startswith(self.series + ":")} | set(in_series)
        self.summary.series_attempts = len(tried)
        self.summary.series_successes = len(in_series)
        if self.h5 is not None:
            self.summary.hdf5_missing = sum(s not in self.h5.sources for s in in_series)
