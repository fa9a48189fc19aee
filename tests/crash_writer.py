"""Writer process for the crash-safety tests: appends synthetic episodes until done or killed.

Run as a script (``python crash_writer.py URL TOTAL``) it reports on stdout; :class:`ForkedWriter` runs the
same loop in a child forked from a server that imported raydata once, so each of the many kills costs
no interpreter start-up and lands in the writing, not in imports.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

from store_fixtures import slice_frames, synthetic_episode

from raydata.store import StoreWriter

LENGTH, BATCH = 40, 7
# s3fs too where installed (a missing module is skipped): an s3:// writer would import it per child otherwise.
PRELOAD = ["raydata.store", "crash_writer", "s3fs"]


def write(url: str, total: int, report: Callable[[str], None]) -> None:
    """Append episodes ``synthetic-0 .. total-1`` to ``url``, skipping those already committed.

    Args:
        url: the store (local path or ``s3://``; credentials from the environment).
        total: the number of episodes the store should end with.
        report: told ``"opened"`` once the writer holds the store, then ``"committed i"`` per episode.
    """
    with StoreWriter(url, fps=20) as writer:
        report("opened")
        for i in range(total):
            episode = synthetic_episode(i, length=LENGTH)
            if writer.has_source(episode.source_id):
                continue
            # Stream in small batches so kills land inside episodes as well as between them.
            with writer.episode(episode.source_id, episode.task, episode.cameras) as ep:
                for start in range(0, LENGTH, BATCH):
                    ep.append(slice_frames(episode.frames, start, start + BATCH))
            report(f"committed {i}")  # lets a slow store's test kill within a later episode


def _child(url: str, total: int, conn: Connection, env: dict[str, str] | None) -> None:
    if env is not None:  # what subprocess.Popen(env=...) would give; read lazily by s3fs and botocore
        os.environ.clear()
        os.environ.update(env)
    write(url, total, conn.send)


class ForkedWriter:
    """A :func:`write` loop in a child forked from the server, with ``env`` as its environment (the
    parent's when None); ``readline()`` gives its next report (bytes, as the script's stdout would)."""

    def __init__(self, url: str, total: int, env: dict[str, str] | None = None) -> None:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(PRELOAD)  # no effect once the server runs: it then already has raydata
        self._conn, child = ctx.Pipe(duplex=False)
        self.process: Any = ctx.Process(target=_child, args=(url, total, child, env), daemon=True)
        self.process.start()
        child.close()

    def readline(self, timeout: float = 300.0) -> bytes:
        """The child's next report; ``b""`` once it has exited (as a pipe at end of file)."""
        if not self._conn.poll(timeout):
            raise TimeoutError(f"no report from the writer in {timeout} s")
        try:
            return self._conn.recv().encode()
        except EOFError:
            return b""

    def kill(self) -> None:
        """SIGKILL the child and reap it (so its pid is gone, as a dead writer's would be)."""
        self.process.kill()
        self.process.join()
        self._conn.close()


if __name__ == "__main__":
    write(sys.argv[1], int(sys.argv[2]), lambda line: print(line, flush=True))
