"""RayViT model: parameter counts, ray (in)variance, gate reduction, EDM/DDIM math, weight loading."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from raydata.train.config import EncoderConfig, preset
from raydata.train.diffusion import (
    ddim_sample,
    edm_loss,
    edm_scalings,
    exponential_sigmas,
    precondition,
    sample_training_sigmas,
)
from raydata.train.encoder import ViewEncoder, cross_view_cosine_loss
from raydata.train.gated_attention import GatedCrossAttention, RayClassToken, RayPatchMLP
from raydata.train.policy import RayViTPolicy


def tiny_encoder(name: str, **kw) -> ViewEncoder:
    cfg = preset("tiny").encoder
    cfg.name = name
    for k, v in kw.items():
        setattr(cfg, k, v)
    torch.manual_seed(0)
    return ViewEncoder(cfg, (64, 64), 3).eval()


def inputs(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (2, 3, 64, 64, 3), generator=g, dtype=torch.uint8)
    rays = torch.randn(2, 3, 4, 4, 6, generator=g)
    return images, rays


def within(value: int, paper_millions: float, tol: float = 0.01) -> bool:
    return abs(value / 1e6 - paper_millions) <= tol * paper_millions


def test_paper_parameter_counts() -> None:
    cfg = preset("paper")
    cfg.encoder.allow_random_init = True
    counts = RayViTPolicy(cfg, (256, 256), ["agentview", "robot0_eye_in_hand"], 7,
                          "robot0_eye_in_hand").param_counts()
    assert within(counts["decoder"], 56.7), counts          # 8 xLSTM-large blocks at 768, ~7.09M each
    assert within(counts["ray_patch_mlp"], 0.15), counts
    assert within(counts["ray_cls"], 3.85), counts
    assert within(counts["backbone"], 21.6), counts
    assert counts["total"] == counts["backbone"] + counts["ray_patch_mlp"] + counts["ray_cls"] + counts["policy"]
    assert sum(p.numel() for p in RayPatchMLP(384).parameters()) == 6 * 384 + 384 + 384 * 384 + 384


@pytest.mark.parametrize("name, changes", [("rgb", False), ("rayvit-cls", True), ("rayvit", True)])
def test_ray_sensitivity(name: str, changes: bool) -> None:
    enc = tiny_encoder(name)
    images, rays = inputs()
    with torch.no_grad():
        a = enc(images, rays).tokens
        b = enc(images, rays + torch.randn_like(rays)).tokens
    assert torch.allclose(a, b) is not changes
    if name == "rgb":
        assert torch.equal(a, enc(images, None).tokens)


def test_rayvit_cls_patch_tokens_ignore_rays_but_rayvit_does_not() -> None:
    """rayvit-cls only changes the class token; rayvit also moves the patch stream."""
    images, rays = inputs()
    for name, patch_changes in (("rayvit-cls", False), ("rayvit", True)):
        enc = tiny_encoder(name)
        bb = enc.backbones[0]
        seen: list[torch.Tensor] = []
        hook = bb.blocks[0].register_forward_pre_hook(lambda m, args, seen=seen: seen.append(args[0].clone()))
        with torch.no_grad():
            enc(images, rays)
            enc(images, rays * 2)
        hook.remove()
        prefix = bb.num_prefix_tokens
        assert torch.allclose(seen[0][:, 1:prefix], seen[1][:, 1:prefix])        # register tokens untouched
        assert torch.allclose(seen[0][:, prefix:], seen[1][:, prefix:]) is not patch_changes
        assert not torch.allclose(seen[0][:, 0], seen[1][:, 0])                  # ray class token


def test_closed_gate_and_zero_ray_features_reduce_to_backbone() -> None:
    """With the gate shut and zero ray features, rayvit is the backbone with its class token set to
    the (then ray-independent) ray class token: exactly the backbone's token stream."""
    enc = tiny_encoder("rayvit")
    with torch.no_grad():
        for block in enc.ray_cls.blocks:
            block.attn.gate.weight.zero_()
            block.attn.gate.bias.fill_(-1e4)        # sigmoid -> 0
        enc.ray_mlp.fc2.weight.zero_()
        enc.ray_mlp.fc2.bias.zero_()                # ray features = 0
    images, rays = inputs()
    with torch.no_grad():
        ours = enc(images, rays).tokens
        other_rays = enc(images, torch.randn_like(rays)).tokens
        cls = enc.ray_cls(torch.zeros(1, 16, enc.dim))
        bb = enc.backbones[0]
        bb.cls_token.copy_(cls[:, None])
        x = images.flatten(0, 1).permute(0, 3, 1, 2).float()
        ref = bb.forward_features((x - enc.mean) / enc.std)[:, 0].view(2, 3, -1)
    assert torch.equal(ours, other_rays)
    torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-5)


