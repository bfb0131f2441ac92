"""The vocabulary drawing (matplotlib): size, strokes where the entries are and nowhere else, orientation."""
import numpy as np
from matplotlib.image import imread

from pipelines.core.plotting import figure_rgb, pyplot
from vocab.plot import vocabulary_figure, write_vocabulary_png


def _poses():
    t = np.arange(1, 9)[:, None] * 1.0
    straight = np.concatenate([5 * t, 0 * t, 0 * t], 1)     # 40 m ahead
    left = np.concatenate([3 * t, 2 * t, 0 * t + 0.5], 1)   # ends at x = 24, y = +16 m (left)
    return np.stack([straight, left])


def test_png_has_the_requested_size(tmp_path):
    path = write_vocabulary_png(tmp_path / "v.png", _poses(), width_px=300, height_px=400, title="K = 2")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert imread(path).shape[:2] == (400, 300)


def test_vocabulary_drawn_top_down_x_up_y_left():
    fig = vocabulary_figure(_poses(), width_px=300, height_px=400)
    img = figure_rgb(fig).astype(int)
    ax = fig.axes[0]
    h = img.shape[0]

    def px(x, y):  # ego (x forward, y left) -> pixel (row, col); data are plotted as (y, x)
        col, row = ax.transData.transform((y, x))
        r, c = int(round(h - row)), int(round(col))
        return img[r - 1:r + 2, c - 1:c + 2].reshape(-1, 3), r, c

    on_straight, row_s, col_s = px(30.0, 0.0)
    on_left, row_l, col_l = px(18.0, 12.0)
    empty, _, _ = px(33.0, -5.0)
    assert on_straight.sum(1).min() < 600 and on_left.sum(1).min() < 600   # strokes where the entries are
    assert (empty >= 200).all()                                             # and nothing where there is none
    assert row_s < px(0.0, 0.0)[1]                                          # x forward = up
    assert col_l < col_s                                                    # y left = left
    pyplot().close(fig)
