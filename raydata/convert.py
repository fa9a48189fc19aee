"""Running converters over many sources: into one store serially, or into a dataset of shards in parallel.

Serially (``workers=1``, no executor, a store as output), episodes stream from the converter straight
into the one store. In parallel (``executor="process"`` or ``"ray"``, or ``workers > 1``), the output
is a dataset (:mod:`raydata.dataset`): the sources are cut, in order, into groups of
``shard_episodes``; one task per group converts its sources and writes its own shard store with the
episode-atomic writer, directly at its place in the dataset, and returns a small record (per-source
results and the shard's manifest entry: counts, content marker, stats). The driver never reads or
copies frames: it keeps a bounded number of tasks in flight (``2 x workers``), retries tasks whose
worker died, and records committed shards in the manifest, in source order, so the dataset reads
episode for episode like a serial store. Shard names derive from their sources, so a rerun after any
kill finds the same shards: committed ones are adopted, partial ones resume through the writer's own
resume. The same task function runs in local processes and on Ray: one code path for laptop and
cluster. A source that fails is reported and skipped; the others still convert.
"""

from __future__ import annotations

import hashlib
import math
import posixpath
import shutil
import tempfile
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from converters import (
    ConvertOptions,
    FrameStream,
    Source,
    available_converters,
    close_frames,
    converter_for,
    converter_named,
)
from converters.registry import unclaimed_hint
from raydata import dataset as ds
from raydata.errors import ConversionError, RaydataError, StoreError
from raydata.inputs import display_path
from raydata.store import Episode, Frames, StoreReader, StoreWriter
from raydata.urls import filesystem, is_url, local_path

EXECUTORS = ("process", "ray")
#: Tries again for a shard task whose worker died or that raised (``--retries``).
DEFAULT_RETRIES = 2
#: Folder of the shard stores inside a dataset.
SHARDS_DIR = "shards"
#: A shard task waits this long for a shard's writer lock still held by a worker of a killed run.
LOCK_WAIT_S = 60.0
#: The driver rewrites the manifest at most this often (and at the end); a shard committed but not
#: yet recorded when the driver dies is adopted by the rerun, so delaying costs no work.
MANIFEST_INTERVAL_S = 1.0


@dataclass(frozen=True)
class ExecutorOptions:
    """How a conversion runs: serially into one store, or as shard tasks on local processes or Ray.

    Attributes:
        executor: ``"process"`` or ``"ray"`` (a dataset of shards), or ``None``: one store,
            serially, unless ``workers > 1`` (then processes).
        workers: parallel shard writers.
        shard_episodes: sources per shard (default :func:`default_shard_episodes`).
        retries: tries again for a shard task whose worker died or that raised.
        ray_address: the Ray cluster of ``executor="ray"`` (``auto``, ``HOST:PORT``,
            ``ray://HOST:10001``; default: ``RAY_ADDRESS`` or a new local one, see
            :func:`raydata.distributed.connect`).
    """

    executor: str | None = None
    workers: int = 1
    shard_episodes: int | None = None
    retries: int = DEFAULT_RETRIES
    ray_address: str | None = None

    def __post_init__(self) -> None:
        if self.executor is not None and self.executor not in EXECUTORS:
            raise ConversionError(f"unknown executor {self.executor!r}; expected one of {', '.join(EXECUTORS)}")
        if self.workers < 1:
            raise ConversionError(f"workers must be at least 1, got {self.workers}")
        if self.shard_episodes is not None and self.shard_episodes < 1:
            raise ConversionError(f"shard episodes must be at least 1, got {self.shard_episodes}")
        if self.retries < 0:
            raise ConversionError(f"retries must be 0 or more, got {self.retries}")

    @property
    def parallel(self) -> bool:
        """Whether the output is a dataset of shards (an executor named, or more than one worker)."""
        return self.executor is not None or self.workers > 1


@dataclass
class SourceResult:
    source: Source
    status: str  # "converted" | "skipped" | "failed"
    frames: int = 0
    error: str | None = None
    report: dict[str, Any] = field(default_factory=dict)


