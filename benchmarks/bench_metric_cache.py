"""Benchmark: metric-cache build time per scene and scoring time for 256 candidates per scene.

Prints ours next to NAVSIM measured in the same run when `navsim` is importable (its MetricCacheProcessor on
the first --navsim-scenes scenes, and one `pdm_score` call per candidate for --navsim-candidates candidates,
the way NAVSIM evaluates; the installed NAVSIM decides the version: main = v2, tag v1.1 = v1), else next to
the reference figures of issue 3 (NAVSIM on a 2-core machine: 0.6 s/scene cache, 41 ms/candidate, 10.5 s
per 256 candidates), plus the projected single-process time of a navtrain-sized run (100,000 x 256).

Before that table, the metric cache alone for v1 and v2 (--cache-versions), ours next to the previous
implementation measured in the same run: the code of --baseline-rev (default dd1c18f, the per-step PDM-Closed),
taken with `git archive` into a temporary folder and timed by this script in a subprocess (one at a time, one
BLAS thread, the same scenes, the same repeats; the median pass is reported).

Usage: python benchmarks/bench_metric_cache.py [--root DATA_ROOT] [--split mini] [--benchmark v2] [--repeats 3]
       [--cache-versions v1,v2] [--baseline-rev dd1c18f | --baseline-rev none]
       (DATA_ROOT holds navsim_logs/<split>/ and maps/: the fixture by default, or a `cddrive synth` world)
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
#: the code to time: this checkout, or (in the baseline subprocess) the previous revision's tree
CODE = Path(os.environ.get("CDDRIVE_BENCH_CODE", str(REPO)))
sys.path.insert(0, str(CODE))

from pipelines.pdm.cache import MetricCacheConfig, build_log_contexts  # noqa: E402
from pipelines.pdm.config import get_config  # noqa: E402
from pipelines.pdm.scorer import score_trajectories  # noqa: E402
from pipelines.scenes.filters import SceneFilter, scene_windows  # noqa: E402
from pipelines.scenes.logs import list_logs, read_log  # noqa: E402
from pipelines.scenes.maps import load_map  # noqa: E402

NAVSIM_REF = {"cache_s_per_scene": 0.6, "score_s_per_candidate": 0.041, "score_s_per_256": 10.5}
NAVTRAIN_SCENES, K = 100_000, 256


def navsim_timings(maps_root: Path, log_dicts: dict, windows: list, cands: np.ndarray) -> dict[str, float]:
    """NAVSIM's own metric cache and per-candidate `pdm_score` on the same scenes (needs navsim importable)."""
    from pipelines.pdm.navsim_reference import NavsimReference

    ref = NavsimReference(maps_root)
    t_cache = t_score = 0.0
    for w in windows:
        t = time.perf_counter()
        mc = ref.metric_cache(log_dicts[w.log.name][w.start:w.start + w.num_frames])
        t_cache += time.perf_counter() - t
        t = time.perf_counter()
        for poses in cands:
            ref.score(mc, poses)
        t_score += time.perf_counter() - t
    per_cand = t_score / (len(windows) * len(cands))
    return {"version": ref.version, "cache_s_per_scene": t_cache / len(windows),
            "score_s_per_candidate": per_cand, "score_s_per_256": per_cand * K}


def load_scenes(root: Path, split: str) -> tuple[list, dict]:
    """Per log, its scene windows (frame interval 1), and the maps by location."""
    per_log = [scene_windows(read_log(p), SceneFilter(frame_interval=1))
               for p in list_logs(root / "navsim_logs" / split)]
    per_log = [ws for ws in per_log if ws]
    maps = {ws[0].log.map_location: load_map(root / "maps", ws[0].log.map_location) for ws in per_log}
    return per_log, maps


def time_cache(per_log: list, maps: dict, version: str, memory: str, repeats: int) -> list[float]:
    """Seconds per scene of each of `repeats` passes over all scenes (after a warm-up pass), as `cache-metrics`
    builds them: a log at a time, PDM-Closed's memory threaded through."""
    cfg = MetricCacheConfig(version, pdm_closed_memory=memory)
    n = sum(len(ws) for ws in per_log)
    out = []
    for i in range(repeats + 1):
        t = time.perf_counter()
        for ws in per_log:
            for _, c in build_log_contexts(ws, maps[ws[0].log.map_location], cfg):
                if isinstance(c, Exception):
                    raise SystemExit(f"a scene failed to cache: {c}")
        if i:
            out.append((time.perf_counter() - t) / n)
    return out


