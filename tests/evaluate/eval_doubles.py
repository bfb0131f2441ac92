"""Test doubles of the trained planner and the feature store, satisfying the contracts eval relies on
(pipelines.evaluate.agents.PlannerLike, pipelines.evaluate.sources.FeatureSource)."""
from __future__ import annotations

import numpy as np
import torch

from pipelines.core.executors import ExecutorConfig
from pipelines.evaluate.sources import InMemoryFeatures
from pipelines.features.batch import PlannerInputs
from pipelines.pdm.context import StateIndex
from pipelines.pdm.stages import vocabulary_hash
from pipelines.planner.output import SOURCE_OTHER, SOURCE_REFINED, SOURCE_VOCAB, PlanOutput

V2_NAMES = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
            "traffic_light_compliance", "ego_progress", "time_to_collision_within_bound", "lane_keeping",
            "history_comfort")
V1_NAMES = ("no_at_fault_collisions", "drivable_area_compliance", "ego_progress", "time_to_collision_within_bound",
            "comfort")


def straight_vocabulary(speeds=(0.0, 2.0, 4.0, 6.0, 8.0, 10.0), lateral=(-1.0, 0.0, 1.0)) -> np.ndarray:
    """(K, 8, 3) entries: constant speed straight ahead with a lateral offset reached by 2 s."""
    t = np.arange(1, 9) * 0.5
    out = []
    for v in speeds:
        for y in lateral:
            yy = y * np.clip(t / 2.0, 0, 1)
            h = np.arctan2(np.gradient(yy), np.maximum(np.gradient(v * t), 1e-3))
            out.append(np.stack([v * t, yy, h], axis=-1))
    return np.asarray(out, dtype=np.float32)


class DoublePlanner:
    """Candidates: the vocabulary and a "refined" copy stretched to the current speed; made-up scores that
    prefer the candidate closest to driving on at the current speed. A `preset="ego-status-mlp"` double
    returns that one trajectory alone (like NAVSIM's ego-status MLP)."""

    def __init__(self, vocabulary: np.ndarray, benchmark: str = "v2", preset: str = "synth-small",
                 vocab_sha256: str | None = None, fail_tokens_speed: float | None = None):
        self.vocabulary = torch.as_tensor(vocabulary)
        self.benchmark, self.preset = benchmark, preset
        self.kind = "ego-status-mlp" if preset == "ego-status-mlp" else "cddrive"
        self.uses_camera = False
        self.num_anchors = 0 if self.kind == "ego-status-mlp" else len(vocabulary)
        self.vocab_sha256 = vocab_sha256 or vocabulary_hash(vocabulary)
        self.metric_names = V2_NAMES if benchmark == "v2" else V1_NAMES
        self.calls = []

    def to(self, device):
        return self

    def plan(self, inputs: PlannerInputs, candidate_set: str | None = None, anchors=None, seeds=None) -> PlanOutput:
        """Unified output of every anchor, cut to the candidate set and anchors asked for (this double's
        scores do not depend on the other candidates, so cutting equals planning with the subset)."""
        self.calls.append((candidate_set, None if anchors is None else anchors.tolist()))
        out = self._unified(inputs)
        if out.candidates.shape[1] == 1:
            return out
        source, anchor = out.candidate_source, out.candidate_anchor
        keep = torch.ones(source.shape, dtype=torch.bool)
        if candidate_set in ("vocab", "refined"):
            keep &= source == (SOURCE_VOCAB if candidate_set == "vocab" else SOURCE_REFINED)
        if anchors is not None:
            keep &= torch.isin(anchor, anchors)
        idx = torch.nonzero(keep)[:, 0]
        score = out.score[:, idx]
        selected = score.argmax(1)
        cands = out.candidates[:, idx]
        return PlanOutput(cands[torch.arange(cands.shape[0]), selected], selected, cands, source[idx], anchor[idx],
                          out.sub_scores[:, idx], out.metric_names, out.imitation[:, idx], score)

    def _unified(self, inputs: PlannerInputs) -> PlanOutput:
        status = inputs.status
        b = status.shape[0]
        speed = torch.hypot(status[:, 4], status[:, 5])                       # (B,)
        k, n = self.vocabulary.shape[:2]
        t = torch.arange(1, n + 1, dtype=torch.float32) * 0.5
        if self.preset == "ego-status-mlp":
            traj = torch.zeros(b, n, 3)
            traj[..., 0] = speed[:, None] * t
            return PlanOutput(traj, torch.zeros(b, dtype=torch.int64), traj[:, None],
                              torch.full((1,), SOURCE_OTHER, dtype=torch.int8), torch.full((1,), -1),
                              torch.zeros(b, 1, 0), (), None, torch.zeros(b, 1))
        vocab = self.vocabulary[None].expand(b, -1, -1, -1)                   # (B, K, n, 3)
        refined = vocab.clone()
        end_x = vocab[..., -1, 0].clamp(min=1e-3)                              # (B, K)
        refined[..., 0] = vocab[..., 0] * (speed[:, None, None] * 4.0 / end_x[..., None]).clamp(max=3.0)
        cands = torch.cat([vocab, refined], dim=1)                             # (B, 2K, n, 3)
        target = speed[:, None] * 4.0
        score = -(cands[..., -1, 0] - target).abs() - cands[..., -1, 1].abs()  # (B, 2K)
        sub = torch.sigmoid(score)[..., None].expand(-1, -1, len(self.metric_names)).contiguous()
        selected = torch.argmax(score, dim=1)
        source = torch.cat([torch.full((k,), SOURCE_VOCAB), torch.full((k,), SOURCE_REFINED)]).to(torch.int8)
        anchor = torch.cat([torch.arange(k), torch.arange(k)])
        return PlanOutput(cands[torch.arange(b), selected], selected, cands, source, anchor, sub, self.metric_names,
                          torch.softmax(score, dim=1), score)


def features_for(store, tokens, vocab_sha256=None) -> InMemoryFeatures:
    """Planner inputs of cached scenes: status from the initial ego state (command unknown), tiny LiDAR."""
    status = torch.zeros(len(tokens), 8)
    for i, t in enumerate(tokens):
        ctx = store.load(t)
        status[i, 3] = 1.0
        status[i, 4] = float(ctx.initial_state[StateIndex.VELOCITY_X])
        status[i, 5] = float(ctx.initial_state[StateIndex.VELOCITY_Y])
    inputs = PlannerInputs(None, torch.zeros(len(tokens), 1, 4, 4), status)
    return InMemoryFeatures.from_inputs(list(tokens), inputs, vocab_sha256)


SERIAL = ExecutorConfig(kind="serial")
