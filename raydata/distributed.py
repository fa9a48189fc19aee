"""Ray for ``raydata convert --executor ray``: connecting, and remote functions with retries.

Ray is optional (``pip install 'raydata[ray]'``; in ``raydata[all]``). The conversion driver
(:mod:`raydata.convert`) submits one task per shard, keeps at most ``2 x workers`` in flight with
``ray.wait``, and gets back small records (per-source results and a manifest entry), never frames:
each task writes its shard to the destination itself, so nothing large passes through Ray's object
store or the driver.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from raydata.errors import RaydataError
from raydata.optional import require_package


def connect(address: str | None = None) -> Any:
    """The ``ray`` module, connected: to ``address`` (``auto``, ``HOST:PORT`` or ``ray://HOST:10001``),
    else to the instance this process already joined, else to ``RAY_ADDRESS`` or a new local one."""
    ray = require_package("ray", "ray", "--executor ray")
    if not ray.is_initialized():
        try:
            ray.init(address=address, ignore_reinit_error=True, log_to_driver=False, include_dashboard=False)
        except Exception as exc:  # Ray raises ConnectionError, RuntimeError, ValueError... for bad addresses
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise RaydataError(f"cannot start or reach Ray at {address or 'a local instance'}: {first}") from None
    return ray


def ray_remote(func: Callable[..., Any], *, address: str | None = None, max_retries: int = 2) -> tuple[Any, Any]:
    """``(ray, remote function)``: ``func`` as a one-CPU Ray task that Ray runs again, up to
    ``max_retries`` times, when its worker process dies or it raises (a transient storage error);
    conversion errors of single sources are results, not exceptions, so they are not retried."""
    ray = connect(address)
    key = (func, max_retries)
    if key not in _REMOTES:  # made once per process: Ray exports a remote function's code on first use
        _REMOTES[key] = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=True)(func)
    return ray, _REMOTES[key]


_REMOTES: dict[tuple[Callable[..., Any], int], Any] = {}
