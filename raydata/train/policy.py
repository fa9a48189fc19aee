"""The RayViT policy: view encoder + EDM/BESO score-based diffusion with a decoder-only xLSTM.

Token sequence (causal, X-IL "decoder-only"): ``[sigma, language, obs_1..obs_V, a_1..a_H]`` with a
learned absolute position embedding (zero init); the last ``H`` outputs are the denoised chunk.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from raydata.train.config import TrainConfig
from raydata.train.diffusion import ddim_sample, edm_loss, exponential_sigmas, precondition, sample_training_sigmas
from raydata.train.encoder import Encoder, build_encoder, cross_view_cosine_loss


class SigmaEmbedding(nn.Module):
    """``c_noise = log(sigma)/4`` -> sinusoidal features -> Linear(D, 2D) -> Mish -> Linear(2D, D)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, 2 * dim), nn.Mish(), nn.Linear(2 * dim, dim))

    def forward(self, c_noise: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000) * torch.arange(half, device=c_noise.device) / half)
        args = c_noise[:, None].float() * freqs[None]
        return self.mlp(torch.cat([args.sin(), args.cos()], dim=-1))


DECODERS = ("xlstm-large", "mlstm")


def xlstm_stack(kind: str, embed_dim: int, num_blocks: int, num_heads: int, seq_len: int) -> nn.Module:
    """The causal xLSTM block stack of the denoiser: ``(B, S, D) -> (B, S, D)``.

    ``xlstm-large`` is the paper's (X-IL's) block: mLSTM with qk factor 0.5 and no convolution, a
    SwiGLU feed-forward (x2.67) and RMSNorm, about 7.09M parameters per block at D = 768. It runs the
    chunkwise kernel in plain PyTorch (no Triton, so CPUs work) with one chunk of the whole sequence,
    since the kernel needs ``S`` divisible by the chunk size and the sequence is only ``2 + V + H``.
    ``mlstm`` is the original mLSTM block (causal conv, block-diagonal qkv; 3.6M per block at 768),
    kept for comparison.
    """
    if kind == "xlstm-large":
        from xlstm.xlstm_large.model import xLSTMLargeBlockStack, xLSTMLargeConfig

        stack = xLSTMLargeBlockStack(xLSTMLargeConfig(
            embedding_dim=embed_dim, num_heads=num_heads, num_blocks=num_blocks, vocab_size=1,
            chunkwise_kernel="chunkwise--native_autograd", sequence_kernel="native_sequence__native",
            step_kernel="native", mode="train", chunk_size=seq_len, return_last_states=True,
            autocast_kernel_dtype="float32",
        ))
        return _FirstOutput(stack)
    if kind == "mlstm":
        from xlstm import mLSTMBlockConfig, mLSTMLayerConfig, xLSTMBlockStack, xLSTMBlockStackConfig

        return xLSTMBlockStack(xLSTMBlockStackConfig(
            mlstm_block=mLSTMBlockConfig(mlstm=mLSTMLayerConfig(conv1d_kernel_size=4, qkv_proj_blocksize=4,
                                                                num_heads=num_heads)),
            context_length=seq_len, num_blocks=num_blocks, embedding_dim=embed_dim, add_post_blocks_norm=True,
        ))
    raise ValueError(f"decoder {kind!r}: choose one of {', '.join(DECODERS)}")


class _FirstOutput(nn.Module):
    """Drops the recurrent state that xLSTM-large's stack returns beside its outputs."""

    def __init__(self, stack: nn.Module) -> None:
        super().__init__()
        self.stack = stack

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.stack(x)[0]


class XLSTMDenoiser(nn.Module):
    """EDM's ``F_theta``: (scaled noisy actions, c_noise, observation tokens, language) -> (B, H, A)."""

    def __init__(self, obs_dim: int, lang_dim: int, action_dim: int, num_views: int, embed_dim: int,
                 num_blocks: int, num_heads: int, horizon: int, decoder: str = "xlstm-large") -> None:
        super().__init__()
        self.horizon = horizon
        self.sigma_emb = SigmaEmbedding(embed_dim)
        self.lang_proj = nn.Linear(lang_dim, embed_dim)
        self.obs_proj = nn.Linear(obs_dim, embed_dim)
        self.action_proj = nn.Linear(action_dim, embed_dim)
        seq_len = 2 + num_views + horizon
        self.pos_emb = nn.Parameter(torch.zeros(1, seq_len, embed_dim))
        self.xlstm = xlstm_stack(decoder, embed_dim, num_blocks, num_heads, seq_len)
        self.head = nn.Linear(embed_dim, action_dim)

    def forward(self, x: torch.Tensor, c_noise: torch.Tensor, obs: torch.Tensor, lang: torch.Tensor) -> torch.Tensor:
        tokens = torch.cat([
            self.sigma_emb(c_noise)[:, None], self.lang_proj(lang)[:, None], self.obs_proj(obs), self.action_proj(x),
        ], dim=1)
        out = self.xlstm(tokens + self.pos_emb)
        return self.head(out[:, -self.horizon:])