def test_gate_scales_attention_output_elementwise() -> None:
    torch.manual_seed(0)
    attn = GatedCrossAttention(32, 4)
    q, ctx = torch.randn(2, 1, 32), torch.randn(2, 5, 32)
    with torch.no_grad():
        attn.gate.weight.zero_()
        attn.gate.bias.fill_(-1e4)
        closed = attn(q, ctx)
        assert torch.allclose(closed, attn.proj.bias.expand_as(closed))   # only the projection bias is left
        attn.gate.bias.fill_(1e4)
        opened = attn(q, ctx)
    assert not torch.allclose(opened, closed)
    assert RayClassToken(32, 4)(torch.randn(3, 5, 32)).shape == (3, 32)


def test_plain_timm_vit_backbone_works() -> None:
    cfg = EncoderConfig(name="rayvit", backbone="vit_tiny_patch16_224", backbone_kwargs={"depth": 2}, cos_layer=2,
                        allow_random_init=True)
    enc = ViewEncoder(cfg, (64, 64), 3).eval()
    images, rays = inputs()
    with torch.no_grad():
        out = enc(images, rays)
        changed = enc(images, rays + 1).tokens
    assert out.tokens.shape == (2, 3, 192) and out.mid_cls.shape == (2, 3, 192)
    assert not torch.allclose(out.tokens, changed)


def test_weights_file_is_loaded(tmp_path) -> None:
    from safetensors.torch import save_file

    torch.manual_seed(1)
    source = tiny_encoder("rgb")
    state = {k: v.contiguous() for k, v in source.backbones[0].state_dict().items()}
    save_file(state, str(tmp_path / "backbone.safetensors"))
    torch.save({"state_dict": state}, tmp_path / "backbone.pt")
    images, _ = inputs()
    for name in ("backbone.safetensors", "backbone.pt"):
        torch.manual_seed(123)  # a different random init, overwritten by the file
        loaded = tiny_encoder("rgb", weights=str(tmp_path / name))
        assert loaded.weights_info.startswith("pretrained weights from")
        with torch.no_grad():
            torch.testing.assert_close(loaded(images, None).tokens, source(images, None).tokens)
    assert "RANDOM INIT" in tiny_encoder("rgb").weights_info


def test_cross_view_cosine_loss() -> None:
    c = torch.randn(4, 3, 16)
    assert cross_view_cosine_loss(c[:, [0, 0, 0]], anchor=1).abs() < 1e-6   # identical views
    opposite = torch.stack([c[:, 0], -c[:, 0]], 1)
    torch.testing.assert_close(cross_view_cosine_loss(opposite, anchor=0), torch.tensor(2.0))
    manual = 1 - torch.nn.functional.cosine_similarity(c[:, [0, 2]], c[:, 1:2], dim=-1).mean()
    torch.testing.assert_close(cross_view_cosine_loss(c, anchor=1), manual)


def test_edm_scalings_and_loss_identity() -> None:
    sigma = torch.tensor([0.01, 0.5, 3.0, 80.0])
    c_skip, c_out, c_in, c_noise = edm_scalings(sigma, 0.5)
    # EDM: unit variance of the network input and of the effective target for data of std sigma_data
    torch.testing.assert_close(c_in**2 * (sigma**2 + 0.25), torch.ones(4))
    torch.testing.assert_close(c_skip, 0.25 / (sigma**2 + 0.25))
    target_var = (0.25 * (1 - c_skip) ** 2 + c_skip**2 * sigma**2) / c_out**2   # EDM Eq. 8 target, per unit
    torch.testing.assert_close(target_var, torch.ones(4))
    torch.testing.assert_close(c_noise, sigma.log() / 4)
    # A network predicting exactly (a - c_skip x) / c_out gives zero loss and D(x) = a.
    a = torch.randn(4, 10, 3)
    noise = torch.randn_like(a)
    x = a + sigma.view(-1, 1, 1) * noise
    oracle = lambda xin, c: (a - c_skip.view(-1, 1, 1) * x) / c_out.view(-1, 1, 1)  # noqa: E731
    assert edm_loss(oracle, a, sigma, 0.5, noise) < 1e-10
    torch.testing.assert_close(precondition(oracle, x, sigma, 0.5), a)


