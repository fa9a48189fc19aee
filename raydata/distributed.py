"""Running conversions on a Ray cluster (``raydata convert --executor ray``).

Ray is optional (``pip install 'raydata[ray]'``). Each source becomes one Ray task; results are
returned as thunks in source order, so the single writer in :mod:`raydata.convert` produces a store
identical to a serial run. Tasks return small records (a staging path and metadata), never frames,
so nothing large passes through Ray's object store.
"""

from __future__ import annotations

from typing import Any, Callable, Iterator, Sequence

from raydata.errors import RaydataError


def ray_map(func: Callable[..., Any], calls: Sequence[tuple[Any, ...]], *, address: str | None = None) -> Iterator[Callable[[], Any]]:
    """One Ray task per argument tuple; yields, in order, a thunk returning ``func(*args)`` or raising its error.

    Connects to ``address`` (a running cluster, e.g. ``ray://head:10001`` or ``auto``); without one,
    joins the Ray instance this process already started or starts a local one.
    """
    try:
        import ray
    except ImportError:
        raise RaydataError("--executor ray needs Ray, which is not installed: pip install 'raydata[ray]' "
                           "(or pip install ray), or use the default --executor process") from None
    if not ray.is_initialized():
        try:
            ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
        except Exception as exc:  # Ray raises ConnectionError, RuntimeError, ... for bad addresses
            raise RaydataError(f"cannot start or reach Ray at {address or 'a local instance'}: {exc}") from None
    remote = ray.remote(func)
    refs = [remote.remote(*args) for args in calls]

    def result(ref: Any) -> Any:
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as exc:
            cause = exc.as_instanceof_cause()
            if isinstance(cause, RaydataError):
                raise RaydataError(str(cause).split("\n")[-1] or str(cause)) from None
            raise RaydataError(f"Ray task failed: {cause}") from None

    for ref in refs:
        yield lambda ref=ref: result(ref)
