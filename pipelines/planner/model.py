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

import math
from contextlib import nullcontext
from dataclasses import dataclass, replace
from typing import Any, Callable

import torch
from torch import nn

from ..core.errors import ConfigError
from ..features.batch import PlannerInputs, PlannerTargets
from .config import PlannerConfig
from .output import SOURCE_REFINED, SOURCE_VOCAB
from .perception import Perception, PerceptionModule, Trunk, front_half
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
        refined_ids: (B, R) vocabulary index of each refined column of `stages` in training (all K in
            order unless `train_anchors` is set), else None.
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
    refined_ids: torch.Tensor | None = None

    @property
    def refined(self) -> torch.Tensor:
        return self.stages[-1].detach()


def trajectory_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """L2 distance over the flattened n x 3 poses (x, y, heading; WoTE's imitation / WTA metric).

    a (..., n, 3), b broadcastable -> (...)."""
    return (a - b).flatten(-2).norm(dim=-1)


def _subset_key(b: int, k: int, size: int | None, device: torch.device) -> torch.Tensor | None:
    """The random key (B, K) of a training subset of `size` of K (drawn from the global RNG), None for all K."""
    return None if size is None or size >= k else torch.rand(b, k, device=device)


def _subset(key: torch.Tensor | None, size: int | None, forced: list[torch.Tensor], k: int) -> torch.Tensor:
    """(B, K) key -> (B, S) indices of 0 .. K-1: the `forced` (B,) indices first, then the smallest keys; with
    key None (no subset) all K in order."""
    if key is None:
        return torch.arange(k, device=forced[0].device).expand(forced[0].shape[0], k)
    key = key.clone()
    for i, f in enumerate(forced):
        key.scatter_(1, f[:, None], -1.0 - i)
    return key.argsort(dim=1)[:, :size]


