"""The training loop of `cddrive train`, top to bottom: one process or many (torchrun), CPU or CUDA.

    setup      resolve the model config from the data (K, n, metric names), seed, build model + AdamW +
               warm-up/cosine schedule (per step), resume from last.pt when asked (refusing another config
               or vocabulary), write config.json + manifest.json beside the checkpoints
    per epoch  a seeded permutation of the training scenes (seed, epoch), cut into global batches; each
               process takes its slice; a resumed epoch skips the batches already done
    per step   forward (bf16 autocast on CUDA) -> [online targets of the refined candidates] -> losses ->
               a non-finite loss stops the run (step and tokens named, last good checkpoint kept) ->
               backward -> gradient clipping -> AdamW step -> schedule step -> metrics.jsonl
    epoch end  validation (main process) -> last.pt (atomic) -> metrics.csv, loss_curves.png
Ctrl-C (SIGINT) asks the loop to stop after the current step and write a resumable checkpoint there;
a second Ctrl-C interrupts at once. Resuming (same config, same data) continues bit for bit on CPU.
"""
from __future__ import annotations

import functools
import hashlib
import json
import logging
import math
import random
import signal
import threading
import time
from contextlib import nullcontext
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np
import torch
from torch.utils.data import DataLoader

from ..core.atomic import write_json_atomic
from ..core.config import config_to_dict
from ..core.errors import CddriveError, ConfigError, MissingDataError
from ..core.manifest import write_manifest
from ..planner.losses import compute_losses, ego_mlp_loss, transfuser_losses
from ..planner.model import CdDrive, TransfuserOutput, TransfuserPlanner, build_model
from ..planner.planner import select
from ..planner.resnet import load_imagenet_weights
from .checkpoint import LAST, check_resumable, load_checkpoint, rng_state, save_checkpoint, set_rng_state
from .config import TrainConfig
from .data import TrainData, vocabulary_hash
from .distributed import DistContext, all_true, barrier, broadcast_buffers, init_distributed
from .logging import MetricsLog
from .perception_cache import (CachedBatch, CachedDataset, cache_directory, collate_cached, freeze_trunk, is_built,
                               load_trunk, perception_cache)
from .validation import ValidationAccumulator

logger = logging.getLogger(__name__)
STAGE = "train"
#: fields that do not change what is learned: a resumed run may change them
RUN_ONLY_FIELDS = ("device", "num_workers", "online_workers", "log_every_steps", "plot_every_epochs", "max_steps",
                   "keep_epoch_checkpoints", "torch_threads", "val_every_epochs", "val_max_scenes", "image_weights",
                   "metric_cache", "cache_perception", "perception_cache")


class NonFiniteLossError(CddriveError):
    """A training loss became NaN or inf."""


class TrainProgress(Protocol):
    def start(self, total: int | None, description: str) -> None: ...

    def advance(self, n: int = 1) -> None: ...

    def update(self, **fields: Any) -> None: ...

    def stop(self) -> None: ...


class NullTrainProgress:
    def start(self, total, description):
        pass

    def advance(self, n=1):
        pass

    def update(self, **fields):
        pass

    def stop(self):
        pass


@dataclass
class TrainResult:
    out_dir: Path
    checkpoint: Path | None
    steps: int
    epochs_done: int
    interrupted: bool
    samples_per_s: float
    last_validation: dict[str, Any]
    config: TrainConfig


class StopFlag:
    """Set by the first SIGINT (or by `request`), read by the loop between steps."""

    def __init__(self) -> None:
        self.requested = False

    def request(self) -> None:
        self.requested = True


def resolve_model(cfg: TrainConfig, data: TrainData) -> TrainConfig:
    """Fill the model fields that come from the data (K, n, interval, sub-score names) and check the camera."""
    k, n = int(data.vocabulary.shape[0]), int(data.vocabulary.shape[1])
    if cfg.model.metric_weights and len(cfg.model.metric_weights) != len(data.metric_names):
        raise ConfigError(f"model.metric_weights has {len(cfg.model.metric_weights)} entries",
                          expected=f"one per sub-score of the targets: {list(data.metric_names)}",
                          fix="set one weight per sub-score, or leave metric_weights empty for the paper's")
    model = replace(cfg.model, vocab_size=k, num_poses=n, interval_s=float(data.interval_s),
                    metric_names=tuple(data.metric_names))
    if model.kind in ("cddrive", "transfuser") and model.use_camera and not data.has_camera:
        raise ConfigError("the model has an image branch but the features have no camera tensors",
                          fix="set model.use_camera = false (the LiDAR-only variant) or cache features with cameras")
    return replace(cfg, model=model)


