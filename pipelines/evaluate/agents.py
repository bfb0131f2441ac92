"""The agents `cddrive eval` runs, all behind `Agent.plan(SceneBatch) -> PlanOutput`.

- constant-velocity: NAVSIM's ConstantVelocityAgent (navsim/agents/constant_velocity_agent.py, main @
  0a380a9): the current speed |v| of the ego status, straight ahead, poses ((i + 1) dt |v|, 0, 0) for
  i < n (8 x 0.5 s).
- human: NAVSIM's HumanAgent, log replay: `Scene.get_future_trajectory(8)` (the cached human future).
  Privileged (reads the log's future).
- pdm-closed: the PDM-Closed planner's trajectory from the metric cache (the EP reference of the scorer),
  0.1 ... 4.0 s at 0.1 s in the current rear-axle frame. Privileged (map, route, ground-truth objects).
- vocab-oracle: the vocabulary entry with the best PDM target score (`cddrive cache-metrics` on the same
  split: NAVSIM's score, human filter applied in v2): the upper bound of selecting from this vocabulary.
  Privileged (the targets are computed from the future).
- cddrive / transfuser / ego-status-mlp: a trained planner (`cddrive train`, `Planner.plan(PlannerInputs)`), with the
  inference-time candidate-set variants of the ablations passed into the planner. One scene per forward and
  the diffusion noise seeded by the scene's inputs (`pipelines.planner.planner.input_seeds`), so a scene's
  plan is the same in any batch and the same as the NAVSIM adapter's, which plans one AgentInput at a time.

An agent without candidates returns its one trajectory as a single candidate (PlanOutput's contract). The
frame of every trajectory: the current ego rear axle, x forward, y left; metres, radians.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Mapping, Protocol, Sequence

import numpy as np
import torch

from pipelines.core.errors import ConfigError, DataFormatError, ManifestMismatchError, MissingDataError
from pipelines.core.geometry import constant_velocity_poses, global_to_local
from pipelines.features.batch import PlannerInputs
from pipelines.pdm.context import ScoringContext, StateIndex
from pipelines.planner.output import SOURCE_OTHER, SOURCE_VOCAB, PlanOutput, concat_outputs
from pipelines.planner.config import DECISION_RULES
from pipelines.planner.planner import NOISE_SEED_SCHEME, input_seeds

log = logging.getLogger(__name__)

#: agent names of `cddrive eval --agent`
AGENT_NAMES = ("cddrive", "transfuser", "ego-status-mlp", "constant-velocity", "human", "pdm-closed", "vocab-oracle")
#: trained planners that regress one trajectory (no candidates, no sim heads, no vocabulary)
TRAJECTORY_PLANNERS = ("transfuser", "ego-status-mlp")
#: agents that are a `cddrive train` checkpoint
PLANNER_AGENTS = ("cddrive",) + TRAJECTORY_PLANNERS
#: candidate sets of the planner's inference-time ablation
CANDIDATE_SETS = ("unified", "vocab", "refined")
#: NAVSIM's default TrajectorySampling(time_horizon=4, interval_length=0.5)
NUM_POSES = 8
INTERVAL_S = 0.5
PDM_CLOSED_INTERVAL_S = 0.1
HORIZON_S = 4.0


@dataclass(frozen=True)
class SceneBatch:
    """What an agent sees for B scenes.

    Attributes:
        tokens: (B,) scene tokens, in evaluation order.
        contexts: (B,) metric-cache contexts (the ego state at t0 for every agent; map, objects, the logged
            future and PDM-Closed only for privileged agents), or None in plan-only runs.
        inputs: the planner inputs of the feature store (learned agents), else None.
    """

    tokens: tuple[str, ...]
    contexts: tuple[ScoringContext, ...] | None = None
    inputs: PlannerInputs | None = None

    def __len__(self) -> int:
        return len(self.tokens)

    def take(self, i: int) -> "SceneBatch":
        """Scene i alone (a batch of one)."""
        inputs = None if self.inputs is None else input_row(self.inputs, i)
        return SceneBatch((self.tokens[i],), None if self.contexts is None else (self.contexts[i],), inputs)


def input_row(inputs: PlannerInputs, i: int) -> PlannerInputs:
    """Scene i's inputs (batch of one) in fresh contiguous tensors: a scene planned alone sees the same memory
    layout whether it came from a batch of the feature store or from NAVSIM's AgentInput."""
    row = lambda t: None if t is None else t[i:i + 1].clone(memory_format=torch.contiguous_format)  # noqa: E731
    return PlannerInputs(row(inputs.camera), row(inputs.lidar), row(inputs.status))


