"""A vectorised LiDAR ray caster for the synthetic world (merged point cloud, ego frame).

What it computes: one spinning-LiDAR sweep (rings x azimuths rays from a sensor above the rear axle)
against the ground plane z = 0, raised sidewalks (z = kerb height beyond the first kerb a ray crosses),
kerb faces (vertical strips of the kerb height along the road edges) and the boxes of the frame's objects
(vertical sides and tops). Because boxes and kerbs are vertical prisms, the horizontal part of every
intersection depends only on the azimuth: it is solved once per azimuth (A x B slab tests, A x K segment
tests) and only the (azimuth, box) pairs that hit are lifted to every ring, so a sweep costs
O(A * (B + K) + R * P) array work (P hit pairs, a few per cent of A * B) and no Python loop over rays. Output as OpenScene's MergedPointCloud: float32 (6, N) rows x, y, z, intensity, ring, lidar_info
in the ego frame (origin at the rear axle on the ground, x forward, y left), as navsim-data.md 1.3.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .traffic import EGO_FRONT_M, EGO_REAR_M, EGO_WIDTH_M


@dataclass(frozen=True)
class LidarConfig:
    """Sensor model (units in names)."""

    n_rings: int = 32
    n_azimuths: int = 540
    min_elevation_deg: float = -25.0
    max_elevation_deg: float = 5.0
    sensor_x_m: float = 1.3
    sensor_z_m: float = 1.9
    max_range_m: float = 70.0
    kerb_height_m: float = 0.15
    range_noise_m: float = 0.02
    n_lidars: int = 5


_INTENSITY = {"ground": 12.0, "sidewalk": 35.0, "kerb": 45.0, "vehicle": 80.0, "pedestrian": 30.0,
              "bicycle": 50.0, "traffic_cone": 120.0, "barrier": 100.0, "generic_object": 60.0,
              "czone_sign": 110.0}


def _ray_dirs(cfg: LidarConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    az = np.linspace(-np.pi, np.pi, cfg.n_azimuths, endpoint=False)  # (A,)
    el = np.deg2rad(np.linspace(cfg.min_elevation_deg, cfg.max_elevation_deg, cfg.n_rings))  # (R,)
    return az, el, np.tan(el)


def cast_sweep(boxes: np.ndarray, names: np.ndarray, kerbs: np.ndarray, cfg: LidarConfig,
               rng: np.random.Generator) -> np.ndarray:
    """Cast one sweep.

    Args:
        boxes: (B, 7) x, y, z, length, width, height, yaw in the ego frame (z = box centre).
        names: (B,) category names (intensity by category).
        kerbs: (K, 2, 2) kerb segments (start, end) in the ego frame.
        cfg: the sensor model.
        rng: range noise.
    Returns:
        (6, N) float32 x, y, z, intensity, ring, lidar_info.
    """
    az, el, tan_el = _ray_dirs(cfg)
    A, R = len(az), len(el)
    ox, oz = cfg.sensor_x_m, cfg.sensor_z_m
    dx, dy = np.cos(az), np.sin(az)  # (A,)
    big = np.inf
    # --- kerbs: first crossing per azimuth (horizontal distance)
    t_kerb = np.full(A, big)
    if len(kerbs):
        p, q = kerbs[:, 0] - np.array([ox, 0.0]), kerbs[:, 1] - np.array([ox, 0.0])  # (K, 2)
        e = q - p  # (K, 2)
        den = dx[:, None] * e[None, :, 1] - dy[:, None] * e[None, :, 0]  # (A, K)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (p[None, :, 0] * e[None, :, 1] - p[None, :, 1] * e[None, :, 0]) / den  # ray distance
            u = (p[None, :, 0] * dy[:, None] - p[None, :, 1] * dx[:, None]) / den    # along the segment
        ok = (np.abs(den) > 1e-9) & (t > 0.3) & (u >= 0.0) & (u <= 1.0)
        t_kerb = np.min(np.where(ok, t, big), axis=1)  # (A,)
    # --- boxes: slab test in each box frame, per azimuth
    B = len(boxes)
    if B:
        cx, cy = boxes[:, 0] - ox, boxes[:, 1]
        c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
        ox_l = -(c * cx + s * cy)  # sensor origin in each box frame (B,)
        oy_l = -(-s * cx + c * cy)
        dxl = dx[:, None] * c[None] + dy[:, None] * s[None]  # (A, B)
        dyl = -dx[:, None] * s[None] + dy[:, None] * c[None]
        hl, hw = 0.5 * boxes[:, 3], 0.5 * boxes[:, 4]
        with np.errstate(divide="ignore", invalid="ignore"):
            tx1, tx2 = (-hl - ox_l) / dxl, (hl - ox_l) / dxl
            ty1, ty2 = (-hw - oy_l) / dyl, (hw - oy_l) / dyl
        t_in = np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2))  # (A, B)
        t_out = np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2))
        hit2d = (t_out > np.maximum(t_in, 0.0)) & np.isfinite(t_in)
        t_in = np.where(hit2d, np.maximum(t_in, 0.0), big)
        t_out = np.where(hit2d, t_out, big)
        z_bot = boxes[:, 2] - 0.5 * boxes[:, 5]
        z_top = boxes[:, 2] + 0.5 * boxes[:, 5]
        box_int = np.array([_INTENSITY.get(str(n), 60.0) for n in names])
        # only the (azimuth, box) pairs whose vertical prism the ray crosses are lifted to the rings
        pa, pb = np.nonzero(hit2d)  # (P,), sorted by azimuth
        t_box_min = np.full((R, A), big)
        int_box = np.zeros((R, A))
        if len(pa):
            tin, tout = t_in[pa, pb], t_out[pa, pb]  # (P,)
            z_in = oz + tin[None] * tan_el[:, None]  # (R, P)
            side = (z_in >= z_bot[pb]) & (z_in <= z_top[pb])
            with np.errstate(divide="ignore", invalid="ignore"):
                t_top = (z_top[pb] - oz)[None] / tan_el[:, None]  # (R, P)
            top = (z_in > z_top[pb]) & (t_top >= tin) & (t_top <= tout)
            t_box = np.where(side, tin[None], np.where(top, t_top, big))  # (R, P)
            ua, starts, seg = np.unique(pa, return_index=True, return_inverse=True)
            t_seg = np.minimum.reduceat(t_box, starts, axis=1)  # (R, U) nearest box per (ring, azimuth)
            first = np.where(t_box == t_seg[:, seg], box_int[pb][None], -np.inf)
            t_box_min[:, ua] = t_seg
            int_box[:, ua] = np.maximum.reduceat(first, starts, axis=1)
    else:
        t_box_min = np.full((R, A), big)
        int_box = np.zeros((R, A))
    # --- ground / sidewalk / kerb face
    with np.errstate(divide="ignore"):
        t_ground = np.where(tan_el < 0, oz / -tan_el, big)[:, None] * np.ones((1, A))  # (R, A)
        t_side = np.where(tan_el < 0, (oz - cfg.kerb_height_m) / -tan_el, big)[:, None] * np.ones((1, A))
    z_at_kerb = oz + t_kerb[None] * tan_el[:, None]  # (R, A)
    kerb_face = np.isfinite(t_kerb)[None] & (z_at_kerb >= 0.0) & (z_at_kerb <= cfg.kerb_height_m)
    beyond = t_ground > t_kerb[None]  # the ground hit lies past the kerb
    t_surf = np.where(kerb_face, t_kerb[None], np.where(beyond & (t_side > t_kerb[None]), t_side, t_ground))
    kind = np.where(kerb_face, 1, np.where(beyond & (t_side > t_kerb[None]), 2, 0))  # 0 ground, 1 kerb, 2 sidewalk
    t_hit = np.minimum(t_surf, t_box_min)
    is_box = t_box_min < t_surf
    valid = np.isfinite(t_hit) & (t_hit < cfg.max_range_m) & (t_hit > 0.5)
    rr, aa = np.nonzero(valid)
    th = t_hit[rr, aa] + rng.normal(0.0, cfg.range_noise_m, len(rr))
    x = ox + th * dx[aa]
    y = th * dy[aa]
    z = oz + th * tan_el[rr]
    z = np.where(kind[rr, aa] == 0, np.where(is_box[rr, aa], z, 0.0), z)
    inten = np.where(kind[rr, aa] == 1, _INTENSITY["kerb"], np.where(kind[rr, aa] == 2, _INTENSITY["sidewalk"],
                                                                      _INTENSITY["ground"]))
    inten = np.where(is_box[rr, aa], int_box[rr, aa], inten)
    inten = np.clip(inten + rng.normal(0.0, 4.0, len(rr)), 0.0, 255.0)
    # remove returns on the ego's own body footprint
    own = (x > -EGO_REAR_M) & (x < EGO_FRONT_M) & (np.abs(y) < 0.5 * EGO_WIDTH_M)
    sel = ~own
    lidar_id = ((aa * cfg.n_lidars) // A) % cfg.n_lidars
    pts = np.stack([x[sel], y[sel], z[sel], inten[sel], rr[sel], lidar_id[sel]]).astype(np.float32)
    return pts
