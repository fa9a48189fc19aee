"""``raydata merge``, ``raydata split`` and ``raydata filter``: datasets of shards, edited by manifest."""

from __future__ import annotations

from typing import Any

import click

from raydata.cli.common import SEED, console, print_json, storage_options_option, writes_to
from raydata.dataset import ALLOW_EXTERNAL_ENV, external_allowed, filter_episodes, outside_dataset, parse_episodes
from raydata.dataset import merge as merge_datasets
from raydata.dataset import split as split_dataset


def _report(manifest: dict[str, Any], out: str, as_json: bool, what: str) -> None:
    external = sum(outside_dataset(out, e["path"]) is not None for e in manifest["shards"])
    if as_json:
        print_json({"dataset": out, "shards": len(manifest["shards"]), "external_shards": external,
                    "episodes": manifest["episodes"], "frames": manifest["frames"], "tasks": manifest["tasks"],
                    "split": manifest.get("split")})
        return
    console.print(f"{out}: {what}: {len(manifest['shards'])} shards, {manifest['episodes']} episodes, "
                  f"{manifest['frames']} frames, {len(manifest['tasks'])} tasks")
    if external and not external_allowed():
        console.print(f"{out}: {external} of its shards are read-only references outside it: read it with "
                      f"`raydata --allow-external-shards ...` or {ALLOW_EXTERNAL_ENV}=1 (docs/format.md)")


@click.command()
@click.argument("inputs", nargs=-1, required=True)
@click.option("-o", "--out", required=True, help="New dataset folder or prefix (gets dataset.json).")
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
@storage_options_option
def merge(inputs: tuple[str, ...], out: str, as_json: bool, storage_options: dict[str, Any]) -> None:
    """Join stores and datasets INPUTS into one dataset (references their shards; copies nothing).

    Tasks are joined by name. Shards with other cameras, image or patch size, distortion model,
    action/state dimensions or world frame are refused by name, as is an episode in two inputs.
    """
    writes_to(out)
    _report(merge_datasets(list(inputs), out, storage_options), out, as_json, "merged")


@click.command()
@click.argument("dataset")
@click.option("--val", type=click.FloatRange(0, 1, min_open=True, max_open=True), required=True,
              help="Fraction of episodes for validation.")
@click.option("--seed", type=SEED, default=0, show_default=True,
              help="Seed of the random episode choice.")
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
@storage_options_option
def split(dataset: str, val: float, seed: int, as_json: bool, storage_options: dict[str, Any]) -> None:
    """Record a random train/validation split of DATASET's episodes in its manifest (replaces any earlier one)."""
    manifest = split_dataset(dataset, val, seed, storage_options)
    s = manifest["split"]
    _report(manifest, dataset, as_json, f"split {s['train_episodes']} train / {s['val_episodes']} val episodes")


@click.command("filter")
@click.argument("dataset")
@click.option("-o", "--out", required=True, help="New dataset folder or prefix (gets dataset.json).")
@click.option("--episodes", help="Episode numbers of DATASET to keep, e.g. 0,3,10-19.")
@click.option("--task", "tasks", multiple=True, help="Keep episodes with this task (repeatable).")
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
@storage_options_option
def filter_cmd(dataset: str, out: str, episodes: str | None, tasks: tuple[str, ...], as_json: bool,
               storage_options: dict[str, Any]) -> None:
    """A new dataset with the chosen episodes of DATASET (a store or dataset; references, copies nothing)."""
    manifest = filter_episodes(dataset, out, parse_episodes(episodes) if episodes is not None else None,
                               list(tasks) or None, storage_options)
    _report(manifest, out, as_json, "filtered")


COMMANDS = [merge, split, filter_cmd]
