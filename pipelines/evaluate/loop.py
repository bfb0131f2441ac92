"""`cddrive eval`: plan every scene of a split with one agent, score it as NAVSIM does, write every result.

The run, in order:
1. the split's metric cache is built or reused (`pipelines.pdm.stages.build_metric_cache`); its scenes, in
   cache order (by log, then time), are the evaluated scenes; scenes that could not be cached are
   invalid rows with their reason (NAVSIM skips them with a warning; here nothing is dropped);
2. the agent plans them in batches (`Agent.plan`); a batch that raises is retried scene by scene, and a
   scene that still fails, or returns NaN/inf poses, is a recorded failure and an invalid row;
3. the selected trajectories are scored through `pipelines.pdm.stages.score_in_order`, the one scoring path
   `cddrive score` uses too (v1 PDMS; v2 EPDMS one-stage with the two-frame extended comfort against the
   agent's own trajectory 0.5 s earlier), sharded by log over the executor;
4. outputs (out_dir): `scores.csv` (NAVSIM's per-scene layout), `trajectories.parquet` (token, candidate
   "selected", poses n x 3, interval_s; what `cddrive score --trajectories` reads), `candidates.parquet`
   (every candidate with its source, anchor, predicted sub-scores, imitation and decision score),
   `candidate_scores.parquet` (with `score_candidates`: every candidate's real sub-scores, no EC),
   `ade.csv` (per scene: ADE of the selected trajectory and min-ADE of each candidate source to the logged
   future), `table.{csv,md,tex}` (the paper's layout with intervals), `failures.parquet`, `summary.json`,
   `manifest.json` (with a planner agent: its noise-seed scheme and whether it ran one scene or one batch
   per forward), and `submission.pkl` (NAVSIM's leaderboard pickle) when asked.
`plan_only` skips the metric cache and scoring (leaderboard splits have no ground truth): planner agents
only, outputs the trajectories, candidates and the submission.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipelines.core.atomic import atomic_path, write_json_atomic, write_text_atomic
from pipelines.core.errors import CddriveError, ConfigError, DataFormatError, EmptySelectionError
from pipelines.core.executors import ExecutorConfig, run_tasks
from pipelines.core.failures import FAILURES_NAME, Failure, write_failures
from pipelines.core.manifest import write_manifest
from pipelines.core.progress import NullProgress, Progress
from pipelines.pdm.context import BENCHMARK_VERSIONS
from pipelines.pdm.stages import MetricCacheStageConfig, SceneTrajectories, build_metric_cache
from pipelines.pdm.store import SCENES_SUFFIX, MetricCacheStore
from pipelines.planner.output import SOURCE_OTHER, SOURCE_REFINED, SOURCE_VOCAB, PlanOutput
from pipelines.scenes.filters import Split

from .agents import Agent, SceneBatch, check_output
from .bootstrap import BootstrapConfig
from .results import CSV_COLUMNS, SCORES_CSV, SceneScores, SubmissionInfo, write_scores_csv, write_submission
from .scoring import STAGE, ScoreTask, score_log, write_candidate_scores
from .sources import FeatureSource, require_features
from .tables import Table, metric_table, write_table

log = logging.getLogger(__name__)

PLAN_STAGE = "plan"
TRAJECTORIES = "trajectories.parquet"
CANDIDATES = "candidates.parquet"
CANDIDATE_SCORES = "candidate_scores.parquet"
ADE_CSV = "ade.csv"
SUMMARY = "summary.json"
TABLE_STEM = "table"
SUBMISSION = "submission.pkl"
SELECTED = "selected"
#: below this many planned scenes per worker, scoring runs in this process (pool start-up dominates)
MIN_SCENES_PER_WORKER = 100
SOURCE_NAMES = {SOURCE_VOCAB: "vocab", SOURCE_REFINED: "refined", SOURCE_OTHER: "other"}


@dataclass(frozen=True)
class EvalConfig:
    """benchmark: v1 | v2; batch_size: scenes per `Agent.plan` call; fail_fast: stop at the first failed
    scene; plan_only: no metric cache and no scoring (leaderboard splits); score_candidates: also score every
    candidate (analysis of the scorer); write_candidates: write candidates.parquet; allow_missing_features:
    scenes without features become invalid rows instead of an error; bootstrap: the intervals;
    submission: team fields, and write submission.pkl when set."""

    benchmark: str = "v2"
    batch_size: int = 32
    fail_fast: bool = False
    plan_only: bool = False
    score_candidates: bool = False
    write_candidates: bool = True
    allow_missing_features: bool = False
    bootstrap: BootstrapConfig = field(default_factory=BootstrapConfig)
    submission: SubmissionInfo | None = None

    def __post_init__(self) -> None:
        if self.benchmark not in BENCHMARK_VERSIONS:
            raise ConfigError(f"unknown benchmark version {self.benchmark!r}", expected="one of v1, v2",
                              fix="pass --benchmark v1 or --benchmark v2")
        if self.batch_size < 1:
            raise ConfigError(f"batch_size = {self.batch_size}", expected=">= 1")
        if self.plan_only and self.score_candidates:
            raise ConfigError("score_candidates with plan_only", expected="scoring needs the metric cache")


@dataclass
class EvalResult:
    out_dir: Path
    agent: str
    benchmark: str
    scores: SceneScores | None
    table: Table | None
    failures: list[Failure]
    n_scenes: int
    n_planned: int
    plan_s: float
    score_s: float
    elapsed_s: float
    paths: dict[str, Path] = field(default_factory=dict)

    @property
    def n_invalid(self) -> int:
        return 0 if self.scores is None else self.scores.n_invalid


# --------------------------------------------------------------------------------------------------
# pure helpers
# --------------------------------------------------------------------------------------------------

def average_displacement(candidates: np.ndarray, interval_s: float, expert: np.ndarray, expert_interval_s: float
                         ) -> np.ndarray:
    """ADE of every candidate to the expert over their common timesteps (the paper's ADE, x/y only).

    Args:
        candidates: (C, n, >=2) poses at interval_s * (1..n).
        expert: (m, >=2) poses at expert_interval_s * (1..m).
    Returns:
        (C,) mean Euclidean distance over the timesteps both sample (DataFormatError when none).
    """
    n, m = candidates.shape[1], expert.shape[0]
    t_c = np.rint((np.arange(n) + 1) * interval_s * 1e6).astype(np.int64)
    t_e = np.rint((np.arange(m) + 1) * expert_interval_s * 1e6).astype(np.int64)
    common, ic, ie = np.intersect1d(t_c, t_e, return_indices=True)
    if not len(common):
        raise DataFormatError(f"no common timesteps between {n} poses every {interval_s} s and the expert's "
                              f"{m} every {expert_interval_s} s")
    d = candidates[:, ic, :2] - expert[None, ie, :2]  # (C, T, 2)
    return np.sqrt((d ** 2).sum(-1)).mean(-1)


def _cached_tokens(store: MetricCacheStore, split: Split) -> list[str]:
    """The split's scenes in the cache, in cache order: shards of the split's logs, the filter's tokens."""
    from pipelines.scenes.logs import list_logs
    logs = {p.stem for p in list_logs(split.log_dir, split.scene_filter.log_names)}
    keep = None if split.scene_filter.tokens is None else set(split.scene_filter.tokens)
    out = []
    for token, (path, _row) in store.index.items():
        if path.name[: -len(SCENES_SUFFIX)] in logs and (keep is None or token in keep):
            out.append(token)
    return out


def _batches(tokens: Sequence[str], size: int) -> Iterator[list[str]]:
    for s in range(0, len(tokens), size):
        yield list(tokens[s:s + size])


# --------------------------------------------------------------------------------------------------
# candidates file
# --------------------------------------------------------------------------------------------------

class _CandidateWriter:
    """Streams candidates.parquet one batch (one row group) at a time; the schema is fixed by the first batch."""

    def __init__(self, path: Path | None):
        self.path = path
        self._ctx = None
        self._writer: pq.ParquetWriter | None = None
        self.metric_names: tuple[str, ...] | None = None

    def __enter__(self) -> "_CandidateWriter":
        if self.path is not None:
            self._ctx = atomic_path(self.path)
            self._tmp = self._ctx.__enter__()
        return self

    def write(self, tokens: Sequence[str], out: PlanOutput, rows: Sequence[int]) -> None:
        """Write the candidates of batch rows `rows` (the scenes that planned well)."""
        if self.path is None or not rows:
            return
        rows = list(rows)
        c = out.candidates.shape[1]
        cands = out.candidates[rows].double().numpy()                     # (b, C, n, 3)
        if self.metric_names is None:
            self.metric_names = tuple(out.metric_names)
        elif tuple(out.metric_names) != self.metric_names:
            raise DataFormatError(f"agent changed its metric names from {self.metric_names} to {out.metric_names}")
        b = len(rows)
        selected = np.zeros((b, c), dtype=bool)
        selected[np.arange(b), out.selected[rows].numpy()] = True
        cols: dict[str, Any] = {
            "token": pa.array(np.repeat(np.asarray([tokens[r] for r in rows], dtype=object), c), pa.string()),
            "candidate": pa.array(np.tile(np.arange(c, dtype=np.int32), b)),
            "source": pa.array(np.tile(out.candidate_source.numpy().astype(np.int8), b)),
            "anchor": pa.array(np.tile(out.candidate_anchor.numpy().astype(np.int64), b)),
            "selected": pa.array(selected.reshape(-1)),
            "poses": pa.array(list(cands.reshape(b * c, -1, 3).tolist()), pa.list_(pa.list_(pa.float64(), 3))),
            "decision_score": pa.array(out.score[rows].double().numpy().reshape(-1)),
            "imitation": pa.array(out.imitation[rows].double().numpy().reshape(-1)) if out.imitation is not None
            else pa.nulls(b * c, pa.float64()),
        }
        sub = out.sub_scores[rows].double().numpy()                       # (b, C, M)
        for j, name in enumerate(self.metric_names):
            cols[f"pred_{name}"] = pa.array(sub[:, :, j].reshape(-1))
        table = pa.table(cols)
        if self._writer is None:
            self._writer = pq.ParquetWriter(self._tmp, table.schema)
        self._writer.write_table(table)

    def __exit__(self, *exc) -> None:
        if self.path is None:
            return
        if self._writer is not None:
            self._writer.close()
        elif exc[0] is None:  # nothing planned: an empty file
            pq.write_table(pa.table({"token": pa.array([], pa.string())}), self._tmp)
        self._ctx.__exit__(*exc)


# --------------------------------------------------------------------------------------------------
# the run
# --------------------------------------------------------------------------------------------------

def run_eval(split: Split, maps_root: str | Path | None, cache_dir: str | Path, out_dir: str | Path, agent: Agent,
             config: EvalConfig = EvalConfig(), *, features: FeatureSource | None = None,
             executor: ExecutorConfig = ExecutorConfig(), progress: Progress = NullProgress(),
             inputs: dict[str, Any] | None = None) -> EvalResult:
    """Plan, score and tabulate one agent on one split.

    Args:
        split: the evaluated split; maps_root: nuPlan maps (None: $NUPLAN_MAPS_ROOT).
        cache_dir: the split's metric cache (built where missing; one directory per split and version).
        out_dir: where every output goes.
        agent: the agent (`agents.py`).
        config: EvalConfig.
        features: planner inputs (required by agents with needs_features).
        inputs: extra provenance for the manifest (checkpoint, features, targets paths ...).
    Returns:
        EvalResult (per-scene scores, table, failures, timings, output paths).
    Raises:
        ConfigError: an agent that needs features without them, a privileged agent asked for a submission;
        MissingDataError: a split without cached features; the first failure's error with fail_fast.
    """
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    version = config.benchmark
    if config.submission is not None:
        config.submission.check()
        if agent.privileged:
            raise ConfigError(f"agent {agent.name} is privileged (uses the log's future, the map or the targets)",
                              expected="a test-time agent for a leaderboard submission, as NAVSIM requires",
                              fix="submit a planner checkpoint or the constant-velocity agent")
    if agent.needs_features and features is None:
        raise ConfigError(f"agent {agent.name} needs planner inputs", fix="pass --features DIR (`cddrive cache-features`)")
    failures: list[Failure] = []
    invalid_reason: dict[str, str] = {}
    store = None
    if config.plan_only:
        if agent.needs_cache:
            raise ConfigError(f"agent {agent.name} reads the metric cache", expected="a planner agent with --plan-only")
        tokens = list(features.tokens()) if features is not None else []
        if split.scene_filter.tokens is not None:
            keep = set(split.scene_filter.tokens)
            tokens = [t for t in tokens if t in keep]
    else:
        cache = build_metric_cache(split, maps_root, cache_dir, MetricCacheStageConfig(version, fail_fast=config.fail_fast),
                                   executor, progress)
        failures.extend(cache.failures)
        keep = None if split.scene_filter.tokens is None else set(split.scene_filter.tokens)
        for f in cache.failures:  # scenes of the split that could not be cached: invalid rows
            token = f.item.split("/", 1)[1] if "/" in f.item else None
            if token is not None and (keep is None or token in keep):
                invalid_reason[token] = f"metric cache: {f.reason}"
        store = MetricCacheStore(cache_dir, version)
        recorded = store.manifest.inputs.get("split")
        if recorded not in (None, split.name):
            log.warning("metric cache %s was first built for split %r, evaluating %r: keep one cache per split",
                        cache_dir, recorded, split.name)
        tokens = _cached_tokens(store, split)
    if not tokens and not invalid_reason:
        raise EmptySelectionError(f"split {split.name} has no scene to evaluate",
                                  fix="check --split / --data-root, and that the metric cache or features cover it")
    if agent.needs_features:
        for t in require_features(features, tokens, split.name, allow_missing=config.allow_missing_features):
            failures.append(Failure(PLAN_STAGE, t, "MissingDataError", f"scene {t}: no cached features"))
            invalid_reason[t] = "no cached features"
    plannable = [t for t in tokens if t not in invalid_reason]

    # ---- plan
    planned: dict[str, tuple[np.ndarray, float]] = {}
    ade_rows: list[dict[str, Any]] = []
    t_plan = time.perf_counter()
    cand_path = out_dir / CANDIDATES if config.write_candidates else None
    progress.start(len(plannable), f"planning ({agent.name})")
    try:
        with _CandidateWriter(cand_path) as writer:
            for batch_tokens in _batches(plannable, config.batch_size):
                batch = _load_batch(batch_tokens, agent, store, features, failures, invalid_reason, config)
                for sub_batch, out in _plan(agent, batch, failures, invalid_reason, config):
                    good = []
                    for i, reason in enumerate(check_output(out, sub_batch.tokens)):
                        token = sub_batch.tokens[i]
                        if reason is not None:
                            failures.append(Failure(PLAN_STAGE, token, "InvalidTrajectoryError", reason))
                            invalid_reason[token] = reason
                            if config.fail_fast:
                                raise DataFormatError(reason)
                            continue
                        good.append(i)
                        planned[token] = (out.trajectory[i].double().numpy(), float(out.interval_s))
                        if sub_batch.contexts is not None and sub_batch.contexts[i].human_future is not None:
                            ade_rows.append(_ade_row(token, out, i, sub_batch.contexts[i].human_future))
                    writer.write(sub_batch.tokens, out, good)
                progress.advance(len(batch_tokens))
    finally:
        progress.stop()
    plan_s = time.perf_counter() - t_plan

    # ---- score
    paths: dict[str, Path] = {}
    scores = None
    table = None
    t_score = time.perf_counter()
    if not config.plan_only:
        columns = _score_all(store, cache_dir, version, plannable, planned, failures, invalid_reason, config,
                             executor, progress, cand_path, out_dir, paths)
        all_tokens = tokens + [t for t in invalid_reason if t not in set(tokens)]
        scores = _scene_scores(version, all_tokens, columns)
        paths["scores"] = write_scores_csv(out_dir / SCORES_CSV, scores)
        table = metric_table(f"{agent.name} on {split.name} ({'PDMS, NAVSIM v1' if version == 'v1' else 'EPDMS, NAVSIM v2 one-stage'})",
                             ("Method",), [((agent.name,), [scores])], config=config.bootstrap)
        paths["table_csv"], paths["table_md"], paths["table_tex"] = write_table(table, out_dir / TABLE_STEM)
    score_s = time.perf_counter() - t_score

    # ---- files
    paths["trajectories"] = _write_trajectories(out_dir / TRAJECTORIES, [t for t in tokens if t in planned], planned)
    if cand_path is not None:
        paths["candidates"] = cand_path
    if ade_rows:
        paths["ade"] = _write_ade(out_dir / ADE_CSV, ade_rows)
    if config.submission is not None:
        paths["submission"] = _submission(out_dir / SUBMISSION, config, planned, split)
    paths["failures"] = write_failures(out_dir / FAILURES_NAME, failures)
    elapsed = time.perf_counter() - t_start
    n_scenes = len(tokens) + len([t for t in invalid_reason if t not in set(tokens)])
    summary = {"agent": agent.name, "kind": agent.kind, "benchmark": version, "split": split.name,
               "n_scenes": n_scenes, "n_planned": len(planned),
               "n_invalid": None if scores is None else scores.n_invalid,
               "means": None if scores is None else scores.means(),
               "table": None if table is None else {c: vars(e) for c, e in zip(table.value_columns, table.rows[0].cells)},
               "seconds": {"plan": plan_s, "score": score_s, "total": elapsed},
               "seconds_per_scene": {"plan": plan_s / max(len(plannable), 1),
                                     "score": score_s / max(len(planned), 1) if not config.plan_only else None},
               "failures": len(failures)}
    paths["summary"] = write_json_atomic(out_dir / SUMMARY, summary)
    paths["manifest"] = write_manifest(out_dir, STAGE, config,
                                       inputs={"split": split.name, "cache_dir": str(cache_dir), "agent": agent.name,
                                               "agent_kind": agent.kind, **dict(getattr(agent, "provenance", {})),
                                               **(inputs or {})},
                                       dims={"benchmark": version},
                                       counts={"scenes": n_scenes, "planned": len(planned),
                                               "invalid": summary["n_invalid"], "failures": len(failures)})
    return EvalResult(out_dir, agent.name, version, scores, table, failures, n_scenes, len(planned), plan_s, score_s,
                      elapsed, paths)


def _load_batch(tokens: list[str], agent: Agent, store, features, failures, invalid_reason, config) -> SceneBatch:
    """Contexts (when scoring) and planner inputs of a batch; a scene whose context fails to load is dropped
    from the batch and recorded."""
    contexts = None
    if store is not None:
        ok, ctxs = [], []
        for t in tokens:
            try:
                ctxs.append(store.load(t))
                ok.append(t)
            except CddriveError as exc:
                failures.append(Failure.from_exception(PLAN_STAGE, t, exc))
                invalid_reason[t] = str(exc)
                if config.fail_fast:
                    raise
        tokens, contexts = ok, tuple(ctxs)
    inputs = None
    if agent.needs_features and tokens:
        inputs = features.inputs(tokens, cameras=bool(getattr(agent, "uses_camera", False)))
    return SceneBatch(tuple(tokens), contexts, inputs)


def _plan(agent: Agent, batch: SceneBatch, failures, invalid_reason, config) -> Iterator[tuple[SceneBatch, PlanOutput]]:
    """The agent's output for the batch; when the batch raises, scene by scene (each failure recorded)."""
    if not len(batch):
        return
    try:
        yield batch, agent.plan(batch)
        return
    except Exception as exc:  # noqa: BLE001  (NAVSIM records any agent failure per scene)
        if config.fail_fast and len(batch) == 1:
            raise
        if len(batch) == 1:
            failures.append(Failure.from_exception(PLAN_STAGE, batch.tokens[0], exc))
            invalid_reason[batch.tokens[0]] = f"{type(exc).__name__}: {exc}"
            return
        log.warning("agent %s failed on a batch of %d (%s: %s); planning it scene by scene", agent.name, len(batch),
                    type(exc).__name__, exc)
    for i in range(len(batch)):
        yield from _plan(agent, batch.take(i), failures, invalid_reason, config)


def _ade_row(token: str, out: PlanOutput, i: int, expert: np.ndarray) -> dict[str, Any]:
    cands = out.candidates[i].double().numpy()
    ade = average_displacement(cands, out.interval_s, np.asarray(expert), 0.5)
    source = out.candidate_source.numpy()
    row: dict[str, Any] = {"token": token, "ade_selected": float(ade[int(out.selected[i])])}
    for code, name in SOURCE_NAMES.items():
        sel = source == code
        row[f"min_ade_{name}"] = float(ade[sel].min()) if sel.any() else float("nan")
    row["min_ade_all"] = float(ade.min())
    return row


def _write_ade(path: Path, rows: list[dict[str, Any]]) -> Path:
    cols = list(rows[0])
    lines = [",".join(cols)] + [",".join(r[c] if c == "token" else ("" if np.isnan(r[c]) else repr(r[c]))
                                         for c in cols) for r in rows]
    return write_text_atomic(path, "\n".join(lines) + "\n")


def _score_all(store, cache_dir, version, plannable, planned, failures, invalid_reason, config, executor, progress,
               cand_path, out_dir, paths) -> dict[str, dict[str, float]]:
    """Score every planned scene (tasks by log); returns token -> column values of the valid ones."""
    by_log: dict[str, list[SceneTrajectories]] = {}
    for t in plannable:
        if t not in planned:
            continue
        path, _ = store.index[t]
        poses, dt = planned[t]
        by_log.setdefault(path.name[: -len(SCENES_SUFFIX)], []).append(SceneTrajectories(t, (SELECTED,), poses[None], dt))
    with_cands = str(cand_path) if (config.score_candidates and cand_path is not None) else None
    if executor.kind == "process" and len(planned) < MIN_SCENES_PER_WORKER * executor.n_workers:
        executor = ExecutorConfig(kind="serial")  # starting worker processes costs more than this little work
    tasks = [ScoreTask(str(cache_dir), version, name, tuple(items), with_cands) for name, items in by_log.items()]
    columns: dict[str, dict[str, float]] = {}
    cand_scores: dict[str, dict] = {}
    progress.start(sum(len(t.items) for t in tasks), "scoring")
    try:
        for task, outcome in run_tasks(score_log, tasks, executor):
            progress.advance(len(task.items))
            if isinstance(outcome, BaseException):  # the whole log failed (e.g. an unreadable shard)
                for it in task.items:
                    failures.append(Failure.from_exception(STAGE, it.token, outcome))
                    invalid_reason[it.token] = str(outcome)
                if config.fail_fast:
                    raise outcome
                continue
            rows, cands = outcome
            cand_scores.update(cands)
            for token, value in rows:
                if isinstance(value, Failure):
                    failures.append(value)
                    if value.stage == STAGE:
                        invalid_reason[token] = value.reason
                        columns.pop(token, None)
                    if config.fail_fast:
                        raise DataFormatError(f"scene {token}: {value.reason}", fix="run without --fail-fast")
                else:
                    columns[token] = {k: float(v[0]) for k, v in value.items()}
    finally:
        progress.stop()
    if with_cands is not None:
        paths["candidate_scores"] = write_candidate_scores(out_dir / CANDIDATE_SCORES, cand_scores, plannable)
    return columns


def _scene_scores(version: str, tokens: Sequence[str], columns: dict[str, dict[str, float]]) -> SceneScores:
    cols = CSV_COLUMNS[version]
    valid = np.array([t in columns for t in tokens], dtype=bool)
    values = {c: np.array([columns[t].get(c, np.nan) if t in columns else np.nan for t in tokens], dtype=np.float64)
              for c in cols}
    return SceneScores(version, np.asarray(tokens, dtype=object), valid, values)


def _write_trajectories(path: Path, tokens: Sequence[str], planned: dict[str, tuple[np.ndarray, float]]) -> Path:
    table = pa.table({"token": pa.array(list(tokens), pa.string()),
                      "candidate": pa.array([SELECTED] * len(tokens), pa.string()),
                      "poses": pa.array([planned[t][0].tolist() for t in tokens], pa.list_(pa.list_(pa.float64(), 3))),
                      "interval_s": pa.array([planned[t][1] for t in tokens], pa.float64())})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return path


def _submission(path: Path, config: EvalConfig, planned, split: Split) -> Path:
    """v1: every scene; v2: original scenes first stage, the split's synthetic scenes second stage (as NAVSIM's
    run_create_submission_pickle splits them by the scene filter)."""
    synthetic = set(split.scene_filter.synthetic_scene_tokens or ())
    first = {t: v for t, v in planned.items() if t not in synthetic}
    second = {t: v for t, v in planned.items() if t in synthetic}
    return write_submission(path, config.submission, config.benchmark, first, second)
