"""What the expert does in each scene of a synthetic log: the situation labels behind synth's behaviour mix.

What it computes: for every NAVSIM scene window of a simulated log (4 history + 10 future frames at 2 Hz,
frame_interval 1, the windows of the synth_* splits), the set of situations that occur in the scene's
4 s future (10 Hz traces of `world.SimResult`; a scene can carry several labels):

  lane_change        the ego changes lanes (to reach its turn or around a blocked lane)
  pass_obstacle      it passes a static obstacle: within its lane ("nudge") or through the oncoming lane
  turn_left / turn_right / junction_straight   it drives a left / right / straight junction connector
  follow_lead        a vehicle ahead limits its speed in >= 25 % of the steps while moving
  stop_for_lead      it stands (< 0.3 m/s) behind a vehicle
  stop_red_light     it stands at a red light (or an amber it cannot clear)
  yield_vehicle      it waits (< 2 m/s) for oncoming traffic (permissive left), cross traffic or a full exit
  yield_pedestrian   it waits (< 2 m/s) for people on a crosswalk or in its path
  start_from_stop    it sets off from a stop (< 0.5 m/s now, > 2 m/s within the 4 s)
  cruise             none of the above

The driving command is not a label here: it is written per frame from the route as OpenScene computes it
(`world.driving_commands`). Units: seconds, metres per second.
"""
from __future__ import annotations

import numpy as np

SITUATIONS = ("lane_change", "pass_obstacle", "turn_left", "turn_right", "junction_straight", "follow_lead",
              "stop_for_lead", "stop_red_light", "yield_vehicle", "yield_pedestrian", "start_from_stop", "cruise")
_STOPPED_MPS = 0.3
_WAITING_MPS = 2.0


def scene_situations(ego: np.ndarray, lane_turns: list[str], maneuvers: list[str], reasons: list[str],
                     frame_steps: np.ndarray, *, num_history: int = 4, num_future: int = 10,
                     steps_per_frame: int = 5) -> list[tuple[int, set[str]]]:
    """Situation labels of every scene window of one log.

    Args:
        ego: (T, 6) 10 Hz ego traces (x, y, yaw, v, a, yaw_rate).
        lane_turns: (T,) turn of the lane the ego is on ("" on lanes; "left"/"right"/"straight" on connectors).
        maneuvers, reasons: (T,) the expert's manoeuvre and speed limiter per step (`world.SimResult`).
        frame_steps: (F,) 10 Hz step of each 2 Hz frame.
        num_history, num_future: the window (frames); steps_per_frame: 10 Hz steps per frame.
    Returns:
        [(current frame index, labels)] for every window, in frame order.
    """
    v = ego[:, 3]
    n_frames = len(frame_steps)
    out = []
    for f in range(num_history - 1, n_frames - num_future):
        a = int(frame_steps[f])
        b = min(a + 8 * steps_per_frame, len(v) - 1)  # the 4 s (8 poses) NAVSIM scores
        sl = slice(a, b + 1)
        man, why, turns, vv = maneuvers[sl], reasons[sl], lane_turns[sl], v[sl]
        labels: set[str] = set()
        if "lane_change" in man:
            labels.add("lane_change")
        if "overtake" in man or "nudge" in man:
            labels.add("pass_obstacle")
        for turn, name in (("left", "turn_left"), ("right", "turn_right"), ("straight", "junction_straight")):
            if turn in turns:
                labels.add(name)
        lead_moving = [w.startswith("lead_vehicle") and s > 1.0 for w, s in zip(why, vv)]
        if np.mean(lead_moving) >= 0.25:
            labels.add("follow_lead")
        for w, s in zip(why, vv):
            if s < _STOPPED_MPS and w.startswith("lead_vehicle"):
                labels.add("stop_for_lead")
            if s < _STOPPED_MPS and w in ("red", "amber"):
                labels.add("stop_red_light")
            if s < _WAITING_MPS and w in ("yield", "junction_busy", "exit_blocked"):
                labels.add("yield_vehicle")
            if s < _WAITING_MPS and (w == "crosswalk" or w.startswith("lead_pedestrian")):
                labels.add("yield_pedestrian")
        if v[a] < 0.5 and vv.max() > 2.0:
            labels.add("start_from_stop")
        out.append((f, labels or {"cruise"}))
    return out


def situation_shares(per_scene: list[set[str]]) -> dict[str, float]:
    """Share of scenes (0..1) that carry each label of SITUATIONS (labels overlap, so shares do not add up)."""
    n = max(len(per_scene), 1)
    return {s: sum(s in labels for labels in per_scene) / n for s in SITUATIONS}
