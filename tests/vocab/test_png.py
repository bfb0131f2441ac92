"""The numpy rasteriser and PNG encoder (no matplotlib)."""
import zlib

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from vocab.png import Canvas, PlotBox, decode_png, draw_vocabulary, encode_png, nice_step, vocabulary_plot_box


@settings(max_examples=30, deadline=None)
@given(img=st.integers(1, 4).flatmap(lambda c: arrays(np.uint8, st.tuples(st.integers(1, 17), st.integers(1, 17),
                                                                           st.just(c)))).filter(
    lambda a: a.shape[2] != 2))
def test_encode_decode_round_trip(img):
    assert np.array_equal(decode_png(encode_png(img)), img)


def test_independent_reader_agrees(tmp_path):
    pil = pytest.importorskip("PIL.Image")
    rgb = np.random.default_rng(0).integers(0, 256, (13, 29, 3), dtype=np.uint8)
    (tmp_path / "a.png").write_bytes(encode_png(rgb))
    assert np.array_equal(np.asarray(pil.open(tmp_path / "a.png").convert("RGB")), rgb)
    grey = rgb[..., 0]
    (tmp_path / "g.png").write_bytes(encode_png(grey))
    assert np.array_equal(np.asarray(pil.open(tmp_path / "g.png")), grey)


def test_structure_and_crc():
    data = encode_png(np.zeros((2, 3, 3), np.uint8))
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR" and data.endswith(b"IEND\xaeB`\x82")
    corrupt = bytearray(data)
    corrupt[20] ^= 0xFF  # inside IHDR
    with pytest.raises(ValueError, match="bad CRC"):
        decode_png(bytes(corrupt))
    with pytest.raises(ValueError):
        encode_png(np.zeros((2, 3, 2), np.uint8))


def test_antialiased_line_splits_coverage_between_rows():
    c = Canvas(20, 10)
    c.polylines(np.array([[[2.0, 4.5], [17.0, 4.5]]]), np.array([[0.0, 0.0, 0.0]]))
    img = c.rgb[..., 0]
    mid = img[:, 5:15]
    assert np.allclose(mid[4], mid[5], atol=1e-9)            # symmetric about row 4.5
    assert (mid[4] < 0.7).all() and (mid[4] > 0.3).all()     # partial coverage: anti-aliased
    assert np.allclose(img[[0, 1, 2, 7, 8, 9]], 1.0)         # nothing far from the line


def test_vocabulary_drawn_top_down_x_up_y_left():
    t = np.arange(1, 9)[:, None] * 1.0
    straight = np.concatenate([5 * t, 0 * t, 0 * t], 1)     # 40 m ahead
    left = np.concatenate([3 * t, 2 * t, 0 * t + 0.5], 1)   # ends at x = 24, y = +16 m (left)
    poses = np.stack([straight, left])
    img = draw_vocabulary(poses, width=300, height=400)
    assert img.shape == (400, 300, 3) and img.dtype == np.uint8
    box = vocabulary_plot_box(poses, width=300, height=400)

    def px(x, y):
        col, row = np.rint(box.to_pixels(np.array([x, y]))).astype(int)
        return img[row, col].astype(int), col, row

    on_straight, col_s, row_s = px(30.0, 0.0)
    on_left, col_l, row_l = px(18.0, 12.0)
    empty, _, _ = px(33.0, -5.0)
    assert on_straight.sum() < 600 and on_left.sum() < 600   # strokes are drawn where the entries are
    assert (empty >= 230).all()                               # and nothing where there is none
    assert row_s < px(0.0, 0.0)[2]                            # x forward = up
    assert col_l < col_s                                      # y left = left


def test_plot_box_mapping():
    box = PlotBox(left=10, top=0, right=110, bottom=100, x_min=0, x_max=50, y_min=-25, y_max=25)
    px = box.to_pixels(np.array([[0.0, 0.0], [50.0, 25.0], [50.0, -25.0]]))
    assert np.allclose(px, [[60, 100], [10, 0], [110, 0]])


@pytest.mark.parametrize("span,step", [(83.0, 20), (10.0, 2), (0.7, 0.2), (300.0, 50)])
def test_nice_step(span, step):
    assert np.isclose(nice_step(span), step)


def test_png_is_compressed_zlib_stream():
    img = np.full((100, 100, 3), 255, np.uint8)
    data = encode_png(img)
    assert len(data) < 1000
    start = data.index(b"IDAT") + 4
    assert zlib.decompress(data[start:start + int.from_bytes(data[start - 8:start - 4], "big")])[:1] == b"\x00"
