"""Model size, compute and speed of the planner presets (issue 9's bar), with baselines from the same run.

    python benchmarks/bench_model.py                     # everything that fits a CPU
    python benchmarks/bench_model.py --skip-paper-latency --train-steps 3

Prints, per preset: parameters and forward GMAC per sample (torch's FLOP counter, inference, 1 sample) next
to shared/spec/models.md section 6's estimate for the paper preset (65.6M, 135 GMAC); training samples/s
(forward + backward + AdamW on the toy task's tensors, which have the feature store's shapes) and batch-1
inference latency; peak memory (max RSS on CPU, max allocated on CUDA); and the cost of online PDM targets
(sim_targets = vocab+refined: samples/s with and without, the "without" run being the baseline); and the
training samples/s of the CPU recipes (synth-small end to end, the baseline; transfuser-small; cddrive-cpu on
its cached frozen trunk with the anchor subset) at one batch size in the same run. On a CUDA
machine it also times the paper preset's bf16 training samples/s (goal >= 30 on one H100) and batch-1 FPS
(goal >= 25).
"""
from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipelines.planner.losses import compute_losses, transfuser_losses  # noqa: E402
from pipelines.planner.model import TransfuserOutput, build_model  # noqa: E402
from pipelines.train.perception_cache import freeze_trunk  # noqa: E402
from pipelines.train.config import resolve_train_config  # noqa: E402
from pipelines.train.loop import resolve_model  # noqa: E402
from pipelines.train.presets import preset  # noqa: E402
from pipelines.train.toy import toy_data  # noqa: E402


def max_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def setup(name: str, k: int, camera: bool, device: torch.device, over: dict | None = None):
    data = toy_data(64, 0, k, camera=camera)
    cfg = resolve_model(resolve_train_config(preset(name), over or {}), data)
    torch.manual_seed(0)
    model = build_model(cfg.model, torch.from_numpy(data.vocabulary)).to(device)
    return cfg, model, data


def batch_of(data, n, device):
    return data.collate([data.train[i % len(data.train)] for i in range(n)]).to(device)


def gmac_per_sample(model, data, device) -> float:
    model.eval()
    b = batch_of(data, 1, device)
    fc = FlopCounterMode(display=False)
    with fc:  # (the FLOP counter's module tracker needs autograd on)
        model(b.inputs)
    return fc.get_total_flops() / 2e9


def latency_s(model, data, device, reps: int) -> float:
    model.eval()
    b = batch_of(data, 1, device)
    with torch.no_grad():
        model(b.inputs)
        if device.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        for _ in range(reps):
            model(b.inputs)
        if device.type == "cuda":
            torch.cuda.synchronize()
    return (time.perf_counter() - t) / reps


def train_samples_per_s(cfg, model, data, device, batch: int, steps: int, bf16: bool = False) -> float:
    """Forward + backward + AdamW on one batch in memory. A frozen trunk (cddrive-cpu) is computed once and
    passed in, as the perception cache does (its data loading, without image decoding, is not timed; nor is
    the end-to-end presets')."""
    extra = {}
    if cfg.freeze_perception:
        freeze_trunk(model)
    model.train()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    b = batch_of(data, batch, device)
    if cfg.freeze_perception:
        with torch.no_grad():
            extra["trunk"] = model.perception.trunk(b.inputs)
    ctx = torch.autocast(device.type, dtype=torch.bfloat16) if bf16 else torch.autocast(device.type, enabled=False)

    def step():
        with ctx:
            out = model(b.inputs, b.targets, **extra)
            if isinstance(out, TransfuserOutput):
                loss = transfuser_losses(out, b.targets, cfg.model).total
            else:
                loss = compute_losses(out, b.targets, cfg.model, model.vocabulary).total
        opt.zero_grad()
        loss.backward()
        opt.step()
    step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(steps):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return batch * steps / (time.perf_counter() - t)


