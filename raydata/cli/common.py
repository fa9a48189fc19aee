"""Shared CLI helpers: consoles, JSON output, progress bars, size parsing."""

from __future__ import annotations

import json
from typing import Any

import click
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

console = Console(soft_wrap=True)
console_err = Console(stderr=True, soft_wrap=True)


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value)}")


def print_json(data: Any) -> None:
    click.echo(json.dumps(data, indent=2, default=_jsonable))


def progress_bar(transient: bool = False) -> Progress:
    """A rich progress bar on stderr, so ``--json`` output on stdout stays clean."""
    return Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
        TimeElapsedColumn(), TimeRemainingColumn(), console=console_err, transient=transient,
    )


#: Defaults of raydata.sim.perturb.PerturbRanges (not imported here: it pulls in MuJoCo; a test keeps them equal).
PERTURB_DEFAULTS = {"azimuth": 20.0, "elevation": 10.0, "distance": 0.10}


def perturb_range_options(command: Any) -> Any:
    """``--azimuth --elevation --distance``: the half-ranges of the camera perturbation, one definition for all CLIs."""
    units = {"azimuth": "degrees", "elevation": "degrees", "distance": "fraction of the distance"}
    for name in reversed(list(PERTURB_DEFAULTS)):
        command = click.option(f"--{name}", type=float, default=PERTURB_DEFAULTS[name], show_default=True,
                               help=f"Camera perturbation {name} half-range ({units[name]}).")(command)
    return command


def parse_size(value: str | None) -> tuple[int, int] | None:
    """``"256x256"`` or ``"240x320"`` (height x width) -> ``(H, W)``; one number means square."""
    if value is None:
        return None
    parts = value.lower().replace(",", "x").split("x")
    try:
        nums = [int(p) for p in parts]
    except ValueError:
        raise click.BadParameter(f"{value!r}: expected HxW, e.g. 256x256") from None
    if len(nums) == 1:
        nums *= 2
    if len(nums) != 2 or min(nums) <= 0:
        raise click.BadParameter(f"{value!r}: expected HxW with positive numbers, e.g. 256x256")
    return nums[0], nums[1]
