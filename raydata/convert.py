"""Running converters over many sources into one store: ordered, resumable, parallel.

Workers (processes, or Ray tasks when asked) read and decode sources; the parent process alone
writes, in source order, so a parallel run produces the same store as a serial one. A source that
fails is reported and skipped; the others still convert and earlier episodes stay intact.
"""

from __future__ import annotations

import concurrent.futures as cf
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

from converters import ConvertOptions, Source, converter_for
from converters.registry import available_converters
from raydata.errors import ConversionError, RaydataError
from raydata.store import Episode, Frames, StoreWriter
from raydata.store.episode import concatenate_frames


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


def plan_sources(paths: Iterable[str | Path], options: ConvertOptions) -> tuple[list[Source], list[SourceResult]]:
    """All sources in the inputs, and failures for inputs that cannot even be listed."""
    sources: list[Source] = []
    failures: list[SourceResult] = []
    for path in expand_inputs(paths):
        try:
            sources.extend(converter_for(path).sources(path, options))
        except RaydataError as exc:
            failures.append(SourceResult(Source(str(path), path, "?"), "failed", error=str(exc)))
    return sources, failures


def _convert_one(source: Source, options: ConvertOptions) -> Episode:
    conv = next(c for c in available_converters() if c.name == source.converter)
    return conv.convert(source, options)


def _materialised(source: Source, options: ConvertOptions) -> Episode:
    """Worker entry point: episodes cross process boundaries whole."""
    ep = _convert_one(source, options)
    if not isinstance(ep.frames, Frames):
        ep.frames = concatenate_frames(list(ep.frames))
    return ep


def _episodes(sources: list[Source], options: ConvertOptions, workers: int, executor: str) -> Iterator[tuple[Source, Callable[[], Episode]]]:
    """Yield each source with a thunk returning its episode (or raising its error), in order."""
    if workers <= 1 and executor == "process":
        for s in sources:
            yield s, (lambda s=s: _convert_one(s, options))
        return
    if executor == "ray":
        from raydata.distributed import ray_map

        for s, thunk in zip(sources, ray_map(_materialised, sources, options, address=options.extra.get("ray_address"))):
            yield s, thunk
        return
    with cf.ProcessPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(_materialised, s, options) for s in sources]
        for s, fut in zip(sources, futures):
            yield s, fut.result


def convert(
    paths: Iterable[str | Path],
    out: str,
    options: ConvertOptions,
    *,
    workers: int = 1,
    executor: str = "process",
    on_source: Callable[[SourceResult], None] | None = None,
) -> ConvertSummary:
    summary = ConvertSummary(store=out)
    sources, failures = plan_sources(paths, options)
    summary.results.extend(failures)
    for f in failures:
        if on_source:
            on_source(f)
    with StoreWriter(out, fps=options.fps, world_frame=options.world_frame or "world") as writer:
        todo = [s for s in sources if not writer.has_source(s.id)]
        for s in sources:
            if writer.has_source(s.id):
                summary.results.append(SourceResult(s, "skipped"))
                if on_source:
                    on_source(summary.results[-1])
        for source, get_episode in _episodes(todo, options, workers, executor):
            try:
                episode = get_episode()
                before = writer.num_frames
                writer.append_episode(episode)
                result = SourceResult(source, "converted", frames=writer.num_frames - before, report=episode.report)
            except RaydataError as exc:
                result = SourceResult(source, "failed", error=str(exc))
            summary.results.append(result)
            if on_source:
                on_source(result)
    return summary
