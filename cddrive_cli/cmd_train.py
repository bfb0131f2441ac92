"""`cddrive train`: train the CdDrive planner (or the ego-status MLP) from a feature store (pipelines.train)."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from pipelines.core.config import read_toml
from pipelines.core.errors import ConfigError
from pipelines.train.config import resolve_train_config, split_paths
from pipelines.train.data import load_feature_data
from pipelines.train.loop import train
from pipelines.train.presets import preset as preset_overrides
from pipelines.train.toy import toy_data

from .console import err, handle_errors, out, render_table

app = typer.Typer()


class RichTrainProgress:
    """The training bar on stderr: steps, loss, lr, samples/s, elapsed and ETA."""

    def __init__(self) -> None:
        self._bar: Progress | None = None
        self._task = None

    def start(self, total: int | None, description: str) -> None:
        self._bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                             TextColumn("ep {task.fields[epoch]} loss {task.fields[loss]} lr {task.fields[lr]} "
                                        "{task.fields[sps]} samples/s"),
                             TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(), console=err)
        self._bar.start()
        self._task = self._bar.add_task(description, total=total, epoch="-", loss="-", lr="-", sps="-")

    def advance(self, n: int = 1) -> None:
        if self._bar is not None:
            self._bar.advance(self._task, n)

    def update(self, **fields: Any) -> None:
        if self._bar is not None:
            self._bar.update(self._task, epoch=fields.get("epoch", "-"), loss=f"{fields.get('loss', 0):.4f}",
                             lr=f"{fields.get('lr', 0):.2e}", sps=f"{fields.get('samples_per_s', 0):.1f}")

    def stop(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None


def _vocabulary(features: Path | None, vocab: Path | None):
    """The store's vocabulary poses: --vocab, else the file its manifest names (read through vocab.vocabulary)."""
    if features is None:
        return None
    from pipelines.core.manifest import read_manifest
    from vocab.vocabulary import load_vocabulary
    if vocab is None:
        named = read_manifest(features).inputs.get("vocab")
        if not named:
            return None
        vocab = Path(named)
    return load_vocabulary(vocab).poses


@app.command("train")
@handle_errors
def train_cmd(
    out_dir: Optional[Path] = typer.Option(None, "--out", help="Run directory (last.pt, config.json, metrics.*, "
                                                               "loss_curves.png) [the TOML's [train] out]."),
    features: Optional[Path] = typer.Option(None, "--features", help="Training feature store (`cddrive cache-features`)."),
    val_features: Optional[Path] = typer.Option(None, "--val-features", help="Validation feature store (held-out split)."),
    vocab: Optional[Path] = typer.Option(None, "--vocab", help="Vocabulary .npy of the store [the one its manifest names]."),
    preset: Optional[str] = typer.Option(None, "--preset", help="paper | synth-small | cddrive-cpu | transfuser | transfuser-small | "
                                                             "ego-status-mlp [the TOML's, else paper]."),
    config: Optional[Path] = typer.Option(None, "--config", help="TOML file; its [train] section (and [train.model]) override the preset."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its last.pt."),
    device: Optional[str] = typer.Option(None, "--device", help="auto | cpu | cuda [auto]."),
    epochs: Optional[int] = typer.Option(None, "--epochs", help="Epochs [preset]."),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", help="Global batch size over all processes [preset]."),
    lr: Optional[float] = typer.Option(None, "--lr", help="Peak learning rate [preset]."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of data order, noise and initialisation [0]."),
    workers: Optional[int] = typer.Option(None, "--workers", help="DataLoader workers per process [preset]."),
    sim_targets: Optional[str] = typer.Option(None, "--sim-targets", help="vocab | vocab+refined (online PDM targets)."),
    metric_cache: Optional[Path] = typer.Option(None, "--metric-cache", help="Metric cache for --sim-targets vocab+refined."),
    online_workers: Optional[int] = typer.Option(None, "--online-workers", help="Scorer processes for online targets (0 = one per core)."),
    image_weights: Optional[Path] = typer.Option(None, "--image-weights", help="ImageNet ResNet-34 state dict (torchvision or timm names)."),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", help="Stop after this many steps (smoke runs)."),
    init_perception: Optional[Path] = typer.Option(None, "--init-perception", help="A trained run (directory or "
                                                   ".pt, e.g. --preset transfuser-small) whose perception trunk "
                                                   "initialises this model's."),
    freeze_perception: Optional[bool] = typer.Option(None, "--freeze-perception/--train-perception",
                                                     help="Freeze the initialised trunk (computed once per scene "
                                                          "and cached) or keep training it [preset]."),
    toy_scenes: Optional[int] = typer.Option(None, "--toy-scenes", help="Train on N scenes of the built-in toy task instead of a store (smoke test)."),
) -> None:
    """Train a planner; checkpoints every epoch (atomic), Ctrl-C writes a resumable one."""
    files, toml = split_paths(read_toml(config).get("train", {}) if config else {})
    out_dir = out_dir or (Path(files["out"]) if "out" in files else None)
    if out_dir is None:
        raise ConfigError("no run directory given", fix="pass --out DIR (or set [train] out in the --config file)")
    features = features or (Path(files["features"]) if "features" in files else None)
    val_features = val_features or (Path(files["val_features"]) if "val_features" in files else None)
    vocab = vocab or (Path(files["vocab"]) if "vocab" in files else None)
    name = preset or toml.get("preset") or "paper"
    cli = {"device": device, "epochs": epochs, "batch_size": batch_size, "lr": lr, "seed": seed, "num_workers": workers,
           "sim_targets": sim_targets, "metric_cache": str(metric_cache) if metric_cache else None,
           "online_workers": online_workers, "image_weights": str(image_weights) if image_weights else None,
           "max_steps": max_steps, "init_perception": str(init_perception) if init_perception else None,
           "freeze_perception": freeze_perception}
    cfg = resolve_train_config(preset_overrides(name), {k: v for k, v in toml.items() if k != "preset"}, cli,
                               {"preset": name})
    if toy_scenes:
        data = toy_data(toy_scenes, max(1, toy_scenes // 4), k=cfg.model.vocab_size if cfg.model.vocab_size <= 64 else 16,
                        seed=cfg.seed, camera=cfg.model.use_camera)
    else:
        data = load_feature_data(features, val_features, _vocabulary(features, vocab),
                                 cameras=None if cfg.model.use_camera and cfg.model.kind != "ego_status_mlp" else False)
    result = train(cfg, data, out_dir, resume=resume, progress=RichTrainProgress())
    if result.interrupted:
        err.print(f"[yellow]stopped[/] at step {result.steps}; resume with: cddrive train --out {out_dir} --resume "
                  f"(and the same flags)")
    rows = [(k, v) for k, v in result.last_validation.items() if v is not None]
    if rows:
        render_table(f"validation after {result.steps} steps", ["metric", "value"], rows,
                     csv_path=out_dir / "validation.csv", markdown_path=out_dir / "validation.md")
    out.print(f"{result.steps} steps, {result.samples_per_s:.1f} samples/s (training steps only)")
    out.print(f"checkpoint: {result.checkpoint}")
    out.print(f"metrics: {out_dir / 'metrics.jsonl'}, {out_dir / 'metrics.csv'}, {out_dir / 'loss_curves.png'}")