def lr_factor(step: int, cfg: TrainConfig, steps_per_epoch: int) -> float:
    """Linear warm-up over warmup_epochs, then cosine annealing to min_lr, as a factor of lr (per step)."""
    total = cfg.epochs * steps_per_epoch
    warm = int(round(cfg.warmup_epochs * steps_per_epoch))
    if step < warm:
        return (step + 1) / warm
    floor = cfg.min_lr / cfg.lr
    progress = (step - warm) / max(1, total - warm)
    return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int) -> list[list[int]]:
    """The global batches of an epoch: a permutation seeded by (seed, epoch), the incomplete tail dropped
    when at least one full batch exists."""
    g = torch.Generator().manual_seed(seed * 100_003 + epoch)
    order = torch.randperm(n, generator=g).tolist()
    full = n // batch_size
    if full == 0:
        return [order]
    return [order[i * batch_size:(i + 1) * batch_size] for i in range(full)]


def _hash_config(cfg: TrainConfig) -> str:
    blob = json.dumps({k: v for k, v in config_to_dict(cfg).items() if k not in RUN_ONLY_FIELDS}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _autocast(cfg: TrainConfig, device: torch.device):
    bf16 = cfg.precision == "bf16" or (cfg.precision == "auto" and device.type == "cuda")
    return torch.autocast(device.type, dtype=torch.bfloat16) if bf16 else nullcontext()


def _install_sigint(stop: StopFlag):
    if threading.current_thread() is not threading.main_thread():
        return None
    previous = signal.getsignal(signal.SIGINT)

    def handler(signum, frame):
        if stop.requested:
            raise KeyboardInterrupt
        stop.request()
        logger.warning("Ctrl-C: stopping after this step and writing a resumable checkpoint "
                       "(press again to abort at once)")

    signal.signal(signal.SIGINT, handler)
    return previous


def validate(model: torch.nn.Module, data: TrainData, cfg: TrainConfig, device: torch.device,
             ctx: DistContext | None = None) -> dict[str, Any]:
    """The validation metrics (validation.py) over the held-out dataset (capped at val_max_scenes).

    Under torchrun every process validates its share of the batches (a collective: every rank calls it) and
    the main process merges them; the metrics are the same whatever the number of processes. Returns the
    summary on the main process, {} on the others.
    """
    if data.val is None or len(data.val) == 0:
        return {}
    rank, world = (ctx.rank, ctx.world_size) if ctx is not None else (0, 1)
    n = len(data.val) if cfg.val_max_scenes is None else min(len(data.val), cfg.val_max_scenes)
    bs = max(1, min(cfg.batch_size, 32))
    batches = [list(range(i, min(n, i + bs))) for i in range(0, n, bs)][rank::world]
    loader = DataLoader(data.val, batch_sampler=batches, collate_fn=data.collate, num_workers=0,
                        generator=torch.Generator().manual_seed(0))
    acc = ValidationAccumulator(tuple(data.metric_names), data.benchmark)
    vocab = torch.as_tensor(data.vocabulary, device=device).float()
    was_training = model.training
    model.eval()
    with torch.no_grad(), _autocast(cfg, device):
        for indices, batch in zip(batches, loader):
            batch = batch.to(device)
            t = batch.targets
            b = t.trajectory.shape[0]
            vocab_b = vocab[None].expand(b, -1, -1, -1)
            if isinstance(model, CdDrive):
                out = model(batch.inputs, noise_seeds=torch.as_tensor(indices))  # noise seeded per scene
                plan = select(out, cfg.model)
                k = vocab.shape[0]
                has_vocab = cfg.model.candidate_set in ("vocab", "unified")
                acc.add(vocab_b, out.refined.float(), plan.trajectory.float(), t.trajectory,
                        plan.sub_scores[:, :k] if has_vocab else None, plan.score[:, :k] if has_vocab else None,
                        t.pdm, t.pdm_valid)
            else:
                pred = model(batch.inputs)
                pred = (pred.trajectory if isinstance(pred, TransfuserOutput) else pred).float()
                acc.add(vocab_b, None, pred, t.trajectory, None, None, t.pdm, t.pdm_valid)
    model.train(was_training)
    if world > 1:
        parts = [None] * world
        torch.distributed.all_gather_object(parts, acc)
        if rank != 0:
            return {}
        acc = ValidationAccumulator.merged(parts)
    return acc.summary()


def train(cfg: TrainConfig, data: TrainData, out_dir: str | Path, *, resume: bool = False,
          progress: TrainProgress | None = None, on_step: Callable[[int, StopFlag], None] | None = None) -> TrainResult:
    """Train (or continue training) a planner; see the module docstring.

    Args:
        cfg: the resolved config (model fields from the data are filled here).
        data: datasets + vocabulary + metric names (data.py).
        out_dir: the run directory (last.pt, config.json, manifest.json, metrics.jsonl/.csv, loss_curves.png).
        resume: continue from out_dir/last.pt (required when it exists).
        on_step: called after every optimiser step with (global step, stop flag) (tests stop runs with it).
    Raises:
        ConfigError (e.g. an existing run without --resume, CUDA absent), ManifestMismatchError (resuming
        another config / vocabulary), DataFormatError (corrupt checkpoint), NonFiniteLossError.
    """
    progress = progress or NullTrainProgress()
    out_dir = Path(out_dir)
    ctx: DistContext = init_distributed(cfg.device)
    device = ctx.device
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    cfg = resolve_model(cfg, data)
    chash, vhash = _hash_config(cfg), vocabulary_hash(data.vocabulary)
    if cfg.batch_size % ctx.world_size:
        raise ConfigError(f"batch_size {cfg.batch_size} over {ctx.world_size} processes",
                          expected="a global batch size divisible by the number of processes")
    per_rank = cfg.batch_size // ctx.world_size
    n_train = len(data.train)
    if n_train == 0:
        raise MissingDataError("the training dataset is empty", fix="check the feature store and its split")
    steps_per_epoch = len(epoch_batches(n_train, cfg.batch_size, cfg.seed, 0))
    ckpt_path = out_dir / LAST
    ckpt = None
    if ckpt_path.is_file() and not resume:
        raise ConfigError(f"{out_dir} already holds a training run ({LAST})",
                          fix="pass --resume to continue it, or choose another --out")
    if resume:
        if not ckpt_path.is_file():
            raise MissingDataError(f"--resume: no checkpoint {ckpt_path}", fix="start the run without --resume")
        ckpt = load_checkpoint(ckpt_path)
        check_resumable(ckpt, chash, vhash, tuple(data.metric_names))

    torch.manual_seed(cfg.seed + ctx.rank)
    np.random.seed((cfg.seed + ctx.rank) % 2**32)
    random.seed(cfg.seed + ctx.rank)
    model = build_model(cfg.model, torch.from_numpy(np.asarray(data.vocabulary, np.float32))).to(device)
    if cfg.image_weights and ckpt is None:
        if not hasattr(model, "perception") or model.perception.backbone.image_encoder is None:
            raise ConfigError("--image-weights given but the model has no image branch",
                              fix="drop --image-weights, or train with model.use_camera = true")
        load_imagenet_weights(model.perception.backbone.image_encoder, cfg.image_weights)
    init_info = None
    if cfg.init_perception and ckpt is None:
        init_info = load_trunk(model, cfg.init_perception, cfg.model, vhash, data.manifest_hashes.get("train_features"))
    if cfg.freeze_perception:
        freeze_trunk(model)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=cfg.lr,
                            weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, cfg, steps_per_epoch))
    start_epoch, start_batch, step = 0, 0, 0
    if ckpt is not None:
        model.load_state_dict(ckpt["state"]["model"])
        opt.load_state_dict(ckpt["state"]["optimizer"])
        sched.load_state_dict(ckpt["state"]["scheduler"])
        start_epoch, start_batch, step = (ckpt["position"][k] for k in ("epoch", "batch", "step"))
        set_rng_state(ckpt["rng"][ctx.rank] if isinstance(ckpt["rng"], list) else ckpt["rng"])
    train_set, collate, cache_info = data.train, data.collate, None
    if cfg.freeze_perception and cfg.cache_perception:
        train_set, collate, cache_info = _cached_training_set(model, data, cfg, device, ctx, progress)
    ddp = model
    if ctx.distributed:
        ddp = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)

    log = MetricsLog(out_dir, enabled=ctx.is_main)
    if ctx.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        log.truncate_after(step)
        write_json_atomic(out_dir / "config.json", config_to_dict(cfg))
        inputs = dict(data.manifest_hashes)
        if init_info is not None:
            inputs["init_perception"] = init_info
        if cache_info is not None:
            inputs["perception_cache"] = cache_info
        write_manifest(out_dir, STAGE, cfg, inputs=inputs,
                       dims={"K": cfg.model.vocab_size, "n": cfg.model.num_poses, "interval_s": cfg.model.interval_s,
                             "benchmark": data.benchmark, "metric_names": list(data.metric_names),
                             "vocab_sha256": vhash, "world_size": ctx.world_size},
                       counts={"train_scenes": n_train, "val_scenes": len(data.val) if data.val is not None else 0,
                               "steps_per_epoch": steps_per_epoch})

    online = None
    if cfg.sim_targets == "vocab+refined" and isinstance(model, CdDrive):
        from .online_targets import OnlineScorer
        cache = cfg.metric_cache or data.metric_cache
        if not cache:
            raise ConfigError("sim_targets = 'vocab+refined' needs the metric cache",
                              fix="pass --metric-cache DIR (the cache `cddrive cache-metrics` built)")
        online = OnlineScorer(cache, data.benchmark, tuple(data.metric_names), cfg.model.interval_s, cfg.online_workers)

    def payload(epoch: int, batch: int) -> dict[str, Any]:
        broadcast_buffers(model, ctx)
        rngs = rng_state()
        if ctx.distributed:
            gathered = [None] * ctx.world_size
            torch.distributed.all_gather_object(gathered, rngs)
            rngs = gathered
        return {"state": {"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict()},
                "rng": rngs, "position": {"epoch": epoch, "batch": batch, "step": step},
                "config": config_to_dict(cfg), "config_hash": chash,
                "data": {"vocabulary": vhash, "metric_names": list(data.metric_names), "benchmark": data.benchmark,
                         "interval_s": cfg.model.interval_s, "manifests": dict(data.manifest_hashes)}}

    def checkpoint(epoch: int, batch: int, tag: str | None = None) -> Path:
        p = payload(epoch, batch)  # collective in DDP: every rank builds it
        if ctx.is_main:
            save_checkpoint(ckpt_path, p)
            if tag:
                save_checkpoint(out_dir / f"{tag}.pt", p)
        barrier(ctx)
        return ckpt_path

    stop = StopFlag()
    previous_handler = _install_sigint(stop)
    total_steps = cfg.epochs * steps_per_epoch
    if cfg.max_steps is not None:
        total_steps = min(total_steps, cfg.max_steps)
    interrupted, samples, train_time = False, 0, 0.0
    last_val: dict[str, Any] = {}
    epoch = start_epoch
    progress.start(total_steps, "training")
    progress.advance(step)
    try:
        for epoch in range(start_epoch, cfg.epochs):
            if cfg.max_steps is not None and step >= cfg.max_steps:
                return _result(out_dir, ckpt_path, step, epoch, False, samples, train_time, last_val, cfg, log)
            batches = epoch_batches(n_train, cfg.batch_size, cfg.seed, epoch)
            mine = [b[ctx.rank * per_rank:(ctx.rank + 1) * per_rank] or b[:1] for b in batches]
            first = start_batch if epoch == start_epoch else 0
            # its own generator: creating the iterator must not draw from the global RNG (resume equality)
            loader = DataLoader(train_set, batch_sampler=mine[first:], collate_fn=collate,
                                num_workers=cfg.num_workers, persistent_workers=False,
                                pin_memory=device.type == "cuda",
                                generator=torch.Generator().manual_seed(cfg.seed * 7919 + epoch))
            ddp.train()
            t_epoch = time.perf_counter()
            for bi, batch in enumerate(loader, start=first):
                if stop.requested or (cfg.max_steps is not None and step >= cfg.max_steps):
                    interrupted = stop.requested
                    checkpoint(epoch, bi)
                    return _result(out_dir, ckpt_path, step, epoch, interrupted, samples, train_time, last_val, cfg, log)
                t0 = time.perf_counter()
                batch = batch.to(device, non_blocking=True)
                with _autocast(cfg, device):
                    hook = (lambda sel, idx: online.submit(batch.tokens, sel)) if online is not None else None
                    extra = {"trunk": batch.trunk} if isinstance(batch, CachedBatch) else {}
                    out = ddp(batch.inputs, batch.targets, refined_hook=hook, **extra)
                    if isinstance(model, TransfuserPlanner):
                        terms = transfuser_losses(out, batch.targets, cfg.model)
                    elif isinstance(model, CdDrive):
                        rt = rv = None
                        if out.hook_result is not None:
                            rt, rv = out.hook_result.result()
                            rt, rv = rt.to(device), rv.to(device)
                        terms = compute_losses(out, batch.targets, cfg.model, model.vocabulary, rt, rv)
                    else:
                        terms = ego_mlp_loss(out.float(), batch.targets)
                if not all_true(bool(torch.isfinite(terms.total).item()), ctx):
                    raise NonFiniteLossError(
                        f"the training loss became non-finite at step {step + 1} (epoch {epoch + 1}, batch {bi}) "
                        f"on scenes {list(batch.tokens)}: {terms.as_floats()}",
                        fix=f"inspect those scenes' features; the last good checkpoint is {ckpt_path} "
                            f"(resume with --resume, e.g. with a lower lr or grad_clip_norm)")
                opt.zero_grad(set_to_none=True)
                terms.total.backward()
                grad_norm = None
                if cfg.grad_clip_norm > 0:
                    grad_norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip_norm))
                opt.step()
                sched.step()
                step += 1
                dt = time.perf_counter() - t0
                samples += cfg.batch_size
                train_time += dt
                sps = samples / train_time if train_time else 0.0
                row = {"kind": "step", "epoch": epoch + 1, "step": step, **terms.as_floats(),
                       "lr": opt.param_groups[0]["lr"], "samples_per_s": sps}
                if grad_norm is not None:
                    row["grad_norm"] = grad_norm
                if isinstance(model, CdDrive) and model.refiner.hatna is not None and model.refiner.hatna.log_gain is not None:
                    row["hatna_gain_mean"] = float(model.refiner.hatna.log_gain.detach().exp().mean())
                if step % cfg.log_every_steps == 0 or step == 1 or bi == len(batches) - 1:
                    log.log(row)
                progress.advance(1)
                progress.update(loss=row["loss"], lr=row["lr"], samples_per_s=sps, epoch=epoch + 1)
                if on_step is not None:
                    on_step(step, stop)
            val = {}
            if (epoch + 1) % cfg.val_every_epochs == 0 or epoch + 1 == cfg.epochs:
                broadcast_buffers(model, ctx)  # every process validates the weights rank 0 holds
                val = validate(model, data, cfg, device, ctx)
                last_val = val
            barrier(ctx)
            if ctx.is_main:
                log.log({"kind": "epoch", "epoch": epoch + 1, "step": step, "epoch_s": time.perf_counter() - t_epoch,
                         "samples_per_s": samples / train_time if train_time else 0.0, **val})
            checkpoint(epoch + 1, 0, f"epoch-{epoch + 1:04d}" if cfg.keep_epoch_checkpoints else None)
            if ctx.is_main:
                log.write_csv()
                if cfg.plot_every_epochs and (epoch + 1) % cfg.plot_every_epochs == 0 and epoch + 1 < cfg.epochs:
                    log.plot()
        epoch = cfg.epochs
    finally:
        progress.stop()
        if previous_handler is not None:
            signal.signal(signal.SIGINT, previous_handler)
        if online is not None:
            online.close()
    return _result(out_dir, ckpt_path, step, epoch, interrupted, samples, train_time, last_val, cfg, log)