@dataclass
class ConvertSummary:
    store: str
    results: list[SourceResult] = field(default_factory=list)
    #: Dataset runs: shards recorded in the manifest, and CPU seconds the shard tasks spent (all workers).
    shards: int | None = None
    worker_cpu_s: float = 0.0

    @property
    def failed(self) -> list[SourceResult]:
        return [r for r in self.results if r.status == "failed"]

    def to_dict(self) -> dict[str, Any]:
        d = {
            "store": self.store,
            "converted": sum(r.status == "converted" for r in self.results),
            "skipped": sum(r.status == "skipped" for r in self.results),
            "failed": len(self.failed),
            "frames": sum(r.frames for r in self.results),
            "sources": [
                {"id": r.source.id, "status": r.status, "frames": r.frames, "error": r.error, **r.report}
                for r in self.results
            ],
        }
        if self.shards is not None:
            d["shards"] = self.shards
        return d


def expand_inputs(paths: Iterable[str | Path]) -> list[Path]:
    """Files, directories of recordings and globs -> recordings, sorted for a deterministic order."""
    out: list[Path] = []
    convs = available_converters()
    for raw in paths:
        p = Path(raw)
        if any(ch in str(raw) for ch in "*?["):
            matches = sorted(Path().glob(str(raw))) if not p.is_absolute() else sorted(Path("/").glob(str(raw)[1:]))
            if not matches:
                raise ConversionError(f"{raw}: the pattern matches nothing")
            out.extend(matches)
        elif p.is_dir() and not any(c.claims(p) for c in convs):
            # Parts of a ROS 2 bag (a .db3 without its metadata.yaml) are listed too, so they fail with a hint, not
            # silently.
            children = sorted(c for c in p.iterdir() if any(conv.claims(c) for conv in convs) or unclaimed_hint(c))
            if not children:
                raise ConversionError(f"{p}: directory holds no recording that a converter recognises")
            out.extend(children)
        else:
            out.append(p)
    return out


@dataclass
class Plan:
    """What a run will do: the sources to convert, in order, and the inputs that failed to list."""

    sources: list[Source]
    failures: list[SourceResult]

    def __len__(self) -> int:
        """Results the run will report: one per source, one per input that failed to list."""
        return len(self.sources) + len(self.failures)


#: Converters of recordings given as URLs, by suffix: one recording, one episode (listed without reading it).
URL_CONVERTERS = {".mcap": "ros", ".bag": "ros"}


def _first_of_each(sources: Iterable[Source], seen: set[str]) -> list[Source]:
    """``sources`` whose id is not in ``seen`` yet (then added): the same recording named twice converts once."""
    out = []
    for s in sources:
        if s.id not in seen:
            seen.add(s.id)
            out.append(s)
    return out


def _url_sources(url: str, storage_options: dict[str, Any] | None) -> list[Source]:
    """Sources of an fsspec URL (a file or a pattern of files), listed without downloading them."""
    fs, path = filesystem(url, storage_options, error=ConversionError)
    try:
        found = sorted(fs.glob(path)) if any(ch in path for ch in "*?[") else [path]
        if not found:
            raise ConversionError(f"{url}: the pattern matches nothing")
        out = []
        for p in found:
            if not fs.isfile(p):
                raise ConversionError(f"{fs.unstrip_protocol(p)}: not a file (URL inputs are .mcap or .bag files; "
                                      "ROS 2 bag folders and HDF5 demo files must be local)")
            suffix = posixpath.splitext(p)[1].lower()
            if suffix not in URL_CONVERTERS:
                raise ConversionError(f"{fs.unstrip_protocol(p)}: URL inputs must be {' or '.join(URL_CONVERTERS)} "
                                      "files")
            out.append(Source(fs.unstrip_protocol(p), Path(posixpath.basename(p)), URL_CONVERTERS[suffix]))
        return out
    except (OSError, ValueError, ImportError) as exc:
        raise ConversionError(f"{url}: cannot list: {type(exc).__name__}: {exc}") from None


