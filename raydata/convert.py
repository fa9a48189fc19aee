"""Running converters over many sources into one store: ordered, resumable, parallel.

Serially, episodes stream from the converter straight into the store. In parallel, workers
(processes, or Ray tasks when asked) convert sources into private staging stores and the parent
alone writes the output, appending staged episodes in source order (the writer recomputes rays
from the same K and poses), so a parallel run produces the same store as a serial one. A source
that fails is reported and skipped; the others still convert and earlier episodes stay intact.
"""

from __future__ import annotations

import concurrent.futures as cf
import shutil
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

from converters import ConvertOptions, FrameStream, Source, available_converters, close_frames, converter_for, converter_named
from raydata.errors import ConversionError, RaydataError
from raydata.store import CameraFrames, Episode, Frames, StoreReader, StoreWriter
from raydata.store import format as fmt
from raydata.store.group import is_local

# Frames per block when copying a staged episode: the store's shard size, so writes stay aligned.
STAGE_BLOCK = fmt.StoreLayout().frames_per_shard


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

    @property
    def failed(self) -> list[SourceResult]:
        return [r for r in self.results if r.status == "failed"]

    def to_dict(self) -> dict[str, Any]:
        return {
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
            children = sorted(c for c in p.iterdir() if any(conv.claims(c) for conv in convs))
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


def plan_sources(paths: Iterable[str | Path], options: ConvertOptions) -> Plan:
    """All sources in the inputs, and failures for inputs that cannot even be listed."""
    sources: list[Source] = []
    failures: list[SourceResult] = []
    seen: set[str] = set()
    for path in expand_inputs(paths):
        try:
            found = converter_for(path).sources(path, options)
        except RaydataError as exc:
            failures.append(SourceResult(Source(str(Path(path).resolve()), path, "?"), "failed", error=str(exc)))
            continue
        # The same recording named twice (e.g. by a glob and by hand) converts once.
        sources.extend(s for s in found if not (s.id in seen or seen.add(s.id)))
    return Plan(sources, failures)


def _convert_one(source: Source, options: ConvertOptions) -> Episode:
    return converter_named(source.converter).convert(source, options)


@dataclass
class StagedEpisode:
    """What a worker sends back: where its episode waits, and the small metadata (no frames)."""

    source_id: str
    url: str
    cameras: dict[str, Any]
    task: str
    report: dict[str, Any]
    world_frame: str | None


def _staged(source: Source, options: ConvertOptions, staging: str, index: int) -> StagedEpisode:
    """Worker entry point: convert ``source`` into a private store under ``staging``.

    Shipping decoded frames back through pickling costs more than decoding them; writing them to
    a local store (compressed, in shard-sized blocks) and sending the path keeps the parent's work
    to an lz4 copy.
    """
    url = str(Path(staging) / f"{index:06d}.zarr")
    try:
        ep = _convert_one(source, options)
        try:
            with StoreWriter(url, fps=options.fps, world_frame=options.world_frame) as writer:
                writer.append_episode(ep)
        finally:
            close_frames(ep.frames)
    except BaseException:
        _remove_store(url)
        raise
    return StagedEpisode(ep.source_id, url, dict(ep.cameras), ep.task, ep.report, ep.world_frame)


def _remove_store(url: str) -> None:
    """Delete a staging store and the writer's lock file beside it."""
    p = Path(url)
    shutil.rmtree(p, ignore_errors=True)
    (p.parent / f".{p.name}.raydata-lock").unlink(missing_ok=True)


def _staged_frames(r: StoreReader, block: int = STAGE_BLOCK) -> Iterator[Frames]:
    """The one episode of a staging store, in blocks of ``block`` frames."""
    for start in range(0, r.num_frames, block):
        stop = min(start + block, r.num_frames)
        cams = {cam: CameraFrames(
            rgb=r.read(fmt.camera_array(cam, "rgb"), start, stop),
            intrinsics=r.lowdim(fmt.camera_array(cam, "intrinsics"))[start:stop] if c["has_intrinsics"] else None,
            cam_from_world=r.lowdim(fmt.camera_array(cam, "cam_from_world"))[start:stop] if c["has_extrinsics"] else None)
            for cam, c in r.cameras.items()}
        yield Frames(timestamp=r.lowdim(fmt.TIMESTAMP)[start:stop], action=r.lowdim(fmt.ACTION)[start:stop],
                     state={k: r.lowdim(fmt.state_array(k))[start:stop] for k in r.state_keys}, cameras=cams)


def _unstage(staged: StagedEpisode) -> Episode:
    reader = StoreReader(staged.url)
    return Episode(staged.source_id, FrameStream(_staged_frames(reader), reader.num_frames), staged.cameras,
                   staged.task, staged.report, staged.world_frame)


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


def staging_dir(out: str, options: ConvertOptions) -> str:
    """Where workers stage episodes: ``options.extra["staging_dir"]``, else beside a local output
    store (same filesystem; on a cluster, storage every node sees), else the system temp dir."""
    root = options.extra.get("staging_dir")
    if root is None and is_local(out):
        root = Path(out.removeprefix("file://")).absolute().parent
    Path(root or tempfile.gettempdir()).mkdir(parents=True, exist_ok=True)
    return tempfile.mkdtemp(prefix=".raydata-staging-", dir=root)


def _episodes(sources: list[Source], options: ConvertOptions, workers: int, executor: str,
              staging: str) -> Iterator[tuple[Source, Callable[[], Episode | StagedEpisode]]]:
    """Yield each source with a thunk returning its episode (serial) or staged episode, in order."""
    if workers <= 1 and executor == "process":
        for s in sources:
            yield s, (lambda s=s: _convert_one(s, options))
        return
    if executor == "ray":
        from raydata.distributed import ray_map

        args = [(s, options, staging, i) for i, s in enumerate(sources)]
        for s, thunk in zip(sources, ray_map(_staged, args, address=options.extra.get("ray_address"))):
            yield s, thunk
        return
    # A bounded window of sources in flight, so staged episodes do not pile up on disk.
    window = 2 * workers
    with cf.ProcessPoolExecutor(max_workers=workers) as pool:
        futures: dict[int, cf.Future[StagedEpisode]] = {}
        submitted = 0
        for i, s in enumerate(sources):
            while submitted < min(len(sources), i + window):
                futures[submitted] = pool.submit(_staged, sources[submitted], options, staging, submitted)
                submitted += 1
            yield s, futures.pop(i).result


def convert(
    inputs: Iterable[str | Path] | Plan,
    out: str,
    options: ConvertOptions,
    *,
    workers: int = 1,
    executor: str = "process",
    on_source: Callable[[SourceResult], None] | None = None,
    on_frames: Callable[[Source, int, int | None], None] | None = None,
) -> ConvertSummary:
    """Convert every source in ``inputs`` into the store ``out``; one failing source fails alone.

    ``inputs`` are paths (files, directories, globs) or their :func:`plan_sources` result, for a
    caller that wants the number of sources before converting starts (a progress bar's total).
    ``on_source`` gets each source's result as it is decided (failed to list, skipped, converted,
    failed). ``on_frames(source, frames, total)`` reports a source's frames as they are appended,
    from 0 up to the episode's frames; ``total`` is ``None`` when the converter cannot tell in
    advance. Serially that follows decoding; with workers it follows the parent's copy of a
    finished staged episode, so it marks per-source completion.
    """
    summary = ConvertSummary(store=out)
    plan = inputs if isinstance(inputs, Plan) else plan_sources(inputs, options)

    def record(result: SourceResult) -> None:
        summary.results.append(result)
        if on_source:
            on_source(result)

    for f in plan.failures:
        record(f)
    with StoreWriter(out, fps=options.fps, world_frame=options.world_frame) as writer:
        todo = []
        for s in plan.sources:
            if writer.has_source(s.id):
                record(SourceResult(s, "skipped"))
            else:
                todo.append(s)
        staging = staging_dir(out, options) if todo and (workers > 1 or executor != "process") else None
        try:
            for source, get_episode in _episodes(todo, options, workers, executor, staging or ""):
                staged = episode = None
                try:
                    got = get_episode()
                    staged = got if isinstance(got, StagedEpisode) else None
                    episode = _unstage(got) if staged else got
                    appended = _reporting(episode, lambda done, total, s=source: on_frames(s, done, total)) if on_frames else episode
                    before = writer.num_frames
                    writer.append_episode(appended)
                    result = SourceResult(source, "converted", frames=writer.num_frames - before, report=episode.report)
                except RaydataError as exc:
                    result = SourceResult(source, "failed", error=str(exc))
                except Exception as exc:  # a reader bug on odd input must not cost the other sources
                    result = SourceResult(source, "failed", error=f"{source.id}: {type(exc).__name__}: {exc}")
                finally:
                    if episode is not None:  # read fully, partly or not at all: its source closes now
                        close_frames(episode.frames)
                    if staged is not None:
                        _remove_store(staged.url)
                record(result)
        finally:
            if staging:
                shutil.rmtree(staging, ignore_errors=True)
    return summary