def _cached_training_set(model, data: TrainData, cfg: TrainConfig, device, ctx: DistContext, progress: TrainProgress):
    """(dataset, collate, manifest info) of training on the cached trunk: the main process builds the cache
    (once per trunk and store), the others open it after the barrier."""
    store_dir = getattr(data.train, "store_dir", None)
    tokens = list(getattr(data.train, "tokens", None) or [str(i) for i in range(len(data.train))])
    store_hash = data.manifest_hashes.get("train_features", "")
    if cfg.perception_cache:
        root = Path(cfg.perception_cache)
    elif store_dir is not None:
        root = Path(store_dir) / "perception"
    else:
        raise ConfigError("cache_perception: the training data has no store directory to cache beside",
                          fix="set perception_cache = DIR, or cache_perception = false")
    cache = None
    if ctx.is_main:
        building = not is_built(cache_directory(model, store_hash, tokens, root))
        if building:
            progress.start(len(tokens), "perception cache")
        done = [0]

        def step(i: int, n: int) -> None:
            progress.advance(i - done[0])
            done[0] = i

        try:
            cache = perception_cache(model, data.train, data.collate, tokens, store_hash, root, device=device,
                                     progress=step)
        finally:
            if building:
                progress.stop()
    barrier(ctx)
    if cache is None:
        cache = perception_cache(model, data.train, data.collate, tokens, store_hash, root, build=False)
    base = data.train
    if store_dir is not None and getattr(base, "load_cameras", False):  # the cached trunk replaces the images
        base = type(base)(store_dir, tokens=tokens, cameras=False)
    info = {"directory": str(cache.directory), "key": cache.key}
    return CachedDataset(base, cache), functools.partial(collate_cached, base_collate=data.collate), info


def _result(out_dir, ckpt_path, step, epoch, interrupted, samples, train_time, last_val, cfg, log) -> TrainResult:
    log.write_csv()
    if cfg.plot_every_epochs >= 0:
        log.plot()
    log.close()
    return TrainResult(out_dir, ckpt_path if ckpt_path.is_file() else None, step, epoch, interrupted,
                       samples / train_time if train_time else 0.0, last_val, cfg)