def test_training_sigmas_are_truncated_log_logistic() -> None:
    s = sample_training_sigmas(200_000, math.log(0.5), 0.5, 0.001, 80.0, generator=torch.Generator().manual_seed(0))
    assert s.min() >= 0.001 and s.max() <= 80.0
    assert abs(float(s.log().median()) - math.log(0.5)) < 0.01
    # logistic scale 0.5: P(|log s - loc| < 0.5 ln 3) = 0.5
    inside = ((s.log() - math.log(0.5)).abs() < 0.5 * math.log(3)).float().mean()
    assert abs(float(inside) - 0.5) < 0.01


def test_exponential_schedule_and_ddim() -> None:
    sig = exponential_sigmas(4, 0.001, 80.0)
    assert sig.shape == (5,) and sig[-1] == 0
    torch.testing.assert_close(sig[:4].log(), torch.linspace(math.log(80), math.log(0.001), 4))
    target = torch.randn(3, 10, 2)
    out = ddim_sample(lambda x, s: target, torch.randn(3, 10, 2) * 80, sig)   # perfect denoiser
    torch.testing.assert_close(out, target)
    # For data that is a single point and the exact denoiser, any schedule ends on the point.
    x = torch.randn(2, 10, 2) * 80
    np.testing.assert_allclose(ddim_sample(lambda xt, s: torch.zeros_like(xt), x, sig).numpy(), 0.0)


def test_weight_decay_only_on_weight_matrices() -> None:
    from raydata.train.loop import make_optimizer

    cfg = preset("tiny")
    model = RayViTPolicy(cfg, (32, 32), ["agentview", "robot0_eye_in_hand"], 4, "robot0_eye_in_hand")
    decay, rest = make_optimizer(model, cfg).param_groups
    assert decay["weight_decay"] == cfg.optim.weight_decay and rest["weight_decay"] == 0
    names = {id(p): n for n, p in model.named_parameters()}
    no_decay = {names[id(p)] for p in rest["params"]}
    bb = "encoder.backbones.0."
    assert {bb + "cls_token", bb + "reg_token", "encoder.ray_cls.query", "denoiser.pos_emb"} <= no_decay
    assert all(model.get_parameter(n).dim() == 1 or not n.endswith("weight") for n in no_decay)
    decayed = {names[id(p)] for p in decay["params"]}
    assert {bb + "patch_embed.proj.weight", "encoder.ray_mlp.fc1.weight", "denoiser.head.weight"} <= decayed
    assert len(decayed) + len(no_decay) == len(names)


