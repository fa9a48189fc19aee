"""Mixed precision through the training loop: bf16 autocast on CPU runs the code path CUDA runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from train_fixtures import tiny_cfg

from raydata.train.loop import train, use_bf16


def test_bf16_autocast_trains_on_cpu_with_float32_master_weights(store: str, tmp_path: Path) -> None:
    linear_out: set[torch.dtype] = set()

    def record(module: torch.nn.Module, args: tuple, out: object) -> None:
        if isinstance(module, torch.nn.Linear) and isinstance(out, torch.Tensor):
            linear_out.add(out.dtype)

    runs = {}
    for bf16 in (False, True):
        cfg = tiny_cfg(store, tmp_path / f"bf16-{bf16}", 2)
        cfg.run.device, cfg.run.bf16 = "cpu", bf16
        assert use_bf16(cfg, torch.device("cpu")) is bf16
        hook = torch.nn.modules.module.register_module_forward_hook(record)
        try:
            runs[bf16] = train(cfg, progress=False)
        finally:
            hook.remove()
        # the backbone, the ray modules and the xLSTM (its native torch kernels) all ran in bf16
        assert linear_out == ({torch.bfloat16} if bf16 else {torch.float32}), linear_out
        linear_out.clear()
    fp32, bf16 = np.array(runs[False].losses), np.array(runs[True].losses)
    assert np.isfinite(bf16).all()
    assert not np.array_equal(fp32, bf16)                      # autocast really changed the arithmetic
    np.testing.assert_allclose(bf16[0], fp32[0], rtol=0.05)    # ...but not the model (same init, same batch)
    ckpt = torch.load(runs[True].checkpoint, weights_only=False)
    for name in ("model", "ema"):
        dtypes = {v.dtype for v in ckpt[name].values() if v.is_floating_point()}
        assert dtypes == {torch.float32}, (name, dtypes)
    assert ckpt["config"]["run"]["bf16"] is True
    assert use_bf16(tiny_cfg(store, tmp_path, 1), torch.device("cpu")) is False   # auto: CUDA only
    assert use_bf16(tiny_cfg(store, tmp_path, 1), torch.device("cuda")) is True