class Agent(Protocol):
    """name: label in tables and file names; kind: one of AGENT_NAMES; needs_features: reads the feature
    store; needs_cache: reads metric-cache contexts; privileged: uses information a test-time agent has not
    (refused for leaderboard submissions, as NAVSIM refuses `requires_scene` agents). An agent may also have
    `provenance` (a dict of how it plans), which eval records in its manifest."""

    name: str
    kind: str
    needs_features: bool
    needs_cache: bool
    privileged: bool

    def plan(self, batch: SceneBatch) -> PlanOutput: ...


def single_output(trajectories: np.ndarray, interval_s: float) -> PlanOutput:
    """PlanOutput of an agent with one trajectory per scene (one candidate, no predicted scores).

    Args:
        trajectories: (B, n, 3) local poses (kept in float64: baselines are scored on exactly these poses).
    """
    traj = torch.as_tensor(np.asarray(trajectories, dtype=np.float64))
    b = traj.shape[0]
    return PlanOutput(trajectory=traj, selected=torch.zeros(b, dtype=torch.int64), candidates=traj[:, None],
                      candidate_source=torch.full((1,), SOURCE_OTHER, dtype=torch.int8),
                      candidate_anchor=torch.full((1,), -1, dtype=torch.int64),
                      sub_scores=torch.zeros(b, 1, 0), metric_names=(), imitation=None,
                      score=torch.zeros(b, 1), interval_s=float(interval_s))


def _contexts(batch: SceneBatch, agent: str) -> tuple[ScoringContext, ...]:
    if batch.contexts is None:
        raise ConfigError(f"agent {agent} needs the metric cache of the split",
                          fix="run eval with scoring (not --plan-only) or choose a planner checkpoint")
    return batch.contexts


class ConstantVelocityAgent:
    """NAVSIM's constant-velocity baseline: |v| at t0, straight ahead, NUM_POSES poses every INTERVAL_S."""

    name = kind = "constant-velocity"
    needs_features = False
    needs_cache = True
    privileged = False

    def __init__(self, num_poses: int = NUM_POSES, interval_s: float = INTERVAL_S):
        self.num_poses, self.interval_s = num_poses, interval_s

    def plan(self, batch: SceneBatch) -> PlanOutput:
        ctxs = _contexts(batch, self.kind)
        v = np.array([c.initial_state[[StateIndex.VELOCITY_X, StateIndex.VELOCITY_Y]] for c in ctxs])  # (B, 2)
        return single_output(constant_velocity_poses(v, self.num_poses, self.interval_s), self.interval_s)


class HumanAgent:
    """Log replay: the logged future poses of every scene (NAVSIM's HumanAgent)."""

    name = kind = "human"
    needs_features = False
    needs_cache = True
    privileged = True

    def plan(self, batch: SceneBatch) -> PlanOutput:
        ctxs = _contexts(batch, self.kind)
        for c in ctxs:
            if c.human_future is None:
                raise MissingDataError(f"scene {c.token} has no logged future (a synthetic scene)",
                                       fix="the human agent replays logs: evaluate it on original scenes")
        return single_output(np.stack([c.human_future for c in ctxs]), INTERVAL_S)


