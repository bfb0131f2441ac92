"""Measurement: how well the synthetic world's expert ego scores on NAVSIM's metrics (v1 PDMS, v2 EPDMS).

Per seed: generates a small world (`cddrive synth`, no LiDAR, no cameras, every log in synth_train), extracts
the expert trajectories (`cddrive extract`), builds the metric caches through `cddrive score` (v1 and v2), then
re-scores every scene with the human penalty filter OFF (the expert is the human here, so the filter
would hide its failures) and, for v2, the two-frame extended comfort chained over consecutive frames of
each log (the simulated plan of the frame 0.5 s earlier). Prints the mean sub-scores per seed and over all
seeds pooled (every scene counts once), the failing frames per sub-score, the overlaps in the world
itself (frames in which the ego's box meets an object's, or two vehicles' boxes meet, read from the written
logs) and where v1 EP is lost (by what limited the expert's speed, `ep_loss_by_reason`), and writes the
tables as expert_quality.md / .json under --out. This is a measurement, not a test.
Real human driving on navtest scores about 0.95 PDMS (v1): NC 1.0, DAC 1.0, EP 0.875, TTC 1.0, C 0.999.

Usage: python benchmarks/expert_quality.py [--logs 24] [--frames 40] [--seeds 3 4 5] [--workers 2] [--out DIR]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import shapely

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipelines.pdm.config import get_config  # noqa: E402
from pipelines.pdm.metrics import box_corners, polygons_from_corners  # noqa: E402
from pipelines.pdm.scorer import score_trajectories  # noqa: E402
from pipelines.pdm.stages import subscore_columns  # noqa: E402
from pipelines.pdm.store import MetricCacheStore  # noqa: E402
from pipelines.scenes.logs import list_logs, read_log  # noqa: E402
from pipelines.synth.traffic import EGO_FRONT_M, EGO_REAR_M, EGO_WIDTH_M  # noqa: E402

CLI = [str(Path(sys.executable).parent / "cddrive")]  # the console script of this environment


def _run(args: list[str]) -> None:
    r = subprocess.run(CLI + args, capture_output=True, text=True, cwd=ROOT)
    if r.returncode:
        raise SystemExit(f"{' '.join(args[:1])} failed:\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")


def world_keys(logs: int, frames: int, seed: int) -> dict:
    """The [synth] keys (`SynthConfig` fields) of a seed's world: no LiDAR, no cameras, no nav splits, every
    log in synth_train (all are scored). `build` writes the world from them, `ep_loss_by_reason` re-simulates it."""
    return {"logs": logs, "frames_per_log": frames, "seed": seed, "lidar": False, "cameras": "none",
            "test_fraction": 0.0, "nav_splits": False}


def build(d: Path, logs: int, frames: int, seed: int, workers: int) -> None:
    """World, expert trajectories and the v1/v2 metric caches under `d`."""
    root = d / "root"
    keys = world_keys(logs, frames, seed)
    (d / "synth.toml").write_text("[synth]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in keys.items()))
    _run(["synth", "--out", str(root), "--config", str(d / "synth.toml"), "--workers", str(workers)])
    _run(["extract", "--split", "synth_train", "--data-root", str(root), "--out", str(d / "x.parquet"),
          "--workers", str(workers)])
    t = pq.read_table(d / "x.parquet")
    fp = t.column("future_poses").to_pylist()
    pq.write_table(pa.table({"token": t.column("token"), "candidate": ["expert"] * len(fp),
                             "poses": [np.asarray(p, dtype=np.float64).reshape(-1).tolist() for p in fp]}),
                   d / "cand.parquet")
    for b in ("v2", "v1"):
        _run(["score", "--split", "synth_train", "--data-root", str(root), "--maps-root", str(root / "maps"),
              "--trajectories", str(d / "cand.parquet"), "--out", str(d / f"s_{b}.parquet"), "--benchmark", b,
              "--workers", str(workers), "--cache-dir", str(d / f"mc_{b}")])


def score_filter_off(d: Path) -> dict[str, dict]:
    """Per benchmark: mean sub-scores and per-frame rows, human filter off, v2 EC chained over frames."""
    t = pq.read_table(d / "x.parquet").to_pydict()
    order = sorted(range(len(t["token"])), key=lambda i: (t["log_name"][i], t["timestamp_us"][i]))
    out = {}
    for b in ("v2", "v1"):
        cfg = get_config(b)
        store = MetricCacheStore(d / f"mc_{b}", b)
        cols: dict[str, list[float]] = {}
        rows, prev = [], None
        for i in order:
            tok = t["token"][i]
            if tok not in store:
                prev = None
                continue
            ctx = store.load(tok)
            poses = np.asarray(t["future_poses"][i], dtype=np.float64).reshape(1, -1, 3)
            kw = {}
            if b == "v2" and prev is not None and prev[0] == t["log_name"][i] \
                    and t["timestamp_us"][i] - prev[1] == 500_000:
                kw = dict(previous_states=prev[2], previous_t0_us=prev[1])
            scored, states = score_trajectories(ctx, poses, 0.5, cfg, human_filter=False, return_states=True, **kw)
            sub = subscore_columns(scored)
            if b == "v2":
                prev = (t["log_name"][i], t["timestamp_us"][i], states)
            row = {k: float(v[0]) for k, v in sub.items()}
            row.update(token=tok, log=t["log_name"][i], ts=int(t["timestamp_us"][i]))
            rows.append(row)
            for k, v in sub.items():
                cols.setdefault(k, []).append(float(v[0]))
        means = {k: float(np.nanmean(v)) for k, v in cols.items() if not all(x != x for x in v)}
        out[b] = {"means": means, "rows": rows}
    return out


def ep_loss_by_reason(d: Path, rows: list[dict], logs: int, frames: int, seed: int) -> dict[str, float]:
    """Where v1 EP is lost: each scene's 1 - EP split over what limited the expert's speed in the scene's 4 s
    future (the share of its 10 Hz steps per `Ego.why` reason: "free", "curve", "lead_<class>", "red",
    "amber", "yield", "junction_busy", "crosswalk", ...), summed over scenes and divided by their number (the
    values add up to 1 - mean EP). The logs are re-simulated (a world is a pure function of its config); the
    re-simulated ego must match the written one."""
    from pipelines.synth.stage import SynthConfig, city_of, log_name, network_for
    from pipelines.synth.world import simulate_log

    cfg = SynthConfig(**world_keys(logs, frames, seed))
    loss = {r["token"]: 1.0 - r["ego_progress"] for r in rows}
    out: dict[str, float] = {}
    for li in range(logs):
        log = read_log(d / "root" / "navsim_logs" / "synth" / f"{log_name(li, frames)}.pkl")
        net = network_for(city_of(li, cfg.maps), cfg.seed, cfg.network)
        sim = simulate_log(net, cfg.world_config(), np.random.default_rng([cfg.seed, li]))
        written = np.stack([f.ego_translation[:2] for f in log.frames])
        if not np.allclose(sim.ego[sim.frame_steps, :2], written, atol=1e-6):
            raise SystemExit(f"log {li}: the re-simulated ego differs from the written one (config mismatch)")
        for f, frame in enumerate(log.frames):
            if frame.token not in loss:
                continue
            steps = sim.reasons[sim.frame_steps[f]:sim.frame_steps[f] + 40]
            for why in set(steps):
                out[why] = out.get(why, 0.0) + loss[frame.token] * steps.count(why) / len(steps)
    return {k: v / max(len(rows), 1) for k, v in sorted(out.items(), key=lambda kv: -kv[1])}


def world_overlaps(root: Path) -> dict[str, int]:
    """Overlaps in the world itself, read from the written logs: frames in which the ego's box meets an
    object's, and frames in which two vehicles' boxes meet (a collision the simulation let happen)."""
    ego = shapely.box(-EGO_REAR_M, -0.5 * EGO_WIDTH_M, EGO_FRONT_M, 0.5 * EGO_WIDTH_M)  # rear-axle frame
    out = {"frames": 0, "ego_object": 0, "vehicle_vehicle": 0}
    for path in list_logs(root / "navsim_logs" / "synth"):
        for frame in read_log(path).frames:
            out["frames"] += 1
            ann = frame.annotations
            if ann is None or not len(ann):
                continue
            polys = polygons_from_corners(box_corners(ann.boxes[:, [0, 1, 6, 3, 4]]))  # x, y, yaw, l, w
            out["ego_object"] += bool(shapely.intersects(ego, polys).any())
            veh = polys[ann.names == "vehicle"]
            i, j = shapely.STRtree(veh).query(veh, predicate="intersects")
            out["vehicle_vehicle"] += bool((i < j).any())
    return out


#: the columns of the table, per benchmark (NAVSIM's result names)
COLUMNS = {"v1": ("no_at_fault_collisions", "drivable_area_compliance", "ego_progress",
                  "time_to_collision_within_bound", "comfort", "driving_direction_compliance", "score"),
           "v2": ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
                  "traffic_light_compliance", "ego_progress", "time_to_collision_within_bound", "lane_keeping",
                  "history_comfort", "two_frame_extended_comfort", "score")}
SHORT = {"no_at_fault_collisions": "NC", "drivable_area_compliance": "DAC", "driving_direction_compliance": "DDC",
         "traffic_light_compliance": "TLC", "ego_progress": "EP", "time_to_collision_within_bound": "TTC",
         "lane_keeping": "LK", "history_comfort": "HC", "two_frame_extended_comfort": "EC", "comfort": "C",
         "score": "score"}


def _mean(rows: list[dict], key: str) -> float:
    vals = [r[key] for r in rows if key in r and r[key] == r[key]]
    return float(np.mean(vals)) if vals else float("nan")


def table(per_seed: dict[int, dict]) -> str:
    """Markdown table: one row per (benchmark, seed) and a pooled row per benchmark."""
    ov = {k: sum(r["overlaps"][k] for r in per_seed.values()) for k in ("frames", "ego_object", "vehicle_vehicle")}
    lines = [f"In-world overlaps (frames, of {ov['frames']}): ego-object {ov['ego_object']}, "
             f"vehicle-vehicle {ov['vehicle_vehicle']}", ""]
    for b in ("v1", "v2"):
        cols = COLUMNS[b]
        name = "PDMS" if b == "v1" else "EPDMS"
        lines += [f"| {b} | seed | scenes | " + " | ".join(SHORT[c] if c != "score" else name for c in cols) + " |",
                  "|---" * (len(cols) + 3) + "|"]
        pooled: list[dict] = []
        for seed, res in per_seed.items():
            rows = res[b]["rows"]
            pooled += rows
            lines.append(f"| {b} | {seed} | {len(rows)} | " + " | ".join(f"{_mean(rows, c):.3f}" for c in cols) + " |")
        lines.append(f"| {b} | all | {len(pooled)} | " + " | ".join(f"**{_mean(pooled, c):.3f}**" for c in cols) + " |")
        lines.append("")
    n = {seed: len(res["v1"]["rows"]) for seed, res in per_seed.items()}
    reasons: dict[str, float] = {}
    for seed, res in per_seed.items():
        for k, v in res["ep_loss"].items():
            reasons[k] = reasons.get(k, 0.0) + v * n[seed] / sum(n.values())
    total = sum(reasons.values())
    lines += ["v1 EP lost per scene by what limited the expert's speed in the scene's 4 s future (pooled; the "
              f"column adds up to 1 - EP = {total:.3f})", "", "| reason | EP lost | share |", "|---|---|---|"]
    lines += [f"| {k} | {v:.4f} | {v / max(total, 1e-12):.0%} |"
              for k, v in sorted(reasons.items(), key=lambda kv: -kv[1])]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=24)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--seeds", type=int, nargs="+", default=[3])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None, help="keep the worlds and caches here")
    a = ap.parse_args()
    base = a.out or Path(tempfile.mkdtemp(prefix="expert_quality_"))
    base.mkdir(parents=True, exist_ok=True)
    per_seed = {}
    for seed in a.seeds:
        d = base / f"seed{seed}"
        d.mkdir(parents=True, exist_ok=True)
        build(d, a.logs, a.frames, seed, a.workers)
        res = score_filter_off(d)
        res["overlaps"] = world_overlaps(d / "root")
        res["ep_loss"] = ep_loss_by_reason(d, res["v1"]["rows"], a.logs, a.frames, seed)
        (d / "expert_quality.json").write_text(json.dumps(res))
        per_seed[seed] = res
        ov = res["overlaps"]
        print(f"seed {seed}: in-world overlaps in {ov['frames']} frames: ego-object {ov['ego_object']}, "
              f"vehicle-vehicle {ov['vehicle_vehicle']}")
        rows = res["v2"]["rows"]
        t0: dict[str, int] = {}
        for r in rows:
            t0[r["log"]] = min(t0.get(r["log"], r["ts"]), r["ts"])
        print(f"seed {seed}: failing frames per sub-score (v2; log, current frame index)")
        for k in sorted(set(rows[0]) - {"token", "log", "ts", "score", "progress_m", "ego_progress",
                                         "multiplicative_metrics_prod", "unstable"} if rows else ()):
            bad = [(r["log"].split("_")[-3], (r["ts"] - t0[r["log"]]) // 500_000 + 3) for r in rows
                   if r.get(k) == r.get(k) and r.get(k, 1.0) < 1.0]
            print(f"  {k}: {len(bad)} {bad[:12]}")
    md = table(per_seed)
    print(f"expert, human filter off, {a.logs} logs x {a.frames} frames per seed\n\n{md}")
    (base / "expert_quality.md").write_text(md + "\n")
    (base / "expert_quality.json").write_text(json.dumps(
        {str(s): {b: (r[b]["means"] if b in COLUMNS else r[b]) for b in r} for s, r in per_seed.items()}))
    print(f"worlds and scores in {base}")


if __name__ == "__main__":
    main()