def _refined_anchors(d_vocab: torch.Tensor, key_r: torch.Tensor | None, nearest: int | None,
                     subset: int | None) -> torch.Tensor:
    """The vocabulary indices (B, R) a training pass refines.

    d_vocab (B, K) each anchor's distance to the expert; key_r the scorer's refined-subset key. All K in
    order when `nearest` is None or >= K; else the `nearest` anchors nearest the expert followed by the
    `subset` smallest keys of key_r (a superset of every anchor the scorer's subset can hold, whichever
    refined candidate wins); an anchor may appear twice (refined twice, identically)."""
    b, k = d_vocab.shape
    if nearest is None or nearest >= k:
        return torch.arange(k, device=d_vocab.device).expand(b, k)
    near = d_vocab.topk(nearest, dim=1, largest=False).indices
    if key_r is None:
        raise ConfigError(f"model.train_anchors = {nearest} of K = {k} with the scorer trained on every refined "
                          "candidate", expected="scorer_train_refined < K (the scorer's subset the extra anchors cover)",
                          fix="set model.scorer_train_refined (e.g. 16), or drop train_anchors")
    return torch.cat([near, key_r.topk(subset, dim=1, largest=False).indices], dim=1)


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
        self.trunk_frozen = False  # set by pipelines.train.perception_cache.freeze_trunk

    def train(self, mode: bool = True) -> "CdDrive":
        super().train(mode)
        if self.trunk_frozen:  # a frozen trunk keeps its BatchNorm statistics and no dropout
            for name in PerceptionModule.TRUNK_MODULES:
                module = getattr(self.perception, name)
                if isinstance(module, nn.Module):
                    module.eval()
        return self

    def forward(self, inputs: PlannerInputs | None, targets: PlannerTargets | None = None,
                refined_hook: Callable[[torch.Tensor, torch.Tensor], Any] | None = None,
                candidate_set: str | None = None, anchors: torch.Tensor | None = None,
                noise_seeds: torch.Tensor | None = None, trunk: Trunk | None = None) -> ModelOutput:
        """Training (module.training and targets given) or test forward.

        candidate_set overrides the config's ("vocab" | "refined" | "unified") at test time, and anchors
        (K',) int64 restricts the test forward to those vocabulary entries (refined from, and scored among,
        only those: the "number of candidates" ablation), so one checkpoint serves the inference-time
        ablations. The scorer attends across the candidates it is given, so these change the scores too.
        noise_seeds (B,) int64 seeds the test-time diffusion noise per scene (None: the global RNG).
        trunk: precomputed outputs of the frozen perception trunk (the perception cache); inputs is then unused.

        In training with `train_anchors = M`, only the M anchors nearest the expert plus the scorer's random
        training subset of refined candidates are refined (the decoder has no attention across anchors, so
        while the refined winner is among the M nearest anchors the loss is the one of refining all K).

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
        if trunk is None:
            with torch.no_grad() if self.trunk_frozen else nullcontext():
                trunk = self.perception.trunk(inputs)
        p = self.perception.heads(trunk, with_semantic=targets is not None, with_agents=not self.trunk_frozen)
        vocabulary = self.vocabulary if anchors is None else self.vocabulary[anchors]     # (K', n, 3)
        b, k = p.tokens.shape[0], vocabulary.shape[0]
        dev = p.tokens.device
        vocab = vocabulary[None].expand(b, -1, -1, -1)
        vocab_ids = torch.arange(k, device=dev) if anchors is None else anchors           # (K',)
        cset = candidate_set or cfg.candidate_set
        use_vocab = cset in ("vocab", "unified") or train
        use_refined = cset in ("refined", "unified")
        refined_ids = None
        if train:
            gt = targets.trajectory[:, None]
            noise = self.refiner.training_noise(b, dev) if cfg.refiner == "diffusion" else None
            d_vocab = trajectory_distance(vocab, gt)                                        # (B, K)
            key_v = _subset_key(b, k, cfg.scorer_train_vocab, dev)
            key_r = _subset_key(b, k, cfg.scorer_train_refined, dev)
            refined_ids = _refined_anchors(d_vocab, key_r, cfg.train_anchors, cfg.scorer_train_refined)
            stages = self.refiner(self.vocabulary[refined_ids], p.dense_bev, p.agent_query, p.ego_query,
                                  anchor_ids=refined_ids, train_noise=noise, status=p.status)
            refined = stages[-1].detach()                                                   # (B, R, n, 3)
            idx_v = _subset(key_v, cfg.scorer_train_vocab, [targets.future_anchor, d_vocab.argmin(1)], k)
            winner = refined_ids.gather(1, trajectory_distance(refined, gt).argmin(1, keepdim=True))[:, 0]
            idx_r = _subset(key_r, cfg.scorer_train_refined, [winner], k)                   # anchor ids
            col_r = (refined_ids[:, None, :] == idx_r[..., None]).float().argmax(-1)        # their columns
        else:
            stages = self.refiner(vocabulary, p.dense_bev, p.agent_query, p.ego_query, anchor_ids=anchors,
                                  noise_seeds=noise_seeds, status=p.status)
            refined = stages[-1].detach()
            idx_v = idx_r = col_r = torch.arange(k, device=dev).expand(b, k)
        parts, sources, anchor_cols = [], [], []
        if use_vocab:
            parts.append(torch.gather(vocab, 1, idx_v[..., None, None].expand(-1, -1, *vocab.shape[2:])))
            sources.append(torch.full((idx_v.shape[1],), SOURCE_VOCAB, dtype=torch.int8))
            anchor_cols.append(vocab_ids[idx_v])
        hook_result = None
        if use_refined:
            sel = torch.gather(refined, 1, col_r[..., None, None].expand(-1, -1, *refined.shape[2:]))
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
                           p, fut, hook_result, refined_ids)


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


@dataclass(frozen=True)
class TransfuserOutput:
    """trajectory (B, n, 3) the regressed poses (heading pi tanh); perception: agents and BEV logits."""

    trajectory: torch.Tensor
    perception: Perception


class TransfuserPlanner(nn.Module):
    """NAVSIM's TransFuser agent (navsim/agents/transfuser/transfuser_model.py; models.md 3.3) on CdDrive's
    perception trunk: the trajectory head is an MLP on the ego query, D -> d_ffn -> n * 3, heading pi tanh;
    the BEV semantic head on P3 (conv 3x3 + ReLU, conv 1x1 to the classes; the front half of the grid
    resized to the target, as CdDrive's decoder does); the agent head of the trunk.

    The trunk is CdDrive's own (same names, same shapes), so a trained TransFuser run initialises CdDrive's
    (`cddrive train --init-perception RUN`), whose ego query then carries the ego's future.
    """

    def __init__(self, cfg: PlannerConfig):
        super().__init__()
        self.cfg = cfg
        self.perception = PerceptionModule(cfg, dense=False, semantic=False)
        f = cfg.fpn_channels
        self.bev_head = nn.Sequential(nn.Conv2d(f, f, 3, padding=1), nn.ReLU(inplace=True),
                                      nn.Conv2d(f, cfg.num_bev_classes, 1))
        self.out_hw = tuple(h // cfg.bev_semantic_stride for h in cfg.bev_semantic_hw)
        self.trajectory_head = nn.Sequential(nn.Linear(cfg.d_model, cfg.d_ffn), nn.ReLU(inplace=True),
                                             nn.Linear(cfg.d_ffn, cfg.num_poses * 3))

    def forward(self, inputs: PlannerInputs, targets: PlannerTargets | None = None,
                refined_hook=None) -> TransfuserOutput:
        t = self.perception.trunk(inputs)
        p = self.perception.heads(t, with_semantic=False, with_agents=targets is not None)
        if targets is not None:
            p = replace(p, bev_logits=front_half(self.bev_head(t.p3), self.out_hw, self.cfg.bev_semantic_x_flip))
        return TransfuserOutput(self.head(t.ego_query), p)

    def head(self, ego_query: torch.Tensor) -> torch.Tensor:
        """(B, 1, D) -> (B, n, 3) poses, heading = pi tanh."""
        raw = self.trajectory_head(ego_query[:, 0]).view(-1, self.cfg.num_poses, 3)
        return torch.cat([raw[..., :2], math.pi * raw[..., 2:].tanh()], dim=-1)


def build_model(cfg: PlannerConfig, vocabulary: torch.Tensor | None) -> nn.Module:
    """The network a config describes (`kind`): CdDrive (needs the (K, n, 3) vocabulary), TransFuser or the
    ego MLP."""
    if cfg.kind == "ego_status_mlp":
        return EgoStatusMLP(cfg)
    if cfg.kind == "transfuser":
        return TransfuserPlanner(cfg)
    if vocabulary is None:
        raise ValueError("CdDrive needs its vocabulary")
    return CdDrive(cfg, torch.as_tensor(vocabulary))
