"""Whether a process on this machine still runs: what a dead one left (a partial export, an object-store
lease) is cleared at once instead of waiting for it to expire."""

from __future__ import annotations

import os


def pid_alive(pid: int) -> bool:
    """Whether the process ``pid`` may still run on this machine; ``False`` only when it surely does not.

    A process of another user counts as alive, and so does an id no process has (zero, negative,
    too large): ``kill`` would read ``0`` and ``-1`` as process groups, and a caller holding such an
    id from a garbled record must leave what it names alone rather than take it over.
    """
    if pid <= 0:
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True