def plan_sources(paths: Iterable[str | Path], options: ConvertOptions,
                 storage_options: dict[str, Any] | None = None) -> Plan:
    """All sources in the inputs, and failures for inputs that cannot even be listed.

    An input with a scheme (``s3://bucket/raw/*.mcap``) is listed with fsspec (``storage_options``)
    and downloaded by whichever process converts it, into its temporary space, removed after.
    """
    sources: list[Source] = []
    failures: list[SourceResult] = []
    seen: set[str] = set()
    paths = list(paths)
    for url in [str(p) for p in paths if is_url(str(p))]:
        try:
            if options.calibration:  # URL inputs are MCAP / ROS bags
                raise ConversionError(f"{url}: --calibration applies to LeRobot datasets only")
            sources.extend(_first_of_each(_url_sources(url, storage_options), seen))
        except RaydataError as exc:
            failures.append(SourceResult(Source(url, Path(url.rsplit("/", 1)[-1]), "?"), "failed", error=str(exc)))
    for path in expand_inputs([p for p in paths if not is_url(str(p))]):
        try:
            conv = converter_for(path)
            if options.calibration and not getattr(conv, "takes_calibration_files", False):
                # The other formats carry their own calibration (camera_info, TF, a recipe's calibration_file).
                raise ConversionError(f"{display_path(path)}: --calibration applies to LeRobot datasets only, not "
                                      f"{conv.name} input (ROS/MCAP: a recipe's calibration_file)")
            found = conv.sources(path, options)
        except RaydataError as exc:
            failures.append(SourceResult(Source(display_path(path), path, "?"), "failed", error=str(exc)))
            continue
        except Exception as exc:  # a reader bug on one odd input must not cost the other inputs
            failures.append(SourceResult(Source(display_path(path), path, "?"), "failed",
                                         error=f"{display_path(path)}: {type(exc).__name__}: {exc}"))
            continue
        # The same recording named twice (e.g. by a glob and by hand) converts once.
        sources.extend(_first_of_each(found, seen))
    return Plan(sources, failures)


def _convert_one(source: Source, options: ConvertOptions) -> Episode:
    return converter_named(source.converter).convert(source, options)


def _download(source: Source, options: ConvertOptions, storage_options: dict[str, Any] | None) -> tuple[Source, str]:
    """A URL source fetched into a fresh temporary folder: the local source and the folder to remove."""
    fs, path = filesystem(source.id, storage_options, error=ConversionError)
    tmp = tempfile.mkdtemp(prefix="raydata-input-")
    local = Path(tmp) / source.path.name
    try:
        fs.get_file(path, str(local))
    except Exception as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise ConversionError(f"{source.id}: cannot download: {type(exc).__name__}: {exc}") from None
    try:
        listed = converter_named(source.converter).sources(local, options)
    except RaydataError:
        listed = []  # the conversion itself reports what is wrong with the file
    if len(listed) > 1:
        shutil.rmtree(tmp, ignore_errors=True)
        raise ConversionError(f"{source.id}: splits into {len(listed)} episodes; split recordings must be local inputs")
    return replace(source, path=local), tmp


def _frame_count(frames: Frames | Iterable[Frames]) -> int | None:
    """Frames in an episode when known before reading them (a single batch or a :class:`FrameStream`)."""
    return len(frames) if isinstance(frames, (Frames, FrameStream)) else None


def _reporting(episode: Episode, report: Callable[[int, int | None], None]) -> Episode:
    """``episode`` whose batches call ``report(frames so far, total or None)`` as the store takes them."""
    total = _frame_count(episode.frames)

    def batches() -> Iterator[Frames]:
        done = 0
        report(done, total)
        for batch in [episode.frames] if isinstance(episode.frames, Frames) else episode.frames:
            yield batch
            done += len(batch)
            report(done, total)

    return replace(episode, frames=batches())


