"""Training logs: metrics.jsonl (one JSON object per step / epoch row), metrics.csv, loss-curve PNG, TensorBoard.

Rows: {"kind": "step" | "epoch", "epoch": e, "step": s, "loss": ..., "loss_traj": ..., "lr": ..., ...}.
On resume, rows after the checkpoint's step are dropped first, so the files describe one consistent run.
matplotlib draws the PNG (Agg backend, no display); TensorBoard logs are written when the optional
`tensorboard` package is installed (`pip install 'cddrive[tensorboard]'`), otherwise skipped with a log line.
"""
from __future__ import annotations

import csv
import json
import logging
from pathlib import Path
from typing import Any

from ..core.atomic import atomic_path, write_text_atomic

logger = logging.getLogger(__name__)
JSONL = "metrics.jsonl"
CSV = "metrics.csv"
PNG = "loss_curves.png"


class MetricsLog:
    def __init__(self, out_dir: str | Path, enabled: bool = True, tensorboard: bool = True):
        self.dir = Path(out_dir)
        self.enabled = enabled
        self.path = self.dir / JSONL
        self._tb = None
        if enabled and tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter  # optional extra
                self._tb = SummaryWriter(str(self.dir / "tensorboard"))
            except Exception:  # noqa: BLE001 - tensorboard missing or broken: logs only
                logger.debug("tensorboard not installed: no TensorBoard logs")

    def rows(self) -> list[dict[str, Any]]:
        if not self.path.is_file():
            return []
        return [json.loads(line) for line in self.path.read_text().splitlines() if line.strip()]

    def truncate_after(self, step: int) -> None:
        """Drop rows written after `step` (a run killed after its last checkpoint)."""
        if not self.enabled or not self.path.is_file():
            return
        keep = [r for r in self.rows() if r["step"] <= step]
        write_text_atomic(self.path, "".join(json.dumps(r) + "\n" for r in keep))

    def log(self, row: dict[str, Any]) -> None:
        if not self.enabled:
            return
        self.dir.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a") as fh:
            fh.write(json.dumps(row) + "\n")
        if self._tb is not None:
            prefix = "train" if row["kind"] == "step" else "epoch"
            for k, v in row.items():
                if isinstance(v, (int, float)) and k not in ("step", "epoch"):
                    self._tb.add_scalar(f"{prefix}/{k}", v, row["step"])

    def write_csv(self) -> Path | None:
        """metrics.csv with the union of every row's keys (empty where a row lacks a column)."""
        if not self.enabled:
            return None
        rows = self.rows()
        cols: list[str] = []
        for r in rows:
            cols += [k for k in r if k not in cols]
        with atomic_path(self.dir / CSV) as tmp:
            with open(tmp, "w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=cols)
                w.writeheader()
                w.writerows(rows)
        return self.dir / CSV

    def plot(self) -> Path | None:
        """loss_curves.png: training loss terms per step, and the validation min-ADEs per epoch."""
        if not self.enabled:
            return None
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        rows = self.rows()
        if not rows:
            return None
        steps = [r for r in rows if r["kind"] == "step"]
        epochs = [r for r in rows if r["kind"] == "epoch"]
        fig, axes = plt.subplots(1, 2, figsize=(11, 4))
        for key in ("loss", "loss_traj", "loss_im", "loss_sim", "loss_lwm", "loss_bev", "loss_agent"):
            pts = [(r["step"], r[key]) for r in steps if key in r and r[key] > 0]
            if pts:
                axes[0].plot(*zip(*pts), label=key, lw=1.2 if key == "loss" else 0.8)
        axes[0].set_yscale("log")
        axes[0].set_xlabel("step")
        axes[0].set_title("training loss (weighted terms)")
        axes[0].legend(fontsize=7)
        for key in ("val_min_ade_vocab", "val_min_ade_refined", "val_min_ade_unified", "val_ade_selected"):
            pts = [(r["epoch"], r[key]) for r in epochs if r.get(key) is not None]
            if pts:
                axes[1].plot(*zip(*pts), marker="o", label=key[4:])
        axes[1].set_xlabel("epoch")
        axes[1].set_ylabel("m")
        axes[1].set_title("validation")
        if axes[1].lines:
            axes[1].legend(fontsize=7)
        fig.tight_layout()
        with atomic_path(self.dir / PNG) as tmp:
            fig.savefig(tmp, format="png", dpi=110)
        plt.close(fig)
        return self.dir / PNG

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
