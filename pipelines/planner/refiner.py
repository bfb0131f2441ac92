"""The refiner: vocabulary-anchored truncated diffusion with a 2-stage cascaded decoder (paper section 3.3).

Decoder (DiffusionDrive's `CustomTransformerDecoderLayer`, models.md section 2.3), one layer per stage, each
conditioned on the dense BEV map, the agent queries, the ego query and the timestep:
  1. BEV cross-attention by sampling: the (value-projected) dense BEV is sampled bilinearly at the query's n
     reference points; weights = softmax over the points of Linear(query) (zero-initialised); residual.
  2. cross-attention to the agent queries + residual, LayerNorm; 3. to the ego query + residual, LayerNorm.
  4. FFN then LayerNorm (no residual, as DiffusionDrive; `refiner_ffn_residual` adds one); 5. time modulation f * (1 + scale) + shift from the time embedding.
  6. heads: position refinement (n, 2) and heading pi * tanh (an own MLP head, paper eq. heading).
Anchor refinement (paper eq. refine): stage 1 outputs p_hat = p_anchor + delta; stage s > 1 refines the
previous stage's output (detached), which also becomes its reference points (D5). Every stage gets the same
query features (DiffusionDrive); the query is the sine embedding of the noisy points (+ a learned per-anchor
embedding, D4).

Noise (paper eq. hatna_noise): x_t = sqrt(abar_t) norm(p) + sqrt(1 - abar_t) HATNA(eps), clamped to [-1, 1]
in normalised units (norm maps norm_x_m / norm_y_m to [-1, 1], D18). Training: one t ~ U{0 .. trunc-1} per
scene (D1). Test: x_{t_tr} from the anchors, then `infer_steps` DDIM steps t_tr, t_tr - stride, ..., each a
full cascade whose last-stage positions are the x0 estimate; the refined set is the last call's output
(paper: p_tilde = p_hat(t = 0)). Regression mode: x = the clean anchors, t = 0, one pass, no noise.

Shapes: anchors (K, n, 3); dense BEV (B, D, P, P); outputs (B, K, n, 3) per stage, local frame.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .config import PlannerConfig
from .ddim import DDIM, truncated_timesteps
from .hatna import HATNA


def sine_embedding(points: torch.Tensor, dim: int = 64, temperature: float = 10000.0) -> torch.Tensor:
    """DAB-DETR-style embedding of 2-D points: (..., 2) -> (..., dim); dim/2 per coordinate, (y, x) order.

    Each coordinate c is scaled by 2 pi and divided by temperature^(2 floor(j/2) / (dim/2)), j = 0 .. dim/2-1;
    even j take sin, odd j cos.
    """
    half = dim // 2
    j = torch.arange(half, dtype=torch.float32, device=points.device)
    freq = temperature ** (2 * (j // 2) / half)                               # (half,)
    args = points[..., None].float() * (2 * math.pi) / freq                   # (..., 2, half)
    emb = torch.where((j % 2 == 0), args.sin(), args.cos())                   # (..., 2, half)
    return torch.cat([emb[..., 1, :], emb[..., 0, :]], dim=-1).to(points.dtype)


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of integer timesteps: (B,) -> (B, dim) = [sin(t w_k), cos(t w_k)], w_k = 1e4^(-k/(h-1))."""
    half = dim // 2
    w = torch.exp(torch.arange(half, device=t.device, dtype=torch.float32) * -(math.log(10000.0) / (half - 1)))
    a = t.float()[:, None] * w[None]
    return torch.cat([a.sin(), a.cos()], dim=-1)


