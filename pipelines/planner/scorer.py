"""Score heads and the decision rule (paper section 3.4, appendix B.3; WoTE `weighted_reward_calculation`).

Heads on the reward feature f (B, C, D): an imitation head (D -> 128 -> 1, softmax over the C candidates)
and one sigmoid head per PDM sub-score of the targets' benchmark version (D -> 128 -> 1 each).

Decision rule S = w . s, argmax over the candidate set. The paper gives six weights (imitation 0.05, NC 0.5,
DAC 0.5, EP 1, TTC 1, comfort 1) and cites Hydra-MDP / WoTE / DriveSuprim; two readings are possible (D15):
  "sum_log" (default):       S = w_im log p_im + sum_m w_m log s_m
      -- Hydra-MDP's rule, the only one in which each of the six weights has its own term; s = log-scores
         makes it literally "S = w^T s".
  "log_weighted_sum":        S = w_im log p_im + sum_{m mult.} w_m log s_m + log(sum_{m weighted} c_m w_m s_m)
      -- WoTE's rule (its single log of 5 TTC + 2 C + 5 EP), c_m = NAVSIM's aggregation weight of m
         (EP 5, TTC 5, comfort / LK / HC 2) and multiplicative m = NC, DAC, DDC, TLC.
  "linear":                  S = w_im p_im + sum_m w_m s_m (the equation read without logs; for comparison).
Probabilities are clamped to [1e-6, 1] before the log.
"""
from __future__ import annotations

import torch
from torch import nn

from .config import PlannerConfig

#: NAVSIM's weighted (non-multiplicative) sub-scores and their aggregation weights (PDMS / EPDMS)
NAVSIM_AGGREGATION_WEIGHTS = {"ego_progress": 5.0, "time_to_collision_within_bound": 5.0, "comfort": 2.0,
                              "lane_keeping": 2.0, "history_comfort": 2.0, "two_frame_extended_comfort": 2.0}
MULTIPLICATIVE = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
                  "traffic_light_compliance")
_EPS = 1e-6


def _head(d: int, hidden: int) -> nn.Module:
    return nn.Sequential(nn.Linear(d, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 1))


class ScoreHeads(nn.Module):
    def __init__(self, cfg: PlannerConfig):
        super().__init__()
        self.imitation = _head(cfg.d_model, cfg.score_hidden)
        self.sim = nn.ModuleList(_head(cfg.d_model, cfg.score_hidden) for _ in cfg.metric_names)

    def forward(self, f: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """f (B, C, D) -> imitation logits (B, C), sim logits (B, C, M)."""
        return self.imitation(f).squeeze(-1), torch.cat([h(f) for h in self.sim], dim=-1)


def decision_score(imitation_logits: torch.Tensor, sim_probs: torch.Tensor, metric_names: tuple[str, ...],
                   weights: tuple[float, ...], w_imitation: float, rule: str = "sum_log") -> torch.Tensor:
    """The decision score S of every candidate.

    Args:
        imitation_logits: (B, C) (softmax over C gives p_im; the softmax is a reduction across candidates).
        sim_probs: (B, C, M) predicted sub-scores in (0, 1), columns in `metric_names` order.
        weights: (M,) w_m; w_imitation: w_im; rule: "sum_log" | "log_weighted_sum" | "linear".
    Returns:
        (B, C) scores; the planner picks the argmax over C.
    """
    p_im = imitation_logits.float().softmax(-1)
    s = sim_probs.float()
    w = torch.tensor(weights, dtype=s.dtype, device=s.device)
    if rule == "linear":
        return w_imitation * p_im + (s * w).sum(-1)
    log_im = w_imitation * p_im.clamp(min=_EPS).log()
    if rule == "sum_log":
        return log_im + (s.clamp(min=_EPS).log() * w).sum(-1)
    if rule == "log_weighted_sum":
        mult = torch.tensor([n in MULTIPLICATIVE for n in metric_names], device=s.device)
        c = torch.tensor([NAVSIM_AGGREGATION_WEIGHTS.get(n, 0.0) for n in metric_names], dtype=s.dtype,
                         device=s.device)
        out = log_im + (s.clamp(min=_EPS).log() * w * mult).sum(-1)
        if bool((c * w).gt(0).any()):
            out = out + (s * c * w).sum(-1).clamp(min=_EPS).log()
        return out
    raise ValueError(f"unknown decision rule {rule!r}")
