"""The CdDrive network as one nn.Module tree, and NAVSIM's ego-status MLP baseline.

CdDrive.forward (models.md section 5.1; paper Fig. 2):
    perception (TransFuser) -> refiner (truncated DDIM around the K anchors, 2-stage cascade, HATNA)
    -> candidate set (vocab | refined | unified = K + K, refined detached: D16) -> world model + scorer
    -> imitation logits and one sim logit per sub-score; in training also the future BEV map of the
    scene's sampled vocabulary anchor (D10).
In training the scorer sees `scorer_train_vocab` vocabulary and `scorer_train_refined` refined candidates per
scene (None = all K): a random subset per scene that always holds the expert-nearest entry of each source and
the sampled future anchor; at test every candidate of the set is scored.

Shapes: B scenes, K anchors, n poses, C candidates, M sub-scores, D width.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import torch
from torch import nn

from ..features.batch import PlannerInputs, PlannerTargets
from .config import PlannerConfig
from .output import SOURCE_REFINED, SOURCE_VOCAB
from .perception import Perception, PerceptionModule
from .refiner import Refiner
from .scorer import ScoreHeads
from .world_model import WorldModelScorer


@dataclass(frozen=True)
class ModelOutput:
    """Attributes:
        stages: the refiner's cascade outputs, each (B, K, n, 3) (with gradient).
        candidates: (B, C, n, 3) the scored candidates (no gradient).
        source: (C,) int8 SOURCE_VOCAB / SOURCE_REFINED of each column.
        anchor: (B, C) int64 vocabulary index each candidate comes from.
        imitation_logits: (B, C); sim_logits: (B, C, M).
        perception: the perception outputs (agents, BEV logits).
        future_bev_logits: (B, 8, 128, 256) of the sampled anchor (training with targets), else None.
        hook_result: what the refined-candidates hook returned (online targets), else None.
    """

    stages: list[torch.Tensor]
    candidates: torch.Tensor
    source: torch.Tensor
    anchor: torch.Tensor
    imitation_logits: torch.Tensor
    sim_logits: torch.Tensor
    perception: Perception
    future_bev_logits: torch.Tensor | None = None
    hook_result: Any = None

    @property
    def refined(self) -> torch.Tensor:
        return self.stages[-1].detach()


def trajectory_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """L2 distance over the flattened n x 3 poses (x, y, heading; WoTE's imitation / WTA metric).

    a (..., n, 3), b broadcastable -> (...)."""
    return (a - b).flatten(-2).norm(dim=-1)


def _subset(dist: torch.Tensor, size: int | None, forced: list[torch.Tensor]) -> torch.Tensor:
    """(B, K) indices -> (B, S) a random subset per row holding the `forced` (B,) indices; all K if size is None."""
    b, k = dist.shape
    if size is None or size >= k:
        return torch.arange(k, device=dist.device).expand(b, k)
    key = torch.rand(b, k, device=dist.device)
    for i, f in enumerate(forced):
        key.scatter_(1, f[:, None], -1.0 - i)
    return key.argsort(dim=1)[:, :size]


class CdDrive(nn.Module):
    def __init__(self, cfg: PlannerConfig, vocabulary: torch.Tensor):
        super().__init__()
        if tuple(vocabulary.shape) != (cfg.vocab_size, cfg.num_poses, 3):
            raise ValueError(f"vocabulary {tuple(vocabulary.shape)} vs config K={cfg.vocab_size}, n={cfg.num_poses}")
        self.cfg = cfg
        self.register_buffer("vocabulary", vocabulary.float().clone())
        self.perception = PerceptionModule(cfg)
        self.refiner = Refiner(cfg)
        self.scorer = WorldModelScorer(cfg)
        self.heads = ScoreHeads(cfg)

    def forward(self, inputs: PlannerInputs, targets: PlannerTargets | None = None,
                refined_hook: Callable[[torch.Tensor, torch.Tensor], Any] | None = None,
                candidate_set: str | None = None, anchors: torch.Tensor | None = None,
                noise_seeds: torch.Tensor | None = None) -> ModelOutput:
        """Training (module.training and targets given) or test forward.

        candidate_set overrides the config's ("vocab" | "refined" | "unified") at test time, and anchors
        (K',) int64 restricts the test forward to those vocabulary entries (refined from, and scored among,
        only those: the "number of candidates" ablation), so one checkpoint serves the inference-time
        ablations. The scorer attends across the candidates it is given, so these change the scores too.
        noise_seeds (B,) int64 seeds the test-time diffusion noise per scene (None: the global RNG).

        refined_hook(refined (B, S, n, 3), anchor (B, S)) is called with the refined candidates the scorer
        will see, before the scorer runs (so online scoring overlaps the world model); its return value is
        passed through as `hook_result`.
        """
        cfg = self.cfg
        train = self.training and targets is not None
        if train and anchors is not None:
            raise ValueError("an anchor subset is a test-time variant; training refines every anchor")
        if anchors is not None:
            anchors = anchors.to(self.vocabulary.device, torch.long)
        p = self.perception(inputs, with_semantic=targets is not None)
        vocabulary = self.vocabulary if anchors is None else self.vocabulary[anchors]     # (K', n, 3)
        stages = self.refiner(vocabulary, p.dense_bev, p.agent_query, p.ego_query, anchor_ids=anchors,
                              noise_seeds=noise_seeds)
        refined = stages[-1].detach()
        b, k = refined.shape[:2]
        vocab = vocabulary[None].expand(b, -1, -1, -1)
        cset = candidate_set or cfg.candidate_set
        use_vocab = cset in ("vocab", "unified") or train
        use_refined = cset in ("refined", "unified")
        if train:
            gt = targets.trajectory[:, None]
            idx_v = _subset(trajectory_distance(vocab, gt), cfg.scorer_train_vocab,
                            [targets.future_anchor, trajectory_distance(vocab, gt).argmin(1)])
            idx_r = _subset(trajectory_distance(refined, gt), cfg.scorer_train_refined,
                            [trajectory_distance(refined, gt).argmin(1)])
        else:
            idx_v = idx_r = torch.arange(k, device=refined.device).expand(b, k)
        vocab_ids = torch.arange(k, device=refined.device) if anchors is None else anchors          # (K',)
        parts, sources, anchor_cols = [], [], []
        if use_vocab:
            parts.append(torch.gather(vocab, 1, idx_v[..., None, None].expand(-1, -1, *vocab.shape[2:])))
            sources.append(torch.full((idx_v.shape[1],), SOURCE_VOCAB, dtype=torch.int8))
            anchor_cols.append(vocab_ids[idx_v])
        hook_result = None
        if use_refined:
            sel = torch.gather(refined, 1, idx_r[..., None, None].expand(-1, -1, *refined.shape[2:]))
            if refined_hook is not None:
                hook_result = refined_hook(sel, idx_r)
            parts.append(sel)
            sources.append(torch.full((idx_r.shape[1],), SOURCE_REFINED, dtype=torch.int8))
            anchor_cols.append(vocab_ids[idx_r])
        cands = torch.cat(parts, dim=1)
        f, b1 = self.scorer(cands, p.tokens, p.status)
        im, sim = self.heads(f)
        fut = None
        if targets is not None:
            col = (idx_v == targets.future_anchor[:, None]).float().argmax(1) if use_vocab else None
            if col is not None:
                fb = b1[torch.arange(b, device=b1.device), col] + self.scorer.future_pos     # (B, g*g, D)
                fut = self.perception.semantic(fb)
        return ModelOutput(stages, cands, torch.cat(sources).to(cands.device), torch.cat(anchor_cols, dim=1), im, sim,
                           p, fut, hook_result)


class EgoStatusMLP(nn.Module):
    """NAVSIM's EgoStatusMLPAgent (navsim/agents/ego_status_mlp_agent.py): 8 -> 512 -> 512 -> 512 -> n*3, L1.

    Its input order is velocity (2), acceleration (2), driving command (4); our status vector is command,
    velocity, acceleration, so it is re-ordered here.
    """

    def __init__(self, cfg: PlannerConfig):
        super().__init__()
        self.cfg = cfg
        h = cfg.mlp_hidden
        self.mlp = nn.Sequential(nn.Linear(8, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(),
                                 nn.Linear(h, cfg.num_poses * 3))

    def forward(self, inputs: PlannerInputs, targets: PlannerTargets | None = None, refined_hook=None) -> torch.Tensor:
        s = inputs.status
        x = torch.cat([s[:, 4:8], s[:, 0:4]], dim=-1)
        return self.mlp(x).view(-1, self.cfg.num_poses, 3)


def build_model(cfg: PlannerConfig, vocabulary: torch.Tensor | None) -> nn.Module:
    """The network a config describes (`kind`): CdDrive (needs the (K, n, 3) vocabulary) or the ego MLP."""
    if cfg.kind == "ego_status_mlp":
        return EgoStatusMLP(cfg)
    if vocabulary is None:
        raise ValueError("CdDrive needs its vocabulary")
    return CdDrive(cfg, torch.as_tensor(vocabulary))