class BEVSampling(nn.Module):
    """Cross-attention to the dense BEV by bilinear sampling at the query's reference points."""

    def __init__(self, d: int, n_points: int, dropout: float):
        super().__init__()
        self.weights = nn.Linear(d, n_points)
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)
        self.value_proj = nn.Sequential(nn.Conv2d(d, d, 3, padding=1), nn.ReLU(inplace=True))
        self.out = nn.Linear(d, d)
        nn.init.xavier_uniform_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.drop = nn.Dropout(dropout)

    def forward(self, q: torch.Tensor, points: torch.Tensor, value: torch.Tensor, half_extent_m: float) -> torch.Tensor:
        """q (B, K, D), points (B, K, n, 2) metres, value (B, D, P, P) (already projected) -> (B, K, D)."""
        grid = torch.stack([points[..., 1], points[..., 0]], dim=-1) / half_extent_m   # (y, x): width = y bins
        sampled = F.grid_sample(value, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        w = self.weights(q).softmax(-1)                                              # (B, K, n)
        out = (sampled * w[:, None]).sum(-1).transpose(1, 2)                         # (B, K, D)
        return q + self.drop(self.out(out))


class RefinerLayer(nn.Module):
    def __init__(self, cfg: PlannerConfig):
        super().__init__()
        d = cfg.d_model
        self.n = cfg.num_poses
        self.ffn_residual = cfg.refiner_ffn_residual
        self.bev = BEVSampling(d, cfg.num_poses, cfg.refiner_dropout)
        self.agent_attn = nn.MultiheadAttention(d, cfg.n_heads, batch_first=True)
        self.ego_attn = nn.MultiheadAttention(d, cfg.n_heads, batch_first=True)
        self.drop1 = nn.Dropout(cfg.refiner_dropout)
        self.drop2 = nn.Dropout(cfg.refiner_dropout)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.ffn = nn.Sequential(nn.Linear(d, cfg.d_ffn), nn.ReLU(inplace=True), nn.Linear(cfg.d_ffn, d))
        self.modulation = nn.Sequential(nn.Mish(), nn.Linear(d, 2 * d))
        self.reg = nn.Sequential(nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, d), nn.ReLU(inplace=True),
                                 nn.Linear(d, cfg.num_poses * 2))
        self.heading = nn.Sequential(nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, cfg.num_poses))

    def forward(self, q, points, value, agent_q, ego_q, temb, half_extent_m):
        """ego_q (B, E, D): the ego query, with the ego-status token when `refiner_status_key` (E = 2)
        -> (delta xy (B, K, n, 2), heading (B, K, n))."""
        f = self.bev(q, points, value, half_extent_m)
        f = self.norm1(f + self.drop1(self.agent_attn(f, agent_q, agent_q, need_weights=False)[0]))
        f = self.norm2(f + self.drop2(self.ego_attn(f, ego_q, ego_q, need_weights=False)[0]))
        f = self.norm3(f + self.ffn(f) if self.ffn_residual else self.ffn(f))
        scale, shift = self.modulation(temb).chunk(2, dim=-1)
        f = f * (1 + scale) + shift
        b, k, _ = f.shape
        return self.reg(f).view(b, k, self.n, 2), math.pi * self.heading(f).tanh()


