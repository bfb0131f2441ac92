"""`cddrive build-vocab`: K-means trajectory vocabulary + coverage report (vocab.build)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from pipelines.core.config import layer_config, read_toml
from vocab.build import BuildVocabConfig, run_build_vocab, run_evaluate_vocab

from .console import RichProgress, handle_errors, out, print_path, render_table

app = typer.Typer()


@app.command("build-vocab")
@handle_errors(on_interrupt="nothing was written (the files are written at the end); rerun to start again")
def build_vocab(
    trajectories: Path = typer.Option(..., "--trajectories", help="Output of `cddrive extract` (file or directory)."),
    out_dir: Path = typer.Option(..., "--out", help="Output directory (vocabulary.npy/.json, coverage.csv, PNG)."),
    k: Optional[int] = typer.Option(None, "--k", help="Vocabulary size K [256]."),
    algorithm: Optional[str] = typer.Option(None, "--algorithm", help="minibatch (WoTE, default) or full."),
    seed: Optional[int] = typer.Option(None, "--seed", help="K-means random_state [0]."),
    n_init: Optional[int] = typer.Option(None, "--n-init", help="k-means++ restarts [sklearn 'auto']."),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", help="Mini-batch size [1000]."),
    max_iter: Optional[int] = typer.Option(None, "--max-iter", help="Iteration cap [sklearn default]."),
    heading_weight: Optional[float] = typer.Option(None, "--heading-weight",
                                                   help="Weight of heading (rad) vs x, y (m) [1.0, as WoTE]."),
    png: Optional[bool] = typer.Option(None, "--png/--no-png", help="Draw vocabulary.png."),
    evaluate: Optional[Path] = typer.Option(None, "--evaluate",
                                            help="Skip clustering; report the coverage of this .npy vocabulary."),
    config: Optional[Path] = typer.Option(None, "--config", help="TOML file; its [build_vocab] section sets defaults."),
) -> None:
    """Cluster the expert trajectories into K entries (K, 8, 3) and print their coverage."""
    toml = read_toml(config).get("build_vocab", {}) if config else {}
    cfg = layer_config(BuildVocabConfig, toml, {"k": k, "algorithm": algorithm, "seed": seed, "n_init": n_init,
                                                "batch_size": batch_size, "max_iter": max_iter,
                                                "heading_weight": heading_weight, "draw_png": png})
    if evaluate is not None:
        result = run_evaluate_vocab(trajectories, evaluate, out_dir, draw_png=cfg.draw_png)
    else:
        result = run_build_vocab(trajectories, out_dir, cfg, progress=RichProgress(unit="steps"))
    render_build_vocab(result, cfg)


def render_build_vocab(result, cfg: BuildVocabConfig) -> None:
    """Print the coverage tables and output paths of a build-vocab run (shared with `cddrive pipeline`)."""
    head = f"K={result.vocabulary.K} entries, {result.n_trajectories} expert trajectories"
    f3 = lambda v: f"{v:.3f}"  # noqa: E731
    render_table(f"min-ADE to the nearest entry (m), {head}", ["group", "n", "mean", "p50", "p90", "p99", "entries"],
                 [(r.group, r.count, f3(r.min_ade_mean_m), f3(r.min_ade_p50_m), f3(r.min_ade_p90_m),
                   f3(r.min_ade_p99_m), r.entries_used) for r in result.coverage])
    render_table("FDE of the ADE-nearest entry (m)", ["group", "n", "mean", "p50", "p90", "p99"],
                 [(r.group, r.count, f3(r.min_fde_mean_m), f3(r.min_fde_p50_m), f3(r.min_fde_p90_m),
                   f3(r.min_fde_p99_m)) for r in result.coverage])
    if result.inertia is not None:
        out.print(f"k-means ({cfg.algorithm}, seed {cfg.seed}, heading weight {cfg.heading_weight}): "
                  f"inertia {result.inertia:.6g}, fit {result.fit_s:.2f} s, total {result.elapsed_s:.2f} s")
    print_path("vocabulary", result.vocabulary_path)
    print_path("coverage", result.coverage_path)
    print_path("drawing", result.png_path)
