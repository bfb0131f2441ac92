"""Polygon and thick-polyline rasterisation with OpenCV's integer rules, vectorised over many shapes.

NAVSIM's TransFuser target builder paints its BEV semantic map with `cv2.fillPoly` (one call per map polygon
or box, integer vertices, 8-connected, no shift) and `cv2.polylines(..., thickness=2)` (NAVSIM pins
opencv-python 4.9.0.80). This module restates those drawing rules over numpy arrays so that a whole map layer
is painted in a few array operations and gives the same pixels as OpenCV:

- `fill_polygons`: OpenCV's `fillPoly` (drawing.cpp `CollectPolyEdges` + `FillEdgeCollection`): every edge is
  drawn as an 8-connected Bresenham line (`LineIterator`, clipped by `clipLine`), then each scanline is filled
  between pairs of edge crossings kept in 16.16 fixed point (even-odd rule, per polygon). The polygons are
  painted independently (the union of one `fillPoly` call per polygon, as NAVSIM calls it).
- `thick_polylines`: OpenCV's `polylines` with thickness 2 (`PolyLine` -> `ThickLine`): each segment is a
  quadrilateral of half-width 1 px filled by `FillConvexPoly` (16.16 fixed point, outline by `Line2`), with a
  filled radius-1 `Circle` at the first vertex and at the end of every segment.

Coordinates are OpenCV's: x = column, y = row, integer pixel indices; masks are (H, W) bool.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

XY_SHIFT = 16
XY_ONE = 1 << XY_SHIFT


def _c_div(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """C integer division (truncation toward zero) of int64 arrays; b != 0."""
    q = np.abs(a) // np.abs(b)
    return np.where((a < 0) != (b < 0), -q, q)


def _trunc_i64(x: np.ndarray) -> np.ndarray:
    return np.trunc(x).astype(np.int64)


def clip_lines(x1, y1, x2, y2, width: int, height: int):
    """OpenCV `clipLine(Size2l, Point2l&, Point2l&)` over arrays of segments (int64 in, int64 out).

    Returns:
        (x1, y1, x2, y2, inside): the clipped end points (modified exactly as OpenCV modifies them, also for
        segments that end up outside) and whether any part lies inside [0, width-1] x [0, height-1].
    """
    x1, y1, x2, y2 = (np.array(v, dtype=np.int64, copy=True) for v in (x1, y1, x2, y2))
    right, bottom = width - 1, height - 1

    def code(x, y, with_y=True):
        c = (x < 0).astype(np.int64) + (x > right) * 2
        if with_y:
            c = c + (y < 0) * 4 + (y > bottom) * 8
        return c

    def move(m, a, u, v, du, dv):  # slide the end (u, v) along the segment to v = a: u += trunc((a - v) du / dv)
        num = (a - v).astype(np.float64) * du.astype(np.float64)
        return np.where(m, u + _trunc_i64(num / np.where(m, dv, 1).astype(np.float64)), u), np.where(m, a, v)

    c1, c2 = code(x1, y1), code(x2, y2)
    work = ((c1 & c2) == 0) & ((c1 | c2) != 0)
    m = work & ((c1 & 12) != 0)  # first the ends above / below the image, pt1 then pt2 (with pt1 moved)
    if m.any():
        x1, y1 = move(m, np.where(c1 < 8, 0, bottom), x1, y1, x2 - x1, y2 - y1)
        c1 = np.where(m, code(x1, y1, with_y=False), c1)
    m = work & ((c2 & 12) != 0)
    if m.any():
        x2, y2 = move(m, np.where(c2 < 8, 0, bottom), x2, y2, x2 - x1, y2 - y1)
        c2 = np.where(m, code(x2, y2, with_y=False), c2)
    work2 = work & ((c1 & c2) == 0) & ((c1 | c2) != 0)
    m = work2 & (c1 != 0)  # then the ends left / right of it
    if m.any():
        y1, x1 = move(m, np.where(c1 == 1, 0, right), y1, x1, y2 - y1, x2 - x1)
        c1 = np.where(m, 0, c1)
    m = work2 & (c2 != 0)
    if m.any():
        y2, x2 = move(m, np.where(c2 == 1, 0, right), y2, x2, y2 - y1, x2 - x1)
        c2 = np.where(m, 0, c2)
    return x1, y1, x2, y2, (c1 | c2) == 0


def line_pixels(x1, y1, x2, y2, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels of OpenCV's 8-connected `Line` (LineIterator, leftToRight) for arrays of integer segments.

    Returns:
        (cols, rows, segment) int64 arrays of every pixel drawn (inside the image) and its segment's index.
    """
    x1, y1, x2, y2 = (np.asarray(v, dtype=np.int64) for v in (x1, y1, x2, y2))
    ids = np.arange(len(x1))
    outside = ((x1 < 0) | (x1 >= width) | (x2 < 0) | (x2 >= width) |
               (y1 < 0) | (y1 >= height) | (y2 < 0) | (y2 >= height))
    if outside.any():
        o = np.flatnonzero(outside)
        cx1, cy1, cx2, cy2, inside = clip_lines(x1[o], y1[o], x2[o], y2[o], width, height)
        x1, y1, x2, y2 = x1.copy(), y1.copy(), x2.copy(), y2.copy()
        x1[o], y1[o], x2[o], y2[o] = cx1, cy1, cx2, cy2
        keep = np.ones(len(x1), dtype=bool)
        keep[o] = inside
        x1, y1, x2, y2, ids = x1[keep], y1[keep], x2[keep], y2[keep], ids[keep]
    swap = x2 < x1  # leftToRight: start at the left end
    sx, sy = np.where(swap, x2, x1), np.where(swap, y2, y1)
    dx = np.abs(x2 - x1)
    dy_signed = np.where(swap, y1 - y2, y2 - y1)
    step_y = np.where(dy_signed < 0, -1, 1)
    dy = np.abs(dy_signed)
    vert = dy > dx
    major, minor = np.where(vert, dy, dx), np.where(vert, dx, dy)
    count = major + 1
    seg = np.repeat(np.arange(len(count)), count)
    i = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    maj, mino = major[seg], minor[seg]
    # Bresenham with OpenCV's error term err0 = major - 2 minor: the minor offset after i steps is
    # ceil((2 minor i - major) / (2 major)).
    m = np.where(maj > 0, -((maj - 2 * mino * i) // np.maximum(2 * maj, 1)), 0)
    v = vert[seg]
    cols = sx[seg] + np.where(v, m, i)
    rows = sy[seg] + step_y[seg] * np.where(v, i, m)
    return cols, rows, ids[seg]


def _span_pixels(width: int, rows: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat pixel indices of inclusive row spans [x1, x2] (already clipped), and each pixel's span index."""
    n = np.maximum(x2 - x1 + 1, 0)
    ends = np.cumsum(n)
    total = int(ends[-1]) if len(ends) else 0
    span = np.repeat(np.arange(len(n)), n)
    return np.arange(total) + np.repeat(rows * width + x1 - (ends - n), n), span


def _flat(shape: tuple[int, int], cols: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices of the (cols, rows) inside the image, and which of the inputs they are."""
    ok = np.flatnonzero((cols >= 0) & (cols < shape[1]) & (rows >= 0) & (rows < shape[0]))
    return rows[ok] * shape[1] + cols[ok], ok


def _mask_from(shape: tuple[int, int], flat: np.ndarray) -> np.ndarray:
    mask = np.zeros(shape, dtype=bool)
    mask.ravel()[flat] = True
    return mask


def _label_image(shape: tuple[int, int], flat: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """uint8 image holding, per pixel, the largest label painted on it (0 elsewhere)."""
    out = np.zeros(shape[0] * shape[1], dtype=np.uint8)
    np.maximum.at(out, flat, labels.astype(np.uint8))
    return out.reshape(shape)


def polygon_pixels(vertices: np.ndarray, starts: np.ndarray, shape: tuple[int, int]
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The pixels OpenCV's `fillPoly` paints for every polygon (each filled on its own), LINE_8, shift 0.

    Args:
        vertices: (V, 2) integer (x = column, y = row) vertices of all polygons, concatenated; rings may repeat
            their first vertex at the end (as shapely exteriors do).
        starts: (P + 1,) offsets of each polygon's vertices in `vertices` (polygon p = starts[p]:starts[p+1]).
        shape: (H, W) of the image.
    Returns:
        (flat pixel indices into the (H, W) image, polygon index of each); a pixel may repeat.
    """
    h, w = shape
    vertices = np.asarray(vertices, dtype=np.int64).reshape(-1, 2)
    starts = np.asarray(starts, dtype=np.int64)
    counts = np.diff(starts)
    empty = np.zeros(0, dtype=np.int64)
    if len(vertices) == 0 or not counts.any():
        return empty, empty
    poly = np.repeat(np.arange(len(counts)), counts)  # (V,)
    # edge i of a polygon goes from vertex i-1 (cyclically) to vertex i, as CollectPolyEdges walks it
    prev = np.arange(len(vertices)) - 1
    first = starts[:-1][counts > 0]
    prev[first] = starts[1:][counts > 0] - 1
    p0, p1 = vertices[prev], vertices[np.arange(len(vertices))]
    lc, lr, lseg = line_pixels(p0[:, 0], p0[:, 1], p1[:, 0], p1[:, 1], w, h)
    line_flat, ok_px = _flat(shape, lc, lr)
    line_poly = poly[lseg[ok_px]]

    # PolyEdges in 16.16 fixed point, from the end points clipped to the image where one lies outside
    x0c, y0c = p0[:, 0].copy(), p0[:, 1].copy()
    x1c, y1c = p1[:, 0].copy(), p1[:, 1].copy()
    outside = ((x0c < 0) | (x0c >= w) | (x1c < 0) | (x1c >= w) | (y0c < 0) | (y0c >= h) | (y1c < 0) | (y1c >= h))
    # inside: the vertex x plus half a pixel; clipped (to a non-horizontal piece): the clipped end points
    fx0 = (x0c << XY_SHIFT) + np.where(outside, 0, XY_ONE >> 1)
    fx1 = (x1c << XY_SHIFT) + np.where(outside, 0, XY_ONE >> 1)
    if outside.any():
        o = np.flatnonzero(outside)
        cx0, cy0, cx1, cy1, _ = clip_lines(x0c[o], y0c[o], x1c[o], y1c[o], w, h)
        o = o[cy0 != cy1]
        new = cy0 != cy1
        y0c[o], y1c[o] = cy0[new], cy1[new]
        fx0[o], fx1[o] = cx0[new] << XY_SHIFT, cx1[new] << XY_SHIFT
    keep = p0[:, 1] != p1[:, 1]  # horizontal edges only draw their line
    if not keep.any():
        return line_flat, line_poly
    ya, yb = p0[keep, 1], p1[keep, 1]
    fx0, fx1, y0c, y1c, poly = fx0[keep], fx1[keep], y0c[keep], y1c[keep], poly[keep]
    edx = _c_div(fx1 - fx0, y1c - y0c)
    down = ya < yb
    ey0, ey1 = np.where(down, ya, yb), np.where(down, yb, ya)
    ex = np.where(down, fx0 + (ya - y0c) * edx, fx1 + (yb - y1c) * edx)

    # per polygon: at least two edges and a bounding box that meets the image (FillEdgeCollection's early out)
    n_poly = len(counts)
    n_edges = np.bincount(poly, minlength=n_poly)
    xend = ex + (ey1 - ey0) * edx
    big = np.iinfo(np.int64)
    ymin = np.full(n_poly, big.max)
    ymax = np.full(n_poly, big.min)
    xmin = np.full(n_poly, big.max)
    xmax = np.full(n_poly, big.min)
    np.minimum.at(ymin, poly, ey0)
    np.maximum.at(ymax, poly, ey1)
    np.minimum.at(xmin, poly, np.minimum(ex, xend))
    np.maximum.at(xmax, poly, np.maximum(ex, xend))
    ok_poly = (n_edges >= 2) & ~((ymax < 0) | (ymin >= h) | (xmax < 0) | (xmin >= (w << XY_SHIFT)))
    ok = ok_poly[poly]
    ex, edx, ey0, ey1, poly = ex[ok], edx[ok], ey0[ok], ey1[ok], poly[ok]

    # every (edge, row) with y0 <= row < y1 inside the image, its crossing x at that row
    r0 = np.maximum(ey0, 0)
    r1 = np.minimum(ey1, h)
    nrow = np.maximum(r1 - r0, 0)
    e = np.repeat(np.arange(len(nrow)), nrow)
    row = r0[e] + (np.arange(int(nrow.sum())) - np.repeat(np.cumsum(nrow) - nrow, nrow))
    x = ex[e] + (row - ey0[e]) * edx[e]
    pid = poly[e]
    order = np.lexsort((x, row, pid))
    x, row, pid = x[order], row[order], pid[order]
    group = np.concatenate([[True], (row[1:] != row[:-1]) | (pid[1:] != pid[:-1])])
    gstart = np.maximum.accumulate(np.where(group, np.arange(len(x)), 0))
    rank = np.arange(len(x)) - gstart
    left = np.flatnonzero(rank % 2 == 0)
    has_pair = left + 1 < len(x)
    left = left[has_pair]
    left = left[(row[left + 1] == row[left]) & (pid[left + 1] == pid[left])]
    xl, xr, srow, spid = x[left], x[left + 1], row[left], pid[left]
    s1 = xl >> XY_SHIFT
    s2 = xr >> XY_SHIFT
    vis = (s1 < w) & (s2 >= 0)
    s1, s2, srow, spid = np.maximum(s1[vis], 0), np.minimum(s2[vis], w - 1), srow[vis], spid[vis]
    span_flat, span = _span_pixels(w, srow, s1, s2)
    return np.concatenate([line_flat, span_flat]), np.concatenate([line_poly, spid[span]])


def fill_polygons(vertices: np.ndarray, starts: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool mask: the union of OpenCV `fillPoly` of every polygon (arguments as `polygon_pixels`)."""
    return _mask_from(shape, polygon_pixels(vertices, starts, shape)[0])


def paint_polygons(vertices: np.ndarray, starts: np.ndarray, labels: np.ndarray, shape: tuple[int, int]
                   ) -> np.ndarray:
    """(H, W) uint8: per pixel the largest label (P,) of the polygons `fillPoly` paints on it, 0 elsewhere.

    Equals painting the polygons one `fillPoly` call at a time in increasing label order.
    """
    flat, poly = polygon_pixels(vertices, starts, shape)
    return _label_image(shape, flat, np.asarray(labels)[poly])


def pack(shapes: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """A list of (n_i, 2) integer vertex arrays -> (vertices (V, 2) int64, starts (P + 1,)) for the fillers."""
    shapes = [np.asarray(p, dtype=np.int64).reshape(-1, 2) for p in shapes]
    verts = np.concatenate(shapes) if shapes else np.zeros((0, 2), dtype=np.int64)
    return verts, np.concatenate([[0], np.cumsum([len(p) for p in shapes], dtype=np.int64)])


def polygon_mask(polygons: Sequence[np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    """`fill_polygons` for a list of (n_i, 2) integer vertex arrays."""
    return fill_polygons(*pack(polygons), shape)


def line2_pixels(x1, y1, x2, y2, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of OpenCV's `Line2` (the outline of a fixed-point `FillConvexPoly`) for 16.16 segments.

    Returns:
        (cols, rows) int64 of the pixels drawn inside the image.
    """
    x1, y1, x2, y2, inside = clip_lines(x1, y1, x2, y2, width << XY_SHIFT, height << XY_SHIFT)
    x1, y1, x2, y2 = x1[inside], y1[inside], x2[inside], y2[inside]
    dx, dy = x2 - x1, y2 - y1
    ax, ay = np.abs(dx), np.abs(dy)
    horiz = ax > ay
    swap = np.where(horiz, dx < 0, dy < 0)
    sx1, sy1 = np.where(swap, x2, x1), np.where(swap, y2, y1)
    sx2, sy2 = np.where(swap, x1, x2), np.where(swap, y1, y2)
    ddx, ddy = sx2 - sx1, sy2 - sy1
    step = np.where(horiz, _c_div(ddy * XY_ONE, ax | 1), _c_div(ddx * XY_ONE, ay | 1))
    ecount = np.where(horiz, ddx, ddy) >> XY_SHIFT
    half = XY_ONE >> 1
    end_c, end_r = (sx2 + half) >> XY_SHIFT, (sy2 + half) >> XY_SHIFT
    n = ecount + 1
    seg = np.repeat(np.arange(len(n)), n)
    i = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
    hz = horiz[seg]
    major0 = np.where(horiz, (sx1 + half) >> XY_SHIFT, (sy1 + half) >> XY_SHIFT)[seg]
    minor = (np.where(horiz, sy1, sx1) + half)[seg] + i * step[seg]
    cols = np.where(hz, major0 + i, minor >> XY_SHIFT)
    rows = np.where(hz, minor >> XY_SHIFT, major0 + i)
    return np.concatenate([end_c, cols]), np.concatenate([end_r, rows])


def _fill_convex_quads(v: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """OpenCV `FillConvexPoly` (LINE_8, shift 16) of quadrilaterals, union mask.

    Args:
        v: (Q, 4, 2) int64 16.16 fixed-point vertices (x, y).
    """
    h, w = shape
    n = 4
    delta = XY_ONE >> 1
    out_c, out_r = [], []
    x0, y0 = v[:, [3, 0, 1, 2], 0].ravel(), v[:, [3, 0, 1, 2], 1].ravel()
    out = line2_pixels(x0, y0, v[:, :, 0].ravel(), v[:, :, 1].ravel(), w, h)
    out_c.append(out[0])
    out_r.append(out[1])
    vx, vy = v[..., 0], v[..., 1]
    q = np.arange(len(v))
    ty = (vy + delta) >> XY_SHIFT  # (Q, 4) vertex rows
    imin = np.argmin(vy, axis=1)
    ymin, ymax = (vy.min(axis=1) + delta) >> XY_SHIFT, (vy.max(axis=1) + delta) >> XY_SHIFT
    xmin, xmax = (vx.min(axis=1) + delta) >> XY_SHIFT, (vx.max(axis=1) + delta) >> XY_SHIFT
    alive = ~((xmax < 0) | (ymax < 0) | (xmin >= w) | (ymin >= h))
    ymax = np.minimum(ymax, h - 1)
    budget = np.full(len(v), n)
    idx = [imin.copy(), imin.copy()]
    di = (1, n - 1)
    ye = [ymin.copy(), ymin.copy()]
    ex = [np.full(len(v), -XY_ONE), np.full(len(v), -XY_ONE)]
    edx = [np.zeros(len(v), np.int64), np.zeros(len(v), np.int64)]
    y = ymin.copy()
    spans = []  # (quad, first row, rows, x of walker 0/1 at the first row, their steps)
    for _ in range(2 * n + 2):
        if not alive.any():
            break
        for k in (0, 1):  # the two edge walkers advance to the next vertex below the current row
            need = alive & (y >= ye[k])
            i0 = idx[k].copy()
            cur = (i0 + di[k]) % n
            found = np.zeros(len(v), dtype=bool)
            for _step in range(n + 1):
                pending = need & ~found
                if not pending.any():
                    break
                can = pending & (budget > 0)
                budget = budget - pending  # edges-- > 0: decremented whether or not it passes
                need = need & (can | found)
                t = ty[q, cur]
                hit = can & (t > y)
                if hit.any():
                    xs, xe = vx[q, i0], vx[q, cur]
                    dyr = np.where(hit, t - y, 1)
                    ye[k] = np.where(hit, t, ye[k])
                    edx[k] = np.where(hit, _c_div((xe - xs) * 2 + dyr, 2 * dyr), edx[k])
                    ex[k] = np.where(hit, xs, ex[k])
                    idx[k] = np.where(hit, cur, idx[k])
                    found |= hit
                miss = can & ~hit
                i0 = np.where(miss, cur, i0)
                cur = np.where(miss, (cur + di[k]) % n, cur)
        alive &= budget >= 0
        nxt = np.minimum(np.minimum(ye[0], ye[1]), ymax + 1)
        rows = np.where(alive, nxt - y, 0)
        sel = np.flatnonzero(rows > 0)
        spans.append((sel, y[sel], rows[sel], ex[0][sel], edx[0][sel], ex[1][sel], edx[1][sel]))
        ex = [ex[k] + np.where(alive, (nxt - y) * edx[k], 0) for k in (0, 1)]
        alive &= nxt <= ymax
        y = np.where(alive, nxt, y)
    if spans:
        sel, ys, nr, xa, da, xb, db = (np.concatenate(parts) for parts in zip(*spans))
        e = np.repeat(np.arange(len(nr)), nr)
        off = np.arange(int(nr.sum())) - np.repeat(np.cumsum(nr) - nr, nr)
        row = ys[e] + off
        xa_r, xb_r = xa[e] + off * da[e], xb[e] + off * db[e]
        lo, hi = np.minimum(xa_r, xb_r), np.maximum(xa_r, xb_r)
        s1, s2 = (lo + delta) >> XY_SHIFT, (hi + delta) >> XY_SHIFT
        vis = (row >= 0) & (row < h) & (s2 >= 0) & (s1 < w)
        flat = _span_pixels(w, row[vis], np.maximum(s1[vis], 0), np.minimum(s2[vis], w - 1))[0]
    else:
        flat = np.zeros(0, dtype=np.int64)
    return _mask_from(shape, np.concatenate([flat, _flat(shape, np.concatenate(out_c), np.concatenate(out_r))[0]]))


def thick_polylines(vertices: np.ndarray, starts: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The union of OpenCV `polylines(isClosed=False, thickness=2)` of every line (LINE_8, shift 0).

    Args:
        vertices: (V, 2) integer (x = column, y = row) vertices of all lines, concatenated.
        starts: (L + 1,) offsets of each line's vertices.
        shape: (H, W).
    Returns:
        (H, W) bool mask.
    """
    vertices = np.asarray(vertices, dtype=np.int64).reshape(-1, 2)
    starts = np.asarray(starts, dtype=np.int64)
    if len(vertices) == 0:
        return np.zeros(shape, dtype=bool)
    # segments (p0 -> p1) inside each line
    is_start = np.zeros(len(vertices), dtype=bool)
    is_start[starts[:-1][np.diff(starts) > 0]] = True
    seg = np.flatnonzero(~is_start)
    p0, p1 = vertices[seg - 1] << XY_SHIFT, vertices[seg] << XY_SHIFT
    ddx = (p0[:, 0] - p1[:, 0]).astype(np.float64) / XY_ONE
    ddy = (p1[:, 1] - p0[:, 1]).astype(np.float64) / XY_ONE
    r2 = ddx * ddx + ddy * ddy
    ok = np.abs(r2) > np.finfo(np.float64).eps
    r = XY_ONE / np.sqrt(np.where(ok, r2, 1.0))  # thickness 2 -> half-width 1 px in 16.16
    dpx, dpy = np.rint(ddy * r).astype(np.int64), np.rint(ddx * r).astype(np.int64)
    dp = np.stack([dpx, dpy], axis=1)[ok]
    a, b = p0[ok], p1[ok]
    quads = np.stack([a + dp, a - dp, b - dp, b + dp], axis=1)  # (Q, 4, 2)
    # a quad whose rounded bounding box misses the image paints nothing, outline included (FillConvexPoly's
    # early return; Line2 then clips every point away)
    lo = (quads.min(axis=1) + (XY_ONE >> 1)) >> XY_SHIFT
    hi = (quads.max(axis=1) + (XY_ONE >> 1)) >> XY_SHIFT
    quads = quads[(hi[:, 0] >= 0) & (hi[:, 1] >= 0) & (lo[:, 0] < shape[1]) & (lo[:, 1] < shape[0])]
    mask = _fill_convex_quads(quads, shape) if len(quads) else np.zeros(shape, dtype=bool)
    # radius-1 filled circles (a plus) at the first vertex and at the end of every segment: every vertex
    cx, cy = vertices[:, 0], vertices[:, 1]
    plus_c = np.concatenate([cx - 1, cx, cx + 1, cx, cx])
    plus_r = np.concatenate([cy, cy, cy, cy - 1, cy + 1])
    return mask | _mask_from(shape, _flat(shape, plus_c, plus_r)[0])


def line_mask(lines: Sequence[np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    """`thick_polylines` for a list of (n_i, 2) integer vertex arrays."""
    return thick_polylines(*pack(lines), shape)
