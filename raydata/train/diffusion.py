"""Score-based diffusion over action chunks: EDM preconditioning, training sigmas, DDIM sampling.

Karras et al. 2022 ("EDM") as used by BESO / X-IL; equation numbers refer to the EDM paper
(arXiv:2206.00364). ``denoiser(x, sigma)`` below is EDM's ``D_theta`` and ``net`` its ``F_theta``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch


def edm_scalings(sigma: torch.Tensor,
                 sigma_data: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``c_skip, c_out, c_in, c_noise`` of EDM Table 1 (Eq. 7); ``c_noise = log(sigma) / 4``."""
    var = sigma**2 + sigma_data**2
    c_skip = sigma_data**2 / var
    c_out = sigma * sigma_data / var.sqrt()
    c_in = 1 / var.sqrt()
    c_noise = sigma.log() / 4
    return c_skip, c_out, c_in, c_noise


def precondition(net: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], x: torch.Tensor, sigma: torch.Tensor,
                 sigma_data: float) -> torch.Tensor:
    """``D(x; sigma) = c_skip x + c_out F(c_in x; c_noise)`` (EDM Eq. 7). ``x`` (B, H, A), ``sigma`` (B,)."""
    c_skip, c_out, c_in, c_noise = (c.view(-1, 1, 1) for c in edm_scalings(sigma, sigma_data))
    return c_skip * x + c_out * net(c_in * x, c_noise.view(-1))


def edm_loss(net: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], actions: torch.Tensor, sigma: torch.Tensor,
             sigma_data: float, noise: torch.Tensor | None = None) -> torch.Tensor:
    """EDM Eq. 8 with the weight lambda = 1/c_out² folded into the target:
    ``|| F(c_in x; c_noise) - (a - c_skip x) / c_out ||²``, ``x = a + sigma n``."""
    noise = torch.randn_like(actions) if noise is None else noise
    c_skip, c_out, c_in, c_noise = (c.view(-1, 1, 1) for c in edm_scalings(sigma, sigma_data))
    x = actions + sigma.view(-1, 1, 1) * noise
    target = (actions - c_skip * x) / c_out
    return (net(c_in * x, c_noise.view(-1)) - target).pow(2).mean()


def sample_training_sigmas(n: int, loc: float, scale: float, sigma_min: float, sigma_max: float,
                           device: torch.device | str = "cpu",
                           generator: torch.Generator | None = None) -> torch.Tensor:
    """Truncated log-logistic: ``log sigma ~ Logistic(loc, scale)`` restricted to [sigma_min, sigma_max]
    by inverse-CDF sampling between the two CDF values (BESO's ``rand_log_logistic``)."""
    lo = 1 / (1 + math.exp(-(math.log(sigma_min) - loc) / scale))
    hi = 1 / (1 + math.exp(-(math.log(sigma_max) - loc) / scale))
    u = torch.rand(n, device=device, generator=generator) * (hi - lo) + lo
    return (torch.logit(u) * scale + loc).exp()


def exponential_sigmas(steps: int, sigma_min: float, sigma_max: float,
                       device: torch.device | str = "cpu") -> torch.Tensor:
    """``exp(linspace(log sigma_max, log sigma_min, steps))`` followed by a final 0 (``steps + 1`` values)."""
    sigmas = torch.linspace(math.log(sigma_max), math.log(sigma_min), steps, device=device).exp()
    return torch.cat([sigmas, sigmas.new_zeros(1)])


@torch.no_grad()
def ddim_sample(denoiser: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], x: torch.Tensor,
                sigmas: torch.Tensor) -> torch.Tensor:
    """DDIM = first-order DPM-solver on the probability-flow ODE (EDM Eq. 4 with s(t)=1, sigma(t)=t).

    With ``t = -log sigma`` and ``h = t_next - t`` one step is
    ``x <- (sigma_next / sigma) x + (1 - sigma_next / sigma) D(x; sigma)``; the final sigma 0 returns D.
    """
    ones = x.new_ones(x.shape[0])
    for sigma, sigma_next in zip(sigmas[:-1], sigmas[1:], strict=True):
        denoised = denoiser(x, sigma * ones)
        ratio = sigma_next / sigma                     # = exp(-h)
        x = ratio * x + (1 - ratio) * denoised
    return x
