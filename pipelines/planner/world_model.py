"""WoTE's latent BEV world model and reward features (liyingyanUCAS/WoTE WoTE_model.py; models.md 1.3-1.6).

Per candidate trajectory c (B*C of them, C candidates per scene):
  e   = TrajEncoder(c)                      MLP (n*3 -> 128 -> D) + a transformer encoder across the C candidates
  a0  = MLP(concat(status, e))              the action token (2D -> D -> D)
  b0  = splat(tokens, a0, at the ego origin) the current BEV state with the action injected
  [a1, b1] = WM([a0; b0] + pos)             a transformer encoder over 1 + g*g tokens: one 4 s step
  b1  = splat(b1, a1, at c's last waypoint)
  r   = avgpool(ConvBNReLU(ConvBNReLU(concat(b0, b1))))   (B*C, D)
  f   = MLP(concat(a0, a1, r))              (B, C, D): the reward feature the heads read
Injection geometry (D11): bilinear splatting into the g x g grid that the tokens cover (x, y in [-32, 32] m,
row = x bin), at the cell-centre coordinates u = (x + 32) / cell - 0.5, v = (y + 32) / cell - 0.5 -- the
geometrically correct mapping (WoTE's own maps x in [0, 32] onto the grid, models.md quirk Q1).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import PlannerConfig


def splat_weights(xy: torch.Tensor, grid: int, extent_m: float = 32.0) -> torch.Tensor:
    """Bilinear splatting weights of points into a grid x grid token map.

    Args:
        xy: (N, 2) positions (x, y) in metres, local frame.
        grid: cells per side; the map covers [-extent, extent]^2, token index = row * grid + col.
    Returns:
        (N, grid*grid) weights: the four cells around each point share 1 (cells outside the map get none).
    """
    cell = 2 * extent_m / grid
    xy = torch.nan_to_num(xy, nan=1e6, posinf=1e6, neginf=-1e6)      # non-finite points fall off the map
    u = (xy[:, 0] + extent_m) / cell - 0.5
    v = (xy[:, 1] + extent_m) / cell - 0.5
    u0, v0 = u.floor(), v.floor()
    du, dv = u - u0, v - v0
    w = xy.new_zeros(xy.shape[0], grid * grid)
    for ru, wu in ((u0, 1 - du), (u0 + 1, du)):
        for cv, wv in ((v0, 1 - dv), (v0 + 1, dv)):
            inside = (ru >= 0) & (ru < grid) & (cv >= 0) & (cv < grid)
            idx = (ru.clamp(0, grid - 1) * grid + cv.clamp(0, grid - 1)).long()
            w.scatter_add_(1, idx[:, None], (wu * wv * inside)[:, None])
    return w


def _encoder(d: int, heads: int, ffn: int, layers: int, dropout: float) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(d, heads, ffn, dropout=dropout, batch_first=True)
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


class WorldModelScorer(nn.Module):
    """Candidates (B, C, n, 3) + BEV tokens + status -> reward features (B, C, D) and the future BEV tokens."""

    def __init__(self, cfg: PlannerConfig):
        super().__init__()
        d, g = cfg.d_model, cfg.bev_grid
        self.grid = g
        self.traj_mlp = nn.Sequential(nn.Linear(cfg.num_poses * 3, cfg.score_hidden), nn.ReLU(inplace=True),
                                      nn.Linear(cfg.score_hidden, d))
        self.traj_encoder = _encoder(d, cfg.n_heads, cfg.wm_ffn, cfg.traj_enc_layers, cfg.wm_dropout)
        self.action_mlp = nn.Sequential(nn.Linear(2 * d, d), nn.ReLU(inplace=True), nn.Linear(d, d))
        self.scene_pos = nn.Parameter(torch.randn(g * g + 1, d) * 0.02)
        self.world_model = _encoder(d, cfg.n_heads, cfg.wm_ffn, cfg.wm_layers, cfg.wm_dropout)
        self.reward_conv = nn.Sequential(
            nn.Conv2d(2 * d, d, 3, padding=1), nn.BatchNorm2d(d), nn.ReLU(inplace=True),
            nn.Conv2d(d, d, 3, padding=1), nn.BatchNorm2d(d), nn.ReLU(inplace=True))
        self.reward_mlp = nn.Sequential(nn.Linear(3 * d, d), nn.ReLU(inplace=True), nn.Linear(d, d))
        self.future_pos = nn.Parameter(torch.randn(g * g, d) * 0.02)

    def forward(self, candidates: torch.Tensor, tokens: torch.Tensor, status: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """candidates (B, C, n, 3), tokens (B, g*g, D), status (B, D) -> reward features (B, C, D),
        future BEV tokens b1 (B, C, g*g, D)."""
        b, c, n, _ = candidates.shape
        g2, d = tokens.shape[1], tokens.shape[2]
        e = self.traj_encoder(self.traj_mlp(candidates.reshape(b, c, n * 3)))               # (B, C, D)
        a0 = self.action_mlp(torch.cat([status[:, None].expand(b, c, d), e], dim=-1))        # (B, C, D)
        a0 = a0.reshape(b * c, d)
        w0 = splat_weights(candidates.new_zeros(1, 2), self.grid)                            # (1, g*g): the ego origin
        b0 = tokens[:, None].expand(b, c, g2, d).reshape(b * c, g2, d) + w0[:, :, None] * a0[:, None]
        out = self.world_model(torch.cat([a0[:, None], b0], dim=1) + self.scene_pos)       # (B*C, 1 + g*g, D)
        a1, b1 = out[:, 0], out[:, 1:]
        w1 = splat_weights(candidates[:, :, -1, :2].reshape(b * c, 2), self.grid)          # (B*C, g*g)
        b1 = b1 + w1[:, :, None] * a1[:, None]
        maps = torch.cat([b0, b1], dim=-1).transpose(1, 2).reshape(b * c, 2 * d, self.grid, self.grid)
        r = F.adaptive_avg_pool2d(self.reward_conv(maps), 1).flatten(1)                     # (B*C, D)
        f = self.reward_mlp(torch.cat([a0, a1, r], dim=-1))                                 # (B*C, D)
        return f.view(b, c, d), b1.view(b, c, g2, d)
