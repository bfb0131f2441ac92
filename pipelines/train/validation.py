"""Per-epoch validation metrics of a CdDrive model on held-out scenes (the issue's list).

    min-ADE of the vocabulary, of the refined set and of the unified set to the expert (m; per scene the
        minimum over candidates of the mean xy displacement, then the mean over scenes: a reduction over K)
    ADE of the selected trajectory
    per sub-score AUC and Brier score of the sim heads on the vocabulary candidates against the PDM targets
        (AUC positive class: target = 1 for the {0, 0.5, 1} sub-scores, target >= 0.5 for EP)
    the mean PDM target score of the vocabulary entry the scorer picks among the vocabulary entries
        (the score recomputed from the targets' sub-scores with the version's aggregation, no EC)
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ..pdm.config import get_config


def ade(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Mean xy displacement (m). pred (B, C, n, 3), gt (B, n, 3) -> (B, C)."""
    return (pred[..., :2] - gt[:, None, :, :2]).norm(dim=-1).mean(-1)


def auc(scores: np.ndarray, labels: np.ndarray) -> float | None:
    """Area under the ROC curve (Mann-Whitney U with tie correction); None when one class is absent."""
    labels = labels.astype(bool)
    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    order = np.argsort(scores, kind="mergesort")
    s = scores[order]
    ranks = np.empty(len(s), dtype=np.float64)
    i = 0
    while i < len(s):  # average ranks over ties
        j = i
        while j + 1 < len(s) and s[j + 1] == s[i]:
            j += 1
        ranks[i:j + 1] = 0.5 * (i + j) + 1
        i = j + 1
    r = np.empty_like(ranks)
    r[order] = ranks
    return float((r[labels].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def positive_label(name: str, target: np.ndarray) -> np.ndarray:
    return target >= 0.5 if name == "ego_progress" else target >= 1.0 - 1e-6


def pdm_score_from_subscores(pdm: torch.Tensor, metric_names: tuple[str, ...], benchmark: str) -> torch.Tensor:
    """NAVSIM's aggregate (multipliers x weighted mean; v2 without EC) of sub-scores (..., M) -> (...)."""
    cfg = get_config(benchmark)
    weights = {"ego_progress": cfg.progress_weight, "time_to_collision_within_bound": cfg.ttc_weight,
               "comfort": cfg.comfort_weight, "lane_keeping": cfg.lane_keeping_weight,
               "history_comfort": cfg.history_comfort_weight}
    out = torch.ones(pdm.shape[:-1], dtype=pdm.dtype, device=pdm.device)
    num = torch.zeros_like(out)
    den = 0.0
    for j, name in enumerate(metric_names):
        if name in cfg.multipliers:
            out = out * pdm[..., j]
        elif weights.get(name, 0.0) > 0:
            num = num + weights[name] * pdm[..., j]
            den += weights[name]
    return out * (num / den if den else 1.0)


@dataclass
class ValidationAccumulator:
    metric_names: tuple[str, ...]
    benchmark: str
    min_ade: dict[str, list[float]] = field(default_factory=lambda: {"vocab": [], "refined": [], "unified": []})
    ade_selected: list[float] = field(default_factory=list)
    picked_score: list[float] = field(default_factory=list)
    probs: list[np.ndarray] = field(default_factory=list)
    targets: list[np.ndarray] = field(default_factory=list)

    def add(self, vocab: torch.Tensor, refined: torch.Tensor | None, selected: torch.Tensor, gt: torch.Tensor,
            vocab_probs: torch.Tensor | None, vocab_decision: torch.Tensor | None, pdm: torch.Tensor,
            pdm_valid: torch.Tensor) -> None:
        """vocab (B, K, n, 3), refined (B, K, n, 3) or None, selected (B, n, 3), gt (B, n, 3);
        vocab_probs (B, K, M) sim-head outputs and vocab_decision (B, K) decision scores on the vocabulary
        (None when the model has no scorer); pdm (B, K, M) targets, pdm_valid (B,)."""
        a_v = ade(vocab, gt).min(1).values
        self.min_ade["vocab"] += a_v.tolist()
        if refined is not None:
            a_r = ade(refined, gt).min(1).values
            self.min_ade["refined"] += a_r.tolist()
            self.min_ade["unified"] += torch.minimum(a_v, a_r).tolist()
        self.ade_selected += ade(selected[:, None], gt)[:, 0].tolist()
        if vocab_probs is None:
            return
        ok = pdm_valid.bool()
        if ok.any():
            self.probs.append(vocab_probs[ok].float().reshape(-1, vocab_probs.shape[-1]).cpu().numpy())
            self.targets.append(pdm[ok].float().reshape(-1, pdm.shape[-1]).cpu().numpy())
            pick = vocab_decision[ok].argmax(1)
            score = pdm_score_from_subscores(pdm[ok].float(), self.metric_names, self.benchmark)
            self.picked_score += score[torch.arange(len(pick)), pick].tolist()

    @classmethod
    def merged(cls, parts: list["ValidationAccumulator"]) -> "ValidationAccumulator":
        """One accumulator holding the scenes of all `parts` (the processes' shares of a validation)."""
        out = cls(parts[0].metric_names, parts[0].benchmark)
        for part in parts:
            for key, values in part.min_ade.items():
                out.min_ade[key] += values
            out.ade_selected += part.ade_selected
            out.picked_score += part.picked_score
            out.probs += part.probs
            out.targets += part.targets
        return out

    def summary(self) -> dict[str, float | None]:
        mean = lambda xs: float(np.mean(xs)) if xs else None  # noqa: E731
        out: dict[str, float | None] = {f"val_min_ade_{k}": mean(v) for k, v in self.min_ade.items()}
        out["val_ade_selected"] = mean(self.ade_selected)
        out["val_picked_pdm_score"] = mean(self.picked_score)
        if self.probs:
            p, t = np.concatenate(self.probs), np.concatenate(self.targets)
            for j, name in enumerate(self.metric_names):
                out[f"val_auc_{name}"] = auc(p[:, j], positive_label(name, t[:, j]))
                out[f"val_brier_{name}"] = float(np.mean((p[:, j] - t[:, j]) ** 2))
        out["val_scenes"] = float(len(self.ade_selected))
        return out
