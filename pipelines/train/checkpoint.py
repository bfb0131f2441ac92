"""Training checkpoints: one torch file per save, written atomically (temp file + rename).

Content (a dict): format, model (state dict), optimizer, scheduler, rng (torch CPU / CUDA, numpy, python),
position (epoch, batch in epoch, global step), config (the resolved TrainConfig as a dict) and its hash,
the data provenance (manifest hashes, vocabulary hash, metric names, benchmark) and the vocabulary itself
(so `Planner.load` needs nothing else). A checkpoint of another config or vocabulary is refused on resume.
"""
from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..core.atomic import atomic_path
from ..core.errors import ManifestMismatchError
from ..planner.checkpoint import FORMAT, LAST, load_checkpoint  # noqa: F401  (reading lives with the Planner)


def rng_state() -> dict[str, Any]:
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write a checkpoint atomically: an interrupted save leaves the previous file intact."""
    payload = {"format": FORMAT, **payload}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return Path(path)


def check_resumable(ckpt: dict[str, Any], config_hash: str, vocab_hash: str, metric_names: tuple[str, ...]) -> None:
    """Refuse to continue a run with another config, vocabulary or target layout."""
    where = ckpt.get("path", "checkpoint")
    if ckpt["data"]["vocabulary"] != vocab_hash:
        raise ManifestMismatchError(f"{where} was trained with vocabulary {ckpt['data']['vocabulary']}",
                                    expected=f"vocabulary {vocab_hash} of the features given now",
                                    fix="resume with the feature store of that run, or start a new run (--out)")
    if tuple(ckpt["data"]["metric_names"]) != tuple(metric_names):
        raise ManifestMismatchError(f"{where} predicts {ckpt['data']['metric_names']}",
                                    expected=f"the targets' sub-scores {list(metric_names)}",
                                    fix="resume with targets of the same benchmark version, or start a new run")
    if ckpt["config_hash"] != config_hash:
        raise ManifestMismatchError(f"{where} was written with another training config (hash {ckpt['config_hash']})",
                                    expected=f"the same config (hash {config_hash}); see config.json in the run",
                                    fix="resume with the run's config.json / flags, or start a new run (--out)")


def clear_checkpoints(out_dir: str | Path) -> None:
    """Remove a run directory's checkpoints (last.pt, epoch-NNNN.pt) before a fresh run of another config
    trains there (its metrics files are truncated by the new run itself)."""
    out_dir = Path(out_dir)
    for path in [out_dir / LAST, *out_dir.glob("epoch-*.pt")]:
        path.unlink(missing_ok=True)