class Refiner(nn.Module):
    def __init__(self, cfg: PlannerConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.ddim = DDIM(cfg.diffusion_steps_train, cfg.beta_start, cfg.beta_end)
        self.hatna = (HATNA(cfg.num_poses, cfg.hatna_kernel_size, cfg.hatna_sigma, cfg.hatna_alpha, cfg.hatna_eps,
                            cfg.hatna_gain) if cfg.hatna and cfg.refiner == "diffusion" else None)
        self.query_encoder = nn.Sequential(nn.Linear(cfg.num_poses * 64, d), nn.ReLU(inplace=True), nn.LayerNorm(d),
                                           nn.Linear(d, d))
        self.anchor_embedding = nn.Embedding(cfg.vocab_size, d) if cfg.anchor_embedding else None
        if self.anchor_embedding is not None:
            nn.init.normal_(self.anchor_embedding.weight, 0.0, 0.02)
        # the clean anchor's poses, encoded by one MLP shared by every anchor (D4 "poses")
        self.anchor_encoder = nn.Sequential(nn.Linear(cfg.num_poses * 3, d), nn.ReLU(inplace=True),
                                            nn.Linear(d, d)) if cfg.anchor_pose_encoding else None
        self.time_mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.Mish(), nn.Linear(4 * d, d))
        self.layers = nn.ModuleList(RefinerLayer(cfg) for _ in range(cfg.cascade_stages))
        lo = torch.tensor([cfg.norm_x_m[0], cfg.norm_y_m[0]], dtype=torch.float32)
        hi = torch.tensor([cfg.norm_x_m[1], cfg.norm_y_m[1]], dtype=torch.float32)
        self.register_buffer("norm_lo", lo, persistent=False)
        self.register_buffer("norm_span", hi - lo, persistent=False)
        self.half_extent_m = 32.0

    def norm(self, xy: torch.Tensor) -> torch.Tensor:
        return 2 * (xy - self.norm_lo) / self.norm_span - 1

    def denorm(self, z: torch.Tensor) -> torch.Tensor:
        return (z + 1) / 2 * self.norm_span + self.norm_lo

    def noise(self, shape, device, dtype, seeds: torch.Tensor | None = None,
              anchor_ids: torch.Tensor | None = None) -> torch.Tensor:
        """HATNA(eps) of shape (B, K, n, 2); eps from the global RNG, or with `seeds` (B,) one generator per
        scene drawing the (K_vocab, n, 2) noise of every vocabulary entry (then taken at `anchor_ids`), so a
        scene's noise does not depend on the batch it is planned in nor on the anchor subset."""
        if seeds is None:
            eps = torch.randn(shape, device=device, dtype=dtype)
        else:
            full = (self.cfg.vocab_size, *shape[2:])
            eps = torch.stack([torch.randn(full, generator=torch.Generator().manual_seed(int(s)))
                               for s in seeds.tolist()])                               # (B, K_vocab, n, 2)
            if anchor_ids is not None:
                eps = eps[:, anchor_ids.cpu()]
            eps = eps[:, :shape[1]].to(device, dtype)
        return self.hatna(eps) if self.hatna is not None else eps

    def training_noise(self, batch: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """The draws of one training pass, in a fixed order from the global RNG: t (B,) ~ U{0 .. trunc-1}, then
        the raw noise eps (B, K_vocab, n, 2) of every vocabulary entry (HATNA is applied per refined anchor)."""
        cfg = self.cfg
        t = torch.randint(0, cfg.trunc_steps_train, (batch,), device=device)
        return t, torch.randn(batch, cfg.vocab_size, cfg.num_poses, 2, device=device)

    def cascade(self, points: torch.Tensor, t: torch.Tensor, anchors: torch.Tensor, values: list[torch.Tensor],
                agent_q: torch.Tensor, ego_q: torch.Tensor, anchor_ids: torch.Tensor | None = None
                ) -> list[torch.Tensor]:
        """One decoder call: noisy points (B, K, n, 2) m, t (B,) -> every stage's (B, K, n, 3).

        anchors (K, n, 3) shared by the batch or (B, K, n, 3) per scene; anchor_ids: (K,) or (B, K) vocabulary
        index of each anchor (its learned embedding); None = 0 .. K-1."""
        b, k = points.shape[:2]
        q = self.query_encoder(sine_embedding(points).flatten(-2))                  # (B, K, D)
        if self.anchor_embedding is not None:
            q = q + (self.anchor_embedding.weight[:k] if anchor_ids is None else self.anchor_embedding(anchor_ids))
        if self.anchor_encoder is not None:
            a = anchors if anchors.dim() == 4 else anchors[None]
            q = q + self.anchor_encoder(torch.cat([self.norm(a[..., :2]), a[..., 2:] / math.pi], dim=-1).flatten(-2))
        temb = self.time_mlp(timestep_embedding(t, q.shape[-1]))[:, None]           # (B, 1, D)
        base = (anchors if anchors.dim() == 4 else anchors[None]).expand(b, -1, -1, -1)[..., :2]
        ref = points
        outs = []
        for layer, value in zip(self.layers, values):
            dxy, psi = layer(q, ref, value, agent_q, ego_q, temb, self.half_extent_m)
            out = torch.cat([base + dxy, psi[..., None]], dim=-1)                    # (B, K, n, 3)
            outs.append(out)
            base = ref = out[..., :2].detach()
        return outs

    def values(self, dense_bev: torch.Tensor) -> list[torch.Tensor]:
        """Each stage's value projection of the dense BEV (computed once, reused by every DDIM call)."""
        return [layer.bev.value_proj(dense_bev) for layer in self.layers]

    def forward(self, anchors: torch.Tensor, dense_bev: torch.Tensor, agent_q: torch.Tensor, ego_q: torch.Tensor,
                anchor_ids: torch.Tensor | None = None, noise_seeds: torch.Tensor | None = None,
                train_noise: tuple[torch.Tensor, torch.Tensor] | None = None,
                status: torch.Tensor | None = None) -> list[torch.Tensor]:
        """anchors (K, n, 3) (or (B, K, n, 3) per scene, in training) -> list over cascade stages of
        (B, K, n, 3); training mode: one noised pass, eval mode: the truncated DDIM chain (only the last
        call's stages are returned). anchor_ids (K,) or (B, K): the vocabulary indices of `anchors` when they
        are a subset of the vocabulary (None: all, in order); noise_seeds (B,): per-scene seeds of the
        test-time noise (None: the global RNG); train_noise: `training_noise`'s (t, eps) (None: drawn here);
        status (B, D): the perception's ego-status token, a second key of the ego cross-attention when
        `refiner_status_key` (required then)."""
        cfg = self.cfg
        b = dense_bev.shape[0]
        if cfg.refiner_status_key:
            if status is None:
                raise ValueError("refiner_status_key: the refiner needs the ego-status token")
            ego_q = torch.cat([ego_q, status[:, None]], dim=1)                      # (B, 2, D)
        values = self.values(dense_bev)
        x0 = self.norm(anchors[..., :2])
        x0 = (x0 if x0.dim() == 4 else x0[None]).expand(b, -1, -1, -1)              # (B, K, n, 2)
        dev = dense_bev.device
        if cfg.refiner == "regression":
            clean = (anchors if anchors.dim() == 4 else anchors[None]).expand(b, -1, -1, -1)[..., :2]
            return self.cascade(clean, torch.zeros(b, device=dev, dtype=torch.long),
                                anchors, values, agent_q, ego_q, anchor_ids)
        if self.training:
            t, eps = train_noise if train_noise is not None else self.training_noise(b, dev)
            if anchor_ids is not None:
                ids = anchor_ids if anchor_ids.dim() == 2 else anchor_ids[None].expand(b, -1)
                eps = torch.gather(eps, 1, ids[..., None, None].expand(-1, -1, *eps.shape[2:]))
            eps = eps[:, :x0.shape[1]].to(x0.dtype)
            eps = self.hatna(eps) if self.hatna is not None else eps
            x_t = self.ddim.add_noise(x0, eps, t).clamp(-1, 1)
            return self.cascade(self.denorm(x_t), t, anchors, values, agent_q, ego_q, anchor_ids)
        steps = truncated_timesteps(cfg.trunc_step_infer, cfg.infer_steps)
        t0 = torch.full((b,), steps[0], device=dev, dtype=torch.long)
        x = self.ddim.add_noise(x0, self.noise(x0.shape, dev, x0.dtype, noise_seeds, anchor_ids), t0)
        outs = []
        for i, step in enumerate(steps):
            t = torch.full((b,), step, device=dev, dtype=torch.long)
            outs = self.cascade(self.denorm(x.clamp(-1, 1)), t, anchors, values, agent_q, ego_q, anchor_ids)
            prev = steps[i + 1] if i + 1 < len(steps) else -1
            x = self.ddim.step(self.norm(outs[-1][..., :2]), step, x, prev)
        return outs
