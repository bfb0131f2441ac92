"""A small numpy rasteriser and PNG encoder, to draw a vocabulary without matplotlib.

`encode_png` writes 8-bit grey, RGB or RGBA images as PNG (signature, IHDR, one zlib IDAT with filter
type 0 on every row, IEND; CRC-32 from zlib), per the PNG specification (ISO/IEC 15948).
`Canvas` draws anti-aliased polylines by sampling each segment twice per pixel and splatting every
sample bilinearly onto the four nearest pixels (coverage accumulates, colours are coverage-weighted),
plus 1-pixel axis lines and a 3x5 bitmap font for tick labels. `draw_vocabulary` renders a (K, n, 3)
vocabulary top-down: x forward = up, y left = left, equal scale in both axes, ticks in metres.
"""
from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass

import numpy as np

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_COLOR_TYPES = {1: 0, 3: 2, 4: 6}  # channels -> PNG colour type (grey, RGB, RGBA)

#: 3x5 bitmap glyphs (rows top to bottom, 3 bits each, MSB = left column).
_FONT = {
    "0": (7, 5, 5, 5, 7), "1": (2, 6, 2, 2, 7), "2": (7, 1, 7, 4, 7), "3": (7, 1, 7, 1, 7),
    "4": (5, 5, 7, 1, 1), "5": (7, 4, 7, 1, 7), "6": (7, 4, 7, 5, 7), "7": (7, 1, 1, 2, 2),
    "8": (7, 5, 7, 5, 7), "9": (7, 5, 7, 1, 7), "-": (0, 0, 7, 0, 0), ".": (0, 0, 0, 0, 2),
    "x": (0, 5, 2, 5, 0), "y": (5, 5, 7, 1, 7), "m": (0, 5, 7, 7, 5), "[": (6, 4, 4, 4, 6),
    "]": (3, 1, 1, 1, 3), " ": (0, 0, 0, 0, 0), "K": (5, 5, 6, 5, 5), "=": (0, 7, 0, 7, 0),
}


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def encode_png(image: np.ndarray, *, compress_level: int = 6) -> bytes:
    """Encode an 8-bit image as PNG bytes.

    Args:
        image: (H, W) grey, (H, W, 1), (H, W, 3) RGB or (H, W, 4) RGBA; uint8 (other dtypes are
            clipped to [0, 255] and rounded).
        compress_level: zlib level 0..9.
    Returns:
        The PNG file content.
    """
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[2] not in _COLOR_TYPES or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"image of shape {img.shape}, expected (H, W), (H, W, 1), (H, W, 3) or (H, W, 4)")
    if img.dtype != np.uint8:
        img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    h, w, c = img.shape
    rows = np.concatenate([np.zeros((h, 1), np.uint8), img.reshape(h, w * c)], axis=1)  # filter byte 0
    ihdr = struct.pack(">IIBBBBB", w, h, 8, _COLOR_TYPES[c], 0, 0, 0)
    return (PNG_SIGNATURE + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(rows.tobytes(), compress_level))
            + _chunk(b"IEND", b""))


def decode_png(data: bytes) -> np.ndarray:
    """Decode PNGs as `encode_png` writes them (8-bit, non-interlaced, filter 0) - for tests and checks.

    Returns:
        (H, W, C) uint8.
    """
    if data[:8] != PNG_SIGNATURE:
        raise ValueError("not a PNG file (bad signature)")
    pos, idat, header = 8, b"", None
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])
        if zlib.crc32(kind + body) & 0xFFFFFFFF != crc:
            raise ValueError(f"PNG chunk {kind!r} has a bad CRC")
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
        pos += 12 + length
    if header is None:
        raise ValueError("PNG without IHDR")
    w, h, depth, ctype, _, _, interlace = header
    channels = {v: k for k, v in _COLOR_TYPES.items()}[ctype]
    if depth != 8 or interlace:
        raise ValueError("only 8-bit non-interlaced PNGs are supported")
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, 1 + w * channels)
    if (raw[:, 0] != 0).any():
        raise ValueError("only filter type 0 is supported")
    return raw[:, 1:].reshape(h, w, channels).copy()


