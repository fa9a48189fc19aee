"""``raydata train rayvit`` (the reference RayViT trainer) and ``raydata embed-tasks``."""

from __future__ import annotations

import logging
import types
import typing
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from raydata.cli.common import NAMES, LazyHelpOption, console_err, print_json, storage_options_option

if TYPE_CHECKING:
    from raydata.train.config import Flag


class EncoderName(click.ParamType):
    """Checked against the encoder registry when parsed, so plugins registered at import count."""

    name = "encoder"

    def convert(self, value: str, param: click.Parameter | None, ctx: click.Context | None) -> str:
        from raydata.train.errors import ConfigError
        from raydata.train.registry import get_encoder_spec

        try:
            get_encoder_spec(value)
        except ConfigError as exc:
            self.fail(str(exc), param, ctx)
        return value


def _encoder_help() -> str:
    from raydata.train.registry import list_encoders

    return f"A registered encoder: {', '.join(list_encoders())} (plugins: docs/train.md) [default: rayvit]."


@click.group("train")
def train_group() -> None:
    """Train policies on raydata stores."""


def _click_type(hint: Any, spec: Flag) -> Any:
    """The click type of a config field's option, from its type hint and :class:`Flag`."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    base = args[0] if typing.get_origin(hint) in (typing.Union, types.UnionType) and len(args) == 1 else hint
    if spec.kind == "encoder":
        return EncoderName()
    if spec.kind == "path":
        return click.Path(dir_okay=False)
    if spec.kind == "epochs" or typing.get_origin(base) is list:
        return NAMES
    if spec.choices:
        return click.Choice(list(spec.choices))
    if spec.minimum is not None:
        return click.FloatRange(min=spec.minimum) if base is float else click.IntRange(min=int(spec.minimum))
    return base


def _whole_epochs(ctx: click.Context, param: click.Parameter, value: list[str] | None) -> list[int] | None:
    if value is None:
        return None
    try:
        return [int(e) for e in value]
    except ValueError:
        raise click.BadParameter(f"{','.join(value)}: expected whole epochs, e.g. 30,40,50") from None


def config_options(command: Any) -> Any:
    """One click option per config field with a :class:`raydata.train.config.Flag` (the flag's one
    definition, beside its field); every option defaults to None (or off): unset, the preset's value stays."""
    from raydata.train.config import flags

    for _section, name, hint, spec in reversed(flags()):
        option = spec.option or "--" + name.replace("_", "-")
        dest = spec.dest or name
        kw: dict[str, Any] = {"help": spec.help or None, "required": spec.required}
        if hint is bool or (spec.negatable and typing.get_origin(hint) in (typing.Union, types.UnionType)):
            decls = [f"{option}/--no-{option[2:]}" if spec.negatable else option, dest]
            kw.update({"default": None} if spec.negatable else {"default": False, "is_flag": True})
            command = click.option(*decls, **kw)(command)
            continue
        kw.update(type=_click_type(hint, spec), metavar=spec.metavar)
        if not spec.required:  # click counts an explicit default of None as given
            kw["default"] = None
        if spec.kind == "epochs":
            kw["callback"] = _whole_epochs
        if spec.kind == "encoder":
            kw.update(cls=LazyHelpOption, help_fn=_encoder_help)
            del kw["help"]
        command = click.option(option, dest, **kw)(command)
    return command


def apply_flags(cfg: Any, values: dict[str, Any]) -> None:
    """Set the config fields whose options were given (``values``: the command's parameters by dest).

    A flag that only turns on counts as given when on; ``clears`` empties its sibling field; a flag
    whose ``unless`` field's flag is given too is ignored (``--steps`` wins over ``--epochs``).
    """
    from raydata.train.config import flags, set_field

    table = flags()
    # identity, not equality: 0 and 0.0 are given values (--cache-budget 0), only an off flag is not
    given = {name for _, name, _, spec in table
             if (v := values.get(spec.dest or name)) is not None and (v is not False or spec.negatable)}
    for section, name, _hint, spec in table:
        if name not in given or (spec.unless and spec.unless in given):
            continue
        set_field(cfg, f"{section}.{name}", values[spec.dest or name])
        if spec.clears:
            setattr(getattr(cfg, section), spec.clears, None)


@train_group.command("rayvit")
@click.option("--preset", type=click.Choice(["paper", "tiny"]), default="paper", show_default=True,
              help="paper: the paper's hyper-parameters; tiny: CPU smoke-test sizes.")
@config_options
@click.option("--resume", is_flag=True, help="Continue from OUT/checkpoints/last.pt.")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
              help="YAML file of {section: {field: value}} applied on top of the preset.")
@click.option("--set", "set_items", multiple=True, metavar="SECTION.FIELD=VALUE",
              help="Set any config field, e.g. --set policy.num_blocks=4 (repeatable; applied last).")
