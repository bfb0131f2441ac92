"""Training runs driven from a resolved train TOML: what `cddrive ablate` and `cddrive pipeline` train with.

A run is a directory holding `train.toml` (the resolved `cddrive train` config: [train] with its files
`out`, `features`, `val_features`, `vocab` and the [train.model] table), the trainer's outputs (last.pt ...)
and a marker (`pipelines.core.manifest.run_once`): a finished run of the same TOML and preset is reused, an
interrupted one is resumed (`--resume`), and a run of another config in the same directory is cleared
first. The trainer is `cddrive train` in a child process (optionally under a launcher such as torchrun,
so a CPU run uses both cores: 2 processes x 1 thread).
"""
from __future__ import annotations

import json
import logging
import subprocess
import sys
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from ..core.atomic import write_text_atomic
from ..core.errors import CddriveError, ConfigError, MissingDataError
from ..core.manifest import content_key, run_once
from .checkpoint import LAST, clear_checkpoints

log = logging.getLogger(__name__)

#: (train.toml, preset, resume) -> None
Trainer = Callable[[Path, str, bool], None]
TRAIN_TOML = "train.toml"
TRAIN_DONE = "train.done.json"


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ConfigError(f"cannot write {v!r} ({type(v).__name__}) to a train config", expected="str, number, bool, list")


def dump_toml(data: Mapping[str, Any]) -> str:
    """A small TOML writer for train configs (tables of scalars and lists, nested tables)."""
    lines: list[str] = []

    def emit(table: Mapping[str, Any], prefix: str) -> None:
        scalars = {k: v for k, v in table.items() if not isinstance(v, Mapping)}
        tables = {k: v for k, v in table.items() if isinstance(v, Mapping)}
        if prefix and (scalars or not tables):
            lines.append(f"[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {_toml_value(v)}")
        if scalars:
            lines.append("")
        for k, v in tables.items():
            emit(v, f"{prefix}.{k}" if prefix else k)

    emit(data, "")
    return "\n".join(lines).rstrip() + "\n"


def launcher_command(launcher: Sequence[str]) -> list[str]:
    """The command prefix that runs `-m cddrive_cli.app` (this Python; `torchrun ...` as this Python's
    torch.distributed.run, so it works without the environment's bin/ on PATH)."""
    if not launcher:
        return [sys.executable]
    head = list(launcher)
    if head[0] == "torchrun":
        head = [sys.executable, "-m", "torch.distributed.run", *head[1:]]
    return head


def subprocess_trainer(launcher: Sequence[str] = ()) -> Trainer:
    """`cddrive train --config FILE --preset P [--resume]` in a child process (under `launcher`, e.g.
    ["torchrun", "--nproc_per_node", "2"], which gives each process one thread unless OMP_NUM_THREADS says)."""

    def train(config_path: Path, preset: str, resume: bool) -> None:
        cmd = launcher_command(launcher) + ["-m", "cddrive_cli.app", "train", "--config", str(config_path),
                                            "--preset", preset] + (["--resume"] if resume else [])
        log.info("training: %s", " ".join(cmd))
        proc = subprocess.run(cmd, check=False)
        if proc.returncode != 0:
            raise CddriveError(f"`{' '.join(cmd)}` exited with code {proc.returncode}",
                               fix="see its output above; rerun the same command to resume from the last checkpoint")

    return train


def ensure_run(run_dir: str | Path, text: str, preset: str, trainer: Trainer, *, marker: str = TRAIN_DONE,
               info: Mapping[str, Any] | None = None, key_extra: Any = None) -> tuple[Path, bool]:
    """Train the run a resolved train TOML describes unless `run_dir` holds it finished.

    Args:
        run_dir: the run directory (the TOML's [train] out should name it: that is where last.pt appears).
        text: the TOML; preset: `--preset`; trainer: how to train.
        key_extra: more of what makes the run (e.g. the feature stores' fingerprints), JSON-able.
    Returns:
        (its last.pt, whether it trained now).
    Raises:
        MissingDataError: the trainer wrote no last.pt there.
    """
    run_dir = Path(run_dir)
    ckpt = run_dir / LAST

    def work(resume: bool) -> None:
        cfg_path = write_text_atomic(run_dir / TRAIN_TOML, text)
        if not resume:
            clear_checkpoints(run_dir)
        trainer(cfg_path, preset, resume)
        if not ckpt.is_file():
            raise MissingDataError(f"training run {run_dir} wrote no {LAST}",
                                   fix="check the train config's output directory ([train] out)")

    now = run_once(run_dir, content_key(text, preset, key_extra), work, product=LAST, marker=marker,
                   info={**(info or {}), "preset": preset})
    return ckpt, now
