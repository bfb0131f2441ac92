"""Scoring workers of `cddrive eval` (one task per log), in a module free of torch so pool workers start fast.

Each task scores the selected trajectories of one log's scenes in time order through
`pipelines.pdm.stages.score_in_order` (the scoring path `cddrive score` uses: v2 EC between consecutive scenes)
and, when asked, every candidate of those scenes (no EC) from candidates.parquet.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipelines.core.atomic import atomic_path
from pipelines.core.errors import CddriveError
from pipelines.core.failures import Failure
from pipelines.pdm.stages import SceneTrajectories, score_in_order, subscore_columns
from pipelines.pdm.store import MetricCacheStore

STAGE = "eval"
CANDIDATE_STAGE = "eval-candidates"


@dataclass(frozen=True)
class ScoreTask:
    """cache_dir / version: the metric cache; log: the log's name; items: its scenes in time order;
    candidates_path: candidates.parquet to score every candidate from (None: selected only)."""

    cache_dir: str
    version: str
    log: str
    items: tuple[SceneTrajectories, ...]
    candidates_path: str | None = None


def score_log(task: ScoreTask) -> tuple[list[tuple[str, dict[str, np.ndarray] | Failure]], dict[str, dict]]:
    """Worker: score one log's selected trajectories (and candidates).

    Returns:
        ([(token, name -> (1,) sub-scores, or the scene's Failure)], {token: candidate sub-score columns}).
    """
    from pipelines.pdm.config import get_config
    from pipelines.pdm.scorer import score_trajectories
    store = MetricCacheStore(task.cache_dir, task.version)
    pdm_cfg = get_config(task.version)
    rows: list[tuple[str, dict[str, np.ndarray] | Failure]] = []
    for item, outcome in score_in_order(store, task.items, pdm_cfg):
        rows.append((item.token, Failure.from_exception(STAGE, item.token, outcome)
                     if isinstance(outcome, CddriveError) else outcome))
    cand_rows: dict[str, dict] = {}
    if task.candidates_path is not None:
        tokens = [it.token for it in task.items]
        table = pq.read_table(task.candidates_path, columns=["token", "candidate", "poses"],
                              filters=[("token", "in", tokens)])
        toks = np.asarray(table.column("token").to_pylist(), dtype=object)
        poses = table.column("poses").to_pylist()
        cand = table.column("candidate").to_numpy()
        interval = {it.token: it.interval_s for it in task.items}
        for t in tokens:
            sel = np.flatnonzero(toks == t)
            if not len(sel):
                continue
            try:
                sub = score_trajectories(store.load(t), np.asarray([poses[i] for i in sel]), interval[t], pdm_cfg)
                cand_rows[t] = {"candidate": cand[sel], **subscore_columns(sub)}
            except CddriveError as exc:
                rows.append((t, Failure.from_exception(CANDIDATE_STAGE, t, exc)))
    return rows, cand_rows


def write_candidate_scores(path: Path, per_token: dict[str, dict], order: Sequence[str]) -> Path:
    """candidate_scores.parquet: token, candidate, every real sub-score and the score, scenes in `order`."""
    cols: dict[str, list] = {"token": [], "candidate": []}
    for t in order:
        if t not in per_token:
            continue
        row = per_token[t]
        cols["token"].extend([t] * len(row["candidate"]))
        for k, v in row.items():
            cols.setdefault(k, []).extend(np.asarray(v).tolist())
    table = pa.table({k: pa.array(v, pa.string() if k == "token" else pa.int32() if k == "candidate" else None)
                      for k, v in cols.items()})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return path
