"""robosuite (and Ray, rerun) print their own warnings and banners around raydata's output; they are
quiet unless a command gets ``--verbose``."""

from __future__ import annotations

import subprocess
import sys

import pytest

pytest.importorskip("robosuite")

SCRIPT = "from raydata.optional import set_verbose; set_verbose({verbose}); import robosuite"


@pytest.mark.parametrize("verbose", [False, True])
def test_robosuite_import_warnings_only_with_verbose(verbose: bool) -> None:
    proc = subprocess.run([sys.executable, "-c", SCRIPT.format(verbose=verbose)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert ("[robosuite WARNING]" in proc.stderr) is verbose, proc.stderr


def test_every_command_takes_verbose() -> None:
    from raydata.cli import main

    assert all("--verbose" in opt for cmd in main.commands.values() for p in cmd.params if p.name == "verbose"
               for opt in [p.opts])
    assert all(any(p.name == "verbose" for p in cmd.params) for cmd in main.commands.values())
