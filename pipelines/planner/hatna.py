"""HATNA, the Horizon-Aware Trajectory Noise Adapter (paper section 3.2 and appendix A.1, Table 7).

    HATNA(eps) = S(eps) (.) s_tilde                                   (paper eq. HATNA)
    S(eps)_{b,m,i,d} = sum_{j=-r..r} g_j eps_{b,m,i+j,d}               (eq. hatna_smoothing; Gaussian, sum g = 1)
    s_i = (i / (n - 1) + eps_c)^alpha,  i = 0 .. n-1                   (eq. hatna_base_scale)
    s_tilde_i = s_i * exp(g_i)                                         (eq. hatna_gain; g learnable, log space)

Values of Table 7: kernel size 5, alpha 1.0, eps_c 1e-6, learnable per-waypoint gain enabled, n = 8, D = 2.
The paper does not give the Gaussian's sigma nor the padding: we use sigma = 1.0 (taps 0.054, 0.244, 0.403,
0.244, 0.054) and replicate padding ("standard padding" at the two ends of the horizon). The gain starts at
0 (exp(g) = 1). The same module runs at training and at test time (it has no mode-dependent behaviour).
Note: with 0-based i, the first waypoint (0.5 s) gets noise of scale ~1e-6, i.e. practically none.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def gaussian_taps(size: int, sigma: float) -> torch.Tensor:
    """(size,) symmetric Gaussian taps g_j, j = -r..r, normalised to sum 1."""
    r = size // 2
    j = torch.arange(-r, r + 1, dtype=torch.float64)
    g = torch.exp(-0.5 * (j / sigma) ** 2)
    return (g / g.sum()).float()


def horizon_profile(n: int, alpha: float, eps: float) -> torch.Tensor:
    """(n,) base scale s_i = (i / (n - 1) + eps)^alpha."""
    i = torch.arange(n, dtype=torch.float64)
    return ((i / max(n - 1, 1) + eps) ** alpha).float()


class HATNA(nn.Module):
    """eps (..., n, D) -> eps' (..., n, D)."""

    def __init__(self, num_poses: int = 8, kernel_size: int = 5, sigma: float = 1.0, alpha: float = 1.0,
                 eps: float = 1e-6, learnable_gain: bool = True):
        super().__init__()
        if num_poses < 2:
            raise ValueError("HATNA needs at least 2 waypoints")
        self.register_buffer("taps", gaussian_taps(kernel_size, sigma), persistent=False)
        self.register_buffer("profile", horizon_profile(num_poses, alpha, eps), persistent=False)
        self.log_gain = nn.Parameter(torch.zeros(num_poses)) if learnable_gain else None

    def smooth(self, eps: torch.Tensor) -> torch.Tensor:
        """S(eps): the Gaussian along the waypoint axis (-2), replicate-padded, per candidate and dimension."""
        n, d = eps.shape[-2], eps.shape[-1]
        x = eps.movedim(-2, -1).reshape(-1, 1, n)                     # (N*D, 1, n)
        r = self.taps.numel() // 2
        x = F.conv1d(F.pad(x, (r, r), mode="replicate"), self.taps.to(x.dtype).view(1, 1, -1))
        return x.reshape(*eps.shape[:-2], d, n).movedim(-1, -2)       # (..., n, D)

    def scale(self) -> torch.Tensor:
        """(n,) s_tilde = s * exp(g)."""
        return self.profile if self.log_gain is None else self.profile * self.log_gain.exp()

    def forward(self, eps: torch.Tensor) -> torch.Tensor:
        return self.smooth(eps) * self.scale().to(eps.dtype)[:, None]


def smoothed_std(kernel_size: int = 5, sigma: float = 1.0) -> float:
    """Per-point standard deviation of S(eps) for i.i.d. unit eps away from the ends: sqrt(sum g_j^2)."""
    return math.sqrt(float((gaussian_taps(kernel_size, sigma) ** 2).sum()))