@click.option("--dry-run", is_flag=True, help="Resolve the config and build the model, do not train.")
@storage_options_option
@click.option("--json", "as_json", is_flag=True,
              help="Print JSON: with --dry-run the config and parameter counts, else the run summary (out, step, "
                   "checkpoint, final loss).")
def rayvit_cmd(store: str, preset: str, resume: bool, config_file: str | None, set_items: tuple[str, ...],
               dry_run: bool, storage_options: dict, as_json: bool, **flag_values: Any) -> None:
    """Train a RayViT / RayViT-cls / RGB encoder with the xLSTM diffusion policy on STORE.

    The options from --encoder to --keep-epochs each set one config field (docs/train.md); --set
    reaches any field.

    Multi-GPU: torchrun --nproc_per_node N $(which raydata) train rayvit --store S ...
    """
    from raydata.train.config import preset as make_preset

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from raydata.train.config import apply_config_file, apply_overrides

    cfg = make_preset(preset)
    if config_file:
        apply_config_file(cfg, config_file)
    cfg.data.storage_options = storage_options
    apply_flags(cfg, {**flag_values, "store": store})
    if flag_values.get("backbone") is not None and preset == "tiny":
        cfg.encoder.backbone_kwargs = {}  # the tiny sizes belong to the default backbone
    apply_overrides(cfg, set_items)
    cfg.validate()

    from raydata.train.device import resolve_device

    resolve_device(cfg.run.device)
    if dry_run:
        from raydata.dataset import open_store
        from raydata.train.loop import build_model
        from raydata.train.preflight import check_store

        reader = open_store(store, storage_options, split=cfg.data.split)
        check_store(cfg, reader)  # what training would refuse, a dry run refuses too
        model, meta = build_model(cfg, reader)
        report: dict = {"config": cfg.to_dict(), "parameters": model.param_counts(), "cameras": list(meta.cameras),
                        "anchor_camera": meta.anchor, "image_size": list(meta.image_size),
                        "backbone_weights": meta.weights_info}
        if as_json:
            print_json(report)
        else:
            for k, v in report["parameters"].items():
                console_err.print(f"{k:>14}: {v / 1e6:8.3f} M")
            console_err.print(f"backbone weights: {meta.weights_info}")
        return

    from raydata.cli.common import progress_bar
    from raydata.train.loop import train

    with progress_bar() as bar:
        task = bar.add_task(f"train {cfg.encoder.name}", total=None)

        def on_step(step: int, total: int, loss: float | None) -> None:
            label = f"train {cfg.encoder.name}" + (f" loss {loss:.4f}" if loss is not None else "")
            bar.update(task, completed=step, total=total, description=label)

        result = train(cfg, resume=resume, progress=on_step)
    summary = {"out": str(result.out), "step": result.step, "checkpoint": str(result.checkpoint),
               "final_loss": result.losses[-1] if result.losses else None}
    if as_json:
        print_json(summary)
    else:
        console_err.print(f"trained {result.step} steps; checkpoint {result.checkpoint}")


@click.command("embed-tasks")
@click.argument("store")
@click.option("--clip", "clip_weights", type=click.Path(exists=True), default=None,
              help="Local CLIP weights: open_clip checkpoint file or transformers CLIP folder.")
@click.option("--model", "model_name", default="ViT-B-32", show_default=True, help="open_clip model name.")
@storage_options_option
@click.option("--json", "as_json", is_flag=True, help="Print the store, tasks, embedding shape and provenance as JSON.")
def embed_tasks_cmd(store: str, clip_weights: str | None, model_name: str, storage_options: dict,
                    as_json: bool) -> None:
    """Write frozen CLIP text embeddings of the store's tasks into meta/task_embedding.

    Without --clip a deterministic PLACEHOLDER embedding (hash-seeded, not a language model) is written
    and labelled as such in the attrs.
    """
    from raydata.store import StoreReader
    from raydata.train.language import clip_embeddings, placeholder_embeddings, write_task_embeddings

    tasks = StoreReader(store, storage_options).tasks
    if clip_weights:
        emb = clip_embeddings(tasks, clip_weights, model_name)
        provenance = {"model": f"clip {model_name}", "weights": str(Path(clip_weights).resolve()), "placeholder": False}
    else:
        emb = placeholder_embeddings(tasks)
        provenance = {"model": "placeholder: sha256-seeded unit vectors", "placeholder": True}
        console_err.print("[yellow]no --clip weights: writing PLACEHOLDER task embeddings (not CLIP)[/]", markup=True)
    write_task_embeddings(store, emb, provenance, storage_options)
    if as_json:
        print_json({"store": store, "tasks": tasks, "shape": list(emb.shape), **provenance})
    else:
        console_err.print(f"wrote meta/task_embedding {emb.shape} for {len(tasks)} task(s)")


COMMANDS = [train_group, embed_tasks_cmd]
