"""The per-step PDM-Closed generator cddrive had before the vectorised one (commit dd1c18f), kept as the
reference the vectorised `pipelines.pdm.pdm_closed._Generator` must reproduce bit for bit.

One path at a time, one 10 Hz step at a time, one proposal at a time for the leading agent: a direct
restatement of upstream's `PDMGenerator` loop (see pipelines/pdm/pdm_closed.py for the semantics).
"""
from __future__ import annotations

from typing import Any

import numpy as np
import shapely

from pipelines.core.geometry import normalize_angle
from pipelines.pdm.metrics import box_corners, polygons_from_corners
from pipelines.pdm.pdm_closed import DYNAMIC_TYPES, Forecast, PDMClosedConfig, ego_boxes
from pipelines.pdm.route import PDMPath


def _idm_propagate(prev: np.ndarray, lead: np.ndarray, target_v: np.ndarray, cfg: PDMClosedConfig) -> np.ndarray:
    """One explicit-Euler IDM step (BatchIDMPolicy.propagate).

    Args:
        prev: (B, 2) progress, velocity; lead: (B, 3) progress, velocity, rear length; target_v: (B,).
    Returns:
        (B, 2).
    """
    x, v = prev[:, 0], prev[:, 1]
    x_lead, v_lead, l_r = lead[:, 0], lead[:, 1], lead[:, 2]
    a, b, s0, T = cfg.accel_max_mps2, cfg.decel_max_mps2, cfg.min_gap_to_lead_agent_m, cfg.headway_time_s
    with np.errstate(all="ignore"):
        s_star = s0 + v * T + (v * (v - v_lead)) / (2 * np.sqrt(a * b))
        s_alpha = np.maximum(x_lead - x - l_r, s0)
        v_dot = a * (1 - (v / target_v) ** cfg.acceleration_exponent - (s_star / s_alpha) ** 2)
    v_dot = np.clip(v_dot, -b, a)
    out = np.empty_like(prev)
    out[:, 0] = x + cfg.interval_s * v
    out[:, 1] = v + cfg.interval_s * v_dot
    return out


class _Generator:
    """Per-step PDMGenerator (one path's 5 proposals per batch)."""

    def __init__(self, paths: list[PDMPath], forecast: Forecast, initial_state: np.ndarray, target_v: np.ndarray,
                 cfg: PDMClosedConfig):
        self.paths, self.fc, self.cfg = paths, forecast, cfg
        n_long = len(target_v)
        self.n_long = n_long
        n = len(paths) * n_long
        steps = cfg.trajectory_steps + 1
        self.states = np.zeros((n, steps, 3))
        self.idm = np.zeros((n, steps, 2))
        self.lead = np.zeros((n, steps, 3))
        self.target_v = np.tile(np.asarray(target_v, dtype=np.float64), len(paths))
        self.max_target_v = float(np.max(target_v))
        self.corridors: dict[int, Any] = {}
        self.init_pose = initial_state[:3]
        self.init_v = float(initial_state[3])

    def lateral(self, p: int) -> int:
        return p // self.n_long

    def init(self, batch: list[int]) -> None:
        path = self.paths[self.lateral(batch[0])]
        prog = float(path.project(shapely.Point(self.init_pose[0], self.init_pose[1])))
        self.idm[batch, 0, 0] = prog
        self.idm[batch, 0, 1] = self.init_v
        self.states[batch, 0] = path.interpolate([prog])[0]

    def corridor(self, p: int):
        lat = self.lateral(p)
        if lat not in self.corridors:
            path = self.paths[lat]
            start = self.idm[p, 0, 0]
            end = start + abs(self.max_target_v) * self.cfg.trajectory_steps * self.cfg.interval_s
            line = path.substring(start, end)
            self.corridors[lat] = line.buffer(self.cfg.ego_half_width_m, cap_style="square")
        return self.corridors[lat]

    def update_leading(self, batch: list[int], t: int) -> None:
        if t % self.cfg.leading_agent_update_rate != 0:
            self.lead[batch, t] = self.lead[batch, t - 1]
            return
        fc = self.fc
        path = self.paths[self.lateral(batch[0])]
        local = fc.local_index(t)
        polys = fc.polygons(local)
        hits = fc.tree(local).query(self.corridor(batch[0]), predicate="intersects")
        hits = [int(h) for h in hits if fc.tokens[int(h)] not in fc.collided]
        if hits:
            obj_prog = np.asarray(path.project(shapely.centroid(polys[hits])), dtype=np.float64)
        else:
            obj_prog = np.zeros(0)
        buf = np.zeros(3)
        ego_polys = None
        if hits:  # ego boxes at the previous poses, built once for the batch
            ego_polys = polygons_from_corners(box_corners(ego_boxes(self.states[batch, t - 1], self.cfg)))
        for bi, p in enumerate(batch):
            cur = self.idm[p, t - 1, 0]
            ahead = [h for h, pr in zip(hits, obj_prog) if pr > cur]
            if ahead:
                pose = self.states[p, t - 1]
                d = shapely.distance(ego_polys[bi], polys[ahead])
                j = int(np.argmin(d))
                h = ahead[j]
                buf[0] = cur + d[j]
                if "red_light" not in fc.tokens[h]:
                    buf[1] = self._lead_velocity(pose[2], h)
            else:
                buf[0] = self.paths[self.lateral(p)].length
                buf[2] = self.cfg.ego_half_length_m
            self.lead[p, t] = buf

    def _lead_velocity(self, ego_heading: float, h: int) -> float:
        fc = self.fc
        i = fc.obj_index[h]
        if fc.all_names[i] not in DYNAMIC_TYPES and fc.all_names[i] != "ego":
            return 0.0
        v = fc.all_velocity[i]
        rel = normalize_angle(fc.all_boxes[i, 2] - ego_heading)
        return float(np.hypot(v[0], v[1]) * np.cos(rel))

    def step(self, batch: list[int], t: int) -> None:
        self.update_leading(batch, t)
        self.idm[batch, t] = _idm_propagate(self.idm[batch, t - 1], self.lead[batch, t], self.target_v[batch],
                                            self.cfg)
        path = self.paths[self.lateral(batch[0])]
        self.states[batch, t] = path.interpolate(self.idm[batch, t, 0])


def reference_generate(paths: list[PDMPath], forecast: Forecast, initial_state: np.ndarray, target_v: np.ndarray,
                       cfg: PDMClosedConfig, best: int | None = None) -> np.ndarray:
    """(P, 51, 3) states of the per-step generator: the proposals' 41 steps, and with `best` its extension."""
    gen = _Generator(paths, forecast, np.asarray(initial_state, dtype=np.float64), target_v, cfg)
    n_long = len(target_v)
    for lat in range(len(paths)):
        batch = list(range(lat * n_long, (lat + 1) * n_long))
        gen.init(batch)
        for t in range(1, cfg.proposal_steps + 1):
            gen.step(batch, t)
    if best is not None:
        for t in range(cfg.proposal_steps + 1, cfg.trajectory_steps + 1):
            gen.step([best], t)
    return gen.states
