"""DDIM (Song et al. 2021, "Denoising Diffusion Implicit Models", eq. 12 with eta = 0) for x0-predicting models.

Small pure maths, the same schedule as diffusers' `DDIMScheduler(num_train_timesteps=1000,
beta_schedule="scaled_linear", prediction_type="sample")` that DiffusionDrive uses (its defaults:
beta 1e-4 .. 0.02, clip_sample True with range 1, set_alpha_to_one True, eta 0); tests/planner/test_ddim.py
compares every step with diffusers when it is importable.

  betas (scaled_linear):   beta_t = (sqrt(beta_start) + t / (T - 1) * (sqrt(beta_end) - sqrt(beta_start)))^2
  alphas_cumprod:          abar_t = prod_{s <= t} (1 - beta_s)                      (paper eq. 4: closed form)
  forward (add_noise):     x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps
  reverse (step, eta 0):   eps_hat = (x_t - sqrt(abar_t) x0_hat) / sqrt(1 - abar_t)
                           x_prev  = sqrt(abar_prev) clip(x0_hat) + sqrt(1 - abar_prev) eps_hat
  with abar_prev = 1 when the previous timestep is < 0 (set_alpha_to_one).
Shapes: any (..., D) sample; timesteps broadcast over the leading (batch) dimension.
"""
from __future__ import annotations

import torch
from torch import nn


class DDIM(nn.Module):
    """The schedule as buffers (so it moves with the model); methods are pure functions of their inputs."""

    def __init__(self, num_train_timesteps: int = 1000, beta_start: float = 1e-4, beta_end: float = 0.02,
                 clip_sample: bool = True, clip_range: float = 1.0):
        super().__init__()
        self.num_train_timesteps = num_train_timesteps
        self.clip_sample = clip_sample
        self.clip_range = clip_range
        betas = torch.linspace(beta_start ** 0.5, beta_end ** 0.5, num_train_timesteps, dtype=torch.float64) ** 2
        self.register_buffer("alphas_cumprod", torch.cumprod(1.0 - betas, dim=0).float(), persistent=False)

    def _abar(self, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """abar_t for integer timesteps t (B,) (or a scalar), 1 where t < 0; shaped to broadcast with `like`."""
        t = torch.as_tensor(t, device=self.alphas_cumprod.device).long()
        abar = torch.where(t >= 0, self.alphas_cumprod[t.clamp(min=0)], torch.ones_like(t, dtype=torch.float32))
        return abar.to(like.dtype).reshape(abar.shape + (1,) * (like.dim() - abar.dim()))

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """q(x_t | x0): x0, noise (B, ...), t (B,) int -> x_t (B, ...)."""
        abar = self._abar(t, x0)
        return abar.sqrt() * x0 + (1.0 - abar).sqrt() * noise

    def step(self, x0_pred: torch.Tensor, t: torch.Tensor | int, sample: torch.Tensor,
             prev_t: torch.Tensor | int) -> torch.Tensor:
        """One deterministic DDIM step x_t -> x_prev from the model's x0 estimate.

        Args:
            x0_pred: (B, ...) the model's estimate of the clean sample (prediction_type "sample").
            t: current timestep (scalar or (B,)); sample: x_t (B, ...).
            prev_t: the timestep to step to (< 0: the end of the chain, abar = 1).
        Returns:
            x_prev (B, ...).
        """
        abar_t = self._abar(t, sample)
        abar_prev = self._abar(prev_t, sample)
        eps = (sample - abar_t.sqrt() * x0_pred) / (1.0 - abar_t).sqrt()    # from the unclipped estimate
        if self.clip_sample:                                                # (diffusers' order)
            x0_pred = x0_pred.clamp(-self.clip_range, self.clip_range)
        return abar_prev.sqrt() * x0_pred + (1.0 - abar_prev).sqrt() * eps


def truncated_timesteps(t_start: int, steps: int) -> list[int]:
    """The timesteps of a truncated reverse chain t_tr, t_tr - stride, ... (stride = t_tr / steps), ending > 0.

    e.g. (8, 2) -> [8, 4]; (8, 1) -> [8]; (10, 4) -> [10, 8, 5, 2]. The chain's last step goes to t = -1,
    i.e. to the clean estimate (paper section 3.3: run t = t_tr, t_tr - stride, ..., then take p_hat(t = 0)).
    """
    return [int(round(t_start - i * t_start / steps)) for i in range(steps)]
