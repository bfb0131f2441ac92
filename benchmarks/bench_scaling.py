"""Benchmark: does the process pool scale? `cddrive cache-metrics` at 1 and 2 workers, as users run it.

Each line is a fresh `cddrive cache-metrics` process (the console script, the environment without any
*_NUM_THREADS variable, a new metric cache and output directory), timed from start to exit, on the same
split and vocabulary:

    workers 1                                   the baseline (serial, in-process, BLAS as wide as the machine)
    workers 1, --threads-per-worker 1           serial with one BLAS thread (the best single-core figure)
    workers 2                                   the default invocation on 2 cores: each worker limits its
                                                BLAS / OpenMP threads to cores // workers
    workers 2, --threads-per-worker <cores>     each worker's BLAS as wide as the machine (the behaviour before
                                                the limit: 2 workers ran 4+ threads on 2 cores)

and prints the speed-up of each line over the baseline (goal >= 1.8x at 2 workers on 2 cores), and, on Linux,
the CPU seconds of the whole process tree (the command, its forkserver and workers; sampled from /proc every
0.1 s): on a shared machine the wall-clock speed-up is capped by the share of the cores the run gets, while
CPU seconds show what oversubscription costs whatever the load. With --repeats R the lines run R times,
interleaved, and the best wall time of each counts.

Usage: python benchmarks/bench_scaling.py [--root DATA_ROOT --split synth_train] [--logs 48] [--k 256] [--repeats 1]
       (without --root a world of --logs logs x 40 frames, no LiDAR, is generated first: 48 logs is the demo's
       world, 972 synth_train scenes)
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipelines.core.executors import ExecutorConfig, available_cores  # noqa: E402
from pipelines.synth.stage import SynthConfig, generate_world  # noqa: E402


def vocabulary(k: int, seed: int = 0) -> np.ndarray:
    """(k, 8, 3) plausible candidates: speeds 0-15 m/s, gentle curvatures, headings along the path."""
    rng = np.random.default_rng(seed)
    t = np.arange(1, 9) * 0.5
    s = rng.uniform(0, 15, k)[:, None] * t                      # (k, 8) arc length
    curv = rng.normal(0, 0.02, k)[:, None]
    heading = curv * s
    return np.stack([s * np.cos(heading / 2), s * np.sin(heading / 2), heading], axis=-1).astype(np.float32)


def cddrive() -> list[str]:
    script = Path(sys.executable).with_name("cddrive")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "cddrive_cli.app"]


def _tree_cpu(root: int, seen: dict[int, float]) -> None:
    """Record the CPU seconds (user + system) of `root` and its descendants now (Linux /proc)."""
    tick = os.sysconf("SC_CLK_TCK")
    stats = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            stats[int(entry.name)] = (int(fields[1]), (int(fields[11]) + int(fields[12])) / tick)
    tree, grew = {root}, True
    while grew:
        kids = {pid for pid, (ppid, _) in stats.items() if ppid in tree} - tree
        tree |= kids
        grew = bool(kids)
    for pid in tree & stats.keys():
        seen[pid] = max(seen.get(pid, 0.0), stats[pid][1])


def run(args: list[str], work: Path, label: str) -> tuple[float, float | None]:
    """(wall seconds, CPU seconds of the process tree or None) of one command."""
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    env["CDDRIVE_CACHE_ROOT"] = str(work / "cache_root")
    linux = Path("/proc/self/stat").is_file()
    seen: dict[int, float] = {}
    t0 = time.perf_counter()
    with open(work / "run.log", "w") as log:
        proc = subprocess.Popen(cddrive() + args, stdout=log, stderr=subprocess.STDOUT, env=env)
        while proc.poll() is None:
            if linux:
                _tree_cpu(proc.pid, seen)
            time.sleep(0.1)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"{label} failed (exit {proc.returncode}):\n{(work / 'run.log').read_text()}")
    return seconds, (sum(seen.values()) if linux else None)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", help="a data root (navsim_logs/, maps/, splits/); default: generate a world")
    ap.add_argument("--split", default="synth_train")
    ap.add_argument("--logs", type=int, default=48, help="logs of the generated world (48: the demo's)")
    ap.add_argument("--k", type=int, default=256)
    ap.add_argument("--benchmark", default="v2", choices=["v1", "v2"])
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args()
    cores = available_cores()
    with tempfile.TemporaryDirectory(prefix="cddrive-scaling-") as tmp:
        work = Path(tmp)
        root = Path(args.root) if args.root else work / "world"
        if not args.root:
            t = time.perf_counter()
            generate_world(SynthConfig(logs=args.logs, frames_per_log=40, maps=4, seed=0, lidar=False,
                                       test_fraction=0.25), root, ExecutorConfig())
            print(f"world: {args.logs} logs x 40 frames in {time.perf_counter() - t:.1f} s")
        np.save(work / "vocab.npy", vocabulary(args.k))
        lines = [("workers 1 (baseline)", ["--workers", "1"]),
                 ("workers 1, --threads-per-worker 1", ["--workers", "1", "--threads-per-worker", "1"]),
                 ("workers 2", ["--workers", "2"]),
                 (f"workers 2, --threads-per-worker {cores} (no limit)", ["--workers", "2", "--threads-per-worker",
                                                                          str(cores)])]
        print(f"cddrive cache-metrics --split {args.split} --benchmark {args.benchmark}, K = {args.k}, "
              f"{cores} cores; each line a fresh process with a fresh metric cache; load average "
              f"{os.getloadavg()[0]:.1f}", flush=True)
        best: dict[str, tuple[float, float | None]] = {}
        for r in range(args.repeats):
            for i, (label, extra) in enumerate(lines):
                run_dir = work / f"run{r}-{i}"
                wall, cpu = run(["cache-metrics", "--data-root", str(root), "--split", args.split, "--vocab",
                                 str(work / "vocab.npy"), "--out", str(run_dir / "targets"), "--cache-dir",
                                 str(run_dir / "cache"), "--benchmark", args.benchmark] + extra, work, label)
                shutil.rmtree(run_dir, ignore_errors=True)
                print(f"    round {r + 1}: {label}: {wall:.1f} s wall" + (f", {cpu:.1f} s CPU" if cpu else ""),
                      flush=True)
                if label not in best or wall < best[label][0]:
                    best[label] = (wall, cpu)
        load = os.getloadavg()[0]
        print(f"  load average at the end: {load:.1f}" + (
            f" (above {cores} cores: other processes share them, which caps the wall-clock speed-up at this run's "
            "share of the machine; compare the CPU seconds)" if load > cores else ""))
        base_wall, base_cpu = best[lines[0][0]]
        for label, _ in lines:
            wall, cpu = best[label]
            cpu_text = f"   CPU {cpu:6.1f} s ({cpu / base_cpu:4.2f}x the baseline's)" if cpu and base_cpu else ""
            print(f"  {label:<45} {wall:7.1f} s   speed-up {base_wall / wall:4.2f}x{cpu_text}")


if __name__ == "__main__":
    main()
