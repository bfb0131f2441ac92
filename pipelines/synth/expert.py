"""The expert ego driver of the synthetic world.

What it computes: one 10 Hz step of a rule-based driver on a kinematic bicycle (rear-axle reference,
nuPlan Pacifica wheelbase 3.089 m). Lateral: pure pursuit on a reference path (the planned lanes and
connectors, with smooth quintic lateral-offset ramps for lane changes and for overtaking through the
oncoming lane), steering angle and rate bounded. Longitudinal: the IDM towards the nearest object in
the ego's corridor (geometric, so parked cars, cones, crossing pedestrians and merging cars all count),
towards stop lines of red lights / occupied junctions / occupied crosswalks, and a curve-speed limit
(lateral acceleration bound), then acceleration and jerk bounds. It follows a route, obeys lights (only
enters a lit connector if it can clear it before the light turns red), keeps distance, changes lanes
to reach its turn or to pass a blocked lane, and overtakes a blocked single lane when the oncoming lane
is free. Units: metres, seconds, radians; city UTM frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .roads import RoadNetwork
from .traffic import (EGO_FRONT_M, EGO_REAR_M, EGO_WHEELBASE_M, EGO_WIDTH_M, LEFT_TURN_AFTER_S, IDMParams, LanePath,
                      Occupancy, corner_twin_leader, crosswalk_blocked, draw_wander, exit_blocked, idm_accel,
                      lane_leader, leader_envelope, left_turn_first, must_yield, time_to_clear, wander_at)


@dataclass(frozen=True)
class ExpertConfig:
    """Driving parameters (units in names)."""

    max_accel_mps2: float = 2.0
    max_decel_mps2: float = 3.0
    emergency_decel_mps2: float = 4.0
    max_jerk_mps3: float = 2.0
    emergency_jerk_mps3: float = 5.0
    #: braking for a stop line that needs more than the comfortable deceleration (an amber decided late)
    #: ramps up this fast, within NAVSIM's comfort bound on longitudinal jerk (4.13 m/s^3): the normal 2 m/s^3
    #: overshoots the line by a metre or more, into the connector the light is about to close
    firm_jerk_mps3: float = 4.0
    #: curve speeds (and the speed at which a junction is crossed): 2-3 m/s^2 is normal human driving
    max_lateral_accel_mps2: float = 2.5
    #: right turns are taken a little slower: the traffic rounding the corner the other way passes on the
    #: outside, where NAVSIM's TTC projects the ego (0.9 s ahead along its heading, so (4 m + 0.9 s v)^2 / 2R
    #: out of the curve) and where its re-simulation from zero steering swings it (1.4 before the median;
    #: 2.5 failed TTC at corners again)
    right_turn_lateral_accel_mps2: float = 2.0
    #: right turns keep this far (at the connector's middle) towards the kerb: NAVSIM re-simulates each
    #: frame from zero steering, so a frame taken mid-turn swings about 1 m out to the left, towards the
    #: traffic rounding the corner the other way
    right_turn_inset_m: float = 0.7
    turn_inset_exit_m: float = 8.0
    max_steer_rad: float = 0.6
    max_steer_rate_radps: float = 0.35
    lookahead_min_m: float = 5.0
    lookahead_gain_s: float = 0.7
    stop_margin_m: float = 1.0
    #: a lit junction is entered only if the ego clears its connector (accelerating at clear_accel_mps2 up
    #: to the connector's curve speed, the IDM's own acceleration) clear_margin_s before the light turns red:
    #: NAVSIM's TLC fails a trajectory that overlaps a red connector at any step (the margin covers the jerk
    #: limit's ramp-up; a larger one stops the ego at lights it would clear)
    clear_margin_s: float = 0.4
    clear_accel_mps2: float = 1.8
    #: a vehicle ahead inside that stretch caps the ego's speed, gathering speed at this from its own (a
    #: queue moving off at green; held at its current speed, the ego judged it could not clear and stopped)
    lead_accel_mps2: float = 1.0
    plan_horizon_m: float = 160.0
    #: car following; standing 2 m behind a standing car, as drivers queue (PDM-Closed, NAVSIM's EP normaliser,
    #: pulls up to 1 m: with 3 m every creep along a queue scored a metre less progress)
    idm: IDMParams = IDMParams(time_gap_s=1.5, min_gap_m=2.0, max_accel_mps2=1.8, comfort_decel_mps2=2.0, delta=6.0)
    stop_idm: IDMParams = IDMParams(time_gap_s=0.8, min_gap_m=0.3, max_accel_mps2=1.8, comfort_decel_mps2=2.0)
    #: the car ahead in the next lane over through a two-lane corner (`traffic.corner_twin_leader`) is
    #: followed this far back: NAVSIM's TTC projects the ego's box 0.9 s straight ahead, across that lane
    twin_idm: IDMParams = IDMParams(time_gap_s=1.0, min_gap_m=1.0, max_accel_mps2=1.8, comfort_decel_mps2=2.0,
                                    delta=6.0)
    turn_weights: tuple[float, float, float] = (0.5, 0.3, 0.3)  # straight, left, right
    #: static obstacles: extra standing gap, so that there is room to steer around them (about 9 m in all)
    static_extra_gap_m: float = 7.0
    #: an obstacle that cannot be passed (a stream of oncoming cars, a crosswalk, the lane's end) is waited
    #: for this long at that distance; then the expert pulls up to the normal standing gap behind it, as a
    #: driver queues behind a broken-down car, and passes it no more (NAVSIM's EP compares the wait with
    #: PDM-Closed's, which stops 1 m behind it: 9 m back, every frame of the wait scored EP 0)
    static_wait_s: float = 6.0
    soft_stop_s: float = 0.8
    #: people walking towards the ego's part of a crosswalk are waited for if they reach it before the ego
    #: (at its speed) has crossed, looking this far ahead (s, at least, at most): with only the shortest
    #: look (`traffic.crosswalk_blocked`'s 2.5 s) a car at 10 m/s saw them 25 m out and braked at -4 m/s^2
    crosswalk_look_s: tuple[float, float] = (2.5, 6.0)
    #: a pass's shift out is complete when the rear axle is this far short of the obstacle's rear (the front
    #: bumper about 1 m short of it): NAVSIM's TTC projects the ego 0.9 s ahead along its heading, and a
    #: nose still turning out beside the obstacle fails it
    pass_shift_done_m: float = 5.0
    pass_clearance_m: float = 0.7
    #: passing an obstacle within the own lane (the ego's centre stays in it, so NAVSIM's driving-direction
    #: check holds) is allowed with this smaller clearance
    pass_in_lane_clearance_m: float = 0.6
    lane_change_time_s: float = 4.0
    #: a permissive left turn waits for a gap of this long in the oncoming traffic (NAVSIM's TTC fails a
    #: turn that oncoming cars pass close in front of)
    left_turn_gap_s: float = 7.0
    #: a left turner from the other side that has started across the ego's connector is let clear it: the
    #: ego reaches the stop line no sooner than this long after it has (`traffic.left_turn_clear_s`)
    left_turn_after_s: float = LEFT_TURN_AFTER_S
    #: smooth lateral wander about the reference (sum of two sinusoids in distance travelled): drivers do
    #: not ride the centreline to the millimetre; amplitudes (m) and wavelengths (m) are drawn per log
    wander_amplitude_m: tuple[float, float] = (0.06, 0.12)
    wander_wavelength_m: tuple[float, float] = (35.0, 110.0)


def smoothstep5(u: np.ndarray) -> np.ndarray:
    """Quintic 0->1 ramp with zero first and second derivatives at both ends; u clipped to [0, 1]."""
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 * (10.0 - 15.0 * u + 6.0 * u * u)


class Ego:
    """The expert ego: state, plan (lane fids) and reference path."""

    def __init__(self, net: RoadNetwork, start_fid: int, start_s: float, v: float, cfg: ExpertConfig,
                 rng: np.random.Generator):
        self.net, self.cfg, self.rng = net, cfg, rng
        self.desired_out: dict[int, int] = {}
        self.plan = [start_fid]
        self._extend_plan()
        self.path = LanePath(net, self.plan).arrays()
        x, y, h = self.path.pose_at(start_s)
        self.x, self.y, self.yaw, self.v, self.a, self.steer = x, y, h, v, 0.0, 0.0
        self.yaw_rate = 0.0
        self.s = start_s
        self.offset_base = 0.0
        self.ramps: list[tuple[float, float, float]] = []
        self.committed: set[int] = set()
        self.go_lit: set[int] = set()
        self.maneuver = ""            # "", "lane_change", "overtake" (through the oncoming lane), "nudge"
        self.maneuver_end_s = 0.0
        self.lane_fid = start_fid
        self.ref_heading = h
        self.odo = 0.0
        self._a_lat, self._a_lat_path = np.zeros(0), None  # `_speed_caps`' per-lane bound, for this path
        self.wait_since: float | None = None  # waiting behind a static obstacle (`_note_wait`)
        self.wait_at = np.nan
        self.why = "free"             # what limits the speed this step (see `step`)
        self.wander = draw_wander(rng, cfg.wander_amplitude_m, cfg.wander_wavelength_m)

    # ------------------------------------------------------------------ planning
    def _choose_out(self, rb_fid: int, from_lane: int | None = None) -> int:
        net = self.net
        outs: dict[int, str] = {}
        lanes = [from_lane] if from_lane is not None else net.roadblocks[rb_fid].lane_fids
        for lf in lanes:
            for c in net.lanes[lf].successors:
                outs[net.lanes[net.lanes[c].successors[0]].group_fid] = net.lanes[c].turn
        keys = sorted(outs)
        w = np.array([self.cfg.turn_weights[("straight", "left", "right").index(outs[k])] for k in keys])
        return keys[int(self.rng.choice(len(keys), p=w / w.sum()))]

    def _extend_plan(self) -> None:
        net = self.net
        total = sum(net.lanes[f].length for f in self.plan)
        while total < self.cfg.plan_horizon_m + 60.0:
            last = net.lanes[self.plan[-1]]
            if last.kind == "connector":
                nxt = last.successors[0]
            else:
                rb = last.group_fid
                if rb not in self.desired_out:
                    self.desired_out[rb] = self._choose_out(rb)
                want = self.desired_out[rb]
                options = [c for c in last.successors if net.lanes[net.lanes[c].successors[0]].group_fid == want]
                if not options:  # reachable only after a lane change; plan the lane's own choice for now
                    options = sorted(last.successors)
                nxt = options[0]
            self.plan.append(nxt)
            total += net.lanes[nxt].length

    def _rebuild(self, plan: list[int]) -> None:
        self.plan = list(plan)
        self._extend_plan()
        self.path = LanePath(self.net, self.plan).arrays()

    def offset(self, s: np.ndarray) -> np.ndarray:
        """(...) lateral offset of the reference at path arc length s."""
        s = np.asarray(s, dtype=np.float64)
        d = np.full(s.shape, self.offset_base)
        for s0, s1, dd in self.ramps:
            d = d + dd * smoothstep5((s - s0) / max(s1 - s0, 1e-6))
        return d

    def _trim(self) -> None:
        """Drop lanes far behind and extend the plan ahead; keeps the ego's path coordinate consistent."""
        if self.ramps and not self.ramps_active():
            self.offset_base = self.offset_base + sum(dd for _, _, dd in self.ramps)
            self.ramps = []
        k, _, _ = self.path.lane_at(self.s)
        if k >= 2 and not self.ramps_active():
            shift = self.path.starts[k]
            self.plan = self.plan[k:]
            self.s -= shift
            self.maneuver_end_s -= shift
            self._rebuild(self.plan)
        elif self.path.length - self.s < self.cfg.plan_horizon_m:
            for f in self.plan[len(self.path.fids):]:
                self.path.append(f)
            self._extend_plan()
            for f in self.plan[len(self.path.fids):]:
                self.path.append(f)
            self.path.arrays()

    def _wander_gain(self, s: float) -> float:
        """1 away from manoeuvres, fading smoothly to 0 over the 10 m before a lateral ramp and back after it:
        a lane change or a pass keeps its planned clearance."""
        if not self.ramps:
            return 1.0
        a, b = min(r[0] for r in self.ramps), max(r[1] for r in self.ramps)
        return float(1.0 - smoothstep5((s - a + 10.0) / 10.0) + smoothstep5((s - b) / 10.0))

    def _turn_inset(self, s: float) -> float:
        """Lateral offset (m, left positive) at path arc length s: a right turn is taken up to
        `right_turn_inset_m` towards the kerb (reached smoothly by the connector's middle and held to its
        end), back to the lane centre over the first `turn_inset_exit_m` of the lane after it, away from
        the traffic on the left that the turn's exit heads towards."""
        cfg = self.cfg
        k, fid, s_in = self.path.lane_at(s)
        ln = self.net.lanes[fid]
        if ln.kind == "connector" and ln.turn == "right":
            return -cfg.right_turn_inset_m * float(smoothstep5(np.array(2.0 * s_in / ln.length)))
        if k > 0 and s_in < cfg.turn_inset_exit_m:
            prev = self.net.lanes[self.path.fids[k - 1]]
            if prev.kind == "connector" and prev.turn == "right":
                return -cfg.right_turn_inset_m * float(1.0 - smoothstep5(np.array(s_in / cfg.turn_inset_exit_m)))
        return 0.0

    def ramps_active(self) -> bool:
        return bool(self.ramps) and any(self.s < s1 + 1.0 for _, s1, _ in self.ramps)

    # ------------------------------------------------------------------ perception helpers
    def corridor_leader(self, objs: dict[str, np.ndarray], horizon_m: float = 70.0
                        ) -> tuple[float, float, int, bool]:
        """Nearest object in the ego's corridor along the (offset) reference.

        Args:
            objs: arrays over N objects: xy (N, 2), yaw (N,), size (N, 3), vxy (N, 2), static (N,) bool,
                is_vru (N,) bool (pedestrians and bicycles: their motion 1.5 s ahead counts too), ident (N,) int.
        Returns:
            (bumper gap m, speed along the path m/s, object index or -1, object is static).
        """
        if len(objs["yaw"]) == 0:
            return np.inf, 0.0, -1, False
        near = np.nonzero(np.hypot(objs["xy"][:, 0] - self.x, objs["xy"][:, 1] - self.y) < horizon_m + 15.0)[0]
        if len(near) == 0:
            return np.inf, 0.0, -1, False
        sub = {k: v[near] for k, v in objs.items()}
        gap, vl, i, st = self._corridor(sub, horizon_m)
        return gap, vl, (int(near[i]) if i >= 0 else -1), st

    def _corridor(self, objs: dict[str, np.ndarray], horizon_m: float) -> tuple[float, float, int, bool]:
        p = self.path
        lo = int(np.searchsorted(p.s, self.s))
        hi = int(np.searchsorted(p.s, self.s + horizon_m))
        idx = np.arange(lo, max(hi, lo + 2), 2)
        idx = idx[idx < len(p.s)]
        off = self.offset(p.s[idx])
        h = p.heading[idx]
        pts = p.xy[idx] + off[:, None] * np.stack([-np.sin(h), np.cos(h)], axis=1)  # (M, 2)
        best = (np.inf, 0.0, -1, False)
        for xy, shift_t in ((objs["xy"], 0.0), (objs["xy"] + 1.5 * objs["vxy"], 1.5)):
            d = np.linalg.norm(xy[:, None, :] - pts[None, :, :], axis=-1)  # (N, M)
            j = np.argmin(d, axis=1)
            dmin = d[np.arange(len(j)), j]
            rel = objs["yaw"] - h[j]
            l, w = objs["size"][:, 0], objs["size"][:, 1]
            lat_ext = 0.5 * (np.abs(l * np.sin(rel)) + np.abs(w * np.cos(rel)))
            lon_ext = 0.5 * (np.abs(l * np.cos(rel)) + np.abs(w * np.sin(rel)))
            inside = dmin < 0.5 * EGO_WIDTH_M + lat_ext + 0.35
            s_obj = p.s[idx][j]
            ahead = s_obj > self.s + 0.5
            gap = s_obj - self.s - EGO_FRONT_M - lon_ext
            if shift_t > 0:  # prediction: people and bicycles moving into the corridor
                inside &= objs["is_vru"]
            ok = inside & ahead
            if np.any(ok):
                i = int(np.argmin(np.where(ok, gap, np.inf)))
                if gap[i] < best[0]:
                    vlon = float(objs["vxy"][i] @ np.array([np.cos(h[j[i]]), np.sin(h[j[i]])]))
                    if shift_t > 0:
                        vlon = 0.0
                    best = (float(gap[i]), vlon, i, bool(objs["static"][i]))
        return best

    # ------------------------------------------------------------------ one step
    def step(self, t: float, dt: float, objs: dict[str, np.ndarray], occ: Occupancy,
             junction_busy: dict[int, set[int]], crosswalk_busy: dict[int, list[tuple[float, float]]],
             decide: bool) -> None:
        cfg, net, p = self.cfg, self.net, self.path
        # --- where am I
        self.s, _ = p.project(np.array([self.x, self.y]), self.s)
        k, lane_fid, s_in = p.lane_at(self.s)
        self.lane_fid = lane_fid
        self.ref_heading = p.pose_at(self.s)[2]
        gap, v_lead, lead_i, lead_static = self.corridor_leader(objs)

        if decide and not self.ramps_active() and not self._queued(t, gap, lead_static):
            self.maneuver = ""
            self._maybe_change_lane(lane_fid, s_in, k, gap, lead_i, lead_static, objs, occ)
            p = self.path
            k, lane_fid, s_in = p.lane_at(self.s)
            gap, v_lead, lead_i, lead_static = self.corridor_leader(objs)

        # --- longitudinal
        v0 = float(p.speed[min(int(np.searchsorted(p.s, self.s)), len(p.s) - 1)])
        # static obstacles: stop well back, so that there is room to steer around them (unless given up on)
        self._note_wait(t, gap, lead_static)
        extra = cfg.static_extra_gap_m if lead_static and not self._queued(t, gap, lead_static) else 0.0
        acc = float(idm_accel(self.v, v0, gap - extra, v_lead, cfg.idm))
        lead_name = str(objs["name"][lead_i]) if lead_i >= 0 else ""
        # the leader along the lane graph: vehicles ahead on the planned lanes and on connectors merging
        # into the same lane (aligned at the merge point), which the corridor sees late or not at all
        centre = self.s + 0.5 * (EGO_FRONT_M - EGO_REAR_M)
        lgap, lv = lane_leader(net, p, centre, EGO_FRONT_M + EGO_REAR_M, -1, occ)
        lead = (gap, v_lead)
        if lgap < np.inf:
            a_lane = float(idm_accel(self.v, v0, lgap, lv, cfg.idm))
            if lgap < gap:
                lead = (lgap, lv)
            if a_lane < acc:
                acc, lead_name, gap = a_lane, "vehicle", min(gap, lgap)
        # through a two-lane corner, the car ahead in the next lane over is not rounded alongside: dropped
        # back from at the normal deceleration (never an emergency stop; where it does not suffice, the corner
        # is rounded alongside as before)
        cgap, cv = corner_twin_leader(net, p, centre, EGO_FRONT_M + EGO_REAR_M, -1, occ)
        if cgap < np.inf:
            a_twin = float(idm_accel(self.v, v0, cgap, cv, cfg.twin_idm))
            if a_twin < acc:
                acc, lead_name = a_twin, "vehicle"
        why = "free"
        if lead_name and acc < 0.5 * cfg.idm.max_accel_mps2 * (1.0 - (self.v / max(v0, 0.1)) ** 4):
            why = "lead_" + lead_name
        stop_gap, stop_why = self._stop_gap(t, k, junction_busy, crosswalk_busy, occ, lead)
        if stop_gap < np.inf:
            a_stop = float(idm_accel(self.v, v0, stop_gap, 0.0, cfg.stop_idm))
            if a_stop < acc:
                acc, why = a_stop, stop_why
        a_curve = self._curve_accel()
        if a_curve < acc:
            acc, why = a_curve, "curve"
        self.why = why
        emergency = gap < cfg.idm.min_gap_m + 0.6 * self.v or stop_gap < 0.4 * self.v
        lo = -(cfg.emergency_decel_mps2 if emergency else cfg.max_decel_mps2)
        acc = float(np.clip(acc, lo, cfg.max_accel_mps2))
        if acc < 0.0:  # soft stop: braking fades out with speed, so the car comes to rest without a jerk
            acc = max(acc, -self.v / cfg.soft_stop_s)
        firm = self.v ** 2 > 2.0 * cfg.idm.comfort_decel_mps2 * max(stop_gap, 0.1)
        jerk = cfg.emergency_jerk_mps3 if emergency else cfg.firm_jerk_mps3 if firm else cfg.max_jerk_mps3
        acc = float(np.clip(acc, self.a - jerk * dt, self.a + jerk * dt))
        if self.v <= 0.0 and acc < 0.0:
            acc = 0.0
        v_new = max(0.0, self.v + acc * dt)
        # --- lateral: pure pursuit on the offset reference
        ld = max(cfg.lookahead_min_m, cfg.lookahead_gain_s * self.v + 3.0)
        st = self.s + ld
        tx, ty, th = p.pose_at(st)
        d = float(self.offset(np.array(st))) + self._wander_gain(st) * wander_at(self.wander, self.odo + ld)[0] \
            + self._turn_inset(st)
        tx, ty = tx - d * np.sin(th), ty + d * np.cos(th)
        alpha = np.arctan2(ty - self.y, tx - self.x) - self.yaw
        alpha = np.arctan2(np.sin(alpha), np.cos(alpha))
        dist = max(np.hypot(tx - self.x, ty - self.y), 1.0)
        steer_cmd = float(np.arctan2(2.0 * EGO_WHEELBASE_M * np.sin(alpha), dist))
        steer_cmd = float(np.clip(steer_cmd, -cfg.max_steer_rad, cfg.max_steer_rad))
        rate = cfg.max_steer_rate_radps * dt
        self.steer = float(np.clip(steer_cmd, self.steer - rate, self.steer + rate))
        v_mid = 0.5 * (self.v + v_new)
        self.yaw_rate = v_mid * np.tan(self.steer) / EGO_WHEELBASE_M
        yaw_mid = self.yaw + 0.5 * self.yaw_rate * dt
        self.x += v_mid * np.cos(yaw_mid) * dt
        self.y += v_mid * np.sin(yaw_mid) * dt
        self.yaw = float(np.arctan2(np.sin(self.yaw + self.yaw_rate * dt), np.cos(self.yaw + self.yaw_rate * dt)))
        self.v, self.a = v_new, acc
        self.odo += v_mid * dt
        self._trim()

    # ------------------------------------------------------------------ waiting behind a static obstacle
    def _waited_for(self, gap: float, lead_static: bool) -> bool:
        """The static obstacle ahead (`gap` m past the front bumper) is the one waited for: its rear within
        2 m of path arc length `wait_at`."""
        return lead_static and abs(self.s + EGO_FRONT_M + gap - self.wait_at) < 2.0

    def _note_wait(self, t: float, gap: float, lead_static: bool) -> None:
        """Track how long the ego has stood at the passing distance behind the same static obstacle (its rear
        at path arc length `wait_at`): `wait_since` is when it came to rest there, None if not."""
        same = self._waited_for(gap, lead_static)
        if lead_static and self.v < 0.3 and gap < self.cfg.idm.min_gap_m + self.cfg.static_extra_gap_m + 3.0:
            if self.wait_since is None or not same:
                self.wait_since, self.wait_at = t, self.s + EGO_FRONT_M + gap
        elif not same:
            self.wait_since = None

    def _queued(self, t: float, gap: float, lead_static: bool) -> bool:
        """True once the ego has waited `static_wait_s` behind the static obstacle ahead without a pass: it
        then pulls up to the normal standing gap and no longer tries to pass it."""
        return (self.wait_since is not None and t - self.wait_since >= self.cfg.static_wait_s
                and self._waited_for(gap, lead_static))

    # ------------------------------------------------------------------ constraints
    def _lateral_accel(self, lane) -> float:
        """The lateral acceleration bound (m/s^2) that sets the curve speed on `lane`."""
        if lane.kind == "connector" and lane.turn == "right":
            return self.cfg.right_turn_lateral_accel_mps2
        return self.cfg.max_lateral_accel_mps2

    def _speed_caps(self, lo: int, hi: int) -> np.ndarray:
        """(hi - lo,) the curve speed (m/s) at path samples lo..hi-1: `_lateral_accel` of their lane over the
        curvature there."""
        p = self.path
        if self._a_lat_path is not p:  # the per-lane bound, once per path
            self._a_lat, self._a_lat_path = np.array([self._lateral_accel(self.net.lanes[f]) for f in p.fids]), p
        return np.sqrt(self._a_lat[p.lane_idx[lo:hi]] / np.maximum(np.abs(p.curvature[lo:hi]), 1e-4))

    def _curve_accel(self) -> float:
        p = self.path
        lo = int(np.searchsorted(p.s, self.s))
        hi = int(np.searchsorted(p.s, self.s + max(40.0, self.v * self.v / 2.0 + 20.0)))
        if hi <= lo:
            return np.inf
        ds = np.maximum(p.s[lo:hi] - self.s, 0.0)
        v_c = self._speed_caps(lo, hi)
        need = (v_c ** 2 - self.v ** 2) / (2.0 * np.maximum(ds, 2.0))
        a = float(np.min(need))
        v_here = float(v_c[0])
        if self.v > v_here:
            a = min(a, (v_here - self.v) / 1.0)
        return a if a < 0 else np.inf

    def _stop_distance(self, dt: float = 0.1) -> float:
        """Metres the ego needs to stop from its speed and acceleration, braking as `step` brakes for a stop
        line it can just make: towards max_decel_mps2 (eased off at low speed, `soft_stop_s`) at the firm
        jerk limit. A decision to go is not flipped to a stop that overshoots the line: the ego would then
        stand with its front in the connector, which NAVSIM's TLC fails for the whole red phase (or, having
        crept in, be committed and cross it on red)."""
        cfg = self.cfg
        v, a, d = self.v, self.a, 0.0
        for _ in range(200):
            if v <= 0.0:
                break
            a = float(np.clip(max(-cfg.max_decel_mps2, -v / cfg.soft_stop_s), a - cfg.firm_jerk_mps3 * dt,
                              a + cfg.firm_jerk_mps3 * dt))
            v_new = max(0.0, v + a * dt)
            d += 0.5 * (v + v_new) * dt
            v = v_new
        return d

    def _junction_clear_s(self, s_end: float, lead: tuple[float, float]) -> float:
        """Seconds (with clear_margin_s) until the ego's rear is 1 m past path arc length s_end (a lit
        connector's end): the approach at the lane's speed, braking into the connector's curve speeds point by
        point (`traffic.time_to_clear`); `lead` (bumper gap m, speed m/s) inside that stretch sets the pace."""
        cfg, p = self.cfg, self.path
        clear = s_end + EGO_REAR_M + 1.0 - self.s
        lo, hi = int(np.searchsorted(p.s, self.s)), int(np.searchsorted(p.s, self.s + clear)) + 1
        v_cap = np.minimum(self._speed_caps(lo, hi), p.speed[lo:hi])
        if lead[0] < clear:  # a vehicle ahead inside the junction sets the pace
            v_cap = np.minimum(v_cap, leader_envelope(p.s[lo:hi] - self.s, lead[1], cfg.lead_accel_mps2))
        # from the speed the ego keeps once braking has eased off (the jerk limit): a decision to go taken
        # while braking for the light would otherwise flip back to a stop that is then too late
        v_go = self.v - (self.a * self.a / (2.0 * cfg.max_jerk_mps3) if self.a < 0.0 else 0.0)
        x = np.concatenate([[self.s], p.s[lo:hi]])
        return time_to_clear(x, np.concatenate([v_cap[:1], v_cap]), max(v_go, 0.0), cfg.clear_accel_mps2,
                             cfg.idm.comfort_decel_mps2) + cfg.clear_margin_s

    def _stop_gap(self, t: float, k0: int, junction_busy: dict[int, set[int]],
                  crosswalk_busy: dict[int, list[tuple[float, float]]],
                  occ: Occupancy, lead: tuple[float, float] = (np.inf, 0.0)) -> tuple[float, str]:
        """Bumper gap to the nearest stop point ahead (inf if none) and why the ego stops there: "red"
        (red light), "amber" (green or amber that turns red before the ego could clear the junction),
        "junction_busy" (cross traffic inside), "yield" (a permissive left turn yields to oncoming
        traffic), "exit_blocked" (no room after the junction) or "crosswalk" (people on it). `lead`: (bumper
        gap m, speed m/s) of the vehicle ahead, which caps the speed at which a junction can be cleared."""
        net, p, cfg = self.net, self.path, self.cfg
        front = self.s + EGO_FRONT_M
        if self.v < 0.5:  # a decision to go does not outlast a stop (e.g. for people on a crosswalk before the line)
            self.go_lit.clear()
        for k in range(k0, len(p.fids)):
            start = p.starts[k]
            if start - self.s > 90.0:
                break
            ln = net.lanes[p.fids[k]]
            for c0, c1, cw in ln.crosswalks:
                stop = start + c0 - cfg.stop_margin_m
                # people walking towards its part of it are waited for if they get there before the ego,
                # at its speed, has crossed it (its rear past the far edge)
                crossed = (start + c1 - front + EGO_FRONT_M + EGO_REAR_M) / max(self.v, 2.0)
                look = float(np.clip(crossed, *cfg.crosswalk_look_s))
                if stop > front - 0.5 and crosswalk_blocked(net, ln.fid, cw, crosswalk_busy, horizon_s=look):
                    return stop - front, "crosswalk"
            if ln.kind != "connector" or ln.fid in self.committed:
                continue
            stop = start - cfg.stop_margin_m
            # in once the front is in the connector: a stop that overshoots the line still stops short of it
            # (NAVSIM's TLC tests the ego polygon against the red connector's polygon)
            if start < front - 0.3:
                self.committed.add(ln.fid)
                continue
            box_full = exit_blocked(net, ln.fid, EGO_FRONT_M + EGO_REAR_M, occ, -1)
            if not ln.lit:
                if box_full:
                    return stop - front, "exit_blocked"
                self.committed.add(ln.fid)
                continue
            cross = bool(junction_busy.get(ln.intersection_fid, set()) - {ln.phase})
            yield_left = ln.turn == "left" and must_yield(net, ln.fid, occ, -1, cfg.left_turn_gap_s)
            # a left turner from the other side that has started across the ego's connector goes first
            if ln.turn != "left" and not yield_left:
                yield_left = left_turn_first(net, ln.fid, occ, -1, self.v, stop - front, cfg.left_turn_after_s)
            busy = cross or box_full or yield_left
            red, t_red = net.light_state(ln.fid, t)
            gap = stop - front
            need = self.v ** 2 / (2.0 * max(gap, 0.1))
            if not red and not busy and t_red > self._junction_clear_s(start + ln.length, lead):
                self.go_lit.add(ln.fid)  # go (re-checked every step until the front is past the line)
                continue
            if ln.fid in self.go_lit and not red and (need > cfg.max_decel_mps2 or self._stop_distance() > gap):
                continue  # decided to go and too close to stop short of the line: keep going
            self.go_lit.discard(ln.fid)
            why = "red" if red else ("junction_busy" if cross else "exit_blocked" if box_full
                                     else "yield" if yield_left else "amber")
            return gap, why
        return np.inf, ""

    # ------------------------------------------------------------------ lane changes and overtaking
    def _maybe_change_lane(self, lane_fid, s_in, k, gap, lead_i, lead_static, objs, occ) -> None:
        net, cfg = self.net, self.cfg
        lane = net.lanes[lane_fid]
        blocked = lead_i >= 0 and lead_static and gap < 50.0
        if lane.kind != "lane" or (self.v < 2.0 and not blocked):
            return
        remaining = lane.length - s_in
        # about 4 s for the change (a peak lateral acceleration near 1 m/s^2 for 3.5 m): NAVSIM re-simulates
        # the logged poses with an LQR that starts from zero steering, and quicker changes overshoot
        l_lc = float(np.clip(cfg.lane_change_time_s * self.v, 30.0 if not blocked else 16.0, 70.0))
        target = None
        want = self.desired_out.get(lane.group_fid)
        if blocked:
            for cand in (lane.left_fid, lane.right_fid):
                if cand is not None:
                    target = cand
                    break
            if target is None:
                self._maybe_overtake(lane, s_in, gap, lead_i, objs, occ)
                return
        elif want is not None:
            reach = [c for c in lane.successors if net.lanes[net.lanes[c].successors[0]].group_fid == want]
            if not reach:
                rb_lanes = net.roadblocks[lane.group_fid].lane_fids
                good = [f for f in rb_lanes
                        if any(net.lanes[net.lanes[c].successors[0]].group_fid == want for c in net.lanes[f].successors)]
                if good:
                    i_cur = rb_lanes.index(lane_fid)
                    i_good = rb_lanes.index(good[0]) if rb_lanes.index(good[0]) < i_cur else rb_lanes.index(good[-1])
                    target = lane.left_fid if i_good < i_cur else lane.right_fid
        if target is None:
            return
        if remaining < l_lc + 12.0 or not self._target_free(target, occ, l_lc) \
                or self._static_in_lane(target, objs, l_lc + 25.0):
            if not blocked and remaining < l_lc + 12.0:  # give up this turn, take one from this lane
                self.desired_out[lane.group_fid] = self._choose_out(lane.group_fid, from_lane=lane_fid)
                self._rebuild(self.plan[:k + 1])
            return
        tp = LanePath(net, [target]).arrays()
        s_t, d_t = tp.project(np.array([self.x, self.y]), s_in, window_m=30.0)
        if blocked:
            self.desired_out.pop(lane.group_fid, None)
        self._rebuild([target])
        self.s = s_t
        self.offset_base = d_t
        self.ramps = [(s_t, s_t + l_lc, -d_t)]
        self.maneuver = "lane_change"
        self.committed = set()

    def _static_in_lane(self, fid: int, objs: dict[str, np.ndarray], ahead_m: float) -> bool:
        """True if a static object or a stopped vehicle overlaps lane `fid` (plus its successors) from
        just behind the ego to `ahead_m` ahead of it."""
        if len(objs["yaw"]) == 0:
            return False
        cand = objs["static"] | (np.hypot(objs["vxy"][:, 0], objs["vxy"][:, 1]) < 0.5)
        d_ego = np.hypot(objs["xy"][:, 0] - self.x, objs["xy"][:, 1] - self.y)
        sel = np.nonzero(cand & (d_ego < ahead_m + 10.0))[0]
        if len(sel) == 0:
            return False
        plan = [fid] + list(self.net.lanes[fid].successors[:1])
        tp = LanePath(self.net, plan).arrays()
        s_t, _ = tp.project(np.array([self.x, self.y]), tp.length / 2, window_m=tp.length)
        keep = (tp.s > s_t - 6.0) & (tp.s < s_t + ahead_m)
        pts = tp.xy[keep]
        if len(pts) == 0:
            return False
        dist = np.linalg.norm(objs["xy"][sel][:, None, :] - pts[None], axis=-1)  # (N, M)
        j = np.argmin(dist, axis=1)
        d = dist[np.arange(len(sel)), j]
        rel = objs["yaw"][sel] - tp.heading[keep][j]
        lat_ext = 0.5 * (np.abs(objs["size"][sel, 0] * np.sin(rel)) + np.abs(objs["size"][sel, 1] * np.cos(rel)))
        half = 0.5 * self.net.lanes[fid].width_m
        return bool(np.any(d < half + lat_ext - 0.2))

    def _target_free(self, target: int, occ: Occupancy, l_lc: float) -> bool:
        net = self.net
        tl = net.lanes[target]
        tp = LanePath(net, [target]).arrays()
        s_t, _ = tp.project(np.array([self.x, self.y]), tp.length / 2, window_m=tp.length)
        for so, vo, lo, io in occ.by_lane.get(target, ()):
            if so >= s_t:
                if so - s_t - 0.5 * lo - EGO_FRONT_M < max(10.0, 1.2 * self.v) + max(0.0, (self.v - vo) * 3.0):
                    return False
            else:
                if s_t - so - 0.5 * lo - EGO_REAR_M < max(10.0, 1.5 * vo) + max(0.0, (vo - self.v) * 3.0):
                    return False
        for pred in tl.predecessors:  # vehicles about to enter the target lane from behind
            for so, vo, lo, io in occ.by_lane.get(pred, ()):
                if s_t + net.lanes[pred].length - so < max(12.0, 2.0 * vo):
                    return False
        return tl.length - s_t > l_lc + 12.0

    def _pass_extent(self, lane, lead_i: int, s_obs0: float, ramp_m: float, objs: dict[str, np.ndarray]
                     ) -> tuple[tuple[float, float], tuple[float, float]]:
        """What one pass of the blocking static object `lead_i` (its rear at path arc length s_obs0) goes by,
        the whole chain first and then the shortest pass: ((path arc length where the passed objects end,
        their left edge m from the reference, left positive), (the same for the shortest pass)).

        Passed: the blocking object; every static object within 12 m of it (a work zone is several cones and
        a barrier) on the ego's side of the road (cars parked across the road are not in the way); and, in a
        chain, every static object that would stand within the pass clearance of the ego back at the lane's
        centre before its return (`ramp_m` long, starting 9 m after the passed objects) is over: the ego
        stays out instead of heading back in at a car parked a little into the lane 20 m on (NAVSIM's TTC
        projects its box straight along the heading, into that car). The shortest pass: the blocking object
        and its group only, ending at the blocking object's far end.
        """
        cfg = self.cfg
        idx = np.nonzero(objs["static"] & (np.hypot(objs["xy"][:, 0] - self.x, objs["xy"][:, 1] - self.y)
                                           < s_obs0 - self.s + 150.0))[0]
        geo: dict[int, tuple[float, float, float, float]] = {}  # object -> (s, d, lateral, longitudinal half extent)
        for i in idx:
            hint = self.s + float(np.hypot(objs["xy"][i, 0] - self.x, objs["xy"][i, 1] - self.y))
            s_i, d_i = self.path.project(objs["xy"][i], hint, window_m=25.0)
            rel = float(objs["yaw"][i]) - float(self.path.pose_at(s_i)[2])
            ln, wd = float(objs["size"][i][0]), float(objs["size"][i][1])
            geo[int(i)] = (s_i, d_i, 0.5 * (abs(ln * np.sin(rel)) + abs(wd * np.cos(rel))),
                           0.5 * (abs(ln * np.cos(rel)) + abs(wd * np.sin(rel))))
        lead_xy = objs["xy"][lead_i]
        passed = {lead_i} | {i for i in geo if np.hypot(*(objs["xy"][i] - lead_xy)) < 12.0
                             and geo[i][1] <= 0.5 * lane.width_m + 0.5}
        end = s_obs0 + float(objs["size"][lead_i][0])
        shortest = (end, max(geo[i][1] + geo[i][2] for i in passed))
        end = max(end, max(geo[i][0] + geo[i][3] for i in passed))
        in_way = -(0.5 * EGO_WIDTH_M + cfg.pass_clearance_m)  # a left edge beyond this is in the ego's way
        while True:
            more = {i for i in geo if i not in passed and s_obs0 < geo[i][0] - geo[i][3] < end + 9.0 + ramp_m
                    and geo[i][1] + geo[i][2] > in_way and geo[i][1] <= 0.5 * lane.width_m + 0.5}
            if not more:
                break
            passed |= more
            end = max(end, max(geo[i][0] + geo[i][3] for i in more))
        return (end, max(geo[i][1] + geo[i][2] for i in passed)), shortest

    def _pass_conflicts(self, lane, onc, up0: float, dn1: float, occ: Occupancy) -> bool:
        """Whether a pass through the oncoming lane `onc` from path arc length up0 to dn1 is ruled out now:
        a crosswalk in the zone, or an oncoming car that reaches it before the ego has left it."""
        net = self.net
        lane_start = self.path.starts[self.path.lane_at(self.s)[0]]
        if any(c0 - 5.0 < dn1 - lane_start and c1 + 5.0 > up0 - lane_start for c0, c1, _ in lane.crosswalks):
            return True  # never stop in the oncoming lane for people crossing: no overtaking over a crosswalk
        dist = dn1 - self.s  # time to leave the zone, accelerating at 1.5 m/s^2 from the current speed
        t_man = (-self.v + np.sqrt(self.v ** 2 + 3.0 * dist)) / 1.5 + 1.0
        zone_end = dn1 + 10.0
        # an oncoming car conflicts if it reaches the manoeuvre zone before the ego has left it
        for so, vo, lo, io in occ.by_lane.get(onc.fid, ()):
            s_eq = lane_start + lane.length * (1.0 - so / onc.length)
            if s_eq > self.s - 5.0 and s_eq - vo * t_man < zone_end:
                return True
        for pred in onc.predecessors:
            for pp in [pred] + list(net.lanes[pred].predecessors):
                base = lane_start + lane.length + (net.lanes[pred].length if pp != pred else 0.0)
                for so, vo, lo, io in occ.by_lane.get(pp, ()):
                    if pp != pred and occ.next_fid.get(io, pred) != pred:
                        continue  # it turns elsewhere at the junction, not into the oncoming lane
                    if base + net.lanes[pp].length - so - vo * t_man < zone_end:
                        return True
        return False

    def _maybe_overtake(self, lane, s_in, gap, lead_i, objs, occ) -> None:
        net, cfg = self.net, self.cfg
        if lane.oncoming_fid is None or len(net.roadblocks[lane.group_fid].lane_fids) != 1 or gap < 4.0:
            return
        s_obs0 = self.s + EGO_FRONT_M + gap
        # the shift out takes about lane_change_time_s at the current speed (at least 6 m, from a stop behind
        # the obstacle): when it does not fit before the obstacle, keep slowing down behind it and decide again
        up1 = s_obs0 - cfg.pass_shift_done_m
        available = up1 - (self.s + 1.0)
        required = max(6.0, cfg.lane_change_time_s * self.v)
        if available < required:
            return
        up0 = up1 - min(available, max(required, 28.0))
        ramp_m = float(np.clip(cfg.lane_change_time_s * max(self.v, 6.0), 20.0, 45.0))  # the return's length
        lane_start = self.path.starts[self.path.lane_at(self.s)[0]]
        onc = net.lanes[lane.oncoming_fid]
        # the whole chain of obstacles in one pass where it fits, else the blocking one (and its group)
        for s_obs1, left_edge in self._pass_extent(lane, lead_i, s_obs0, ramp_m, objs):
            dn0 = s_obs1 + 9.0
            dn1 = dn0 + ramp_m
            if s_obs1 + 30.0 <= lane_start + lane.length and not self._pass_conflicts(lane, onc, up0, dn1, occ):
                break
        else:
            return
        # shift only as far as the obstacles need (their left edge + ego half width + clearance), at most
        # to the oncoming lane's centre: a car pulled over onto the shoulder is passed within the own lane
        w_full = 0.5 * (lane.width_m + onc.width_m) + self.net.config.median_width_m
        # the largest shift that keeps the ego's centre (1.46 m ahead of the rear axle, so off the reference
        # while the heading turns) in its lane, with room for the wander and NAVSIM's re-simulation
        w_in = 0.5 * lane.width_m - 0.45
        need = left_edge + 0.5 * EGO_WIDTH_M
        w = need + cfg.pass_clearance_m
        if w > w_in and need + cfg.pass_in_lane_clearance_m <= w_in:
            w = w_in
        w = float(np.clip(w, 0.6, w_full - 0.35))  # the far side stays inside the oncoming lane
        self.ramps = [(up0, up1, w), (dn0, dn1, -w)]
        self.offset_base = 0.0
        self.maneuver = "overtake" if w > w_in else "nudge"
