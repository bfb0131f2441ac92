"""`cddrive eval`: run one agent on a split, score it as NAVSIM does, print and write the paper's table."""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Optional

import typer

from pipelines.core.config import layer_config, read_toml
from pipelines.core.executors import ExecutorConfig
from pipelines.evaluate.agents import AGENT_NAMES
from pipelines.evaluate.loop import EvalConfig, EvalResult, run_eval
from pipelines.evaluate.sources import AgentSpec, build_agent, open_feature_source
from pipelines.pdm.stages import MetricCacheStageConfig, default_cache_dir
from pipelines.scenes.filters import resolve_split
from pipelines.scenes.paths import DataPaths
from vocab.vocabulary import load_vocabulary

from . import options as opt
from .console import RichProgress, handle_errors, out, print_failures, print_metric_table

app = typer.Typer()


@app.command("eval")
@handle_errors
def eval_cmd(
    split: str = opt.SPLIT,
    out_dir: Path = typer.Option(..., "--out", help="Output directory (scores.csv, table.*, trajectories ...)."),
    agent: Optional[str] = typer.Option(None, "--agent", help=f"One of {', '.join(AGENT_NAMES)} [cddrive with "
                                                              "--checkpoint]."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="`cddrive train` checkpoint (last.pt)."),
    features: Optional[Path] = typer.Option(None, "--features", help="Feature store of the split "
                                                                     "(`cddrive cache-features`), for planners."),
    targets: Optional[Path] = typer.Option(None, "--targets", help="`cddrive cache-metrics` output of the split "
                                                                   "(vocab-oracle)."),
    vocab: Optional[Path] = typer.Option(None, "--vocab", help="Vocabulary .npy (vocab-oracle; checked against "
                                                               "a planner's)."),
    benchmark: Optional[str] = typer.Option(None, "--benchmark", help="v1 (PDMS) or v2 (EPDMS one-stage) [v2]."),
    cache_dir: Optional[Path] = typer.Option(None, "--cache-dir", help="Metric cache of the split [the one "
                                                                       "every command shares, under $CDDRIVE_CACHE_ROOT]."),
    name: Optional[str] = typer.Option(None, "--name", help="Row label in the table [the agent's name]."),
    device: Optional[str] = typer.Option(None, "--device", help="cpu, cuda, cuda:N or auto [cpu]."),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", help="Scenes per planner call [32]."),
    batched_forward: Optional[bool] = typer.Option(None, "--batched-forward",
                                                   help="Run the planner on a whole batch per forward: faster, but a "
                                                        "scene's plan then depends on its batch at float rounding "
                                                        "[one scene per forward, as under NAVSIM]."),
    candidate_set: Optional[str] = typer.Option(None, "--candidate-set", help="unified, vocab or refined [unified]."),
    decision: Optional[str] = typer.Option(None, "--decision", help="CdDrive's decision rule: sum_log, "
                                                                    "log_weighted_sum or linear [the checkpoint's]."),
    num_candidates: Optional[int] = typer.Option(None, "--num-candidates", help="Keep the candidates of this many "
                                                                                "anchors (seeded subset)."),
    score_candidates: Optional[bool] = typer.Option(None, "--score-candidates", help="Also score every candidate."),
    plan_only: Optional[bool] = typer.Option(None, "--plan-only", help="No scoring (leaderboard splits)."),
    submission: bool = typer.Option(False, "--submission", help="Write submission.pkl (team fields from "
                                                                "[eval.submission] of --config)."),
    bootstrap: Optional[int] = typer.Option(None, "--bootstrap", help="Bootstrap resamples (0 = none) [1000]."),
    allow_missing_features: Optional[bool] = typer.Option(None, "--allow-missing-features",
                                                          help="Scenes without features become invalid rows."),
    fail_fast: Optional[bool] = typer.Option(None, "--fail-fast", help="Stop at the first failed scene."),
    data_root: Optional[Path] = opt.DATA_ROOT,
    maps_root: Optional[Path] = opt.MAPS_ROOT,
    splits_dir: Optional[Path] = opt.SPLITS_DIR,
    scene_filter: Optional[Path] = opt.SCENE_FILTER,
    data_split: Optional[str] = opt.DATA_SPLIT,
    executor: str = opt.EXECUTOR,
    workers: int = opt.WORKERS,
    ray_address: Optional[str] = opt.RAY_ADDRESS,
    ray_max_retries: int = opt.RAY_MAX_RETRIES,
    config: Optional[Path] = typer.Option(None, "--config", help="TOML file; its [eval] section (and [eval.agent], "
                                                                 "[eval.bootstrap], [eval.submission]) sets defaults."),
) -> None:
    """Plan every scene, score it (v1 PDMS / v2 EPDMS), print the table with its 95% intervals."""
    section = dict(read_toml(config).get("eval", {})) if config else {}
    agent_toml = section.pop("agent", {})
    if not submission:
        section.pop("submission", None)
    elif "submission" not in section:
        section["submission"] = {}
    cfg = layer_config(EvalConfig, section, {"benchmark": benchmark, "batch_size": batch_size,
                                             "score_candidates": score_candidates, "plan_only": plan_only,
                                             "allow_missing_features": allow_missing_features, "fail_fast": fail_fast})
    if bootstrap is not None:
        cfg = dataclasses.replace(cfg, bootstrap=dataclasses.replace(cfg.bootstrap, resamples=bootstrap))
    spec = layer_config(AgentSpec, agent_toml, {"agent": agent, "checkpoint": None if checkpoint is None else str(checkpoint),
                                                "targets": None if targets is None else str(targets), "device": device,
                                                "candidate_set": candidate_set, "num_candidates": num_candidates,
                                                "name": name, "batched_forward": batched_forward,
                                                "decision": decision})
    paths = DataPaths.resolve(data_root, maps_root, splits_dir)
    resolved = resolve_split(split, paths.data_root, paths.splits_dir, scene_filter_path=scene_filter,
                             data_split=data_split)
    vocabulary = load_vocabulary(vocab).poses if vocab is not None else None
    store = open_feature_source(features) if features is not None else None
    the_agent = build_agent(spec, cfg.benchmark, vocabulary=vocabulary, features=store)
    cache_dir = cache_dir or default_cache_dir(resolved, paths.maps_root, MetricCacheStageConfig(cfg.benchmark))
    result = run_eval(resolved, paths.maps_root, cache_dir, out_dir, the_agent, cfg, features=store,
                      executor=ExecutorConfig(kind=executor, workers=workers, ray_address=ray_address,
                                              max_retries=ray_max_retries),
                      progress=RichProgress(unit="scenes"),
                      inputs={"checkpoint": spec.checkpoint, "features": None if features is None else str(features),
                              "targets": spec.targets, "vocab": None if vocab is None else str(vocab)})
    render_result(result)


def render_result(result: EvalResult) -> None:
    """Print an eval run's table, invalid scenes, failures, timing and output paths (shared with ablate)."""
    if result.table is not None:
        print_metric_table(result.table, full_table=result.paths.get("table_md"))
    print_failures(result.failures, result.paths.get("failures"))
    per_plan = result.plan_s / max(result.n_planned, 1)
    per_score = result.score_s / max(result.n_planned, 1)
    out.print(f"{result.n_planned} of {result.n_scenes} scenes planned; {per_plan * 1e3:.1f} ms/scene planning, "
              f"{per_score * 1e3:.1f} ms/scene scoring; total {result.elapsed_s:.1f} s")
    for key in ("scores", "table_md", "trajectories", "candidates", "submission"):
        if key in result.paths:
            out.print(f"{key}: {result.paths[key]}")
