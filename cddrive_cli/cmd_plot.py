"""`cddrive plot`: BEV plots of chosen scenes, the qualitative panels and sub-score bars of eval outputs."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from pipelines.core.config import layer_config
from pipelines.evaluate.figures import PANELS, PlotConfig, plot_runs

from .console import handle_errors, out

app = typer.Typer()


@app.command("plot")
@handle_errors
def plot_cmd(
    scores: List[Path] = typer.Option(..., "--scores", help="A `cddrive eval` output directory (repeatable)."),
    out_dir: Path = typer.Option(..., "--out", help="Where the PNGs go."),
    tokens: Optional[str] = typer.Option(None, "--tokens", help="Tokens (comma separated), or worst:N, best:N, "
                                                                "random:N by the first run's score [worst:4]."),
    panel: Optional[List[str]] = typer.Option(None, "--panel", help=f"Any of {', '.join(PANELS)} (repeatable) "
                                                                    "[bev, bars]; hatna: --scores WITH --scores WITHOUT."),
    label: Optional[List[str]] = typer.Option(None, "--label", help="Row label per --scores [the agent name]."),
    cache_dir: Optional[Path] = typer.Option(None, "--cache-dir", help="Metric cache [the one the eval used]."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of random:N [0]."),
) -> None:
    """Draw the chosen scenes (map, agents, vocabulary, refined candidates by predicted score, selected, human)."""
    cfg = layer_config(PlotConfig, {"tokens": tokens, "panels": tuple(panel) if panel else None, "seed": seed})
    for path in plot_runs(scores, out_dir, cfg, labels=label, cache_dir=cache_dir):
        out.print(str(path))
