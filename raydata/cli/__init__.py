"""The ``raydata`` command line. Each command group lives in its own module and is added here."""

from __future__ import annotations

import sys

import click
from rich.markup import escape

from raydata import __version__
from raydata.cli.common import console_err
from raydata.errors import RaydataError, one_line


class _Main(click.Group):
    """Prints raydata's own errors as one line (no traceback) and exits with status 1."""

    def invoke(self, ctx: click.Context) -> object:
        try:
            return super().invoke(ctx)
        except RaydataError as exc:
            # escape: messages hold brackets (pip install 'raydata[viz]', array shapes) that rich would eat as markup
            console_err.print(f"[bold red]error:[/] {escape(one_line(str(exc)))}", markup=True, highlight=False)
            sys.exit(1)
        except OSError as exc:
            # The system refused a path (a file where a directory must be, no space, no permission):
            # the user's environment, not a bug, so one line naming the path rather than a traceback.
            if exc.filename is None:
                raise
            where = f"{exc.filename}" + (f" -> {exc.filename2}" if exc.filename2 else "")
            console_err.print(f"[bold red]error:[/] {escape(where)}: {escape(exc.strerror or type(exc).__name__)}",
                              markup=True, highlight=False)
            sys.exit(1)
        except Exception as exc:
            # A store written with a codec this install lacks fails deep inside zarr: say which one.
            from raydata.store.codecs import unknown_codec_message

            message = unknown_codec_message(exc)
            if message is None:
                raise
            console_err.print(f"[bold red]error:[/] {escape(message)}", markup=True, highlight=False)
            sys.exit(1)


@click.group(cls=_Main, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="raydata")
def main() -> None:
    """Robot demonstrations -> geometry-annotated Zarr datasets (K, poses, Plücker rays) -> RayViT."""


def _register() -> None:
    from raydata.cli import (
        calibrate_cmd,
        convert_cmd,
        dataset_cmds,
        eval_cmd,
        interop_cmds,
        sim_cmd,
        store_cmds,
        train_cmd,
    )

    for module in (store_cmds, convert_cmd, sim_cmd, calibrate_cmd, train_cmd, eval_cmd, interop_cmds, dataset_cmds):
        for command in module.COMMANDS:
            main.add_command(command)


_register()
