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
    cameras: Optional[str] = typer.Option(None, "--cameras", help="Camera images to render: none, front (CAM_L0, CAM_F0, CAM_R0) or all (the 8) [default front]."),
    camera_frames: Optional[str] = typer.Option(None, "--camera-frames", help="Frames that get images: history (every frame a scene reads sensors of: all but a log's last 10) or all [default history]."),
    nav_splits: Optional[bool] = typer.Option(None, "--nav-splits/--no-nav-splits", help="Also select synth_navtrain / synth_navtest as NAVSIM selected navtrain / navtest (v1 PDMS of every window) [default on]."),
    workers: int = typer.Option(0, "--workers", help="Worker processes (0 = one per core)."),
    config: Optional[Path] = typer.Option(None, "--config", help="TOML file; its [synth] table (or top level) sets SynthConfig."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing synthetic world under --out "
                                                              "(without it, an interrupted run of the same config "
                                                              "resumes)."),
    max_failures: str = opt.MAX_FAILURES,
) -> None:
    """Generate logs, maps, LiDAR sweeps, camera images and the splits in NAVSIM's formats."""
    budget = FailureBudget.parse(max_failures)
    toml = read_toml(config) if config is not None else None
    if toml is not None and "synth" in toml:
        toml = toml["synth"]
    cfg = layer_config(SynthConfig, toml, {"logs": logs, "frames_per_log": frames_per_log, "maps": maps,
                                            "seed": seed, "lidar": lidar, "cameras": cameras,
                                            "camera_frames": camera_frames, "nav_splits": nav_splits})
    summary = generate_world(cfg, out_root, ExecutorConfig(workers=workers), RichProgress("logs"), overwrite=overwrite,
                             resume=not overwrite)
    c = summary["counts"]
    render_table("synthetic world", ["item", "value"], [
        ["root", summary["root"]], ["maps root", summary["maps_root"]], ["logs", c["logs"]],
        ["frames", c["frames"]], ["lidar points", c["points"]], ["camera images", c["images"]], ["train / test logs", f"{c['train_logs']} / {c['test_logs']}"],
        ["scenes (4 + 10 frames, every frame)", c["scenes"]],
        ["synth_navtrain / synth_navtest scenes",
         f"{c['synth_navtrain_scenes']} / {c['synth_navtest_scenes']}" if "synth_navtrain_scenes" in c else "not selected"],
        ["commands L/S/R/U", " / ".join(map(str, c["commands_left_straight_right_unknown"]))],
        ["failed logs", c["failed"]], ["resumed logs", summary["resumed_logs"]]])
    root = Path(summary["root"])
    shares = c["situation_shares"]
    render_table("behaviour mix (share of scenes; a scene can be in several)", ["situation", "scenes", "share"],
                 [[s, round(v * c["scenes"]), f"{100 * v:.1f} %"] for s, v in shares.items()])
    out.print(f"behaviour mix written to {root / 'situations.csv'} (per scene: {root / 'scene_situations.parquet'})")
    err.print(summary["note"])
    print_failures(summary["failures"], root / "failures.parquet")
    out.print(f"export OPENSCENE_DATA_ROOT={summary['root']} NUPLAN_MAPS_ROOT={summary['maps_root']}")
    exit_on_failures(len(summary["failures"]), c["logs"] + len(summary["failures"]), budget, "logs",
                     failures=summary["failures"])