def _append_source(writer: StoreWriter, source: Source, options: ConvertOptions,
                   on_frames: Callable[[Source, int, int | None], None] | None = None,
                   storage_options: dict[str, Any] | None = None) -> SourceResult:
    """Convert ``source`` and append it to ``writer``; a failure is this source's result, not an exception."""
    episode = None
    downloaded = None
    try:
        local = source
        if is_url(source.id) and source.key is None:
            local, downloaded = _download(source, options, storage_options)
        episode = _convert_one(local, options)
        appended = _reporting(episode, lambda done, total: on_frames(source, done, total)) if on_frames else episode
        before = writer.num_frames
        writer.append_episode(appended)
        return SourceResult(source, "converted", frames=writer.num_frames - before, report=episode.report)
    except RaydataError as exc:
        return SourceResult(source, "failed", error=str(exc))
    except Exception as exc:  # a reader bug on odd input must not cost the other sources
        return SourceResult(source, "failed", error=f"{source.id}: {type(exc).__name__}: {exc}")
    finally:
        if episode is not None:  # read fully, partly or not at all: its source closes now
            close_frames(episode.frames)
        if downloaded is not None:
            shutil.rmtree(downloaded, ignore_errors=True)


# -- shard tasks (run in workers) -----------------------------------------------------------------------


@dataclass
class ShardTask:
    """One unit of parallel work: the sources of one shard and where the shard goes. Small and picklable."""

    root: str
    path: str  # relative to root
    sources: list[Source]
    options: ConvertOptions
    storage_options: dict[str, Any] | None = None
    #: Every source id the shard was given, across runs (a rerun retries only the missing ones).
    assigned: list[str] | None = None


@dataclass
class ShardResult:
    """What a shard task sends back: per-source results and the manifest entry (no frames)."""

    path: str
    results: list[SourceResult]
    entry: dict[str, Any] | None
    cpu_s: float


def shard_name(sources: Iterable[Source]) -> str:
    """The shard of a group of sources: named by their ids, so every rerun finds it again."""
    digest = hashlib.sha256("\n".join(s.id for s in sources).encode()).hexdigest()[:16]
    return f"{SHARDS_DIR}/shard-{digest}.zarr"


def _open_writer(url: str, options: ConvertOptions, storage_options: dict[str, Any] | None) -> StoreWriter:
    deadline = time.monotonic() + LOCK_WAIT_S
    while True:
        try:
            return StoreWriter(url, fps=options.fps, world_frame=options.world_frame, storage_options=storage_options,
                               layout=options.store_layout())
        except StoreError as exc:
            # A worker of a killed run may still hold the shard for a moment (its process is being
            # reaped); any other error, or a lock held for longer, is this task's failure.
            if "another process" not in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def _remove_empty_store(url: str, storage_options: dict[str, Any] | None) -> None:
    if is_url(url):
        # the writer reached this store a moment ago: no reachability check needed again
        fs, path = filesystem(url, storage_options)
        if fs.exists(path):  # a writer removes a store it created and committed nothing to itself
            fs.rm(path, recursive=True)
    else:
        shutil.rmtree(local_path(url), ignore_errors=True)


def convert_shard(task: ShardTask) -> ShardResult:
    """Worker entry point: convert ``task.sources`` into the shard store, resuming what is there.

    Sources the shard already holds (a run killed after they committed) are reported as skipped. A
    shard left with no episode is removed, so a failed group leaves nothing behind.
    """
    cpu0 = time.process_time()
    url = ds.shard_url(task.root, task.path)
    results: list[SourceResult] = []
    with _open_writer(url, task.options, task.storage_options) as writer:
        for source in task.sources:
            if writer.has_source(source.id):
                results.append(SourceResult(source, "skipped"))
            else:
                results.append(_append_source(writer, source, task.options, storage_options=task.storage_options))
        committed = writer.num_episodes
    if committed:
        reader = StoreReader(url, task.storage_options)
        held = set(reader.episode_sources)
        assigned = task.assigned or [s.id for s in task.sources]
        entry = ds.shard_entry(reader, task.path, assigned)
        entry["missing"] = [sid for sid in assigned if sid not in held]
    else:
        entry = None
        _remove_empty_store(url, task.storage_options)
    return ShardResult(task.path, results, entry, time.process_time() - cpu0)


