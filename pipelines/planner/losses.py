"""CdDrive's training objective (paper section 3.5, appendix A.2-A.3, Table 7; models.md section 5.2).

    L = lambda_traj L_traj + lambda_im L_im + lambda_sim L_sim + lambda_lwm L_lwm + lambda_bev L_bev
        + lambda_agent L_agent,       lambdas 4, 0.01, 0.1, 0.1, 10, 0.1 [paper]

L_traj  winner-take-all L1 over the cascade: for each stage s, the winner k*_s is the candidate with the
        smallest L2 distance (over the n x 3 poses) to the expert (paper: "on the denoised trajectories";
        wta_winner = "anchor" picks the nearest vocabulary anchor instead, D6); L1 of the winner to the expert,
        mean over n x 3 and the batch, summed over the stages (D8). A reduction across K (the arg-min).
L_im    soft cross-entropy of the imitation softmax against r_im = softmax_k(-||tau_k - tau_gt||_2) over the
        scored candidates (D12; imitation_over = "vocab": the vocabulary columns only); mean over the batch.
L_sim   BCE of each sigmoid head against the PDM targets (soft targets, NC keeps its 0.5), mean over the
        candidates that have targets (paper eq. lsim: 1/K sum_k) and scenes, summed over the sub-scores.
L_lwm, L_bev  focal loss (alpha 0.5, gamma 2, WoTE's form: mean over pixels of alpha (1 - p_t)^gamma CE) of the
        future (sampled anchor) and current BEV semantic maps.
L_agent sigmoid focal loss (alpha 0.25, gamma 2) of the 30 agent logits + L1 of the matched valid boxes,
        Hungarian matching per scene (cost: -log sigmoid(logit) + L1 of x, y), D13: one weight for both.
Every function takes and returns tensors; shapes in the docstrings.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch
import torch.nn.functional as F

from ..features.batch import PlannerTargets
from .config import PlannerConfig
from .model import ModelOutput, TransfuserOutput, trajectory_distance
from .output import SOURCE_VOCAB


@dataclass(frozen=True)
class LossTerms:
    """Weighted loss terms (scalars); total is their sum."""

    total: torch.Tensor
    traj: torch.Tensor
    im: torch.Tensor
    sim: torch.Tensor
    lwm: torch.Tensor
    bev: torch.Tensor
    agent: torch.Tensor

    def as_floats(self) -> dict[str, float]:
        return {f"loss_{f.name}" if f.name != "total" else "loss": float(getattr(self, f.name).detach())
                for f in fields(self)}


def wta_l1(stages: list[torch.Tensor], anchors: torch.Tensor, gt: torch.Tensor, winner: str = "refined") -> torch.Tensor:
    """Winner-take-all L1 summed over the cascade.

    Args:
        stages: per stage (B, K, n, 3) predictions; anchors (K, n, 3), or (B, K, n, 3) per scene; gt (B, n, 3).
        winner: "refined" (argmin over each stage's own predictions) or "anchor" (over the anchors).
    Returns:
        scalar sum_s mean_{b, n, 3} |R_s[b, k*] - gt|.
    """
    b = gt.shape[0]
    rows = torch.arange(b, device=gt.device)
    total = gt.new_zeros(())
    k_anchor = trajectory_distance(anchors if anchors.dim() == 4 else anchors[None], gt[:, None]).argmin(1)
    for pred in stages:
        k = trajectory_distance(pred.detach(), gt[:, None]).argmin(1) if winner == "refined" else k_anchor
        total = total + (pred[rows, k] - gt).abs().mean()
    return total


def imitation_loss(logits: torch.Tensor, candidates: torch.Tensor, gt: torch.Tensor,
                   mask: torch.Tensor | None = None) -> torch.Tensor:
    """Soft CE. logits (B, C), candidates (B, C, n, 3), gt (B, n, 3), mask (C,) bool columns to use -> scalar."""
    d = trajectory_distance(candidates, gt[:, None])                                   # (B, C)
    if mask is not None:
        logits, d = logits[:, mask], d[:, mask]
    target = torch.softmax(-d, dim=-1)
    return -(target * torch.log_softmax(logits.float(), dim=-1)).sum(-1).mean()


def sim_loss(logits: torch.Tensor, targets: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """BCE per sub-score. logits, targets (B, C, M); valid (B, C) bool -> sum over M of the mean over valid."""
    if not bool(valid.any()):
        return logits.sum() * 0.0
    bce = F.binary_cross_entropy_with_logits(logits.float(), targets.float(), reduction="none")   # (B, C, M)
    return (bce * valid[..., None]).sum((0, 1)).div(valid.sum()).sum()


def focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 0.5, gamma: float = 2.0) -> torch.Tensor:
    """Multi-class focal loss, WoTE's form. logits (B, C, h, w), target (B, H, W) int64 -> scalar; when the
    logits are coarser (H = s h), the target pixels at the centres of the s x s blocks are used."""
    s = target.shape[-1] // logits.shape[-1]
    if s > 1:
        target = target[:, s // 2::s, s // 2::s]
    ce = F.cross_entropy(logits.float(), target, reduction="none")
    pt = torch.exp(-ce).clamp(min=1e-6)
    return (alpha * (1 - pt) ** gamma * ce).mean()


def sigmoid_focal(logits: torch.Tensor, target: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0) -> torch.Tensor:
    """Binary focal loss (Lin et al. 2017), mean. logits, target same shape."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    a_t = alpha * target + (1 - alpha) * (1 - target)
    return (a_t * (1 - p_t) ** gamma * ce).mean()


def hungarian_match(states: torch.Tensor, logits: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """Match predictions to ground-truth agents per scene.

    Args:
        states (B, A, 5), logits (B, A) predictions; gt (B, G, 5), valid (B, G) bool.
    Returns:
        (pred_index (B, G), gt_index (B, G)) int64: prediction pred_index[b, j] is matched to ground truth
        gt_index[b, j] (a permutation; only entries with valid[b, gt_index] count).
    """
    from scipy.optimize import linear_sum_assignment

    cls_cost = -F.logsigmoid(logits.float())                                            # (B, A)
    box_cost = torch.cdist(states[..., :2].float(), gt[..., :2].float(), p=1)           # (B, A, G)
    cost = torch.nan_to_num(cls_cost[..., None] + box_cost, nan=1e6, posinf=1e6).detach().cpu().numpy()  # (B, A, G)
    vmask = valid.cpu().numpy()
    b, a, g = cost.shape
    pred_idx = np.zeros((b, g), dtype=np.int64)
    gt_idx = np.zeros((b, g), dtype=np.int64)
    for i in range(b):
        c = np.where(vmask[i][None, :], cost[i], 1e6)   # invalid ground truth goes last, to any leftover query
        r, cidx = linear_sum_assignment(c)
        pred_idx[i, : len(r)], gt_idx[i, : len(r)] = r, cidx
    return torch.from_numpy(pred_idx).to(states.device), torch.from_numpy(gt_idx).to(states.device)


def agent_loss(states: torch.Tensor, logits: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor,
               alpha: float = 0.25) -> torch.Tensor:
    """Focal classification of every query + L1 of the matched valid boxes (sum / number of valid boxes)."""
    pred_idx, gt_idx = hungarian_match(states, logits, gt, valid)
    rows = torch.arange(states.shape[0], device=states.device)[:, None]
    matched_valid = valid[rows, gt_idx]                                                  # (B, G)
    labels = torch.zeros_like(logits, dtype=torch.float32)
    labels[rows.expand_as(pred_idx)[matched_valid], pred_idx[matched_valid]] = 1.0
    cls = sigmoid_focal(logits.float(), labels, alpha)
    l1 = (states[rows, pred_idx].float() - gt[rows, gt_idx].float()).abs().sum(-1)     # (B, G)
    box = (l1 * matched_valid).sum() / matched_valid.sum().clamp(min=1)
    return cls + box


def compute_losses(out: ModelOutput, targets: PlannerTargets, cfg: PlannerConfig, anchors: torch.Tensor,
                   refined_targets: torch.Tensor | None = None, refined_valid: torch.Tensor | None = None) -> LossTerms:
    """All weighted terms of one training batch.

    Args:
        out: the model's training output; targets: the batch's targets; anchors (K, n, 3).
        refined_targets: (B, S_r, M) online PDM sub-scores of the refined candidates the scorer saw
            (sim_targets = "vocab+refined"), refined_valid (B, S_r) bool; None: vocabulary targets only.
    """
    gt = targets.trajectory
    traj = wta_l1(out.stages, anchors if out.refined_ids is None else anchors[out.refined_ids], gt, cfg.wta_winner)
    is_vocab = out.source == SOURCE_VOCAB                                                # (C,)
    im = imitation_loss(out.imitation_logits, out.candidates, gt, is_vocab if cfg.imitation_over == "vocab" else None)
    b, c, m = out.sim_logits.shape
    sim_t = out.sim_logits.new_zeros(b, c, m)
    sim_valid = torch.zeros(b, c, dtype=torch.bool, device=gt.device)
    nv = int(is_vocab.sum())
    if nv:
        idx = out.anchor[:, :nv]
        sim_t[:, :nv] = torch.gather(targets.pdm, 1, idx[..., None].expand(-1, -1, m))
        sim_valid[:, :nv] = targets.pdm_valid[:, None]
    if refined_targets is not None and c > nv:
        sim_t[:, nv:] = refined_targets.to(sim_t)
        sim_valid[:, nv:] = refined_valid if refined_valid is not None else True
    sim = sim_loss(out.sim_logits, sim_t, sim_valid)
    zero = gt.new_zeros(())
    lwm = focal_loss(out.future_bev_logits, targets.future_bev_semantic, cfg.focal_alpha, cfg.focal_gamma) \
        if out.future_bev_logits is not None else zero
    p = out.perception
    bev = focal_loss(p.bev_logits, targets.bev_semantic, cfg.focal_alpha, cfg.focal_gamma) \
        if p.bev_logits is not None else zero
    agent = agent_loss(p.agent_states, p.agent_logits, targets.agent_states, targets.agent_valid, cfg.agent_focal_alpha) \
        if p.agent_states is not None else zero      # None: a frozen trunk (its agent loss is a constant)
    terms = dict(traj=cfg.lambda_traj * traj, im=cfg.lambda_im * im, sim=cfg.lambda_sim * sim,
                 lwm=cfg.lambda_lwm * lwm, bev=cfg.lambda_bev * bev, agent=cfg.lambda_agent * agent)
    return LossTerms(total=sum(terms.values()), **terms)


def transfuser_losses(out: TransfuserOutput, targets: PlannerTargets, cfg: PlannerConfig) -> LossTerms:
    """NAVSIM's TransFuser loss (transfuser_loss.py): 10 L1(trajectory) + 10 agent BCE + 1 agent box L1 +
    10 BEV cross-entropy (weights `tf_*` of the config). Agents matched per scene as in `agent_loss`; the BEV
    term on our semantic map (8 classes, the pixels `focal_loss` compares), CE = focal with alpha 1, gamma 0.
    Reported as traj, bev and agent (class + box); im, sim and lwm are 0."""
    p = out.perception
    traj = F.l1_loss(out.trajectory.float(), targets.trajectory.float())
    pred_idx, gt_idx = hungarian_match(p.agent_states, p.agent_logits, targets.agent_states, targets.agent_valid)
    rows = torch.arange(p.agent_states.shape[0], device=gt_idx.device)[:, None]
    matched_valid = targets.agent_valid[rows, gt_idx]                                   # (B, G)
    labels = torch.zeros_like(p.agent_logits, dtype=torch.float32)
    labels[rows.expand_as(pred_idx)[matched_valid], pred_idx[matched_valid]] = 1.0
    cls = F.binary_cross_entropy_with_logits(p.agent_logits.float(), labels)
    l1 = (p.agent_states[rows, pred_idx].float() - targets.agent_states[rows, gt_idx].float()).abs().sum(-1)
    box = (l1 * matched_valid).sum() / matched_valid.sum().clamp(min=1)
    zero = traj.new_zeros(())
    bev = focal_loss(p.bev_logits, targets.bev_semantic, 1.0, 0.0) if p.bev_logits is not None else zero
    terms = dict(traj=cfg.tf_trajectory_weight * traj, im=zero, sim=zero, lwm=zero, bev=cfg.tf_bev_weight * bev,
                 agent=cfg.tf_agent_class_weight * cls + cfg.tf_agent_box_weight * box)
    return LossTerms(total=sum(terms.values()), **terms)


def ego_mlp_loss(pred: torch.Tensor, targets: PlannerTargets) -> LossTerms:
    """NAVSIM's ego-status MLP loss: L1 of the trajectory (mean)."""
    l1 = F.l1_loss(pred, targets.trajectory)
    z = l1.new_zeros(())
    return LossTerms(total=l1, traj=l1, im=z, sim=z, lwm=z, bev=z, agent=z)
