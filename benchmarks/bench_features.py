"""Benchmark: `cache-features` build rate (scenes/s, process pool) and the training loader's rate (samples/s,
DataLoader with workers, batch 32), each next to a NAVSIM-style per-scene Python baseline measured in the
same run, plus the store's bytes per scene.

The baseline does what NAVSIM's TransFuser builders and caching do, scene by scene: np.histogramdd for the
LiDAR, shapely affine transforms and one cv2.fillPoly / cv2.polylines call per map object and per box (our
OpenCV-rule rasteriser per object when cv2 is not importable), then one gzip (level 1) pickle of torch
tensors per builder and scene, read back by a loader that un-pickles one file per sample (NAVSIM's
CacheOnlyDataset). Inputs: a synthetic world with LiDAR (generated here unless --root), a K = 256
vocabulary, and PDM targets in cache-metrics' layout filled with target-like values (binary sub-scores, a
continuous progress), so that the benchmark does not spend its time scoring.

Usage: python benchmarks/bench_features.py [--logs 8] [--frames 40] [--workers 2] [--root WORLD] [--keep]
"""
from __future__ import annotations

import argparse
import gzip
import io
import pickle
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipelines.core.executors import ExecutorConfig  # noqa: E402
from pipelines.core.manifest import write_manifest  # noqa: E402
from pipelines.features import builders as b  # noqa: E402
from pipelines.features.config import FeatureConfig  # noqa: E402
from pipelines.features.stage import FeatureStageConfig, cache_features  # noqa: E402
from pipelines.pdm.stages import TARGETS_STAGE, vocabulary_hash  # noqa: E402
from pipelines.scenes.filters import resolve_split, scene_windows  # noqa: E402
from pipelines.scenes.logs import list_logs, read_log  # noqa: E402
from pipelines.scenes.maps import load_map  # noqa: E402
from pipelines.scenes.pcd import read_pcd  # noqa: E402

K = 256
V2_COLUMNS = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
              "traffic_light_compliance", "ego_progress", "time_to_collision_within_bound", "lane_keeping",
              "history_comfort", "progress_m", "multiplicative_metrics_prod", "score_unfiltered", "score")


def make_vocab() -> np.ndarray:
    rng = np.random.default_rng(0)
    t = np.arange(1, 9) * 0.5
    speed, curv = rng.uniform(0, 15, K)[:, None], rng.normal(0, 0.02, K)[:, None]
    s = speed * t
    return np.stack([s, 0.5 * curv * s ** 2, curv * s], axis=-1)


