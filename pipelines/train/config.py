"""`cddrive train` configuration: one frozen dataclass (schedule, devices, data, logging) holding the model's.

Layering: a preset (presets.py: paper, synth-small, ego-status-mlp), then the TOML file's [train] section
(its [train.model] table overrides model fields one by one), then explicit CLI flags.
Paper values [paper]: AdamW lr 1e-4, weight decay 0.01, 30 epochs, 5 warm-up epochs then cosine annealing
(stepped per step, D14), global batch 128 over 8 GPUs.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

from ..core.config import layer_config
from ..core.errors import ConfigError
from ..planner.config import PlannerConfig

SIM_TARGETS = ("vocab", "vocab+refined")
DEVICES = ("auto", "cpu", "cuda")
PRECISIONS = ("auto", "fp32", "bf16")


@dataclass(frozen=True)
class TrainConfig:
    """Attributes:
        preset: the preset the config started from (recorded; the fields below are what counts).
        model: the network (PlannerConfig).
        epochs, batch_size (global, over all processes), lr, weight_decay, warmup_epochs, min_lr: the
            schedule (linear warm-up from 0 over warmup_epochs, then cosine to min_lr, per optimiser step).
        grad_clip_norm: max global gradient norm (0 = off).
        seed: everything random (data order per epoch, noise, dropout) derives from it; CPU runs repeat
            bit for bit.
        device: auto (CUDA when present) | cpu | cuda; precision: auto (bf16 autocast on CUDA, fp32 on
            CPU) | fp32 | bf16.
        num_workers: DataLoader worker processes per training process.
        sim_targets: "vocab" (WoTE, D7) or "vocab+refined" (online PDM targets of the refined candidates
            from the metric cache, scored by `online_workers` CPU processes while the model steps).
        metric_cache: the metric-cache directory for online targets (None: from the feature store's manifest).
        online_workers: scorer processes (0 = one per core).
        val_every_epochs: validation frequency; val_max_scenes: cap on validation scenes (None = all).
        log_every_steps: metrics.jsonl / progress refresh period.
        plot_every_epochs: redraw loss_curves.png every so many epochs (0: only when the run ends, < 0: never).
        keep_epoch_checkpoints: also keep epoch-NNNN.pt next to last.pt.
        max_steps: stop after this many optimiser steps (None = the whole schedule), e.g. for smoke tests.
        image_weights: an ImageNet ResNet-34 state dict (torchvision / timm names) for the image branch.
        torch_threads: intra-op threads per process (0 = torch's default).
        init_perception: a `cddrive train` run (directory or .pt) whose perception trunk initialises this
            model's (a TransFuser run: its ego query was trained to carry the ego's future); its trunk sizes,
            vocabulary and training store must be this run's.
        freeze_perception: the trunk does not learn (CdDrive only; needs init_perception). With
            cache_perception its outputs are computed once per training scene (perception_cache.py) under
            perception_cache (None: `<training store>/perception/`), keyed by the trunk's weights and the store.
    """

    preset: str = "paper"
    model: PlannerConfig = field(default_factory=PlannerConfig)
    epochs: int = 30
    batch_size: int = 128
    lr: float = 1e-4
    weight_decay: float = 0.01
    warmup_epochs: float = 5.0
    min_lr: float = 0.0
    grad_clip_norm: float = 5.0
    seed: int = 0
    device: str = "auto"
    precision: str = "auto"
    num_workers: int = 2
    sim_targets: str = "vocab"
    metric_cache: str | None = None
    online_workers: int = 0
    val_every_epochs: int = 1
    val_max_scenes: int | None = None
    log_every_steps: int = 10
    plot_every_epochs: int = 1
    keep_epoch_checkpoints: bool = False
    max_steps: int | None = None
    image_weights: str | None = None
    torch_threads: int = 0
    init_perception: str | None = None
    freeze_perception: bool = False
    cache_perception: bool = True
    perception_cache: str | None = None

    def __post_init__(self) -> None:
        for name, allowed in (("sim_targets", SIM_TARGETS), ("device", DEVICES), ("precision", PRECISIONS)):
            if getattr(self, name) not in allowed:
                raise ConfigError(f"train.{name} = {getattr(self, name)!r}", expected=f"one of {allowed}")
        for name in ("epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"train.{name} = {getattr(self, name)}", expected=">= 1")
        if self.lr <= 0 or self.warmup_epochs < 0 or self.warmup_epochs > self.epochs:
            raise ConfigError(f"train.lr = {self.lr}, warmup_epochs = {self.warmup_epochs}",
                              expected="lr > 0 and 0 <= warmup_epochs <= epochs")
        if self.freeze_perception and (self.model.kind != "cddrive" or not self.init_perception):
            raise ConfigError("freeze_perception without a trained trunk to freeze",
                              expected="a CdDrive model with init_perception = a trained run",
                              fix="pass --init-perception RUN (e.g. a `--preset transfuser-small` run), or drop "
                                  "--freeze-perception")
        if self.sim_targets == "vocab+refined" and self.model.kind != "cddrive":
            raise ConfigError("sim_targets = 'vocab+refined' needs the CdDrive model", fix="use sim_targets = 'vocab'")


#: keys of a train TOML's [train] section that name the run's files rather than what is learned (the flags
#: --out, --features, --val-features, --vocab win over them); `cddrive ablate` writes them per run
PATH_KEYS = ("out", "features", "val_features", "vocab")


def split_paths(section: Mapping[str, Any]) -> tuple[dict[str, str], dict[str, Any]]:
    """A [train] section -> (its PATH_KEYS, everything else: the TrainConfig layer)."""
    section = {k.replace("-", "_"): v for k, v in section.items()}
    return ({k: str(v) for k, v in section.items() if k in PATH_KEYS},
            {k: v for k, v in section.items() if k not in PATH_KEYS})


def deep_merge(base: Mapping[str, Any], over: Mapping[str, Any] | None) -> dict[str, Any]:
    """A copy of `base` with `over` merged in (nested mappings merged key by key; None values skipped)."""
    out = dict(base)
    for key, value in (over or {}).items():
        key = key.replace("-", "_")
        if value is None:
            continue
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def resolve_train_config(preset: Mapping[str, Any], *layers: Mapping[str, Any] | None) -> TrainConfig:
    """preset, then TOML [train], then CLI overrides (nested `model` tables merge field by field)."""
    merged: dict[str, Any] = dict(preset)
    for layer in layers:
        merged = deep_merge(merged, layer)
    return layer_config(TrainConfig, merged)