class PDMClosedAgent:
    """PDM-Closed's trajectory from the metric cache, 0.1 ... 4.0 s in the current rear-axle frame."""

    name = kind = "pdm-closed"
    needs_features = False
    needs_cache = True
    privileged = True

    def plan(self, batch: SceneBatch) -> PlanOutput:
        ctxs = _contexts(batch, self.kind)
        n = int(round(HORIZON_S / PDM_CLOSED_INTERVAL_S))
        out = []
        for c in ctxs:
            poses = np.asarray(c.pdm_closed_poses, dtype=np.float64)  # (P, 3) global, t0 + 0.1 s * i
            if len(poses) < n + 1:
                raise DataFormatError(f"scene {c.token}: PDM-Closed trajectory has {len(poses)} poses",
                                      expected=f">= {n + 1} (t0 ... {HORIZON_S} s at 0.1 s)")
            origin = c.initial_state[[StateIndex.X, StateIndex.Y, StateIndex.HEADING]]
            out.append(global_to_local(poses[1:n + 1], origin))
        return single_output(np.stack(out), PDM_CLOSED_INTERVAL_S)


@dataclass(frozen=True)
class OracleTargets:
    """PDM targets of one split (`cddrive cache-metrics`): per token, every vocabulary entry's sub-scores.

    Attributes:
        metric_names: the M sub-score columns (the targets' version).
        per_token: token -> ((K, M) sub-scores, (K,) NAVSIM score).
    """

    metric_names: tuple[str, ...]
    per_token: Mapping[str, tuple[np.ndarray, np.ndarray]]


class VocabOracleAgent:
    """The vocabulary entry with the best PDM target score in each scene (first one on ties)."""

    name = kind = "vocab-oracle"
    needs_features = False
    needs_cache = False
    privileged = True

    def __init__(self, vocabulary: np.ndarray, targets: OracleTargets, interval_s: float = INTERVAL_S):
        vocabulary = np.asarray(vocabulary, dtype=np.float32)
        if vocabulary.ndim != 3 or vocabulary.shape[-1] != 3:
            raise DataFormatError(f"vocabulary of shape {vocabulary.shape}", expected="(K, n, 3)")
        self.vocabulary, self.targets, self.interval_s = vocabulary, targets, interval_s

    def plan(self, batch: SceneBatch) -> PlanOutput:
        k = self.vocabulary.shape[0]
        subs, scores = [], []
        for t in batch.tokens:
            if t not in self.targets.per_token:
                raise MissingDataError(f"scene {t} has no PDM targets",
                                       fix="run `cddrive cache-metrics` on the evaluated split with this vocabulary")
            sub, score = self.targets.per_token[t]
            if len(score) != k:
                raise ManifestMismatchError(f"scene {t} has targets for {len(score)} entries",
                                            expected=f"{k} (the vocabulary's K)")
            subs.append(sub)
            scores.append(score)
        score = torch.as_tensor(np.stack(scores), dtype=torch.float32)                   # (B, K)
        selected = torch.argmax(score, dim=1)                                            # first maximum
        cands = torch.as_tensor(self.vocabulary)[None].expand(len(batch), -1, -1, -1)   # (B, K, n, 3)
        return PlanOutput(trajectory=cands[torch.arange(len(batch)), selected], selected=selected,
                          candidates=cands, candidate_source=torch.full((k,), SOURCE_VOCAB, dtype=torch.int8),
                          candidate_anchor=torch.arange(k), metric_names=self.targets.metric_names,
                          sub_scores=torch.as_tensor(np.stack(subs), dtype=torch.float32), imitation=None,
                          score=score, interval_s=self.interval_s)


# --------------------------------------------------------------------------------------------------
# trained planners
# --------------------------------------------------------------------------------------------------

class PlannerLike(Protocol):
    """What eval needs of a trained planner (`pipelines.planner.planner.Planner`).

    benchmark: the targets' version its sim heads were trained on; vocab_sha256: the hash of its vocabulary
    (as `cache-metrics` and `cache-features` record it); preset: "paper" | "synth-small" | "ego-status-mlp" ...;
    kind: "cddrive" | "ego-status-mlp"; uses_camera: reads the camera input; num_anchors: K (0 without a
    vocabulary). `plan` takes the inference-time candidate set and an anchor subset (vocabulary indices).
    """

    benchmark: str
    vocab_sha256: str
    preset: str
    kind: str
    uses_camera: bool
    num_anchors: int

    def plan(self, inputs: PlannerInputs, candidate_set: str | None = None, anchors: torch.Tensor | None = None,
             seeds: torch.Tensor | None = None) -> PlanOutput: ...


