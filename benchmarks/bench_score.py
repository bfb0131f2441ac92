"""Benchmark: scoring 256 candidates in one scene (simulation, PDM-Closed row, v2 human filter included).

Times `score_trajectories` in a single process and prints it next to the reference figures of issue 3
(NAVSIM on a 2-core machine: 41 ms per candidate in v2, 10.5 s per 256 candidates scored the way NAVSIM
evaluates, 2.4 s for 256 in one call) and, when `navsim` is importable, next to NAVSIM measured in the
same run on a synthetic-world scene (one `pdm_score` call per candidate, the way it evaluates).

Scenes, built from our own code only:
- `dense` (default): a hand-built scene of a 4-lane road with a crossing, 40 tracks (30 vehicles, 5 cones,
  5 pedestrians), 63 map polygons and a red light, the ego at 9 m/s;
- `synth`: the first scene of a one-log synthetic world (pipelines.synth + pipelines.pdm.cache.build_context).
Candidates: 256 deterministic ego-frame trajectories (8 poses at 0.5 s): straight accelerating / braking,
arcs, lane changes (some off-road or wrong-way), stops, reversing, standing still and noisy ones.

Reported: CPU time (process_time) and wall time, min and median over the repeats, of a warm call (the
context's map index and observation already built) and of a cold call (fresh context, as `cache-metrics`
scores each scene once). Run with one BLAS thread for stable numbers:

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_score.py [--version v2] [--scene dense] [--repeats 7]
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import shapely

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipelines.pdm.config import get_config  # noqa: E402
from pipelines.pdm.context import MapLayer, SceneType, ScoringContext  # noqa: E402
from pipelines.pdm.scorer import score_trajectories  # noqa: E402

# issue 3: NAVSIM's own code on a 2-core machine, v2
NAVSIM_REF = {"ms_per_candidate": 41.0, "s_per_256_as_evaluated": 10.5, "s_per_256_one_call": 2.4}
TARGET_S_PER_256 = 0.1
NAVTRAIN_SCENES, K = 100_000, 256


# --------------------------------------------------------------------------------------------------
# scenes and candidates
# --------------------------------------------------------------------------------------------------


def dense_scene(version: str, seed: int = 0) -> ScoringContext:
    """The hand-built dense scene (see module docstring) as a ScoringContext of `version`."""
    rng = np.random.default_rng(seed)
    lw = 3.5
    polys, types, toks, route = [], [], [], []

    def add(poly, layer, token, on_route=False):
        polys.append(poly)
        types.append(layer)
        toks.append(token)
        if on_route:
            route.append(token)

    for s in range(10):  # a 4-lane road along x (2 lanes each way) in 30 m roadblocks, an intersection at 50..80
        x0, x1 = -100 + 30 * s, -70 + 30 * s
        if 50 <= x0 < 80:
            continue
        add(shapely.box(x0, -2 * lw, x1, 2 * lw), MapLayer.ROADBLOCK, f"rb{s}")
        for lane in range(4):
            add(shapely.box(x0, (lane - 2) * lw, x1, (lane - 1) * lw), MapLayer.LANE, f"lane{s}_{lane}", lane < 2)
    add(shapely.box(50, -2 * lw, 80, 2 * lw), MapLayer.INTERSECTION, "inter")
    for lane in range(4):
        add(shapely.box(50, (lane - 2) * lw, 80, (lane - 1) * lw), MapLayer.LANE_CONNECTOR, f"lc_{lane}", lane < 2)
    for s in range(4):  # the crossing road along y
        for side in (-1, 1):
            ya, yb = sorted((side * (2 * lw + 30 * s), side * (2 * lw + 30 * (s + 1))))
            add(shapely.box(50, ya, 80, yb), MapLayer.ROADBLOCK, f"crb{s}{side}")
            if s == 0:
                for lane in range(2):
                    add(shapely.box(50 + 15 * lane, ya, 65 + 15 * lane, yb), MapLayer.LANE, f"cl{s}{side}{lane}")
    add(shapely.Polygon([(-40, 7), (-20, 7), (-20, 25), (-40, 25)]), MapLayer.CARPARK_AREA, "cp")

    n_steps = 41 if version == "v2" else 51
    t = np.arange(n_steps) * 0.1
    steps, tracks, boxes, tokens, agent, vel, kind = [], [], [], [], [], [], []

    def track(box, token, is_agent, v, typ):
        steps.append(np.arange(n_steps))
        tracks.append(np.full(n_steps, len(tokens)))
        boxes.append(box)
        tokens.append(token)
        agent.append(is_agent)
        vel.append(v)
        kind.append(typ)

    for i in range(30):
        lane = rng.integers(0, 4)
        y = (lane - 1.5) * lw
        direction = 1 if lane < 2 else -1
        v = rng.uniform(0, 14) * direction
        x0 = rng.uniform(-60, 150)
        track(np.stack([x0 + v * t, np.full(n_steps, y), np.full(n_steps, 0.0 if direction > 0 else np.pi),
                        np.full(n_steps, 4.8), np.full(n_steps, 2.0)], -1), f"veh{i}", True, (v, 0.0), "vehicle")
    for i in range(5):
        b = np.array([rng.uniform(0, 120), rng.choice([-7.3, 7.3]), 0.0, 0.5, 0.5])
        track(np.repeat(b[None], n_steps, 0), f"cone{i}", False, (0.0, 0.0), "traffic_cone")
    for i in range(5):
        x0, y0 = rng.uniform(40, 90), rng.uniform(-15, 15)
        track(np.stack([np.full(n_steps, x0), y0 + 1.3 * t, np.full(n_steps, np.pi / 2), np.full(n_steps, 0.6),
                        np.full(n_steps, 0.6)], -1), f"ped{i}", True, (0.0, 1.3), "pedestrian")

    y_ego = -1.5 * lw
    init = np.zeros(11)
    init[1], init[3] = y_ego, 9.0
    t0 = 1_700_000_000_000_000
    past_t = t0 + np.array([-1_500_010, -1_000_000, -500_000, 0])
    past = np.zeros((4, 11))
    past[:, 0], past[:, 1], past[:, 3] = 9.0 * (past_t - t0) / 1e6, y_ego, 9.0
    cl_x = np.linspace(-100, 200, 301)
    red_step = np.arange(15, 41) if version == "v2" else np.zeros(0, np.int64)
    return ScoringContext(
        version=version, token="bench0123456789a", log_name="bench", map_location="bench",
        scene_type=SceneType.ORIGINAL, t0_us=t0, initial_state=init,
        pdm_closed_poses=np.stack([9.0 * np.arange(51) * 0.1, np.full(51, y_ego), np.zeros(51)], -1),
        centerline=np.stack([cl_x, np.full_like(cl_x, y_ego), np.zeros_like(cl_x)], -1),
        route_lane_ids=tuple(route), map_polygons=np.array(polys, dtype=object),
        map_types=np.array(types, np.int64), map_tokens=np.array(toks), num_obs_steps=n_steps,
        obj_step=np.concatenate(steps), obj_track=np.concatenate(tracks), obj_box=np.concatenate(boxes),
        track_tokens=np.array(tokens), track_is_agent=np.array(agent), track_velocity=np.array(vel),
        track_type=np.array(kind), red_step=red_step, red_lane_connector=np.array(["lc_0"] * len(red_step)),
        red_polygons=np.array([shapely.box(50, -2 * lw, 80, -lw)] * len(red_step), dtype=object),
        past_times_us=past_t, past_states=past,
        human_future=np.stack([9.0 * np.arange(1, 9) * 0.5, np.zeros(8), np.zeros(8)], -1))


def _rollout(v0: float, accel: np.ndarray, yaw_rate: np.ndarray, n: int = 8, dt: float = 0.5,
             sub: int = 10) -> np.ndarray:
    """Unicycle integration with per-pose (accel, yaw rate): (n, 3) poses at dt, 2 ... n dt."""
    x = y = h = 0.0
    v = v0
    out = []
    for i in range(n):
        for _ in range(sub):
            d = dt / sub
            x += v * np.cos(h) * d
            y += v * np.sin(h) * d
            h += yaw_rate[i] * d
            v += accel[i] * d
        out.append([x, y, h])
    return np.array(out)


def candidates(k: int = K, seed: int = 5) -> np.ndarray:
    """(k, 8, 3) deterministic ego-frame candidates at 0.5 s (a mix of easy and hard cases)."""
    rng = np.random.default_rng(seed)
    t = np.arange(1, 9) * 0.5
    c = []
    for _ in range(k // 8):  # straight, accelerating or braking (sometimes past standstill)
        v0, a = rng.uniform(0, 18), rng.uniform(-5, 3.5)
        s = v0 * t + 0.5 * a * t**2
        c.append(np.stack([np.maximum(s, 0) if rng.random() < 0.8 else s, 0 * t, 0 * t], -1))
    for _ in range(k // 4):  # arcs
        v0 = rng.uniform(1, 16)
        yr = rng.uniform(-0.6, 0.6) + np.cumsum(rng.normal(0, 0.08, 8))
        c.append(_rollout(v0, rng.uniform(-1.5, 1.5, 8), yr))
    for _ in range(k // 5):  # lane changes, some wrong-way or off-road
        v0, d = rng.uniform(2, 15), rng.choice([-1, 1]) * rng.uniform(1, 9)
        frac = np.clip(t / rng.uniform(1, 3.5), 0, 1)
        lat = d * (10 * frac**3 - 15 * frac**4 + 6 * frac**5)
        x = v0 * t
        c.append(np.stack([x, lat, np.arctan(np.gradient(lat, x))], -1))
    for _ in range(k // 12):  # stops
        v0, ts = rng.uniform(1, 12), rng.uniform(0.3, 3.5)
        tt = np.minimum(t, ts)
        c.append(np.stack([v0 * tt - 0.5 * v0 / ts * tt**2, 0 * t, 0 * t], -1))
    for _ in range(k // 24):  # reversing
        v = rng.uniform(0.5, 4)
        c.append(np.stack([-v * t, rng.uniform(-0.2, 0.2) * t, 0 * t], -1))
    c.append(np.zeros((8, 3)))  # standing still
    while len(c) < k:  # noisy, heading-inconsistent
        base = _rollout(rng.uniform(0, 14), rng.uniform(-2, 2, 8), rng.uniform(-0.3, 0.3, 8))
        base[:, :2] += rng.normal(0, 0.3, (8, 2))
        base[:, 2] += rng.normal(0, 0.3, 8)
        c.append(base)
    out = np.array(c[:k])
    out[:, :, 2] = np.arctan2(np.sin(out[:, :, 2]), np.cos(out[:, :, 2]))
    return out


def synth_world(root: Path):
    """A one-log synthetic world under root; returns (its first scene window, the map)."""
    from pipelines.core.executors import ExecutorConfig
    from pipelines.scenes.filters import SceneFilter, scene_windows
    from pipelines.scenes.logs import list_logs, read_log
    from pipelines.scenes.maps import load_map
    from pipelines.synth.stage import SynthConfig, generate_world

    generate_world(SynthConfig(logs=1, frames_per_log=20, maps=1, seed=7, lidar=False), root,
                   ExecutorConfig(kind="serial"))
    log = read_log(list_logs(root / "navsim_logs" / "synth")[0])
    window = scene_windows(log, SceneFilter(frame_interval=1))[0]
    return window, load_map(root / "maps", log.map_location)


# --------------------------------------------------------------------------------------------------
# timing
# --------------------------------------------------------------------------------------------------


def _time(fn, repeats: int) -> tuple[np.ndarray, np.ndarray]:
    cpu, wall = [], []
    for _ in range(repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        fn()
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
    return np.array(cpu), np.array(wall)


def navsim_seconds_per_candidate(root: Path, version: str, cands: np.ndarray, repeats: int) -> float | None:
    """NAVSIM's own pdm_score on the synthetic scene, one call per candidate (its evaluation); s / candidate.

    Only run when `navsim` (with nuplan-devkit and hydra) is importable; mirrors
    tests/pdm/test_parity_navsim_scores.py. Returns None when it cannot run.
    """
    if version != "v2":
        return None  # the reference figures are v2
    try:
        from pipelines.pdm.navsim_reference import NavsimReference

        ref = NavsimReference(root / "maps")
    except ImportError:
        return None
    if ref.version != "v2":
        return None
    from pipelines.scenes.logs import list_logs, load_frame_dicts

    dicts = load_frame_dicts(list_logs(root / "navsim_logs" / "synth")[0])
    mc = ref.metric_cache(dicts[0:14])
    n = min(len(cands), 16)  # a subset: NAVSIM takes tens of ms per candidate

    def run():
        for poses in cands[:n]:
            ref.score(mc, poses)

    cpu, _ = _time(run, max(1, repeats // 3))
    return float(cpu.min()) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--version", default="v2", choices=["v1", "v2"])
    ap.add_argument("--scene", default="dense", choices=["dense", "synth"])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--profile", action="store_true", help="print a cProfile breakdown of the warm calls")
    args = ap.parse_args()
    cfg = get_config(args.version)
    cands = candidates()
    navsim_importable = importlib.util.find_spec("navsim") is not None
    tmp = tempfile.TemporaryDirectory() if (args.scene == "synth" or navsim_importable) else None
    window = nmap = None
    if tmp is not None:
        window, nmap = synth_world(Path(tmp.name))
    if args.scene == "synth":
        from pipelines.pdm.cache import MetricCacheConfig, build_context

        def make():
            return build_context(window, nmap, MetricCacheConfig(args.version))
    else:
        def make():
            return dense_scene(args.version)

    ctx = make()
    print(f"scene {args.scene} ({args.version}): {len(ctx.track_tokens)} tracks, {len(ctx.obj_step)} object "
          f"instances, {len(ctx.map_polygons)} map polygons; {len(cands)} candidates (8 poses at 0.5 s)")
    score_trajectories(ctx, cands, 0.5, cfg)  # warm-up: imports, caches of this context
    if args.profile:
        import cProfile
        import pstats

        prof = cProfile.Profile(time.process_time)
        prof.enable()
        for _ in range(args.repeats):
            score_trajectories(ctx, cands, 0.5, cfg)
        prof.disable()
        pstats.Stats(prof).sort_stats("tottime").print_stats(25)
    warm_cpu, warm_wall = _time(lambda: score_trajectories(ctx, cands, 0.5, cfg), args.repeats)
    fresh = [dataclasses.replace(ctx) for _ in range(args.repeats)]  # new objects: no cached map / observation
    it = iter(fresh)
    cold_cpu, cold_wall = _time(lambda: score_trajectories(next(it), cands, 0.5, cfg), args.repeats)

    def ms(a):
        return f"{1e3 * a.min():7.1f} / {1e3 * np.median(a):7.1f}"

    print(f"score_trajectories, {len(cands)} candidates, ms (min / median of {args.repeats}):")
    print(f"  {'':28s} {'cpu':>17s} {'wall':>17s}")
    print(f"  {'warm (context reused)':28s} {ms(warm_cpu):>17s} {ms(warm_wall):>17s}")
    print(f"  {'cold (fresh context)':28s} {ms(cold_cpu):>17s} {ms(cold_wall):>17s}")
    ours = float(cold_cpu.min())
    print(f"target: < {1e3 * TARGET_S_PER_256:.0f} ms per 256-candidate scene, single process -> "
          f"{'met' if ours < TARGET_S_PER_256 else 'NOT met'} ({1e3 * ours:.1f} ms cold cpu)")

    measured = navsim_seconds_per_candidate(Path(tmp.name), args.version, cands, args.repeats) \
        if navsim_importable and tmp is not None else None
    print()
    print(f"{'':44s} {'cddrive':>10s} {'NAVSIM (issue 3)':>17s} {'speed-up':>9s}"
          + (f" {'NAVSIM (this run)':>18s}" if measured is not None else ""))
    rows = [
        ("ms / candidate", 1e3 * ours / len(cands), NAVSIM_REF["ms_per_candidate"],
         None if measured is None else 1e3 * measured),
        ("s / 256 candidates, as NAVSIM evaluates", ours * K / len(cands), NAVSIM_REF["s_per_256_as_evaluated"],
         None if measured is None else measured * K),
        ("s / 256 candidates, all in one call", ours * K / len(cands), NAVSIM_REF["s_per_256_one_call"], None),
    ]
    for name, ov, rv, mv in rows:
        extra = "" if measured is None else (f" {mv:18.3f}" if mv is not None else f" {'-':>18s}")
        print(f"{name:44s} {ov:10.4f} {rv:17.3f} {rv / ov:8.0f}x{extra}")
    if not navsim_importable:
        print("(navsim is not importable here: NAVSIM column = the reference figures of issue 3, 2-core machine)")
    hours = NAVTRAIN_SCENES * ours * K / len(cands) / 3600
    ref_hours = NAVTRAIN_SCENES * NAVSIM_REF["s_per_256_as_evaluated"] / 3600
    print(f"projected navtrain scoring ({NAVTRAIN_SCENES:,} scenes x {K}), one core: cddrive {hours:.1f} h, "
          f"NAVSIM {ref_hours:.0f} h")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