# -- executors: the same tasks on local processes or Ray ------------------------------------------------


def _die_with_parent() -> None:
    """Process-pool worker initialiser: on Linux, die with the driver instead of writing on alone."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class _InlineExecutor:
    """One worker: tasks run in the driver's own process, one at a time (no pool to start)."""

    def __init__(self) -> None:
        self._done: deque[tuple[int, Any]] = deque()

    def submit(self, key: int, task: ShardTask) -> None:
        try:
            self._done.append((key, convert_shard(task)))
        except Exception as exc:
            self._done.append((key, exc))

    def wait(self) -> tuple[int, Any]:
        return self._done.popleft()

    def close(self) -> None:
        pass


def _run_child(conn: Any, task: ShardTask) -> None:
    _die_with_parent()
    try:
        outcome: Any = convert_shard(task)
    except Exception as exc:  # sent back as one line; the driver decides about retrying
        outcome = RaydataError(f"{type(exc).__name__}: {exc}" if not isinstance(exc, RaydataError) else str(exc))
    conn.send(outcome)
    conn.close()


class _ProcessExecutor:
    """Local processes, one per shard task (forked: ~10 ms, nothing to import again). Unlike a pool,
    a worker that dies (killed, out of memory) takes only its own task with it, which comes back
    from :meth:`wait` as ``_LOST`` for the driver to retry."""

    def __init__(self, workers: int) -> None:
        import multiprocessing as mp

        self.mp = mp.get_context("fork")
        self.running: dict[int, tuple[Any, Any]] = {}  # key -> (process, receiving end)

    def submit(self, key: int, task: ShardTask) -> None:
        recv, send = self.mp.Pipe(duplex=False)
        proc = self.mp.Process(target=_run_child, args=(send, task), daemon=True)
        proc.start()
        send.close()
        self.running[key] = (proc, recv)

    def wait(self) -> tuple[int, Any]:
        from multiprocessing.connection import wait

        by_handle = {}
        for key, (proc, recv) in self.running.items():
            by_handle[recv] = key
            by_handle[proc.sentinel] = key
        ready = wait(list(by_handle))
        key = by_handle[ready[0]]
        proc, recv = self.running.pop(key)
        try:
            outcome = recv.recv() if recv.poll() else _LOST
        except Exception:  # noqa: BLE001 - died before or while answering (EOF, a torn pickle)
            outcome = _LOST
        recv.close()
        proc.join()
        return key, outcome

    def close(self) -> None:
        for proc, recv in self.running.values():
            proc.kill()
            proc.join()
            recv.close()
        self.running.clear()


class _RayExecutor:
    """Ray tasks (``num_cpus=1``); Ray itself retries a task whose worker died, up to ``retries``."""

    def __init__(self, retries: int, address: str | None) -> None:
        from raydata.distributed import ray_remote

        self.ray, self.remote = ray_remote(convert_shard, address=address, max_retries=retries)
        self.refs: dict[Any, int] = {}

    def submit(self, key: int, task: ShardTask) -> None:
        self.refs[self.remote.remote(task)] = key

    def wait(self) -> tuple[int, Any]:
        ready, _ = self.ray.wait(list(self.refs), num_returns=1)
        ref = ready[0]
        key = self.refs.pop(ref)
        try:
            return key, self.ray.get(ref)
        except self.ray.exceptions.RayTaskError as exc:
            return key, exc.as_instanceof_cause()
        except (self.ray.exceptions.WorkerCrashedError, self.ray.exceptions.ObjectLostError) as exc:
            return key, RaydataError(f"the Ray worker died {type(exc).__name__} after all retries")
        except self.ray.exceptions.RayError as exc:
            return key, RaydataError(f"Ray task failed: {type(exc).__name__}: "
                                     f"{str(exc).splitlines()[0] if str(exc) else ''}")

    def close(self) -> None:
        for ref in self.refs:
            self.ray.cancel(ref, force=True)