def baseline_cache_times(rev: str, args: argparse.Namespace, versions: list[str]) -> dict[str, list[float]]:
    """`time_cache` of revision `rev`'s code, in a subprocess of this script (CDDRIVE_BENCH_CODE)."""
    with tempfile.TemporaryDirectory(prefix="bench_baseline_") as tmp:
        archive = Path(tmp) / "rev.tar"
        subprocess.run(["git", "-C", str(REPO), "archive", "-o", str(archive), rev], check=True)
        with tarfile.open(archive) as tf:
            tf.extractall(Path(tmp) / "code", filter="data")
        env = dict(os.environ, CDDRIVE_BENCH_CODE=str(Path(tmp) / "code"), OMP_NUM_THREADS="1",
                   MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
        cmd = [sys.executable, __file__, "--cache-only", "--root", args.root, "--split", args.split,
               "--repeats", str(args.repeats), "--cache-versions", ",".join(versions),
               "--pdm-closed-memory", args.pdm_closed_memory]
        res = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
        return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", default=str(REPO.parent / "shared" / "fixtures" / "navsim-mini"))
    ap.add_argument("--split", default="mini")
    ap.add_argument("--benchmark", default="v2", choices=["v1", "v2"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--navsim-scenes", type=int, default=3)
    ap.add_argument("--navsim-candidates", type=int, default=8)
    ap.add_argument("--pdm-closed-memory", default="navsim", choices=["navsim", "per-scene"])
    ap.add_argument("--cache-versions", default="v1,v2", help="versions of the same-run cache comparison ('' = none)")
    ap.add_argument("--baseline-rev", default="dd1c18f", help="previous implementation to time ('none' = skip)")
    ap.add_argument("--cache-only", action="store_true", help="print the cache times as JSON and stop")
    args = ap.parse_args()
    root = Path(args.root)
    per_log, maps = load_scenes(root, args.split)
    windows = [w for ws in per_log for w in ws]
    versions = [v for v in args.cache_versions.split(",") if v]
    if args.cache_only:
        print(json.dumps({v: time_cache(per_log, maps, v, args.pdm_closed_memory, args.repeats) for v in versions}))
        return
    if versions:
        ours = {v: time_cache(per_log, maps, v, args.pdm_closed_memory, args.repeats) for v in versions}
        base = baseline_cache_times(args.baseline_rev, args, versions) if args.baseline_rev != "none" else {}
        print(f"metric cache, {len(windows)} scenes ({args.split}), ms / scene, median of {args.repeats} passes, "
              f"one process, one BLAS thread")
        print(f"{'version':8s} {'cddrive':>10s} {'baseline ' + args.baseline_rev:>22s} {'ratio':>7s}")
        for v in versions:
            o = 1e3 * statistics.median(ours[v])
            if v in base:
                b = 1e3 * statistics.median(base[v])
                print(f"{v:8s} {o:10.2f} {b:22.2f} {b / o:6.2f}x")
            else:
                print(f"{v:8s} {o:10.2f}")
    cfg = MetricCacheConfig(args.benchmark, pdm_closed_memory=args.pdm_closed_memory)

    def cache_all():  # as `cache-metrics` builds them: a log at a time, PDM-Closed's memory threaded through
        out = []
        for ws in per_log:
            out += [c for _, c in build_log_contexts(ws, maps[ws[0].log.map_location], cfg)]
        return out

    ctxs = cache_all()  # warm-up (map layers, imports)
    t = time.perf_counter()
    for _ in range(args.repeats):
        ctxs = cache_all()
    cache_s = (time.perf_counter() - t) / (args.repeats * len(windows))
    failed = [c for c in ctxs if isinstance(c, Exception)]
    if failed:
        raise SystemExit(f"{len(failed)} scenes failed to cache, e.g. {failed[0]}")

    rng = np.random.default_rng(0)
    tt = np.arange(1, 9) * 0.5
    speed = rng.uniform(0, 15, K)[:, None]
    curv = rng.normal(0, 0.02, K)[:, None]
    s = speed * tt
    vocab = np.stack([s, 0.5 * curv * s ** 2, curv * s], axis=-1)
    pdm = get_config(args.benchmark)
    score_trajectories(ctxs[0], vocab, 0.5, pdm)
    t = time.perf_counter()
    for _ in range(args.repeats):
        for c in ctxs:
            score_trajectories(c, vocab, 0.5, pdm)
    score_s = (time.perf_counter() - t) / (args.repeats * len(ctxs))

    ref, ref_label = NAVSIM_REF, "NAVSIM (issue 3 reference)"
    if importlib.util.find_spec("navsim") is not None:
        from pipelines.scenes.logs import load_frame_dicts
        sub = windows[:: max(1, len(windows) // args.navsim_scenes)][:args.navsim_scenes]
        dicts = {w.log.name: load_frame_dicts(w.log.path) for w in sub}
        ref = navsim_timings(root / "maps", dicts, sub, vocab[:args.navsim_candidates])
        ref_label = f"NAVSIM {ref['version']} (this run, {len(sub)} scenes)"
        if ref["version"] != args.benchmark:
            ref_label += f" [installed navsim is {ref['version']}]"
    rows = [("metric cache, s / scene", cache_s, ref["cache_s_per_scene"]),
            ("scoring 256 candidates, s / scene", score_s, ref["score_s_per_256"]),
            ("scoring, ms / candidate", 1e3 * score_s / K, 1e3 * ref["score_s_per_candidate"])]
    print(f"{len(windows)} scenes ({args.split}), benchmark {args.benchmark}, pdm_closed_memory "
          f"{args.pdm_closed_memory}, single process")
    print(f"{'':38s} {'cddrive':>10s} {ref_label:>40s} {'speed-up':>9s}")
    for name, ours, theirs in rows:
        print(f"{name:38s} {ours:10.4f} {theirs:40.4f} {theirs / ours:8.1f}x")
    ours_h = NAVTRAIN_SCENES * (cache_s + score_s) / 3600
    ref_h = NAVTRAIN_SCENES * (ref["cache_s_per_scene"] + ref["score_s_per_256"]) / 3600
    print(f"projected navtrain ({NAVTRAIN_SCENES:,} scenes x {K}): cddrive {ours_h:.1f} h, NAVSIM {ref_h:.1f} h "
          f"(one core)")


if __name__ == "__main__":
    main()
