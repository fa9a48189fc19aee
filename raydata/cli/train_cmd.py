"""``raydata train rayvit`` (the reference RayViT trainer) and ``raydata embed-tasks``."""

from __future__ import annotations

import logging
from pathlib import Path

import click

from raydata.cli.common import NAMES, console_err, print_json, storage_options_option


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


@click.group("train")
def train_group() -> None:
    """Train policies on raydata stores."""


@train_group.command("rayvit")
@click.option("--store", required=True, help="Store URL (local path or fsspec URL).")
@click.option("--preset", type=click.Choice(["paper", "tiny"]), default="paper", show_default=True,
              help="paper: the paper's hyper-parameters; tiny: CPU smoke-test sizes.")
@click.option("--encoder", type=EncoderName(), default=None,
              help="A registered encoder: rayvit, rayvit-cls, rgb, campose, or a plugin's [default: rayvit].")
@click.option("--backbone", default=None, help="timm model name [default: vit_small_patch16_dinov3].")
@click.option("--weights", type=click.Path(dir_okay=False), default=None,
              help="Backbone state dict (.safetensors/.pt).")
@click.option("--allow-random-init", is_flag=True, default=False,
              help="Train without pretrained backbone weights (the paper's scratch ablation).")
@click.option("--allow-placeholder-language", is_flag=True, default=False,
              help="Train on placeholder task embeddings instead of CLIP's (see `raydata embed-tasks --clip`).")
@click.option("--decoder", type=click.Choice(["xlstm-large", "mlstm"]), default=None,
              help="xLSTM decoder block [default: xlstm-large, the paper's; mlstm: the original block].")
@click.option("--steps", type=int, default=None, help="Optimiser steps (overrides --epochs).")
@click.option("--epochs", type=float, default=None, help="Epochs over the store's frames.")
@click.option("--batch-size", type=int, default=None, help="Global batch per optimiser step.")
@click.option("--grad-accum", type=int, default=None, help="Micro-batches per optimiser step.")
@click.option("--lr", type=float, default=None)
@click.option("--cameras", type=NAMES, default=None, help="Comma-separated cameras [default: all].")
@click.option("--anchor-camera", default=None, help="Cross-view loss anchor [default: the eye-in-hand camera].")
@click.option("--cos-weight", type=float, default=None,
              help="Cross-view cosine loss weight (0 disables) [default: paper preset 0.01, but 0 for rgb (the "
                   "paper's recipe, not a matched comparison); tiny preset 0 for every encoder].")
@click.option("--cos-layer", type=int, default=None, help="1-based block for the cosine loss [default: 10].")
@click.option("--workers", type=int, default=None, help="DataLoader workers.")
@click.option("--cache", default=None, metavar="auto|off|DIR",
              help="Decoded frame cache: auto (only when it fits --cache-budget and the free disk), off (decode "
                   "JPEG/PNG frames from the store in the DataLoader workers), or a folder (always) [default: auto].")
@click.option("--cache-budget", type=click.FloatRange(min=0), default=None, metavar="GB",
              help="Largest decoded cache --cache auto builds [default: 32].")
@click.option("--cache-dir", default=None, help="Where --cache auto puts the decoded cache [default: OUT/cache].")
@click.option("--augment/--no-augment", default=None, help="Colour jitter.")
@click.option("--split", "data_split", type=click.Choice(["train", "val"]), default=None,
              help="Train on one side of the dataset's recorded split (`raydata split DATASET --val 0.1`) [default: "
                   "all episodes].")
@click.option("--compile/--no-compile", "compile_", default=None, help="torch.compile the model.")
@click.option("--bf16/--no-bf16", default=None,
              help="bfloat16 autocast [default: on CUDA only; --bf16 also on CPU].")
@click.option("--device", default=None, help="cpu, cuda, cuda:1 [default: cuda when available].")
@click.option("--seed", type=int, default=None)
@click.option("--out", default=None, help="Run folder [default: runs/rayvit].")
@click.option("--log-every", type=int, default=None, help="Steps between metrics rows.")
@click.option("--ckpt-every", type=int, default=None, help="Steps between checkpoints.")
@click.option("--resume", is_flag=True, help="Continue from OUT/checkpoints/last.pt.")
@click.option("--keep-epochs", type=NAMES, default=None,
              help="Also keep checkpoints/epoch_NNN.pt at these epochs [default: 30,40,50 (paper), none (tiny)].")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
              help="YAML file of {section: {field: value}} applied on top of the preset.")