@dataclass
class LossOutput:
    loss: torch.Tensor
    il: torch.Tensor
    cos: torch.Tensor


class RayViTPolicy(nn.Module):
    """Encoder + diffusion head. Works in z-scored action space; ``action_mean/std`` undo it."""

    action_mean: torch.Tensor  # (A,) buffers, saved with the weights
    action_std: torch.Tensor

    def __init__(self, cfg: TrainConfig, image_size: tuple[int, int], cameras: list[str], action_dim: int,
                 anchor_camera: str | None, action_mean: torch.Tensor | None = None,
                 action_std: torch.Tensor | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.cameras = list(cameras)
        self.image_size = tuple(image_size)
        self.anchor = self.cameras.index(anchor_camera) if anchor_camera is not None else None
        p = cfg.policy
        self.encoder: Encoder = build_encoder(cfg.encoder, image_size, len(cameras))
        self.denoiser = XLSTMDenoiser(self.encoder.dim, p.lang_dim, action_dim, len(cameras), p.embed_dim,
                                      p.num_blocks, p.num_heads, p.horizon, p.decoder)
        mean = torch.zeros(action_dim) if action_mean is None else torch.as_tensor(action_mean, dtype=torch.float32)
        std = torch.ones(action_dim) if action_std is None else torch.as_tensor(action_std, dtype=torch.float32)
        self.register_buffer("action_mean", mean)
        self.register_buffer("action_std", torch.where(std > 1e-6, std, torch.ones_like(std)))

    def param_counts(self) -> dict[str, int]:
        counts = self.encoder.param_counts()
        counts["policy"] = sum(p.numel() for p in self.denoiser.parameters())
        counts["decoder"] = sum(p.numel() for p in self.denoiser.xlstm.parameters())
        counts["total"] = sum(p.numel() for p in self.parameters())
        return counts

    def normalize(self, actions: torch.Tensor) -> torch.Tensor:
        return (actions - self.action_mean) / self.action_std

    def unnormalize(self, actions: torch.Tensor) -> torch.Tensor:
        return actions * self.action_std + self.action_mean

    def forward(self, images: torch.Tensor, rays: torch.Tensor | None, lang: torch.Tensor, actions: torch.Tensor,
                sigma: torch.Tensor | None = None, noise: torch.Tensor | None = None) -> LossOutput:
        """Training loss ``L = L_IL + lambda L_cos`` (paper Eq. L_cos) for z-scored ``actions`` (B, H, A).

        ``sigma`` (B,) and ``noise`` (B, H, A) default to fresh draws; the training loop passes its own
        so that runs are reproducible across resumes and DDP world sizes.
        """
        enc = self.encoder(images, rays)
        p = self.cfg.policy
        if sigma is None:
            sigma = sample_training_sigmas(actions.shape[0], p.sigma_loc, p.sigma_scale, p.sigma_min, p.sigma_max,
                                           actions.device)
        il = edm_loss(lambda x, c: self.denoiser(x, c, enc.tokens, lang), actions.float(), sigma, p.sigma_data, noise)
        weight = self.cfg.encoder.resolved_cos_weight()
        if weight > 0 and self.anchor is not None and enc.mid_cls is not None:
            cos = cross_view_cosine_loss(enc.mid_cls.float(), self.anchor)
        else:
            cos = il.new_zeros(())
        return LossOutput(il + weight * cos, il.detach(), cos.detach())

    @torch.no_grad()
    def sample(self, images: torch.Tensor, rays: torch.Tensor | None, lang: torch.Tensor,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """A z-scored action chunk (B, H, A): 4-step DDIM from ``randn * sigma_max``."""
        p = self.cfg.policy
        obs = self.encoder(images, rays).tokens
        B = images.shape[0]
        x = torch.randn((B, p.horizon, self.action_mean.numel()), device=images.device,
                        generator=generator) * p.sigma_max
        sigmas = exponential_sigmas(p.sampling_steps, p.sigma_min, p.sigma_max, images.device)
        return ddim_sample(lambda xt, s: precondition(lambda xi, c: self.denoiser(xi, c, obs, lang), xt, s,
                                                      p.sigma_data),
                           x, sigmas)