class Canvas:
    """An RGB float canvas (values 0..1) with anti-aliased polylines, lines, rectangles and text.

    Pixel coordinates: (col, row) floats, (0, 0) = centre of the top-left pixel.
    """

    def __init__(self, width: int, height: int, background: tuple[float, float, float] = (1.0, 1.0, 1.0)):
        self.width, self.height = int(width), int(height)
        self.rgb = np.empty((self.height, self.width, 3))
        self.rgb[:] = background

    def polylines(self, points: np.ndarray, colors: np.ndarray, *, opacity: float = 1.0,
                  samples_per_px: float = 2.0) -> None:
        """Draw M polylines of P points each, anti-aliased (about 2 px wide).

        Args:
            points: (M, P, 2) pixel coordinates (col, row).
            colors: (M, 3) RGB in 0..1.
            opacity: coverage of a line drawn once (overlaps accumulate up to 1).
        """
        pts = np.asarray(points, dtype=np.float64)
        cols = np.asarray(colors, dtype=np.float64)
        p0 = pts[:, :-1].reshape(-1, 2)                              # (S, 2) segment starts
        p1 = pts[:, 1:].reshape(-1, 2)                               # (S, 2) segment ends
        seg_color = np.repeat(cols, pts.shape[1] - 1, axis=0)        # (S, 3)
        length = np.hypot(*(p1 - p0).T)                              # (S,)
        count = np.maximum(np.ceil(length * samples_per_px).astype(np.int64), 1)
        seg = np.repeat(np.arange(len(count)), count)                # (T,) segment of each sample
        first = np.cumsum(count) - count
        t = (np.arange(len(seg)) - first[seg] + 0.5) / count[seg]    # (T,) in (0, 1)
        xy = p0[seg] + t[:, None] * (p1 - p0)[seg]                   # (T, 2)
        weight = np.minimum(length[seg] / count[seg], 1.0) * opacity
        self._splat(xy, weight, seg_color[seg])

    def _splat(self, xy: np.ndarray, weight: np.ndarray, color: np.ndarray) -> None:
        """Bilinear splat of weighted coloured samples ((T, 2), (T,), (T, 3)); composite over the canvas."""
        h, w = self.height, self.width
        c0 = np.floor(xy[:, 0]).astype(np.int64)
        r0 = np.floor(xy[:, 1]).astype(np.int64)
        fc, fr = xy[:, 0] - c0, xy[:, 1] - r0
        cover = np.zeros(h * w)
        paint = np.zeros((h * w, 3))
        for dc, dr, wt in ((0, 0, (1 - fc) * (1 - fr)), (1, 0, fc * (1 - fr)), (0, 1, (1 - fc) * fr), (1, 1, fc * fr)):
            cc, rr = c0 + dc, r0 + dr
            ok = (cc >= 0) & (cc < w) & (rr >= 0) & (rr < h)
            idx = rr[ok] * w + cc[ok]
            ww = (wt * weight)[ok]
            cover += np.bincount(idx, weights=ww, minlength=h * w)
            for ch in range(3):
                paint[:, ch] += np.bincount(idx, weights=ww * color[ok, ch], minlength=h * w)
        alpha = np.minimum(cover, 1.0).reshape(h, w, 1)
        mean = (paint / np.maximum(cover, 1e-12)[:, None]).reshape(h, w, 3)
        self.rgb = self.rgb * (1 - alpha) + mean * alpha

    def hline(self, row: int, col0: int, col1: int, color=(0.0, 0.0, 0.0)) -> None:
        if 0 <= row < self.height:
            self.rgb[row, max(min(col0, col1), 0):min(max(col0, col1) + 1, self.width)] = color

    def vline(self, col: int, row0: int, row1: int, color=(0.0, 0.0, 0.0)) -> None:
        if 0 <= col < self.width:
            self.rgb[max(min(row0, row1), 0):min(max(row0, row1) + 1, self.height), col] = color

    def rect(self, col0: float, row0: float, col1: float, row1: float, color=(0.5, 0.5, 0.5)) -> None:
        c0, c1 = sorted((int(round(col0)), int(round(col1))))
        r0, r1 = sorted((int(round(row0)), int(round(row1))))
        self.rgb[max(r0, 0):max(min(r1 + 1, self.height), 0), max(c0, 0):max(min(c1 + 1, self.width), 0)] = color

    def text(self, col: int, row: int, s: str, *, scale: int = 2, color=(0.0, 0.0, 0.0), anchor: str = "left") -> None:
        """Draw `s` with the 3x5 font; (col, row) = top-left ("left"), top-centre ("center") or top-right."""
        width = text_width(s, scale)
        if anchor == "center":
            col -= width // 2
        elif anchor == "right":
            col -= width
        for i, ch in enumerate(s):
            glyph = _FONT.get(ch, _FONT[" "])
            bits = np.array([[(r >> (2 - b)) & 1 for b in range(3)] for r in glyph], dtype=bool)  # (5, 3)
            block = np.kron(bits, np.ones((scale, scale), dtype=bool))
            c0 = col + i * 4 * scale
            rows, cols = np.nonzero(block)
            rows, cols = rows + row, cols + c0
            ok = (rows >= 0) & (rows < self.height) & (cols >= 0) & (cols < self.width)
            self.rgb[rows[ok], cols[ok]] = color

    def to_uint8(self) -> np.ndarray:
        """(H, W, 3) uint8."""
        return np.clip(np.rint(self.rgb * 255), 0, 255).astype(np.uint8)


