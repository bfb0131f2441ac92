"""Draw a trajectory vocabulary top-down with matplotlib (`vocabulary.png` of `cddrive build-vocab`).

Every entry is a polyline from the ego origin through its n poses, in the ego frame (x forward up, y left to
the left, equal scale; `pipelines.core.plotting`), coloured by the direction of its end point so neighbouring
entries are told apart, over the ego footprint.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from pipelines.core.plotting import draw_ego, ego_axes, figure, save_figure, with_origin


def vocabulary_figure(poses: np.ndarray, *, width_px: int = 720, height_px: int = 900, title: str | None = None):
    """The figure of K entries.

    Args:
        poses: (K, n, 2 or 3) entries (x forward m, y left m, ...) in the ego frame.
        width_px, height_px: figure size in pixels (at 100 dpi).
        title: optional title.
    Returns:
        A matplotlib Figure (drawn by `save_figure` or `pipelines.core.plotting.figure_rgb`).
    """
    import matplotlib
    from matplotlib.collections import LineCollection
    xy = with_origin(poses)                                                   # (K, n + 1, 2)
    fig = figure(width_px, height_px)
    ax = fig.add_subplot(1, 1, 1)
    ego_axes(ax)
    draw_ego(ax, zorder=1)
    angle = np.arctan2(xy[:, -1, 1], xy[:, -1, 0])                            # (K,) end-point direction
    order = np.argsort(np.argsort(angle))
    colors = matplotlib.colormaps["hsv"](order / max(len(order), 1) * 0.85)  # (K, 4)
    ax.add_collection(LineCollection(xy[..., ::-1], colors=colors, linewidths=1.0, alpha=0.9, zorder=3))
    ax.autoscale_view()
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig


def write_vocabulary_png(path: str | Path, poses: np.ndarray, *, width_px: int = 720, height_px: int = 900,
                         title: str | None = None) -> Path:
    """Draw the vocabulary and write it as a PNG (atomically)."""
    return save_figure(vocabulary_figure(poses, width_px=width_px, height_px=height_px, title=title), path)


__all__ = ["vocabulary_figure", "write_vocabulary_png"]