_LOST = object()  # a task whose worker died with it (process pool)


def _executor(run: ExecutorOptions) -> Any:
    if run.executor == "ray":
        return _RayExecutor(run.retries, run.ray_address)
    return _InlineExecutor() if run.workers <= 1 else _ProcessExecutor(run.workers)


def default_shard_episodes(num_sources: int, workers: int) -> int:
    """Sources per shard when not given: about four shards per worker (so a slow shard does not
    idle the others), at most 64 episodes each. A function of the whole plan and the worker count
    only, so rerunning the same command cuts the same shards."""
    return max(1, min(64, math.ceil(num_sources / (4 * max(workers, 1)))))


def _existing_shards(out: str, storage_options: dict[str, Any] | None) -> list[dict[str, Any]]:
    """The shard entries already recorded at ``out`` (none for a new folder), after refusing a
    single store or a ``shards/`` that leads outside the dataset."""
    if not ds.is_dataset(out, storage_options) and _is_store(out):
        raise ConversionError(f"{out}: is a single store; a parallel conversion writes a dataset of shards: "
                              "name a new folder (`raydata merge` can join the two later)")
    entries: list[dict[str, Any]] = (ds.read_manifest(out, storage_options, allow_empty=True)["shards"]
                                     if ds.is_dataset(out, storage_options) else [])
    escaped = ds.outside_dataset(out, SHARDS_DIR)
    if escaped is not None:  # a symlink planted as shards/ would take every new shard elsewhere
        raise ConversionError(f"{out}: {SHARDS_DIR}/ resolves outside the dataset (to {escaped}); refusing to write")
    return entries


def _shard_tasks(plan: Plan, out: str, options: ConvertOptions, run: ExecutorOptions,
                 storage_options: dict[str, Any] | None, entries: list[dict[str, Any]],
                 record: Callable[[SourceResult], None]) -> list[ShardTask]:
    """The shard tasks of a run: recorded shards first, for their missing sources, then new shards of
    ``run.shard_episodes`` unassigned sources each. Sources already converted are recorded as skipped."""
    by_id = {s.id: s for s in plan.sources}
    assigned = {sid: e for e in entries for sid in e.get("sources", [])}
    tasks: list[ShardTask] = []
    for entry in entries:  # recorded shards with sources still missing (failed, or added by hand)
        missing = [by_id[sid] for sid in entry.get("missing", []) if sid in by_id]
        # Only shards this dataset made are written to: never a store a manifest merely points at
        # (outside the dataset, through a symlink, or a merge/filter reference).
        own = entry["path"].startswith(SHARDS_DIR + "/") and ds.write_refusal(out, entry) is None
        if missing and own:
            tasks.append(ShardTask(out, entry["path"], missing, options, storage_options, assigned=entry["sources"]))
    retry_ids = {s.id for t in tasks for s in t.sources}
    for s in plan.sources:
        if s.id in assigned and s.id not in retry_ids:
            record(SourceResult(s, "skipped"))
    todo = [s for s in plan.sources if s.id not in assigned]
    k = run.shard_episodes or default_shard_episodes(len(plan.sources), run.workers)
    for i in range(0, len(todo), k):
        group = todo[i:i + k]
        tasks.append(ShardTask(out, shard_name(group), group, options, storage_options))
    return tasks


