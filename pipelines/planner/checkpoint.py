"""Reading `cddrive train` checkpoints (the format is written by pipelines/train/checkpoint.py).

A checkpoint is one torch file: {format, state{model, optimizer, scheduler}, rng, position{epoch, batch, step},
config (the resolved TrainConfig as a dict), config_hash, data{vocabulary (hash), metric_names, benchmark,
interval_s, manifests}}; the model state holds the vocabulary buffer, so `Planner.load` needs nothing else.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from ..core.errors import DataFormatError, MissingDataError

FORMAT = "cddrive-train-checkpoint/1"
LAST = "last.pt"


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by `save_checkpoint`.

    Raises:
        MissingDataError: no such file (a directory means its last.pt).
        DataFormatError: truncated / corrupt file, or not a cddrive training checkpoint.
    """
    path = Path(path)
    if path.is_dir():
        path = path / LAST
    if not path.is_file():
        raise MissingDataError(f"checkpoint {path} does not exist",
                               fix="point at a run directory of `cddrive train` (it holds last.pt) or a .pt file")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:  # noqa: BLE001 - torch raises many types for damaged files
        raise DataFormatError(f"checkpoint {path} cannot be read ({type(exc).__name__}: {exc})",
                              expected="a complete file written by `cddrive train`",
                              fix="the file is truncated or corrupt: resume from another checkpoint "
                                  "(epoch-NNNN.pt) or start the run again") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise DataFormatError(f"checkpoint {path} is not a cddrive training checkpoint",
                              expected=f"format {FORMAT!r}", fix="pass a file written by `cddrive train`")
    ckpt["path"] = str(path)
    return ckpt
