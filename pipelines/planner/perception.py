"""Perception: TransFuser backbone -> BEV tokens, ego-status token, 1 ego + 30 agent queries, agent head,
BEV semantic map, and the dense BEV map the refiner samples (shared/spec/models.md section 5.1).

Shapes (g = bev_grid, D = d_model, A = num_agents, P = LiDAR pixels / 4):
    tokens     (B, g*g, D)   BEV state tokens (1x1 conv of F5 + learned embedding); token r*g + c covers
                             x in [-32 + r*64/g, ...), y in [-32 + c*64/g, ...) (row = x bin, col = y bin)
    status     (B, D)        Linear(8 -> D) of the ego status
    ego_query  (B, 1, D), agent_query (B, A, D): a 3-layer TransformerDecoder over keyval = tokens + status
    agent_states (B, A, 5) (x, y = 32 tanh, heading = pi tanh, length, width), agent_logits (B, A)
    bev_logits (B, 8, 128 / s, 256 / s) (s = bev_semantic_stride, 1 in the paper): WoTE's semantic decoder on the tokens (D9); the full 64 m x 64 m grid is
                             decoded and its front half (x in [0, 32) m) resized to 128 x 256, so a target
                             pixel and the logit it is compared with cover the same ground
    dense_bev  (B, D, P, P)  DiffusionDrive's cross-BEV map: up-sampled tokens ++ P3 -> Linear ReLU LN
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ..features.batch import PlannerInputs
from .config import PlannerConfig
from .transfuser import TransfuserBackbone


@dataclass(frozen=True)
class Trunk:
    """What the TransFuser trunk computes (the part `--init-perception` shares and `freeze_perception` freezes):
    tokens (B, g*g, D), status (B, D), ego_query (B, 1, D), agent_query (B, A, D), p3 (B, fpn, P, P)."""

    tokens: torch.Tensor
    status: torch.Tensor
    ego_query: torch.Tensor
    agent_query: torch.Tensor
    p3: torch.Tensor


#: Trunk fields in the order the perception cache stores them
TRUNK_FIELDS = ("tokens", "status", "ego_query", "agent_query", "p3")


@dataclass(frozen=True)
class Perception:
    tokens: torch.Tensor
    status: torch.Tensor
    ego_query: torch.Tensor
    agent_query: torch.Tensor
    dense_bev: torch.Tensor
    agent_states: torch.Tensor | None
    agent_logits: torch.Tensor | None
    bev_logits: torch.Tensor | None


class AgentHead(nn.Module):
    def __init__(self, d_model: int, d_ffn: int):
        super().__init__()
        self.states = nn.Sequential(nn.Linear(d_model, d_ffn), nn.ReLU(inplace=True), nn.Linear(d_ffn, 5))
        self.label = nn.Linear(d_model, 1)

    def forward(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        s = self.states(q)
        s = torch.cat([32.0 * s[..., :2].tanh(), math.pi * s[..., 2:3].tanh(), s[..., 3:]], dim=-1)
        return s, self.label(q).squeeze(-1)


class SemanticDecoder(nn.Module):
    """BEV tokens (B, g*g, D) -> class logits (B, C, 128, 256) over x in [0, 32) m, y in [-32, 32) m.

    WoTE's decoder (1x1 conv, x2 up + 3x3 conv, up to the FPN size + 3x3 conv, 3x3 conv, 1x1 conv to the
    classes); shared by the current map and the world model's future map.
    """

    def __init__(self, cfg: PlannerConfig):
        super().__init__()
        f = cfg.fpn_channels
        self.grid = cfg.bev_grid
        self.full = cfg.lidar_size // cfg.lidar_scale // 4
        self.out_hw = tuple(h // cfg.bev_semantic_stride for h in cfg.bev_semantic_hw)
        self.x_flip = cfg.bev_semantic_x_flip
        self.c5 = nn.Conv2d(cfg.d_model, f, 1)
        self.up1 = nn.Conv2d(f, f, 3, padding=1)
        self.up2 = nn.Conv2d(f, f, 3, padding=1)
        self.head = nn.Sequential(nn.Conv2d(f, f, 3, padding=1), nn.ReLU(inplace=True),
                                  nn.Conv2d(f, cfg.num_bev_classes, 1))

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        g = self.grid
        x = F.relu(self.c5(tokens.transpose(1, 2).reshape(tokens.shape[0], -1, g, g)))
        x = F.relu(self.up1(F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)))
        x = F.relu(self.up2(F.interpolate(x, size=(self.full, self.full), mode="bilinear", align_corners=False)))
        return front_half(self.head(x), self.out_hw, self.x_flip)


def front_half(logits: torch.Tensor, out_hw: tuple[int, ...], x_flip: bool = False) -> torch.Tensor:
    """Full-grid logits (B, C, P, P) (row = x bin over [-32, 32) m) -> (B, C, *out_hw) over x in [0, 32) m:
    the rows with x >= 0, flipped along x when asked, resized bilinearly."""
    logits = logits[:, :, logits.shape[2] // 2:]
    if x_flip:
        logits = logits.flip(2)
    return F.interpolate(logits, size=out_hw, mode="bilinear", align_corners=False)


class PerceptionModule(nn.Module):
    """The TransFuser trunk (backbone, BEV tokens, status token, query decoder), the agent head, and with
    `dense` / `semantic` CdDrive's dense BEV projection and WoTE's semantic decoder (TransFuser has neither).

    `trunk` is what a TransFuser run trains and CdDrive's CPU recipe freezes; `heads` the rest."""

    #: the submodules of the trunk (what `--init-perception` loads and `freeze_perception` freezes)
    TRUNK_MODULES = ("backbone", "bev_downscale", "status_encoding", "keyval_embedding", "query_embedding",
                     "decoder", "agent_head")

    def __init__(self, cfg: PlannerConfig, dense: bool = True, semantic: bool = True):
        super().__init__()
        self.cfg = cfg
        d, g = cfg.d_model, cfg.bev_grid
        self.backbone = TransfuserBackbone(cfg)
        c5 = self.backbone.lidar_encoder.channels[3]
        self.bev_downscale = nn.Conv2d(c5, d, 1)
        self.status_encoding = nn.Linear(8, d)
        self.keyval_embedding = nn.Parameter(torch.randn(g * g + 1, d) * 0.02)
        self.query_embedding = nn.Parameter(torch.randn(1 + cfg.num_agents, d) * 0.02)
        layer = nn.TransformerDecoderLayer(d, cfg.n_heads, cfg.d_ffn, dropout=0.0, batch_first=True)
        self.decoder = nn.TransformerDecoder(layer, cfg.tf_layers)
        self.agent_head = AgentHead(d, cfg.d_ffn)
        self.semantic = SemanticDecoder(cfg) if semantic else None
        self.bev_proj = nn.Sequential(nn.Linear(d + cfg.fpn_channels, d), nn.ReLU(inplace=True),
                                      nn.LayerNorm(d)) if dense else None

    def trunk(self, inputs: PlannerInputs) -> Trunk:
        cfg = self.cfg
        g = cfg.bev_grid
        f5, p3 = self.backbone(inputs.camera if cfg.use_camera else None, inputs.lidar)
        if f5.shape[-1] != g:
            f5 = F.adaptive_avg_pool2d(f5, (g, g))
        b = f5.shape[0]
        tok = self.bev_downscale(f5).flatten(2).transpose(1, 2)            # (B, g*g, D)
        status = self.status_encoding(inputs.status)                        # (B, D)
        keyval = torch.cat([tok, status[:, None]], dim=1) + self.keyval_embedding
        q = self.decoder(self.query_embedding.expand(b, -1, -1), keyval)    # (B, 1 + A, D)
        return Trunk(keyval[:, :-1], status, q[:, :1], q[:, 1:], p3)

    def heads(self, t: Trunk, with_semantic: bool = True, with_agents: bool = True) -> Perception:
        """The trunk's outputs -> Perception (dense BEV, agents, semantic map); a cached trunk (frozen
        perception) skips the agent head (with_agents=False: its loss is a constant)."""
        g, b, p = self.cfg.bev_grid, t.tokens.shape[0], t.p3.shape[-1]
        agent_states, agent_logits = self.agent_head(t.agent_query) if with_agents else (None, None)
        dense = None
        if self.bev_proj is not None:
            up = F.interpolate(t.tokens.transpose(1, 2).reshape(b, -1, g, g), size=(p, p), mode="bilinear",
                               align_corners=False)
            dense = torch.cat([up, t.p3], dim=1).flatten(2).transpose(1, 2)     # (B, P*P, D + fpn)
            dense = self.bev_proj(dense).transpose(1, 2).reshape(b, -1, p, p)   # (B, D, P, P)
        bev = self.semantic(t.tokens) if with_semantic and self.semantic is not None else None
        return Perception(t.tokens, t.status, t.ego_query, t.agent_query, dense, agent_states, agent_logits, bev)

    def forward(self, inputs: PlannerInputs, with_semantic: bool = True) -> Perception:
        return self.heads(self.trunk(inputs), with_semantic)
