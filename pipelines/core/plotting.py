"""Matplotlib helpers shared by every figure: a headless backend, the ego-frame axes, atomic PNG writes.

Ego-frame convention of every top-down plot (NAVSIM's local frame): x forward points up, y left points left,
equal scale in both axes, metres; the ego footprint (nuPlan Pacifica, origin at the rear axle) at the origin.
matplotlib is imported on first use, with the non-interactive Agg backend (no display needed).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .atomic import atomic_path

#: nuPlan Pacifica footprint about the rear axle (m): front overhang + wheelbase, rear overhang, width
EGO_FRONT_M, EGO_REAR_M, EGO_WIDTH_M = 4.049, 1.127, 2.297


def pyplot():
    """matplotlib.pyplot on the Agg backend."""
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    return plt


def figure(width_px: int, height_px: int, dpi: int = 100, **kw: Any):
    """A figure of exactly width_px x height_px pixels when saved at `dpi`."""
    return pyplot().figure(figsize=(width_px / dpi, height_px / dpi), dpi=dpi, **kw)


def ego_axes(ax, *, grid: bool = True, adjustable: str = "datalim") -> None:
    """Set up axes for ego-frame data plotted as `ax.plot(y, x)`: x forward up, y left to the left.

    adjustable: "datalim" (autoscaled data) or "box" (when the caller sets both limits)."""
    ax.set_aspect("equal", adjustable=adjustable)
    if not ax.xaxis_inverted():
        ax.invert_xaxis()
    ax.set_xlabel("y [m] (left)")
    ax.set_ylabel("x [m] (forward)")
    if grid:
        ax.grid(True, color="0.92", linewidth=0.6, zorder=0)
        ax.set_axisbelow(True)


def draw_ego(ax, color: str = "0.55", zorder: float = 5) -> None:
    """The ego footprint at the origin (rear axle), in ego-frame axes."""
    from matplotlib.patches import Rectangle
    ax.add_patch(Rectangle((-EGO_WIDTH_M / 2, -EGO_REAR_M), EGO_WIDTH_M, EGO_FRONT_M + EGO_REAR_M, facecolor=color,
                           edgecolor="0.2", linewidth=0.8, zorder=zorder))


def with_origin(poses: np.ndarray) -> np.ndarray:
    """(..., n, >=2) -> (..., n + 1, 2): the x, y of the poses preceded by the ego origin (0, 0)."""
    poses = np.asarray(poses, dtype=np.float64)
    zeros = np.zeros(poses.shape[:-2] + (1, 2))
    return np.concatenate([zeros, poses[..., :2]], axis=-2)


def save_figure(fig, path: str | Path, dpi: int = 100) -> Path:
    """Write a figure as PNG atomically and close it; returns the path."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    pyplot().close(fig)
    return path


def figure_rgb(fig) -> np.ndarray:
    """(H, W, 3) uint8 pixels of a drawn figure (what save_figure writes)."""
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