@dataclass
class _ShardCollector:
    """The driver's side of a dataset run: takes each shard task's outcome into the manifest
    ``entries``, reports its sources, and writes the manifest now and then."""

    out: str
    entries: list[dict[str, Any]]
    position: dict[str, int]  # source id -> its place in the plan
    storage_options: dict[str, Any] | None
    record: Callable[[SourceResult], None]
    on_frames: Callable[[Source, int, int | None], None] | None
    summary: ConvertSummary
    last_write_at: float = 0.0  # time.monotonic() of the last manifest write
    last_write_s: float = 0.0  # and what it cost

    def _order(self, entry: dict[str, Any]) -> int:
        return min((self.position[sid] for sid in entry.get("sources", []) if sid in self.position), default=-1)

    def save(self, force: bool = False) -> None:
        """Write the manifest, at most once per 20 of its own write times unless ``force``."""
        # A manifest grows with the shards (~1.5 kB each): writing it at most once per 20 of its own
        # write times keeps the driver's share of a huge run small.
        now = time.monotonic()
        if not self.entries and not force:
            return  # no shard yet (the first to finish failed): a manifest listing none is not a valid dataset
        if force or now - self.last_write_at >= max(MANIFEST_INTERVAL_S, 20 * self.last_write_s):
            self.entries.sort(key=self._order)  # stable: shards from other runs' inputs keep their place, first
            ds.write_manifest(self.out, ds.build_manifest(self.entries), self.storage_options)
            self.last_write_at, self.last_write_s = time.monotonic(), time.monotonic() - now

    def _add_entry(self, result: ShardResult, entry: dict[str, Any]) -> bool:
        """Record (or replace) the shard's entry; False, its converted sources failed, when its
        geometry does not match the dataset's other shards."""
        reference = next((e for e in self.entries if e["episodes"] and e["path"] != entry["path"]), None)
        try:
            if reference is not None:
                ds.check_compatible(reference["geometry"], entry["geometry"], f"{self.out}: shard {entry['path']}",
                                    f"shard {reference['path']}")
        except ds.DatasetError as exc:
            for r in result.results:
                self.record(SourceResult(r.source, "failed", error=str(exc)) if r.status == "converted" else r)
            return False
        known = next((i for i, e in enumerate(self.entries) if e["path"] == entry["path"]), None)
        if known is None:
            self.entries.append(entry)
        else:
            self.entries[known] = entry
        return True

    def accept(self, task: ShardTask, result: ShardResult) -> None:
        """Take in the result of a shard task that ran to its end."""
        self.summary.worker_cpu_s += result.cpu_s
        if result.entry is not None and not self._add_entry(result, result.entry):
            return
        for r in result.results:
            if r.status == "converted" and self.on_frames:
                self.on_frames(r.source, 0, r.frames)
                self.on_frames(r.source, r.frames, r.frames)
            self.record(r)
        self.save()

    def fail(self, task: ShardTask, error: str) -> None:
        """Record every source of a shard task that failed for good."""
        for s in task.sources:
            self.record(SourceResult(s, "failed", error=f"{s.id}: shard {task.path}: {error}"))


def _failure(outcome: Any, attempts: int) -> str:
    """The one line a shard task's sources fail with, after ``attempts`` tries ending in ``outcome``."""
    if outcome is _LOST:
        reason = "its worker process died"
    else:
        reason = str(outcome).splitlines()[-1] if str(outcome) else type(outcome).__name__
    return f"{reason} ({attempts} attempts)" if attempts > 1 else reason


def _drive(pool: Any, tasks: list[ShardTask], run: ExecutorOptions, collector: _ShardCollector) -> None:
    """Run ``tasks`` on ``pool``, at most two per worker in flight, retrying failed ones ``run.retries`` times."""
    window = 2 * max(run.workers, 1)
    pending = deque(range(len(tasks)))
    attempts = [0] * len(tasks)
    inflight = 0
    while pending or inflight:
        while pending and inflight < window:
            key = pending.popleft()
            pool.submit(key, tasks[key])
            inflight += 1
        key, outcome = pool.wait()
        inflight -= 1
        task = tasks[key]
        if isinstance(outcome, ShardResult):
            collector.accept(task, outcome)
            continue
        attempts[key] += 1
        # Ray retries dead workers itself; here come the process pool's losses and task errors.
        if attempts[key] <= run.retries and (outcome is _LOST or run.executor != "ray"):
            pending.append(key)
            continue
        collector.fail(task, _failure(outcome, attempts[key]))