def anchor_subset(num_anchors: int, num_candidates: int | None, seed: int = 0) -> np.ndarray | None:
    """The seeded subset of vocabulary indices of the "number of candidates" variant, sorted (None: all).

    Raises:
        ConfigError: more candidates asked for than the planner has anchors.
    """
    if num_candidates is None:
        return None
    if not 1 <= num_candidates <= num_anchors:
        raise ConfigError(f"num_candidates = {num_candidates}",
                          expected=f"1 .. {num_anchors}, the planner's number of anchors")
    return np.sort(np.random.default_rng(seed).choice(num_anchors, num_candidates, replace=False))


class PlannerAgent:
    """A trained planner on feature-store inputs, with its inference-time candidate-set variant.

    The variant is passed into the planner (`plan(inputs, candidate_set=, anchors=)`), not cut from its
    unified output: CdDrive's scorer attends across the candidates it scores, so a candidate's score depends
    on the set it is scored in.

    Reproducible by default: the network runs on one scene per forward (`input_row`), and CdDrive's diffusion
    noise is seeded by `input_seeds` of the scene's inputs, so a scene's plan is bit for bit the same in any
    batch of `cddrive eval` and through the NAVSIM adapter (one AgentInput per call), on one machine with one
    torch build. `batched_forward` runs each `plan` batch in one forward instead: faster, and the plan then
    depends on the batch at float rounding (docs/cli.md gives the measured effect).

    Args:
        planner: the loaded planner.
        kind: one of PLANNER_AGENTS (must be the checkpoint's).
        name: label (default: kind plus the variant).
        device: where inputs go ("cpu", "cuda", ...).
        candidate_set: unified | vocab | refined.
        num_candidates: plan with this many anchors (a seeded random subset of the vocabulary), None = all.
        subset_seed: seed of that subset.
        decision: CdDrive's decision rule at inference (None: the checkpoint's; `PlannerConfig.decision`).
        batched_forward: one forward per batch instead of one per scene.
    """

    needs_features = True
    needs_cache = False
    privileged = False

    def __init__(self, planner: PlannerLike, kind: str = "cddrive", *, name: str | None = None,
                 device: str = "cpu", candidate_set: str = "unified", num_candidates: int | None = None,
                 subset_seed: int = 0, decision: str | None = None, batched_forward: bool = False):
        if kind not in PLANNER_AGENTS:
            raise ConfigError(f"planner agent kind {kind!r}", expected=f"one of {PLANNER_AGENTS}")
        have = str(getattr(planner, "kind", ""))
        if kind != have:
            raise ConfigError(f"agent {kind} given a checkpoint of preset {getattr(planner, 'preset', '')!r} "
                              f"(a {have or 'unknown'} model)",
                              fix="use --agent ego-status-mlp / transfuser for checkpoints of `cddrive train "
                                  "--preset ego-status-mlp` / `transfuser[-small]` and --agent cddrive for the others")
        if candidate_set not in CANDIDATE_SETS:
            raise ConfigError(f"candidate set {candidate_set!r}", expected=f"one of {CANDIDATE_SETS}")
        if kind in TRAJECTORY_PLANNERS and (candidate_set != "unified" or num_candidates is not None
                                            or decision is not None):
            raise ConfigError(f"candidate-set or decision variants of {kind}", expected="a CdDrive checkpoint",
                              fix=f"drop --candidate-set / --num-candidates / --decision for {kind}")
        if decision is not None and decision not in DECISION_RULES:
            raise ConfigError(f"decision rule {decision!r}", expected=f"one of {DECISION_RULES}")
        self.planner, self.kind, self.device = planner, kind, device
        self.candidate_set, self.num_candidates, self.subset_seed = candidate_set, num_candidates, subset_seed
        self.batched_forward, self.decision = bool(batched_forward), decision
        subset = anchor_subset(int(getattr(planner, "num_anchors", 0)), num_candidates, subset_seed)
        self.anchors = None if subset is None else torch.as_tensor(subset, dtype=torch.int64)
        variant = "" if candidate_set == "unified" and num_candidates is None else \
            f"-{candidate_set}" + ("" if num_candidates is None else f"{num_candidates}")
        variant += "" if decision is None else f"-{decision}"
        self.name = name or f"{kind}{variant}"

    @property
    def uses_camera(self) -> bool:
        return bool(getattr(self.planner, "uses_camera", False))

    @property
    def provenance(self) -> dict[str, str | None]:
        """How this agent plans, for the eval manifest: the noise-seed scheme (None: no diffusion noise) and
        the forward ("per-scene" | "batched")."""
        return {"noise_seed": NOISE_SEED_SCHEME if self.kind == "cddrive" else None,
                "forward": "batched" if self.batched_forward else "per-scene", "decision": self.decision}

    def plan(self, batch: SceneBatch) -> PlanOutput:
        if batch.inputs is None:
            raise MissingDataError(f"agent {self.name} needs planner inputs (the feature store) for "
                                   f"{len(batch)} scene(s)", fix="pass --features DIR (`cddrive cache-features`)")
        seeds = input_seeds(batch.inputs, self.uses_camera) if self.kind == "cddrive" else None
        if self.batched_forward:
            return self._forward(batch.inputs, seeds)
        return concat_outputs([self._forward(input_row(batch.inputs, i), None if seeds is None else seeds[i:i + 1])
                               for i in range(len(batch))])

    def _forward(self, inputs: PlannerInputs, seeds: torch.Tensor | None) -> PlanOutput:
        """One planner call on (B, ...) inputs with their (B,) seeds -> PlanOutput on the CPU."""
        with torch.no_grad():
            if self.kind in TRAJECTORY_PLANNERS:
                out = self.planner.plan(inputs.to(self.device))
            else:
                extra = {} if self.decision is None else {"decision": self.decision}
                out = self.planner.plan(inputs.to(self.device), candidate_set=self.candidate_set,
                                        anchors=self.anchors, seeds=seeds, **extra)
        return _to_cpu(out)


