"""`cddrive synth`: generate the synthetic world (logs, maps, LiDAR, splits) under one data root."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from pipelines.core.config import layer_config, read_toml
from pipelines.core.executors import ExecutorConfig
from pipelines.core.failures import FailureBudget
from pipelines.synth.stage import SynthConfig, generate_world

from . import options as opt
from .console import RichProgress, err, exit_on_failures, handle_errors, out, print_failures, render_table

app = typer.Typer()


@app.command("synth")
@handle_errors(on_interrupt="finished logs are kept; rerun the same command to generate the rest")
def synth(
    out_root: Path = typer.Option(..., "--out", help="Data root to write (becomes OPENSCENE_DATA_ROOT; maps in <out>/maps)."),
    logs: Optional[int] = typer.Option(None, "--logs", help="Number of logs [default 20]."),
    frames_per_log: Optional[int] = typer.Option(None, "--frames-per-log", help="2 Hz frames per log [default 40]."),
    maps: Optional[int] = typer.Option(None, "--maps", help="Cities the logs are spread over, 1-4 [default 4]."),
    seed: Optional[int] = typer.Option(None, "--seed", help="World seed [default 0]."),
    lidar: Optional[bool] = typer.Option(None, "--lidar/--no-lidar", help="Write LiDAR sweeps [default on]."),
    workers: int = typer.Option(0, "--workers", help="Worker processes (0 = one per core)."),
    config: Optional[Path] = typer.Option(None, "--config", help="TOML file; its [synth] table (or top level) sets SynthConfig."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing synthetic world under --out "
                                                              "(without it, an interrupted run of the same config "
                                                              "resumes)."),
    max_failures: str = opt.MAX_FAILURES,
) -> None:
    """Generate logs, maps, LiDAR sweeps and synth_train/synth_test splits in NAVSIM's formats."""
    budget = FailureBudget.parse(max_failures)
    toml = read_toml(config) if config is not None else None
    if toml is not None and "synth" in toml:
        toml = toml["synth"]
    cfg = layer_config(SynthConfig, toml, {"logs": logs, "frames_per_log": frames_per_log, "maps": maps,
                                            "seed": seed, "lidar": lidar})
    summary = generate_world(cfg, out_root, ExecutorConfig(workers=workers), RichProgress("logs"), overwrite=overwrite,
                             resume=not overwrite)
    c = summary["counts"]
    render_table("synthetic world", ["item", "value"], [
        ["root", summary["root"]], ["maps root", summary["maps_root"]], ["logs", c["logs"]],
        ["frames", c["frames"]], ["lidar points", c["points"]], ["train / test logs", f"{c['train_logs']} / {c['test_logs']}"],
        ["commands L/S/R/U", " / ".join(map(str, c["commands_left_straight_right_unknown"]))],
        ["failed logs", c["failed"]], ["resumed logs", summary["resumed_logs"]]])
    err.print(summary["note"])
    print_failures(summary["failures"], Path(summary["root"]) / "failures.parquet")
    out.print(f"export OPENSCENE_DATA_ROOT={summary['root']} NUPLAN_MAPS_ROOT={summary['maps_root']}")
    exit_on_failures(len(summary["failures"]), c["logs"] + len(summary["failures"]), budget, "logs")
