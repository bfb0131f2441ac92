"""TransFuser's multi-scale image + LiDAR fusion backbone (NAVSIM navsim/agents/transfuser/transfuser_backbone.py,
main @ 0a380a9; shared/spec/models.md section 3.2), re-written in plain torch.

After each of the 4 ResNet stages both maps are average-pooled to token grids (image img_anchors = 8 x 32,
LiDAR lidar_anchors = 8 x 8), the LiDAR tokens are projected to the image width (1x1 conv), a GPT (learned
position embedding, `gpt_layers` pre-norm blocks with `gpt_heads` heads, MLP x4 with ReLU, dropout, final
LayerNorm) runs over the concatenated tokens, and both outputs are resized back (bilinear) and added
residually. The LiDAR-only variant (no camera) runs the same GPT over the LiDAR tokens alone.
Outputs: the fused LiDAR map F5 (B, 8w, L/32, L/32) and the FPN top-down map P3 (B, fpn, L/4, L/4), where L is
the LiDAR grid after `lidar_scale` down-sampling and w the ResNet width (64 -> F5 of 512 channels).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import PlannerConfig
from .resnet import ResNet


class GPTBlock(nn.Module):
    """Pre-norm transformer block: x + attn(ln(x)), x + mlp(ln(x)) (TransFuser's Block)."""

    def __init__(self, dim: int, heads: int, dropout: float):
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.ln1 = nn.LayerNorm(dim)
        self.ln2 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.resid_drop = nn.Dropout(dropout)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.ReLU(inplace=True), nn.Linear(4 * dim, dim),
                                 nn.Dropout(dropout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, c = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(b, t, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        x = x + self.resid_drop(self.proj(y.transpose(1, 2).reshape(b, t, c)))
        return x + self.mlp(self.ln2(x))


class GPT(nn.Module):
    """Fusion transformer over image tokens (optional) and LiDAR tokens of one stage."""

    def __init__(self, dim: int, n_tokens: int, layers: int, heads: int, dropout: float):
        super().__init__()
        self.pos_emb = nn.Parameter(torch.zeros(1, n_tokens, dim))
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.Sequential(*[GPTBlock(dim, heads, dropout) for _ in range(layers)])
        self.ln_f = nn.LayerNorm(dim)
        for m in self.modules():  # TransFuser's GPT init: N(0, 0.02) linears, zero biases, unit LayerNorms
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, 0.0, 0.02)
                nn.init.zeros_(m.bias)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.ln_f(self.blocks(self.drop(tokens + self.pos_emb)))


def _to_tokens(x: torch.Tensor) -> torch.Tensor:
    return x.flatten(2).transpose(1, 2)  # (B, C, h, w) -> (B, h*w, C)


def _from_tokens(t: torch.Tensor, h: int, w: int) -> torch.Tensor:
    return t.transpose(1, 2).reshape(t.shape[0], -1, h, w)  # (B, h*w, C) -> (B, C, h, w)


class TransfuserBackbone(nn.Module):
    def __init__(self, cfg: PlannerConfig):
        super().__init__()
        self.cfg = cfg
        self.lidar_encoder = ResNet(1, cfg.resnet_width, cfg.resnet_layers)
        chans = self.lidar_encoder.channels
        self.image_encoder = ResNet(3, cfg.resnet_width, cfg.resnet_layers) if cfg.use_camera else None
        ih, iw = cfg.img_anchors
        lh, lw = cfg.lidar_anchors
        n_img = ih * iw if cfg.use_camera else 0
        self.transformers = nn.ModuleList(
            GPT(c, n_img + lh * lw, cfg.gpt_layers, cfg.gpt_heads, cfg.gpt_dropout) for c in chans)
        if cfg.use_camera:  # 1x1 convs between the branches (equal widths in ResNet-34, kept as TransFuser has them)
            self.lidar_channel_to_img = nn.ModuleList(nn.Conv2d(c, c, 1) for c in chans)
            self.img_channel_to_lidar = nn.ModuleList(nn.Conv2d(c, c, 1) for c in chans)
        f = cfg.fpn_channels
        self.c5_conv = nn.Conv2d(chans[3], f, 1)
        self.up_conv5 = nn.Conv2d(f, f, 3, padding=1)
        self.up_conv4 = nn.Conv2d(f, f, 3, padding=1)
        self.lidar_px = cfg.lidar_size // cfg.lidar_scale

    def fuse(self, i: int, img: torch.Tensor | None, lidar: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor]:
        lh, lw = self.cfg.lidar_anchors
        lt = F.adaptive_avg_pool2d(lidar, (lh, lw))
        if img is None:
            out = self.transformers[i](_to_tokens(lt))
            lidar_out = _from_tokens(out, lh, lw)
            return None, lidar + F.interpolate(lidar_out, size=lidar.shape[2:], mode="bilinear", align_corners=False)
        ih, iw = self.cfg.img_anchors
        it = F.adaptive_avg_pool2d(img, (ih, iw))
        lt = self.lidar_channel_to_img[i](lt)
        out = self.transformers[i](torch.cat([_to_tokens(it), _to_tokens(lt)], dim=1))   # (B, ih*iw + lh*lw, C)
        img_out = _from_tokens(out[:, : ih * iw], ih, iw)
        lidar_out = self.img_channel_to_lidar[i](_from_tokens(out[:, ih * iw:], lh, lw))
        img = img + F.interpolate(img_out, size=img.shape[2:], mode="bilinear", align_corners=False)
        lidar = lidar + F.interpolate(lidar_out, size=lidar.shape[2:], mode="bilinear", align_corners=False)
        return img, lidar

    def forward(self, camera: torch.Tensor | None, lidar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """camera (B, 3, 256, 1024) or None, lidar (B, 1, 256, 256) -> F5 (B, 8w, L/32, L/32), P3 (B, fpn, L/4, L/4)."""
        cfg = self.cfg
        if cfg.lidar_scale > 1:
            lidar = F.avg_pool2d(lidar, cfg.lidar_scale)
        img = None
        if self.image_encoder is not None:
            if camera is None:
                from ..core.errors import ConfigError
                raise ConfigError("the batch has no camera tensor but the model has an image branch",
                                  fix="train the LiDAR-only variant (model.use_camera = false) or cache cameras")
            img = F.avg_pool2d(camera, cfg.camera_scale) if cfg.camera_scale > 1 else camera
            img = self.image_encoder.stem(img)
        x = self.lidar_encoder.stem(lidar)
        for i in range(4):
            x = self.lidar_encoder.stage(i, x)
            if img is not None:
                img = self.image_encoder.stage(i, img)
            img, x = self.fuse(i, img, x)
        p5 = F.relu(self.c5_conv(x))
        p4 = F.relu(self.up_conv5(F.interpolate(p5, scale_factor=2, mode="bilinear", align_corners=False)))
        size = (self.lidar_px // 4, self.lidar_px // 4)
        p3 = F.relu(self.up_conv4(F.interpolate(p4, size=size, mode="bilinear", align_corners=False)))
        return x, p3
