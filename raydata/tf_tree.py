"""A TF buffer: timed transforms between named frames, path lookup and interpolation.

Edges are stored as ``parent_from_child`` (the TF convention). A lookup walks the tree from the
source frame to the target frame, interpolates every dynamic edge at the query times (linear in
translation, slerp in rotation) and composes. Static edges (``/tf_static``, recipe extrinsics) hold
for all time; a dynamic edge only between its first and last sample (plus a tolerance).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from raydata.errors import TFError as TFError
from raydata.geometry import interpolate_transforms, invert_transform


@dataclass
class _Edge:
    """One parent->child edge. Dynamic samples (``/tf``) and a static transform (``/tf_static``,
    latest wins) are kept apart: an edge with any dynamic sample is dynamic, so a static message
    for the same pair never replaces the recorded motion (nor does one dynamic sample at its time
    turn a static edge into a one-instant edge)."""

    parent: str
    child: str
    times: list[int] = field(default_factory=list)
    transforms: list[np.ndarray] = field(default_factory=list)
    static_transform: np.ndarray | None = None
    _cache: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def static(self) -> bool:
        return not self.times

    def samples(self) -> tuple[np.ndarray, np.ndarray]:
        """Dynamic samples sorted by time with duplicate stamps collapsed (the last one published wins)."""
        if self._cache is None:
            t = np.asarray(self.times, dtype=np.int64)
            T = np.stack(self.transforms)
            order = np.argsort(t, kind="stable")
            t, T = t[order], T[order]
            keep = np.append(np.diff(t) > 0, True)
            self._cache = (t[keep], T[keep])
        return self._cache


class TFBuffer:
    """Transforms between frames over time, as published on ``/tf`` and ``/tf_static``."""

    def __init__(self) -> None:
        self._edges: dict[str, _Edge] = {}  # keyed by child: TF is a tree, each frame has one parent

    def add(self, parent: str, child: str, stamp_ns: int, parent_from_child: np.ndarray, *,
            static: bool = False) -> None:
        edge = self._edges.get(child)
        if edge is None or edge.parent != parent:
            # A re-parented frame keeps its latest parent (tf2 does the same).
            edge = self._edges[child] = _Edge(parent, child)
        T = np.asarray(parent_from_child, dtype=np.float64)
        if static:
            edge.static_transform = T
        else:
            edge.times.append(int(stamp_ns))
            edge.transforms.append(T)
            edge._cache = None

    @property
    def frames(self) -> set[str]:
        return set(self._edges) | {e.parent for e in self._edges.values()}

    def __contains__(self, frame: str) -> bool:
        return frame in self.frames

    def root_of(self, frame: str) -> str:
        seen = set()
        while frame in self._edges and frame not in seen:
            seen.add(frame)
            frame = self._edges[frame].parent
        return frame

    def roots(self) -> list[str]:
        return sorted({self.root_of(f) for f in self.frames})

    def tree(self) -> dict[str, dict[str, str | int]]:
        """``{child: {"parent": ..., "kind": "static"|"dynamic", "samples": n}}`` for ``inspect``."""
        return {c: {"parent": e.parent, "kind": "static" if e.static else "dynamic", "samples": len(e.times) or 1}
                for c, e in sorted(self._edges.items())}

    def _path(self, target: str, source: str) -> list[tuple[_Edge, bool]]:
        """Edges from ``source`` up/down to ``target``; ``True`` where the edge is walked child->parent."""
        def chain(frame: str) -> list[str]:
            out = [frame]
            while out[-1] in self._edges and self._edges[out[-1]].parent not in out:
                out.append(self._edges[out[-1]].parent)
            return out

        up, down = chain(source), chain(target)
        common = next((f for f in up if f in set(down)), None)
        if common is None or source not in self or target not in self:
            raise TFError(self._no_path_message(target, source))
        edges = [(self._edges[f], True) for f in up[: up.index(common)]]
        edges += [(self._edges[f], False) for f in reversed(down[: down.index(common)])]
        return edges

    def _no_path_message(self, target: str, source: str) -> str:
        missing = [f for f in (source, target) if f not in self]
        if missing:
            return (f"TF has no frame {' or '.join(repr(m) for m in missing)} (frames: "
                    f"{', '.join(sorted(self.frames)) or 'none'})")
        return (f"TF has no path from {source!r} (tree root {self.root_of(source)!r}) to {target!r} "
                f"(tree root {self.root_of(target)!r})")

    def lookup(self, target: str, source: str, times_ns: np.ndarray,
               tolerance_ns: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """``target_from_source`` at each time ``(N, 4, 4)`` and a mask of times every edge covers.

        A dynamic edge covers ``[first - tolerance, last + tolerance]``; outside it the transform is
        clamped to the nearest sample and the mask is ``False`` (callers drop those frames).
        """
        times = np.asarray(times_ns, dtype=np.int64)
        out = np.broadcast_to(np.eye(4), times.shape + (4, 4)).copy()
        ok = np.ones(times.shape, dtype=bool)
        if target == source:
            return out, ok
        for edge, upward in self._path(target, source):
            if edge.static_transform is not None and edge.static:
                parent_from_child = np.broadcast_to(edge.static_transform, times.shape + (4, 4))
            else:
                t, T = edge.samples()
                # Interpolate relative to the first sample: float64 ns since 1970 lose sub-µs detail.
                parent_from_child = interpolate_transforms((t - t[0]).astype(np.float64), T,
                                                           (times - t[0]).astype(np.float64))
                ok &= (times >= t[0] - tolerance_ns) & (times <= t[-1] + tolerance_ns)
            step = parent_from_child if upward else invert_transform(parent_from_child)
            # Walking from source towards target: accumulated = step @ accumulated.
            out = step @ out
        return out, ok