def text_width(s: str, scale: int = 2) -> int:
    return max(len(s) * 4 * scale - scale, 0)


def nice_step(span: float, target_ticks: int = 6) -> float:
    """A 1/2/5 x 10^k tick step giving about `target_ticks` ticks over `span`."""
    raw = max(span, 1e-9) / target_ticks
    mag = 10 ** math.floor(math.log10(raw))
    return next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)


def hue_colors(n: int, *, saturation: float = 0.75, value: float = 0.8) -> np.ndarray:
    """(n, 3) RGB colours evenly spaced in hue (HSV), 0..1."""
    h = np.arange(n) / max(n, 1) * 6.0
    c = np.full(n, value * saturation)
    x = c * (1 - np.abs(np.mod(h, 2) - 1))
    zero = np.zeros(n)
    sector = np.floor(h).astype(int) % 6
    table = np.stack([np.stack(v, -1) for v in ((c, x, zero), (x, c, zero), (zero, c, x), (zero, x, c),
                                                (x, zero, c), (c, zero, x))])  # (6, n, 3)
    rgb = table[sector, np.arange(n)]
    return rgb + (value - c)[:, None]


@dataclass(frozen=True)
class PlotBox:
    """Maps ego-frame metres to pixels: x forward -> up, y left -> left, same scale on both axes."""

    left: int
    top: int
    right: int
    bottom: int
    x_min: float
    x_max: float
    y_min: float
    y_max: float

    @property
    def px_per_m(self) -> float:
        return min((self.bottom - self.top) / (self.x_max - self.x_min), (self.right - self.left) / (self.y_max - self.y_min))

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) metres (x, y) -> (..., 2) pixels (col, row)."""
        s = self.px_per_m
        col = self.left + (self.y_max - xy[..., 1]) * s
        row = self.bottom - (xy[..., 0] - self.x_min) * s
        return np.stack([col, row], axis=-1)


def vocabulary_plot_box(poses: np.ndarray, *, width: int, height: int, title: str | None = None,
                        ego_length_front_m: float = 4.049, ego_length_rear_m: float = 1.127,
                        ego_width_m: float = 2.297) -> PlotBox:
    """The metres-to-pixels mapping `draw_vocabulary` uses for these entries ((K, n, >=2)) and image size."""
    poses = np.asarray(poses, dtype=np.float64)
    xy = np.concatenate([np.zeros((poses.shape[0], 1, 2)), poses[..., :2]], axis=1)  # (K, n + 1, 2)
    margin_l, margin_b, margin_t, margin_r = 64, 48, 30, 14
    x_lo, x_hi = min(xy[..., 0].min(), -ego_length_rear_m), max(xy[..., 0].max(), ego_length_front_m)
    y_lo, y_hi = min(xy[..., 1].min(), -ego_width_m), max(xy[..., 1].max(), ego_width_m)
    pad = 0.05 * max(x_hi - x_lo, y_hi - y_lo, 1.0)
    x_lo, x_hi, y_lo, y_hi = x_lo - pad, x_hi + pad, y_lo - pad, y_hi + pad
    # Equal scale: widen the tighter axis so the plot area is filled.
    avail_h, avail_w = height - margin_t - margin_b, width - margin_l - margin_r
    s = min(avail_h / (x_hi - x_lo), avail_w / (y_hi - y_lo))
    extra_x = avail_h / s - (x_hi - x_lo)
    extra_y = avail_w / s - (y_hi - y_lo)
    return PlotBox(margin_l, margin_t, width - margin_r, height - margin_b, x_lo - extra_x / 2, x_hi + extra_x / 2,
                   y_lo - extra_y / 2, y_hi + extra_y / 2)


def draw_vocabulary(poses: np.ndarray, *, width: int = 720, height: int = 900, title: str | None = None,
                    ego_length_front_m: float = 4.049, ego_length_rear_m: float = 1.127,
                    ego_width_m: float = 2.297) -> np.ndarray:
    """Render vocabulary entries top-down as polylines from the ego origin.

    Args:
        poses: (K, n, 2 or 3) entries (x forward m, y left m, ...) in the ego frame.
        width, height: image size in pixels.
        title: optional text at the top (3x5 font: digits, "K=", x, y, m, brackets).
        ego_*: the ego footprint drawn at the origin (nuPlan Pacifica, rear-axle origin).
    Returns:
        (height, width, 3) uint8 RGB.
    """
    poses = np.asarray(poses, dtype=np.float64)
    k = poses.shape[0]
    xy = np.concatenate([np.zeros((k, 1, 2)), poses[..., :2]], axis=1)  # (K, n + 1, 2) with the origin
    box = vocabulary_plot_box(poses, width=width, height=height, title=title, ego_length_front_m=ego_length_front_m,
                              ego_length_rear_m=ego_length_rear_m, ego_width_m=ego_width_m)
    x_lo, x_hi, y_lo, y_hi = box.x_min, box.x_max, box.y_min, box.y_max

    canvas = Canvas(width, height)
    grid = (0.92, 0.92, 0.92)
    step = nice_step(max(x_hi - x_lo, y_hi - y_lo), target_ticks=8)
    x_ticks = np.arange(math.ceil(x_lo / step), math.floor(x_hi / step) + 1) * step
    y_ticks = np.arange(math.ceil(y_lo / step), math.floor(y_hi / step) + 1) * step
    for xt in x_ticks:
        row = int(round(box.to_pixels(np.array([xt, 0.0]))[1]))
        canvas.hline(row, box.left, box.right, grid)
    for yt in y_ticks:
        col = int(round(box.to_pixels(np.array([0.0, yt]))[0]))
        canvas.vline(col, box.top, box.bottom, grid)
    # Ego footprint at the origin.
    (c0, r0), (c1, r1) = box.to_pixels(np.array([[ego_length_front_m, ego_width_m / 2],
                                                 [-ego_length_rear_m, -ego_width_m / 2]]))
    canvas.rect(c0, r0, c1, r1, (0.6, 0.6, 0.6))
    # Entries, coloured by final heading so neighbours are told apart.
    order = np.argsort(np.arctan2(xy[:, -1, 1], xy[:, -1, 0]))
    colors = np.empty((k, 3))
    colors[order] = hue_colors(k)
    canvas.polylines(box.to_pixels(xy), colors, opacity=0.9)
    # Axes box, ticks and labels.
    canvas.hline(box.top, box.left, box.right)
    canvas.hline(box.bottom, box.left, box.right)
    canvas.vline(box.left, box.top, box.bottom)
    canvas.vline(box.right, box.top, box.bottom)
    fmt = (lambda v: f"{v:.0f}") if step >= 1 else (lambda v: f"{v:.1f}")
    for xt in x_ticks:
        row = int(round(box.to_pixels(np.array([xt, 0.0]))[1]))
        canvas.hline(row, box.left - 6, box.left)
        canvas.text(box.left - 9, row - 5, fmt(xt), anchor="right")
    for yt in y_ticks:
        col = int(round(box.to_pixels(np.array([0.0, yt]))[0]))
        canvas.vline(col, box.bottom, box.bottom + 6)
        canvas.text(col, box.bottom + 10, fmt(yt), anchor="center")
    canvas.text(box.left + (box.right - box.left) // 2, box.bottom + 30, "y [m]", anchor="center")
    canvas.text(box.left - 9, box.top - 20, "x [m]", anchor="right")
    if title:
        canvas.text(width // 2, 6, title, anchor="center")
    return canvas.to_uint8()


__all__ = ["encode_png", "decode_png", "Canvas", "draw_vocabulary", "vocabulary_plot_box", "hue_colors", "nice_step", "PlotBox"]