@click.option("--set", "set_items", multiple=True, metavar="SECTION.FIELD=VALUE",
              help="Set any config field, e.g. --set policy.num_blocks=4 (repeatable; applied last).")
@click.option("--dry-run", is_flag=True, help="Resolve the config and build the model, do not train.")
@storage_options_option
@click.option("--json", "as_json", is_flag=True,
              help="Print JSON: with --dry-run the config and parameter counts, else the run summary (out, step, "
                   "checkpoint, final loss).")
def rayvit_cmd(store: str, preset: str, encoder: str | None, backbone: str | None, weights: str | None,
               allow_random_init: bool, allow_placeholder_language: bool, decoder: str | None,
               steps: int | None, epochs: float | None, batch_size: int | None, grad_accum: int | None,
               lr: float | None, cameras: list[str] | None, anchor_camera: str | None, cos_weight: float | None,
               cos_layer: int | None, workers: int | None, cache: str | None, cache_budget: float | None,
               cache_dir: str | None, augment: bool | None, data_split: str | None,
               compile_: bool | None, bf16: bool | None, device: str | None, seed: int | None, out: str | None,
               log_every: int | None, ckpt_every: int | None, resume: bool, keep_epochs: list[str] | None,
               config_file: str | None, set_items: tuple[str, ...],
               dry_run: bool, storage_options: dict, as_json: bool) -> None:
    """Train a RayViT / RayViT-cls / RGB encoder with the xLSTM diffusion policy on STORE.

    Multi-GPU: torchrun --nproc_per_node N $(which raydata) train rayvit --store S ...
    """
    from raydata.train.config import preset as make_preset

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from raydata.train.config import apply_config_file, apply_overrides, set_field

    cfg = make_preset(preset)
    if config_file:
        apply_config_file(cfg, config_file)
    cfg.data.store = store
    cfg.data.storage_options = storage_options
    overrides = [
        (cfg.encoder, "name", encoder), (cfg.encoder, "backbone", backbone), (cfg.encoder, "weights", weights),
        (cfg.encoder, "anchor_camera", anchor_camera), (cfg.encoder, "cos_weight", cos_weight),
        (cfg.encoder, "cos_layer", cos_layer), (cfg.optim, "batch_size", batch_size),
        (cfg.optim, "grad_accum", grad_accum), (cfg.optim, "lr", lr), (cfg.optim, "seed", seed),
        (cfg.data, "num_workers", workers), (cfg.data, "cache_dir", cache_dir),
        (cfg.data, "cache", cache), (cfg.data, "cache_budget_gb", cache_budget), (cfg.data, "augment", augment),
        (cfg.data, "split", data_split),
        (cfg.run, "compile", compile_), (cfg.run, "bf16", bf16), (cfg.run, "device", device), (cfg.run, "out", out),
        (cfg.run, "log_every", log_every), (cfg.run, "ckpt_every", ckpt_every), (cfg.policy, "decoder", decoder),
        (cfg.encoder, "allow_random_init", allow_random_init or None),
        (cfg.policy, "allow_placeholder_language", allow_placeholder_language or None),
    ]
    for section, name, value in overrides:
        if value is not None:
            setattr(section, name, value)
    if backbone is not None and preset == "tiny":
        cfg.encoder.backbone_kwargs = {}
    if cameras:
        cfg.data.cameras = cameras
    if steps is not None:
        cfg.optim.steps, cfg.optim.epochs = steps, None
    elif epochs is not None:
        cfg.optim.steps, cfg.optim.epochs = None, epochs
    if keep_epochs is not None:
        try:
            set_field(cfg, "run.keep_epochs", [int(e) for e in keep_epochs])
        except ValueError:
            raise click.BadParameter(f"{','.join(keep_epochs)}: expected whole epochs, e.g. 30,40,50") from None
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
        report = {"config": cfg.to_dict(), "parameters": model.param_counts(),
                  "cameras": meta["cameras"], "anchor_camera": meta["anchor"], "image_size": meta["image_size"],
                  "backbone_weights": meta["weights_info"]}
        if as_json:
            print_json(report)
        else:
            for k, v in report["parameters"].items():
                console_err.print(f"{k:>14}: {v / 1e6:8.3f} M")
            console_err.print(f"backbone weights: {meta['weights_info']}")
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