def make_targets(split, vocab: np.ndarray, out: Path) -> None:
    """cache-metrics' layout (manifest + targets/<log>.parquet) with target-like values."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    rng = np.random.default_rng(1)
    for p in list_logs(split.log_dir):
        tokens = [w.token for w in scene_windows(read_log(p), split.scene_filter)]
        n = len(tokens) * K
        cols = {"token": pa.array(np.repeat(tokens, K)), "vocab_index": pa.array(np.tile(np.arange(K), len(tokens)),
                                                                                   type=pa.int32())}
        for c in V2_COLUMNS:
            if c in ("ego_progress", "progress_m", "score", "score_unfiltered"):
                v = rng.uniform(0, 1, n) * (40.0 if c == "progress_m" else 1.0)
            else:
                v = (rng.uniform(0, 1, n) < 0.9).astype(np.float64)
            cols[c] = pa.array(v)
        (out / "targets").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(cols), out / "targets" / f"{p.stem}.parquet")
    write_manifest(out, TARGETS_STAGE, None, dims={"benchmark": "v2", "K": K, "n": 8, "interval_s": 0.5,
                                                   "vocab_sha256": vocabulary_hash(vocab)})


# ------------------------------------------------------------------------------------ NAVSIM-style baseline
def _navsim_style_scene(window, nmap, sensor_root: Path, anchors: np.ndarray, cv2) -> dict:
    """One scene the way NAVSIM's builders compute it: per object, shapely + cv2, then torch tensors."""
    import shapely
    import torch
    from shapely import affinity

    from pipelines.features.raster import line_mask, polygon_mask
    frame = window.current_frame
    pc = read_pcd(sensor_root / frame.lidar_path)[:3].T
    pc = pc[pc[:, 2] < 100]
    above = pc[pc[:, 2] > 0.2]
    edges = np.linspace(-32, 32, 257)
    hist = np.histogramdd(above[:, :2], bins=(edges, edges))[0]
    hist[hist > 5] = 5
    lidar = torch.tensor((hist / 5)[None].astype(np.float32))
    status = torch.tensor(b.status_vector(frame))
    x, y, h = frame.ego_pose
    c, s = np.cos(h), np.sin(h)

    def local(g):
        g = affinity.affine_transform(g, [1, 0, 0, 1, -x, -y])
        return affinity.affine_transform(g, [c, s, -s, c, 0, 0])

    def to_px(coords):
        return (np.asarray(coords) / 0.25 + np.array([0, 128.0])).astype(np.int32)

    def fill(mask, pts):
        if cv2 is not None:
            cv2.fillPoly(mask, [pts.reshape(-1, 1, 2)], 255)
        else:
            mask[polygon_mask([pts], mask.shape)] = 255

    def poly_mask(layers):
        m = np.zeros((256, 128), np.uint8)
        near = nmap.proximal(list(layers), x, y, 32.0)
        for layer in layers:
            table = nmap.layer(layer)
            for fid in near[layer]:
                fill(m, to_px(local(table.geometries[table.index[fid]]).exterior.coords))
        return np.rot90(m)[::-1] > 0

    def line_layer_mask():
        m = np.zeros((256, 128), np.uint8)
        near = nmap.proximal(["LANE", "LANE_CONNECTOR"], x, y, 32.0)
        lines = [nmap.lane(f).baseline for f in near["LANE"]] + \
            [nmap.lane_connector(f).baseline for f in near["LANE_CONNECTOR"]]
        for line in lines:
            pts = to_px(local(line).coords)
            if cv2 is not None:
                cv2.polylines(m, [pts.reshape(-1, 1, 2)], isClosed=False, color=255, thickness=2)
            else:
                m[line_mask([pts], m.shape)] = 255
        return np.rot90(m)[::-1] > 0

    def box_mask(anns, names):
        m = np.zeros((256, 128), np.uint8)
        if anns is not None:
            for name, box in zip(anns.names, anns.boxes):
                if name in names:
                    poly = shapely.Polygon(b.box_corners(np.array([[box[0], box[1], box[6], box[3], box[4]]]))[0])
                    fill(m, to_px(poly.exterior.coords))
        return np.rot90(m)[::-1] > 0

    bev = np.zeros((128, 256), np.int64)
    for label, mask in ((1, poly_mask(("LANE", "INTERSECTION"))), (2, poly_mask(("WALKWAYS",))),
                        (3, line_layer_mask())):
        bev[mask] = label
    base = bev.copy()
    for label, names in ((4, b.STATIC_BOX_NAMES), (5, ("vehicle",)), (6, ("pedestrian",))):
        bev[box_mask(frame.annotations, names)] = label
    states, valid = b.agent_targets(frame.annotations)
    future = window.future_trajectory(8)
    fut = b.future_boxes_in_current_frame(window.frames[11].annotations, future[7])
    fbev = base.copy()
    for label, names in ((4, b.STATIC_BOX_NAMES), (5, ("vehicle",)), (6, ("pedestrian",))):
        fbev[box_mask(fut, names)] = label
    return {"features": {"lidar_feature": lidar, "status_feature": status},
            "targets": {"trajectory": torch.tensor(future), "agent_states": torch.tensor(states),
                        "agent_labels": torch.tensor(valid), "bev_semantic_map": torch.tensor(bev),
                        "fut_bev_semantic_map": torch.tensor(fbev)}}


def navsim_style_baseline(split, maps_root: Path, data_root: Path, anchors: np.ndarray, out: Path,
                          max_scenes: int) -> tuple[float, float, float, int]:
    """(scenes/s built, the same per CPU second, samples/s loaded, bytes/scene) of the per-scene Python baseline
    (one process)."""
    try:
        import cv2
    except ImportError:
        cv2 = None
    sensor_root = data_root / "sensor_blobs" / split.data_split
    windows = []
    for p in list_logs(split.log_dir):
        windows += scene_windows(read_log(p), split.scene_filter)
    windows = windows[:max_scenes]
    nmap = load_map(maps_root, windows[0].log.map_location)
    _navsim_style_scene(windows[0], nmap, sensor_root, anchors, cv2)  # warm-up
    files = []
    t, c = time.perf_counter(), time.process_time()
    for w in windows:
        if w.log.map_location != nmap.location:
            nmap = load_map(maps_root, w.log.map_location)
        res = _navsim_style_scene(w, nmap, sensor_root, anchors, cv2)
        d = out / w.log.name / w.token
        d.mkdir(parents=True, exist_ok=True)
        for name, tensors in res.items():
            buf = io.BytesIO()
            pickle.dump(tensors, buf)
            with gzip.open(d / f"{name}.gz", "wb", compresslevel=1) as fh:
                fh.write(buf.getvalue())
            files.append(d / f"{name}.gz")
    build = len(windows) / (time.perf_counter() - t)
    build_cpu = len(windows) / (time.process_time() - c)
    t = time.perf_counter()
    for d in {f.parent for f in files}:
        for name in ("features", "targets"):
            with gzip.open(d / f"{name}.gz", "rb") as fh:
                pickle.load(fh)
    load = len(windows) / (time.perf_counter() - t)
    return build, build_cpu, load, sum(f.stat().st_size for f in files) // len(windows)


