"""Paired differences between `cddrive eval` outputs: every ordered pair of the given runs, over the scenes they share.

    python benchmarks/paired_differences.py out/cpu_benchmark/eval/cddrive out/cpu_benchmark/eval/transfuser \
        out/cpu_benchmark/eval/ego-status-mlp [--columns score ec tlc] [--resamples 1000]

For each column (NAVSIM's names in scores.csv; `score` is the PDMS / EPDMS) and each pair (a, b) in the order
given: mean(a) - mean(b) over the scenes both planned, in percent, with the 95 % paired bootstrap interval over
scenes (the same resampling as the tables, `pipelines.evaluate.bootstrap.paired_difference`); "a beats b" holds
when the interval's lower end is above 0. With --out, the differences are also written as JSON.
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipelines.evaluate.bootstrap import BootstrapConfig, paired_difference  # noqa: E402
from pipelines.evaluate.results import read_scores_csv  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("evals", nargs="+", help="`cddrive eval` output directories (scores.csv), best guess first")
    ap.add_argument("--columns", nargs="+", default=["score"])
    ap.add_argument("--resamples", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="write the differences as JSON here")
    args = ap.parse_args()
    runs = {Path(d).name: read_scores_csv(d) for d in args.evals}
    common = set.intersection(*(set(np.asarray(s.tokens)[np.asarray(s.valid)].tolist()) for s in runs.values()))
    tokens = sorted(common)
    cfg = BootstrapConfig(args.resamples, 0.95, args.seed)
    print(f"{len(tokens)} scenes planned by all of {', '.join(runs)}")
    rows = []
    for col in args.columns:
        values = {}
        for name, s in runs.items():
            pos = {t: i for i, t in enumerate(np.asarray(s.tokens).tolist())}
            values[name] = 100.0 * np.asarray(s.column(col), dtype=np.float64)[[pos[t] for t in tokens]]
        for a, b in itertools.combinations(runs, 2):
            e = paired_difference(values[a], values[b], cfg)
            rows.append({"column": col, "a": a, "b": b, "diff": e.mean, "lo": e.lo, "hi": e.hi})
            verdict = "a > b" if e.lo > 0 else "a < b" if e.hi < 0 else "not separated"
            print(f"{col:>6}  {a} - {b}: {e.mean:+.2f} [{e.lo:+.2f}, {e.hi:+.2f}]  ({verdict})")
    if args.out:
        Path(args.out).write_text(json.dumps({"scenes": len(tokens), "differences": rows}, indent=1))


if __name__ == "__main__":
    main()
