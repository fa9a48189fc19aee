"""The ``raydata`` command line. Each command group lives in its own module and is added here."""

from __future__ import annotations

import os
import sys

import click
from rich.markup import escape

from raydata import __version__
from raydata.cli.common import console_err, fit_consoles, os_error_line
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
        except Exception as exc:
            # The system refused a path (a file where a directory must be, no space, no permission),
            # possibly under a library's own exception: the user's environment, not a bug, so one
            # line naming the path rather than a traceback. And a store written with a codec this
            # install lacks fails deep inside zarr: say which one.
            from raydata.store.codecs import unknown_codec_message

            message = os_error_line(exc, ctx) or unknown_codec_message(exc)
            if message is None:
                raise
            console_err.print(f"[bold red]error:[/] {escape(message)}", markup=True, highlight=False)
            sys.exit(1)


@click.group(cls=_Main, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="raydata")
@click.option("--allow-external-shards", is_flag=True,
              help="Let a dataset read shards its dataset.json lists outside its folder or prefix (the inputs "
                   "`merge` and `filter` reference); same as RAYDATA_ALLOW_EXTERNAL_SHARDS=1. Never allows writing "
                   "to them.")
def main(allow_external_shards: bool) -> None:
    """Robot demonstrations -> geometry-annotated Zarr datasets (K, poses, Plücker rays) -> RayViT."""
    fit_consoles()
    if allow_external_shards:
        from raydata.dataset import ALLOW_EXTERNAL_ENV

        # Through the environment, so worker processes (data loaders, conversion pools) see it too.
        os.environ[ALLOW_EXTERNAL_ENV] = "1"


def _verbose(ctx: click.Context, param: click.Parameter, value: bool) -> None:
    from raydata.optional import set_verbose

    set_verbose(value)


def _with_verbose(command: click.Command) -> click.Command:
    """Every command takes ``--verbose``: third-party packages are quiet unless it is given."""
    command.params.append(click.Option(
        ["--verbose"], is_flag=True, expose_value=False, is_eager=True, callback=_verbose,
        help="Let robosuite, Ray, rerun and other third-party packages print their own warnings and banners."))
    if isinstance(command, click.Group):
        for sub in command.commands.values():
            _with_verbose(sub)
    return command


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
            main.add_command(_with_verbose(command))


_register()
