"""Presets of `cddrive train --preset NAME`: starting points that a TOML file and flags refine.

paper           the paper's model (TransFuser ResNet-34 + camera, K = 256, d 256, 2-stage cascade, HATNA,
                unified 512 candidates) and schedule (30 epochs, 5 warm-up, AdamW 1e-4 / 0.01, global batch
                128): for GPUs (about 65.3M parameters, 127 GMAC per sample; benchmarks/bench_model.py).
synth-small     the same architecture at CPU size for the synthetic world (ResNet-34 depths at width 16,
                LiDAR-only by default since the demo world has no images, a 4 x 4 BEV token grid, d 64,
                LiDAR at 0.5 m, the scorer trained on 16 + 16 candidates per scene): a full run on the demo world in about
                half an hour on 2 cores (README, "cddrive train").
transfuser      NAVSIM's TransFuser agent at paper size (the paper preset's perception, camera + LiDAR, an MLP
                trajectory head on the ego query, L1 + agent + BEV losses; NAVSIM's schedule: Adam lr 1e-4 without
                a schedule, batch 64, 100 epochs).
transfuser-small  the same at CPU size (synth-small's perception, reading the front cameras at 1/4
                resolution, 64 x 256): the CPU benchmark's TransFuser row and the perception CdDrive's CPU
                recipe starts from (`--init-perception`).
ego-status-mlp  NAVSIM's ego-status MLP baseline (8 -> 512 x 3 -> 24, L1, Adam lr 1e-4 in NAVSIM; AdamW
                with weight decay 0 here), needed by `cddrive eval` as a baseline.
"""
from __future__ import annotations

from typing import Any

from ..core.errors import ConfigError

#: synth-small's perception at CPU size (shared by every CPU preset, so their perceptions are interchangeable)
CPU_PERCEPTION: dict[str, Any] = {
    "resnet_width": 16, "lidar_scale": 2, "camera_scale": 4, "img_anchors": [2, 8], "gpt_heads": 4, "bev_grid": 4,
    "d_model": 64, "n_heads": 4, "d_ffn": 256, "tf_layers": 2, "fpn_channels": 32, "gpt_dropout": 0.0,
    "bev_semantic_stride": 4,
}

PRESETS: dict[str, dict[str, Any]] = {
    "paper": {"preset": "paper", "model": {}},
    "synth-small": {
        "preset": "synth-small",
        "epochs": 10, "warmup_epochs": 1.0, "batch_size": 16, "lr": 5e-4, "num_workers": 1,
        "val_max_scenes": 128,
        "model": {
            **CPU_PERCEPTION, "use_camera": False, "wm_ffn": 128, "score_hidden": 64, "scorer_train_vocab": 16,
            "scorer_train_refined": 16, "refiner_dropout": 0.0, "wm_dropout": 0.0,
        },
    },
    "transfuser": {
        "preset": "transfuser", "epochs": 100, "warmup_epochs": 0.0, "batch_size": 64, "lr": 1e-4, "min_lr": 1e-4,
        "weight_decay": 0.0, "grad_clip_norm": 0.0, "model": {"kind": "transfuser"},
    },
    "transfuser-small": {
        "preset": "transfuser-small", "epochs": 10, "warmup_epochs": 0.5, "batch_size": 16, "lr": 5e-4,
        "num_workers": 1, "val_max_scenes": 256,
        "model": {**CPU_PERCEPTION, "kind": "transfuser", "use_camera": True},
    },
    "cddrive-cpu": {
        "preset": "cddrive-cpu", "epochs": 20, "warmup_epochs": 1.0, "batch_size": 64, "lr": 2e-3, "num_workers": 1,
        "val_max_scenes": 256, "freeze_perception": True,
        "model": {
            **CPU_PERCEPTION, "use_camera": True, "wm_ffn": 128, "score_hidden": 64, "scorer_train_vocab": 16,
            "scorer_train_refined": 16, "train_anchors": 32, "refiner_dropout": 0.0, "wm_dropout": 0.0,
            "anchor_pose_encoding": True, "refiner_status_key": True, "refiner_ffn_residual": True,
        },
    },
    "ego-status-mlp": {
        "preset": "ego-status-mlp", "epochs": 100, "warmup_epochs": 0.0, "batch_size": 64, "lr": 1e-4,
        "weight_decay": 0.0, "grad_clip_norm": 0.0, "model": {"kind": "ego_status_mlp"},
    },
}


def preset(name: str) -> dict[str, Any]:
    """The override dict of a preset. Raises ConfigError for an unknown name."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}", expected=f"one of {sorted(PRESETS)}",
                          fix=f"pass --preset {' | '.join(PRESETS)}")
    return PRESETS[name]
