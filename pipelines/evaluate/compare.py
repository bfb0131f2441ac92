"""Evaluating agents side by side, each once: what `cddrive pipeline` and `cddrive ablate` run.

`evaluate_once` is one `cddrive eval` (an AgentSpec on a split) into its own directory, skipped when that
directory holds a finished evaluation of the same spec, checkpoint file (size, mtime), features, config
and split (`pipelines.core.manifest.run_once`). `compare_agents` evaluates several specs that way and
puts them in one table in the paper's layout, every cell with its bootstrap interval and the paired
difference of each row's headline score against the first row.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from pipelines.core.config import config_to_dict
from pipelines.core.executors import ExecutorConfig
from pipelines.core.manifest import content_key, run_once
from pipelines.core.progress import NullProgress, Progress
from pipelines.pdm.stages import vocabulary_hash
from pipelines.scenes.filters import Split

from .agents import PLANNER_AGENTS
from .loop import EvalConfig, run_eval
from .results import read_scores_csv
from .sources import AgentSpec, FeatureSource, build_agent
from .tables import Table, metric_table, write_table

EVAL_DONE = "eval.done.json"


def _stamp(path: str | None) -> tuple[int, int] | None:
    p = None if path is None else Path(path)
    if p is not None and p.is_dir():
        p = p / "last.pt"
    return None if p is None or not p.is_file() else (p.stat().st_size, p.stat().st_mtime_ns)


def evaluate_once(spec: AgentSpec, split: Split, maps_root: str | Path | None, cache_dir: str | Path,
                  out_dir: str | Path, config: EvalConfig, *, features: Callable[[], FeatureSource] | None = None,
                  features_path: str | None = None, vocabulary: np.ndarray | None = None, planner_loader=None,
                  executor: ExecutorConfig = ExecutorConfig(), progress: Progress = NullProgress(),
                  inputs: dict | None = None) -> bool:
    """`cddrive eval` of one spec into `out_dir` unless it is there already; returns whether it ran.

    Args:
        features: opens the feature store the agent reads (called only when the evaluation runs).
        features_path: that store's path (part of the reuse key).
        vocabulary: (K, n, 3) for vocab-oracle (and checked against a planner's when given).
        planner_loader: (checkpoint, device) -> planner (default: Planner.load).
    """
    key = content_key(dataclasses.asdict(spec), _stamp(spec.checkpoint), features_path, config_to_dict(config),
                      split.name, list(split.scene_filter.tokens or ()), str(cache_dir),
                      None if vocabulary is None else vocabulary_hash(vocabulary))

    def work(resume: bool) -> None:
        store = features() if features is not None else None
        agent = build_agent(spec, config.benchmark, vocabulary=vocabulary, features=store,
                            planner_loader=planner_loader)
        run_eval(split, maps_root, cache_dir, out_dir, agent, config, features=store, executor=executor,
                 progress=progress, inputs={"checkpoint": spec.checkpoint, "features": features_path, **(inputs or {})})

    return run_once(out_dir, key, work, marker=EVAL_DONE, info={"agent": spec.name or spec.kind})


@dataclass
class Comparison:
    """table: one row per agent (first row the reference of the paired differences); dirs: each agent's
    eval directory; evaluated / reused: the agents run now and those found finished; paths: table files."""

    table: Table
    dirs: dict[str, Path]
    evaluated: list[str]
    reused: list[str]
    paths: tuple[Path, Path, Path]


def compare_agents(specs: Sequence[AgentSpec], split: Split, maps_root: str | Path | None, cache_dir: str | Path,
                   out_dir: str | Path, config: EvalConfig, *, features: Callable[[], FeatureSource] | None = None,
                   features_path: str | None = None, vocabulary: np.ndarray | None = None, title: str | None = None,
                   executor: ExecutorConfig = ExecutorConfig(), progress: Progress = NullProgress()) -> Comparison:
    """Evaluate every spec (each once, into out_dir/<name>) and write their table (out_dir/table.*).

    The row label of a spec is its `name`, else its agent kind.
    """
    out_dir = Path(out_dir)
    dirs: dict[str, Path] = {}
    evaluated, reused = [], []
    for spec in specs:
        name = spec.name or spec.kind
        spec = dataclasses.replace(spec, name=name)
        d = out_dir / name
        planner = spec.kind in PLANNER_AGENTS
        ran = evaluate_once(spec, split, maps_root, cache_dir, d, config, features=features if planner else None,
                            features_path=features_path if planner else None, vocabulary=vocabulary,
                            executor=executor, progress=progress)
        (evaluated if ran else reused).append(name)
        dirs[name] = d
    score = "PDMS, NAVSIM v1" if config.benchmark == "v1" else "EPDMS, NAVSIM v2 one-stage"
    names = list(dirs)
    table = metric_table(title or f"Agents on {split.name} ({score})", ("Method",),
                         [((n,), [read_scores_csv(dirs[n])]) for n in names], config=config.bootstrap,
                         reference=(names[0],))
    return Comparison(table, dirs, evaluated, reused, write_table(table, out_dir / "table"))