def test_paper_preset_dry_run_reports_the_papers_decoder_and_refuses_scratch(tmp_path) -> None:
    """--preset paper is the paper: xLSTM-large decoder (56.7M), rgb without the cosine loss, and no
    silent random init or placeholder language (each one flag away, as the scratch ablation)."""
    import json

    from click.testing import CliRunner

    from raydata.cli import main
    from raydata.train.synthetic import make_store

    store = make_store(tmp_path / "s.zarr", episodes=1, frames=12, size=32)
    runner = CliRunner()
    # batch 8: the paper's 256 is more than this store's 12 frames, which train refuses before anything else
    base = ["train", "rayvit", "--store", store, "--preset", "paper", "--dry-run", "--json", "--batch-size", "8"]
    res = runner.invoke(main, base)
    assert res.exit_code == 1 and "--weights" in res.output and "--allow-random-init" in res.output, res.output
    assert "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1
    res = runner.invoke(main, base + ["--allow-random-init"])
    assert res.exit_code == 1 and "embed-tasks" in res.output and "--allow-placeholder-language" in res.output
    ok = base + ["--allow-random-init", "--allow-placeholder-language"]
    res = runner.invoke(main, ok + ["--encoder", "rgb"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.output)
    assert within(report["parameters"]["decoder"], 56.7)
    assert report["config"]["encoder"]["cos_weight"] == 0.0 and report["config"]["policy"]["decoder"] == "xlstm-large"
    rayvit = json.loads(runner.invoke(main, ok).output)
    assert rayvit["config"]["encoder"]["cos_weight"] == 0.01
    assert within(rayvit["parameters"]["ray_cls"], 3.85) and within(rayvit["parameters"]["backbone"], 21.6)
    assert json.loads(runner.invoke(main,
                                    ok + ["--encoder", "rgb", "--cos-weight",
                                          "0.02"]).output)["config"]["encoder"]["cos_weight"] == 0.02
    mlstm = json.loads(runner.invoke(main, ok + ["--decoder", "mlstm"]).output)
    assert within(mlstm["parameters"]["decoder"], 29.1, tol=0.02)


@pytest.mark.parametrize("backbone, kwargs",
                         [("vit_small_patch16_dinov3", {"embed_dim": 64, "depth": 2, "num_heads": 2}),
                                              ("vit_tiny_patch16_224", {"depth": 2})])
def test_rgb_encoder_is_timms_own_forward(backbone: str, kwargs: dict) -> None:
    """Our unrolled forward (needed to inject rays before block 1) equals timm's public
    ``forward_features`` class token: a timm change to the forward path fails here, not silently."""
    cfg = EncoderConfig(name="rgb", backbone=backbone, backbone_kwargs=kwargs, cos_layer=1, allow_random_init=True)
    enc = ViewEncoder(cfg, (64, 64), 3).eval()
    images, _ = inputs()
    with torch.no_grad():
        ours = enc(images, None).tokens
        x = (images.flatten(0, 1).permute(0, 3, 1, 2).float() - enc.mean) / enc.std
        theirs = enc.backbones[0].forward_features(x)[:, 0].view(2, 3, -1)
    torch.testing.assert_close(ours, theirs)


def test_campose_fuses_rays_late() -> None:
    enc = tiny_encoder("campose")
    images, rays = inputs()
    with torch.no_grad():
        a = enc(images, rays).tokens
        b = enc(images, rays + torch.randn_like(rays)).tokens
        plain = enc.backbones[0].forward_features(
            (images.flatten(0, 1).permute(0, 3, 1, 2).float() - enc.mean) / enc.std)[:, 0]
    assert a.shape == (2, 3, enc.dim) and not torch.allclose(a, b)
    assert enc.uses_rays and "late_fusion" in enc.param_counts() and enc.ray_cls is None
    # the image stream itself never sees the rays: fusing the plain class token reproduces the output
    ray_token = enc.ray_mlp(rays.flatten(0, 1).flatten(1, 2)).mean(1)
    torch.testing.assert_close(enc.late_fuse(torch.cat([plain, ray_token], -1)).view(2, 3, -1), a)


def test_a_third_party_encoder_registers_and_trains(tmp_path) -> None:
    """The registry is the one list: a plugin's encoder passes config validation, the CLI's --encoder
    and trains, with no edit to raydata."""
    from click.testing import CliRunner

    from raydata.cli import main
    from raydata.train.encoder import EncoderOutput
    from raydata.train.registry import _REGISTRY, list_encoders, register_encoder
    from raydata.train.synthetic import make_store

    class MeanColour(nn.Module):
        """A toy encoder: per-view mean colour through a linear layer."""

        dim = 16
        uses_rays = False
        weights_info = "random init (toy)"

        def __init__(self) -> None:
            super().__init__()
            self.proj = nn.Linear(3, self.dim)

        def param_counts(self) -> dict[str, int]:
            return {"backbone": sum(p.numel() for p in self.parameters())}

        def forward(self, images: torch.Tensor, rays: torch.Tensor | None) -> EncoderOutput:
            return EncoderOutput(self.proj(images.float().mean(dim=(2, 3)) / 255), None)

    @register_encoder("mean-colour", description="toy")
    def build(cfg, image_size, num_views):
        return MeanColour()

    try:
        assert "mean-colour" in list_encoders()
        store = make_store(tmp_path / "s.zarr", episodes=1, frames=24, size=32)
        res = CliRunner().invoke(main, ["train", "rayvit", "--store", store, "--preset", "tiny", "--encoder",
                                        "mean-colour", "--steps", "2", "--out", str(tmp_path / "run"), "--json"])
        assert res.exit_code == 0, res.output
        bad = CliRunner().invoke(main, ["train", "rayvit", "--store", store, "--encoder", "nope", "--dry-run"])
        assert bad.exit_code == 2 and "mean-colour" in bad.output and "campose" in bad.output
    finally:
        _REGISTRY.pop("mean-colour", None)