def online_targets_cost(batch: int, steps: int) -> tuple[float, float]:
    """samples/s of synth-small training on the toy task without and with online targets (one pool worker)."""
    sys.path.insert(0, str(ROOT / "tests" / "pdm"))
    from scenes import SceneSpec, make_context  # the hand-built straight-road scenes of the scorer's tests

    from pipelines.pdm import store
    from pipelines.planner.config import metric_names_for
    from pipelines.train.data import TrainData
    from pipelines.train.loop import train
    names = metric_names_for("v2")
    n = batch * (steps + 1)
    base = toy_data(n, 0, 256)

    class V2(torch.utils.data.Dataset):
        def __len__(self):
            return n

        def __getitem__(self, i):
            from dataclasses import replace
            item = base.train[i]
            pdm = item.targets.pdm[..., :1].expand(-1, -1, len(names)).contiguous()
            return replace(item, targets=replace(item.targets, pdm=pdm))
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        ctxs = [make_context(SceneSpec(token=f"toy{i:06d}", speed_mps=3.0 + i % 7)) for i in range(n)]
        store.write_shard(Path(tmp) / "cache", "log_a", ctxs)
        store.write_cache_manifest(Path(tmp) / "cache", "v2", None, pdm_closed_memory="navsim")
        data = TrainData(V2(), None, base.collate, base.vocabulary, names, "v2", has_camera=False,
                         metric_cache=str(Path(tmp) / "cache"))
        for mode in ("vocab", "vocab+refined"):
            cfg = resolve_train_config(preset("synth-small"), {"epochs": 1, "batch_size": batch, "num_workers": 0,
                                                               "sim_targets": mode, "online_workers": 1,
                                                               "plot_every_epochs": -1})
            res = train(cfg, data, Path(tmp) / mode.replace("+", "_"))
            out[mode] = res.samples_per_s
    return out["vocab"], out["vocab+refined"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--train-steps", type=int, default=3)
    ap.add_argument("--batch", type=int, default=16, help="synth-small training batch")
    ap.add_argument("--recipe-batch", type=int, default=32, help="batch of the CPU-recipe comparison")
    ap.add_argument("--skip-paper-latency", action="store_true")
    ap.add_argument("--skip-online", action="store_true")
    args = ap.parse_args()
    cpu = torch.device("cpu")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, CUDA: {torch.cuda.is_available()}")

    cfg, model, data = setup("paper", 256, True, cpu)
    n = sum(p.numel() for p in model.parameters())
    g = gmac_per_sample(model, data, cpu)
    print(f"paper        params {n / 1e6:6.2f}M (models.md estimate 65.6M)   forward {g:6.1f} GMAC/sample "
          f"(estimate 135; the estimate recomputes the refiner's value convs per DDIM call, we reuse them)")
    if not args.skip_paper_latency:
        lat = latency_s(model, data, cpu, 1)
        print(f"paper        CPU batch-1 inference {lat:6.2f} s   peak RSS {max_rss_mb():,.0f} MB")
    del model

    cfg, model, data = setup("synth-small", 256, False, cpu)
    n = sum(p.numel() for p in model.parameters())
    g = gmac_per_sample(model, data, cpu)
    lat = latency_s(model, data, cpu, 3)
    sps = train_samples_per_s(cfg, model, data, cpu, args.batch, args.train_steps)
    print(f"synth-small  params {n / 1e6:6.2f}M   forward {g:6.2f} GMAC/sample (paper: x{g and 127 / g:.0f})   "
          f"CPU batch-1 inference {lat * 1e3:6.0f} ms   CPU training {sps:6.1f} samples/s (batch {args.batch}, "
          f"{1e3 / sps:.0f} ms/sample)   peak RSS {max_rss_mb():,.0f} MB")
    recipes = {}
    for name, over in (("synth-small", {}), ("transfuser-small", {}),
                       ("cddrive-cpu", {"init_perception": "(timed without one)"})):
        cfg, model, data = setup(name, 256, name != "synth-small", cpu, over)
        recipes[name] = train_samples_per_s(cfg, model, data, cpu, args.recipe_batch, args.train_steps)
        del model
    base = recipes["synth-small"]
    print(f"CPU recipes, training samples/s at batch {args.recipe_batch} (same run; synth-small, end to end, is "
          f"the baseline; goal for cddrive-cpu >= 10x):")
    for name, sps in recipes.items():
        print(f"  {name:17s} {sps:7.1f} samples/s  {sps / base:5.1f}x")
    if not args.skip_online:
        without, with_ = online_targets_cost(8, args.train_steps)
        print(f"online targets (synth-small, batch 8, 1 scorer process): vocab {without:.1f} samples/s (baseline), "
              f"vocab+refined {with_:.1f} samples/s ({with_ / without:.2f}x)")

    if torch.cuda.is_available():
        dev = torch.device("cuda")
        cfg, model, data = setup("paper", 256, True, dev)
        torch.cuda.reset_peak_memory_stats()
        sps = train_samples_per_s(cfg, model, data, dev, 16, 10, bf16=True)
        mem = torch.cuda.max_memory_allocated() / 2**30
        with torch.autocast("cuda", dtype=torch.bfloat16):
            fps = 1.0 / latency_s(model, data, dev, 20)
        print(f"paper on {torch.cuda.get_device_name()}: bf16 training {sps:.1f} samples/s at 16/GPU (goal >= 30), "
              f"batch-1 inference {fps:.1f} FPS (goal >= 25), peak {mem:.1f} GiB")


if __name__ == "__main__":
    main()
