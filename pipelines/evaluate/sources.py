"""Where the agents' inputs come from: planner inputs (the feature store), planner checkpoints, PDM targets.

- `open_feature_source(DIR)`: the feature store of `cddrive cache-features` as a `FeatureSource` (the
  tokens it holds, the vocabulary hash and targets' version it was built with, whether it has cameras, and
  `PlannerInputs` for a list of tokens, read without decoding the training targets);
- `load_planner(CHECKPOINT)`: `pipelines.planner.planner.Planner.load`, whose object carries the benchmark
  version its sim heads were trained for, its vocabulary hash, its preset and kind;
- `check_planner`: a planner against the evaluation (version, vocabulary, camera input) before any work.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Protocol, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from pipelines.core.errors import ConfigError, DataFormatError, ManifestMismatchError, MissingDataError
from pipelines.core.manifest import read_manifest
from pipelines.features.batch import PlannerInputs
from pipelines.features.dataset import FeatureDataset
from pipelines.pdm.stages import TARGETS_DIR, TARGETS_STAGE, vocabulary_hash
from pipelines.planner.planner import Planner

from .agents import (AGENT_NAMES, PLANNER_AGENTS, TRAJECTORY_PLANNERS, Agent, ConstantVelocityAgent, HumanAgent,
                     OracleTargets, PDMClosedAgent, PlannerAgent, PlannerLike, VocabOracleAgent)
from .results import CSV_COLUMNS


class FeatureSource(Protocol):
    """Planner inputs by token.

    vocab_sha256: hash of the vocabulary the store was built with (None when it records none);
    has_cameras: whether it holds the camera input.
    """

    vocab_sha256: str | None
    has_cameras: bool

    def tokens(self) -> Sequence[str]: ...

    def inputs(self, tokens: Sequence[str], cameras: bool | None = None) -> PlannerInputs: ...


@dataclass(frozen=True)
class InMemoryFeatures:
    """A FeatureSource over tensors already in memory (tests, the NAVSIM adapter, small runs).

    Attributes:
        token_index: token -> row.
        camera: (N, 3, H, W) or None; lidar: (N, 1, H, W); status: (N, 8).
    """

    token_index: Mapping[str, int]
    lidar: torch.Tensor
    status: torch.Tensor
    camera: torch.Tensor | None = None
    vocab_sha256: str | None = None

    @classmethod
    def from_inputs(cls, tokens: Sequence[str], inputs: PlannerInputs, vocab_sha256: str | None = None
                    ) -> "InMemoryFeatures":
        if len(tokens) != inputs.batch_size:
            raise DataFormatError(f"{len(tokens)} tokens for {inputs.batch_size} input rows")
        return cls({t: i for i, t in enumerate(tokens)}, inputs.lidar, inputs.status, inputs.camera, vocab_sha256)

    @property
    def has_cameras(self) -> bool:
        return self.camera is not None

    def tokens(self) -> Sequence[str]:
        return list(self.token_index)

    def inputs(self, tokens: Sequence[str], cameras: bool | None = None) -> PlannerInputs:
        missing = [t for t in tokens if t not in self.token_index]
        if missing:
            raise MissingDataError(f"no planner inputs for scene(s) {missing[:3]}",
                                   fix="run `cddrive cache-features` on the evaluated split")
        idx = torch.as_tensor([self.token_index[t] for t in tokens])
        camera = None if self.camera is None or cameras is False else self.camera[idx]
        return PlannerInputs(camera, self.lidar[idx], self.status[idx])


class StoreFeatures:
    """A `cddrive cache-features` store as a FeatureSource (pipelines.features.dataset.FeatureDataset).

    Attributes:
        path: the store; vocab_sha256, benchmark (the targets' version), has_cameras: from its manifest.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.dataset = FeatureDataset(self.path, cameras=False)
        dims = self.dataset.manifest.dims
        self.vocab_sha256: str | None = dims.get("vocab_sha256")
        self.benchmark: str | None = dims.get("benchmark")
        self.has_cameras = self.dataset.has_cameras
        self._row = {t: i for i, t in enumerate(self.dataset.tokens)}

    def tokens(self) -> Sequence[str]:
        return self.dataset.tokens

    def inputs(self, tokens: Sequence[str], cameras: bool | None = None) -> PlannerInputs:
        """(B,) tokens -> PlannerInputs; cameras: decode the camera input (None: when the store has it)."""
        missing = [t for t in tokens if t not in self._row]
        if missing:
            raise MissingDataError(f"no planner inputs for scene(s) {missing[:3]} in {self.path}",
                                   fix="run `cddrive cache-features` on the evaluated split")
        return self.dataset.inputs([self._row[t] for t in tokens], self.has_cameras if cameras is None else cameras)


def open_feature_source(path: str | Path) -> FeatureSource:
    """The feature store of `cddrive cache-features` at `path` as a FeatureSource.

    Raises:
        MissingDataError: no store there; ManifestMismatchError: a store of another format.
    """
    path = Path(path)
    if not path.exists():
        raise MissingDataError(f"no feature store at {path}",
                               fix="run `cddrive cache-features --split <the evaluated split> --out DIR` and pass "
                                   "--features DIR")
    return StoreFeatures(path)


def load_planner(checkpoint: str | Path, device: str = "cpu") -> PlannerLike:
    """`Planner.load(checkpoint)` on `device` (a run directory means its last.pt).

    Raises:
        MissingDataError: no checkpoint there; DataFormatError: a corrupt or foreign file.
    """
    return Planner.load(checkpoint, device)


def check_planner(planner: PlannerLike, benchmark: str, *, features_vocab: str | None = None,
                  vocab_hash: str | None = None, features_cameras: bool | None = None,
                  source: str = "checkpoint") -> None:
    """Refuse a planner that does not fit the evaluation: sim heads trained for another benchmark version,
    another vocabulary than the feature store's (or --vocab), an image branch without camera features.
    The ego-status MLP has neither sim heads nor a vocabulary: only its inputs are checked.

    Args:
        benchmark: the evaluation's version.
        features_vocab: vocabulary hash of the feature store it will read.
        vocab_hash: hash of a vocabulary the evaluation is told to use (e.g. --vocab), if any.
        features_cameras: whether that store holds camera inputs.
    Raises:
        ManifestMismatchError: naming what differs and how to fix it.
    """
    if getattr(planner, "uses_camera", False) and features_cameras is False:
        raise ManifestMismatchError(f"{source} has an image branch but the feature store holds no camera input",
                                    expected="features cached with cameras (`cddrive cache-features --cameras on`)",
                                    fix="cache the split's features with cameras, or evaluate a LiDAR-only planner")
    if getattr(planner, "kind", "cddrive") in TRAJECTORY_PLANNERS:
        return
    have = getattr(planner, "benchmark", None)
    if have != benchmark:
        raise ManifestMismatchError(
            f"{source} was trained on {have} PDM targets", expected=f"a planner trained on {benchmark} targets",
            fix=f"evaluate it with --benchmark {have}, or train on `cache-metrics --benchmark {benchmark}` targets")
    mine = getattr(planner, "vocab_sha256", None)
    for what, want in (("the feature store", features_vocab), ("--vocab", vocab_hash)):
        if want is not None and mine is not None and mine != want:
            raise ManifestMismatchError(
                f"{source} was trained with vocabulary {mine}, {what} holds vocabulary {want}",
                expected="one vocabulary for training, features and evaluation",
                fix="evaluate with the features (and vocabulary) the planner was trained with")


def load_oracle_targets(targets_dir: str | Path, benchmark: str, vocabulary: np.ndarray,
                        interval_s: float = 0.5) -> OracleTargets:
    """Every entry's PDM sub-scores per scene from a `cddrive cache-metrics` output.

    Raises:
        MissingDataError: no targets; ManifestMismatchError: another version, vocabulary or sampling.
    """
    targets_dir = Path(targets_dir)
    manifest = read_manifest(targets_dir, stage=TARGETS_STAGE)
    manifest.require(source=targets_dir, benchmark=benchmark, vocab_sha256=vocabulary_hash(vocabulary),
                     K=int(vocabulary.shape[0]), interval_s=float(interval_s),
                     fix="run `cddrive cache-metrics` on the evaluated split with this vocabulary and --benchmark")
    files = sorted((targets_dir / TARGETS_DIR).glob("*.parquet"))
    if not files:
        raise MissingDataError(f"no targets under {targets_dir}", fix="run `cddrive cache-metrics` first")
    table = pa.concat_tables([pq.read_table(f) for f in files], promote_options="default")
    names = tuple(c for c in CSV_COLUMNS[benchmark] if c in table.column_names and c != "score")
    if "score" not in table.column_names or not names:
        raise DataFormatError(f"targets under {targets_dir} have columns {table.column_names}",
                              expected=f"token, vocab_index, {', '.join(CSV_COLUMNS[benchmark][:-1])}, score")
    tokens = np.asarray(table.column("token").to_pylist(), dtype=object)
    index = table.column("vocab_index").to_numpy()
    sub = np.stack([table.column(c).to_numpy() for c in names], axis=1)  # (R, M)
    score = table.column("score").to_numpy()
    order = np.lexsort((index, tokens))
    tokens, index, sub, score = tokens[order], index[order], sub[order], score[order]
    starts = np.flatnonzero(np.r_[True, tokens[1:] != tokens[:-1]])
    k = int(vocabulary.shape[0])
    per: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for s, e in zip(starts, np.r_[starts[1:], len(tokens)]):
        if e - s != k or not np.array_equal(index[s:e], np.arange(k)):
            raise DataFormatError(f"scene {tokens[s]} has targets for {e - s} entries",
                                  expected=f"one row per entry 0..{k - 1}")
        per[str(tokens[s])] = (sub[s:e], score[s:e])
    return OracleTargets(names, per)


def require_features(features: FeatureSource, tokens: Sequence[str], split: str, *, allow_missing: bool = False
                     ) -> set[str]:
    """The tokens of `tokens` the feature store lacks (an error unless `allow_missing`, and always when none
    is covered: a split without cached features)."""
    have = set(features.tokens())
    missing = {t for t in tokens if t not in have}
    if missing and (len(missing) == len(tokens) or not allow_missing):
        raise MissingDataError(
            f"{len(missing)} of {len(tokens)} scenes of split {split} have no cached features "
            f"(e.g. {sorted(missing)[:3]})",
            fix=f"run `cddrive cache-features --split {split}` and pass its output as --features"
                + ("" if len(missing) == len(tokens) else ", or --allow-missing-features to record them as invalid"))
    if not tokens:
        raise ConfigError(f"split {split} has no scenes")
    return missing


# --------------------------------------------------------------------------------------------------
# building an agent from its spec
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class AgentSpec:
    """Which agent `cddrive eval` runs and what it reads (the [eval.agent] section / the agent flags).

    agent: one of AGENT_NAMES (default: cddrive when a checkpoint is given); checkpoint: `cddrive train`'s
    last.pt (cddrive, ego-status-mlp); targets: `cddrive cache-metrics` output of the evaluated split
    (vocab-oracle, with the vocabulary); device: cpu | cuda | auto; candidate_set / num_candidates /
    subset_seed: the planner's inference-time candidate-set variant; decision: the decision rule the scores
    are combined with (None: the checkpoint's; one of DECISION_RULES); name: the row label; batched_forward:
    run the planner on a whole batch per forward (faster; the plan then depends on the batch at float
    rounding) instead of one scene per forward, as NAVSIM's adapter does (the default).
    """

    agent: str | None = None
    checkpoint: str | None = None
    targets: str | None = None
    device: str = "cpu"
    candidate_set: str = "unified"
    num_candidates: int | None = None
    subset_seed: int = 0
    decision: str | None = None
    name: str | None = None
    batched_forward: bool = False

    @property
    def kind(self) -> str:
        kind = self.agent or ("cddrive" if self.checkpoint else None)
        if kind is None:
            raise ConfigError("no agent given", expected=f"--agent one of {AGENT_NAMES}, or --checkpoint FILE",
                              fix="e.g. --agent constant-velocity, or --checkpoint runs/cddrive/last.pt")
        if kind not in AGENT_NAMES:
            raise ConfigError(f"unknown agent {kind!r}", expected=f"one of {', '.join(AGENT_NAMES)}")
        return kind


def resolve_device(device: str) -> str:
    """cpu | cuda[:i] | auto (cuda when available) -> a torch device string."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device {device!r} but CUDA is not available", fix="pass --device cpu (or auto)")
    if device != "cpu" and not device.startswith("cuda"):
        raise ConfigError(f"device {device!r}", expected="cpu, cuda, cuda:N or auto")
    return device


def build_agent(spec: AgentSpec, benchmark: str, *, vocabulary: np.ndarray | None = None,
                features: FeatureSource | None = None, planner_loader=None) -> Agent:
    """The agent a spec names, with its inputs checked against the evaluation.

    Args:
        benchmark: the evaluation's version (a planner trained for the other one is refused).
        vocabulary: (K, n, 3) the vocabulary (vocab-oracle; for planners, checked against theirs when given).
        features: the feature store the planner will read (its vocabulary hash is checked).
        planner_loader: (checkpoint, device) -> planner (default `load_planner`).
    Raises:
        ConfigError: unknown agent, missing checkpoint/targets/vocabulary; ManifestMismatchError: a checkpoint
        or targets of another version or vocabulary.
    """
    kind = spec.kind
    if kind in PLANNER_AGENTS:
        if not spec.checkpoint:
            raise ConfigError(f"agent {kind} needs --checkpoint", fix="pass the last.pt of its `cddrive train` run")
        device = resolve_device(spec.device)
        planner = (planner_loader or load_planner)(spec.checkpoint, device)
        check_planner(planner, benchmark, features_vocab=None if features is None else features.vocab_sha256,
                      vocab_hash=None if vocabulary is None else vocabulary_hash(vocabulary),
                      features_cameras=None if features is None else features.has_cameras, source=spec.checkpoint)
        if spec.agent is None:  # --checkpoint alone: the checkpoint's own kind
            kind = str(getattr(planner, "kind", kind))
        return PlannerAgent(planner, kind, name=spec.name, device=device, candidate_set=spec.candidate_set,
                            num_candidates=spec.num_candidates, subset_seed=spec.subset_seed,
                            decision=spec.decision, batched_forward=spec.batched_forward)
    if spec.checkpoint:
        raise ConfigError(f"agent {kind} takes no checkpoint", fix="drop --checkpoint, or use --agent cddrive")
    if spec.batched_forward:
        raise ConfigError(f"batched_forward for agent {kind}", expected="a planner checkpoint (cddrive, "
                          f"{', '.join(TRAJECTORY_PLANNERS)})", fix="drop --batched-forward")
    if kind == "vocab-oracle":
        if vocabulary is None or not spec.targets:
            raise ConfigError("agent vocab-oracle needs --vocab and --targets",
                              fix="pass the vocabulary and the `cddrive cache-metrics` output of the evaluated split")
        agent: Agent = VocabOracleAgent(vocabulary, load_oracle_targets(spec.targets, benchmark, vocabulary))
    else:
        agent = {"constant-velocity": ConstantVelocityAgent, "human": HumanAgent, "pdm-closed": PDMClosedAgent}[kind]()
    if spec.name:
        agent.name = spec.name
    return agent