def ours_in_process(split, maps_root: Path, data_root: Path, vocab: np.ndarray, targets_dir: Path,
                    max_scenes: int) -> tuple[float, float]:
    """(scenes/s, scenes per CPU second) of our per-scene builder in one warm process (the same scenes as the
    baseline, no I/O of the store), to compare per core with the baseline."""
    from pipelines.features import stage as st
    from pipelines.features.store import CellCodec
    windows = []
    for p in list_logs(split.log_dir):
        windows += scene_windows(read_log(p), split.scene_filter)
    windows = windows[:max_scenes]
    task = st._LogTask("", str(maps_root), str(data_root / "sensor_blobs" / split.data_split), "", split.scene_filter,
                       None, "", V2_COLUMNS, vocab[:, 7], FeatureConfig(cameras="off"), False, False)
    nmap = load_map(maps_root, windows[0].log.map_location)
    codec = CellCodec("zstd")
    st._scene_row(windows[0], nmap, task, None, codec)  # warm-up
    t, c = time.perf_counter(), time.process_time()
    for w in windows:
        st._scene_row(w, nmap, task, None, codec)
    return len(windows) / (time.perf_counter() - t), len(windows) / (time.process_time() - c)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", help="an existing synthetic world (else one is generated in a temporary folder)")
    ap.add_argument("--logs", type=int, default=8)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=3, help="passes of the loader over the store")
    ap.add_argument("--baseline-scenes", type=int, default=40)
    ap.add_argument("--keep", action="store_true", help="keep the temporary folder (world, stores) and print it")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_features_"))
    root = Path(args.root) if args.root else tmp / "world"
    if not args.root:
        from pipelines.synth.stage import SynthConfig, generate_world
        t = time.perf_counter()
        generate_world(SynthConfig(logs=args.logs, frames_per_log=args.frames, maps=1, seed=0, lidar=True,
                                   test_fraction=0.0), root, ExecutorConfig(workers=args.workers))
        print(f"synthetic world: {args.logs} logs x {args.frames} frames in {time.perf_counter() - t:.1f} s")
    split = resolve_split("synth_train", root)
    vocab = make_vocab()
    make_targets(split, vocab, tmp / "targets")
    ex = ExecutorConfig(kind="process", workers=args.workers)
    cfg = FeatureStageConfig(features=FeatureConfig(cameras="off"), overwrite=True)
    res = cache_features(split, root, root / "maps", tmp / "targets", vocab, tmp / "features", cfg, ex)
    build = res.built_scenes / res.build_s
    # imported here: the build's pool workers re-import this module (forkserver) and need no torch
    from pipelines.features.dataset import FeatureDataset, feature_loader
    ds = FeatureDataset(tmp / "features")
    loader = feature_loader(ds, batch_size=32, num_workers=args.workers, shuffle=True, seed=0)
    next(iter(loader))  # start the workers
    t, n = time.perf_counter(), 0
    for _ in range(args.epochs):
        for batch in loader:
            n += batch.inputs.batch_size
    load = n / (time.perf_counter() - t)
    base_build, base_cpu, base_load, base_bytes = navsim_style_baseline(split, root / "maps", root,
                                                              vocab[:, 7], tmp / "navsim_cache",
                                                              args.baseline_scenes)
    warm, warm_cpu = ours_in_process(split, root / "maps", root, vocab, tmp / "targets", args.baseline_scenes)
    print(f"\n{res.n_scenes} scenes, K = {K}, LiDAR + BEV + future BEV + agents + PDM targets, no cameras "
          f"(measured under load on this machine; ratios are what carries over)")
    print(f"{'':38s} {'cddrive':>12s} {'NAVSIM-style':>14s} {'ratio':>7s}")
    print(f"{'build, one warm process, scenes/s':38s} {warm:12.1f} {base_build:14.1f} {warm / base_build:6.1f}x"
          f"   (the same {args.baseline_scenes} scenes, per core)")
    print(f"{'  the same per CPU second':38s} {warm_cpu:12.1f} {base_cpu:14.1f} {warm_cpu / base_cpu:6.1f}x"
          f"   (CPU time: what one quiet core would do)")
    print(f"{'build, the stage with ' + str(args.workers) + ' workers, scenes/s':38s} {build:12.1f} "
          f"{base_build * args.workers:14.1f} {build / (base_build * args.workers):6.1f}x"
          f"   (incl. pool start, log/map/targets reading, shard writes; baseline: x {args.workers} at best)")
    print(f"{'load (DataLoader, batch 32), samples/s':38s} {load:12.1f} {base_load:14.1f} {load / base_load:6.1f}x"
          f"   (cddrive: {args.workers} workers incl. collate to FeatureBatch; baseline: un-pickling only)")
    print(f"{'bytes / scene':38s} {res.bytes_per_scene:12.0f} {base_bytes:14.0f}")
    print("targets: build >= 50 scenes/s, load >= 500 samples/s, < 150,000 bytes/scene")
    if args.keep:
        print(f"kept {tmp} (pass --root {root} to reuse the world)")
    else:
        import shutil
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