def _to_cpu(out: PlanOutput) -> PlanOutput:
    changes = {k: v.detach().float().cpu() if k in ("trajectory", "candidates", "sub_scores", "score", "imitation")
               else v.detach().cpu() for k, v in vars(out).items() if isinstance(v, torch.Tensor)}
    return replace(out, **changes)


def check_output(out: PlanOutput, tokens: Sequence[str]) -> list[str | None]:
    """Per scene, None when the selected trajectory is well formed, else the reason it is not.

    Raises:
        DataFormatError: the output's shapes do not match its batch (a broken agent, not a bad scene).
    """
    b = len(tokens)
    traj = out.trajectory
    if traj.ndim != 3 or traj.shape[0] != b or traj.shape[2] != 3:
        raise DataFormatError(f"agent output trajectory of shape {tuple(traj.shape)}", expected=f"({b}, n, 3)")
    if out.candidates.shape[0] != b or out.candidates.shape[1] != out.candidate_source.shape[0]:
        raise DataFormatError(f"agent output candidates of shape {tuple(out.candidates.shape)} with "
                              f"{out.candidate_source.shape[0]} sources", expected=f"({b}, C, n, 3) and (C,)")
    if out.sub_scores.shape[-1] != len(out.metric_names):
        raise DataFormatError(f"{out.sub_scores.shape[-1]} predicted sub-scores for metric names "
                              f"{out.metric_names}", expected="one name per sub-score")
    finite = torch.isfinite(traj).reshape(b, -1).all(dim=1).tolist()
    return [None if ok else f"scene {t}: the selected trajectory has NaN/inf poses" for t, ok in zip(tokens, finite)]
