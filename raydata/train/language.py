"""Language conditioning: frozen CLIP text embeddings per task, precomputed into the store.

``meta/task_embedding`` (T, 512) float32 holds one row per entry of ``attrs["raydata"]["tasks"]``;
``attrs["raydata"]["task_embedding"]`` records how it was made. Without CLIP weights a deterministic
placeholder (unit vectors seeded by the SHA-256 of the task text) keeps offline runs working; it is
labelled ``placeholder: true`` so nobody mistakes it for CLIP.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np

from raydata.train.errors import LanguageError as LanguageError

CLIP_DIM = 512


def placeholder_embeddings(tasks: list[str], dim: int = CLIP_DIM) -> np.ndarray:
    """Deterministic unit vectors, one per task, seeded by the task text (not a language model)."""
    rows = []
    for task in tasks:
        seed = int.from_bytes(hashlib.sha256(task.encode()).digest()[:8], "little")
        v = np.random.default_rng(seed).standard_normal(dim)
        rows.append(v / np.linalg.norm(v))
    return np.asarray(rows, dtype=np.float32).reshape(len(tasks), dim)


def clip_embeddings(tasks: list[str], weights: str | Path, model_name: str = "ViT-B-32") -> np.ndarray:
    """L2-normalised CLIP text embeddings (T, D) from local weights, never downloading.

    ``weights`` is an open_clip checkpoint file (e.g. ``open_clip_pytorch_model.bin``) or a
    Hugging Face ``transformers`` CLIP folder (``openai/clip-vit-base-patch32`` snapshot).
    """
    import torch

    path = Path(weights)
    if not path.exists():
        raise LanguageError(f"CLIP weights {path} do not exist")
    if path.is_dir():
        try:
            from transformers import CLIPModel, CLIPTokenizer
        except ImportError:
            raise LanguageError(f"{path} is a folder (transformers format) but transformers is not installed") from None
        model = CLIPModel.from_pretrained(str(path), local_files_only=True).eval()
        tokenizer = CLIPTokenizer.from_pretrained(str(path), local_files_only=True)
        with torch.no_grad():
            feats = model.get_text_features(**tokenizer(tasks, padding=True, return_tensors="pt"))
    else:
        try:
            import open_clip
        except ImportError:
            raise LanguageError("open_clip is not installed (pip install open-clip-torch)") from None
        try:
            model = open_clip.create_model(model_name, pretrained=str(path)).eval()
        except RuntimeError as exc:
            raise LanguageError(f"CLIP weights {path} do not fit open_clip model {model_name}: {exc}") from None
        tokenizer = open_clip.get_tokenizer(model_name)
        with torch.no_grad():
            feats = model.encode_text(tokenizer(tasks))
    feats = feats / feats.norm(dim=-1, keepdim=True)
    return feats.float().numpy()


def write_task_embeddings(url: str, embeddings: np.ndarray, provenance: dict[str, Any],
                          storage_options: dict[str, Any] | None = None) -> None:
    """Write ``meta/task_embedding`` and its provenance into a store (under the writer's lock)."""
    from raydata.store import StoreWriter
    from raydata.store import format as fmt

    with StoreWriter(url, storage_options=storage_options) as writer:
        info = writer.store_info
        tasks = list(info.tasks)
        if embeddings.shape[0] != len(tasks):
            raise LanguageError(f"{url}: {embeddings.shape[0]} embeddings for {len(tasks)} tasks")
        if fmt.TASK_EMBEDDING in writer.root:
            del writer.root[fmt.TASK_EMBEDDING]
        writer.root.create_array(fmt.TASK_EMBEDDING, data=np.asarray(embeddings, dtype=np.float32))
        writer.update_info(info.replace(task_embedding={**provenance, "dim": int(embeddings.shape[1]),
                                                        "tasks": tasks}))
        writer.root.attrs[fmt.ATTRS_KEY] = writer.info
