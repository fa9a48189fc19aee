"""The ``raydata`` command line. Each command group lives in its own module and is added here."""

from __future__ import annotations

import sys

import click

from raydata import __version__
from raydata.cli.common import console_err
from raydata.errors import RaydataError


class _Main(click.Group):
    """Prints raydata's own errors as one line (no traceback) and exits with status 1."""

    def invoke(self, ctx: click.Context) -> object:
        try:
            return super().invoke(ctx)
        except RaydataError as exc:
            console_err.print(f"[bold red]error:[/] {exc}", markup=True, highlight=False)
            sys.exit(1)


@click.group(cls=_Main, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="raydata")
def main() -> None:
    """Robot demonstrations -> geometry-annotated Zarr datasets (K, poses, Plücker rays) -> RayViT."""


def _register() -> None:
    from raydata.cli import calibrate_cmd, convert_cmd, eval_cmd, sim_cmd, store_cmds, train_cmd

    for command in (*store_cmds.COMMANDS, *convert_cmd.COMMANDS, *sim_cmd.COMMANDS, *calibrate_cmd.COMMANDS, *train_cmd.COMMANDS, *eval_cmd.COMMANDS):
        main.add_command(command)


_register()