def _convert_dataset(plan: Plan, out: str, options: ConvertOptions, run: ExecutorOptions, *,
                     storage_options: dict[str, Any] | None, record: Callable[[SourceResult], None],
                     on_frames: Callable[[Source, int, int | None], None] | None, summary: ConvertSummary) -> None:
    entries = _existing_shards(out, storage_options)
    position = {s.id: i for i, s in enumerate(plan.sources)}
    tasks = _shard_tasks(plan, out, options, run, storage_options, entries, record)
    collector = _ShardCollector(out, entries, position, storage_options, record, on_frames, summary)
    pool = _executor(run)
    try:
        _drive(pool, tasks, run, collector)
    finally:
        pool.close()
        collector.save(force=True)  # also with no shard: the output is then an empty dataset, recognised as one
    summary.shards = len(entries)


def _is_store(url: str) -> bool:
    if is_url(url):
        return False
    p = Path(local_path(url))
    return (p / "zarr.json").is_file()


# The spelled-out workers, shard_episodes and retries keywords are those of callers older than
# ExecutorOptions.
def convert(  # noqa: PLR0913
    inputs: Iterable[str | Path] | Plan,
    out: str,
    options: ConvertOptions,
    *,
    workers: int = 1,
    executor: str | ExecutorOptions | None = None,
    shard_episodes: int | None = None,
    retries: int = DEFAULT_RETRIES,
    storage_options: dict[str, Any] | None = None,
    on_source: Callable[[SourceResult], None] | None = None,
    on_frames: Callable[[Source, int, int | None], None] | None = None,
) -> ConvertSummary:
    """Convert every source in ``inputs`` into ``out``; one failing source fails alone.

    ``out`` is one store (serial: ``workers=1`` and no ``executor``) or a dataset of shards
    (``executor="process"|"ray"``, ``workers > 1``, or ``out`` already a dataset); see the module
    docstring. ``shard_episodes`` sources per shard (default :func:`default_shard_episodes`);
    ``retries``: tries again for a shard task whose worker died or that raised. ``executor`` may
    instead be an :class:`ExecutorOptions` holding all of these (and the Ray address); the
    keywords are then left at their defaults.
    ``inputs`` are paths (files, directories, globs) or their :func:`plan_sources` result, for a
    caller that wants the number of sources before converting starts (a progress bar's total).
    ``on_source`` gets each source's result as it is decided (failed to list, skipped, converted,
    failed). ``on_frames(source, frames, total)`` reports a source's frames: serially from 0 up to
    the episode's frames as they are appended (``total`` is ``None`` when the converter cannot tell
    in advance); in a dataset run 0 and then all frames, when its shard task returns.
    """
    if isinstance(executor, ExecutorOptions):
        if (workers, shard_episodes, retries) != (1, None, DEFAULT_RETRIES):
            raise ConversionError("give workers, shard_episodes and retries in the ExecutorOptions, not beside it")
        run = executor
    else:
        run = ExecutorOptions(executor, workers, shard_episodes, retries)
    summary = ConvertSummary(store=out)
    plan = inputs if isinstance(inputs, Plan) else plan_sources(inputs, options, storage_options)

    def record(result: SourceResult) -> None:
        summary.results.append(result)
        if on_source:
            on_source(result)

    for f in plan.failures:
        record(f)
    if run.parallel or ds.is_dataset(out, storage_options):
        _convert_dataset(plan, out, options, replace(run, executor=run.executor or "process"),
                         storage_options=storage_options, record=record, on_frames=on_frames, summary=summary)
        # Reported as they finish; summarised in source order, as a serial run lists them.
        rank = {s.id: i for i, s in enumerate(plan.sources)}
        summary.results.sort(key=lambda r: rank.get(r.source.id, -1))
        return summary
    with StoreWriter(out, fps=options.fps, world_frame=options.world_frame, storage_options=storage_options,
                     layout=options.store_layout()) as writer:
        for s in plan.sources:
            if writer.has_source(s.id):
                record(SourceResult(s, "skipped"))
            else:
                record(_append_source(writer, s, options, on_frames, storage_options))
    return summary
