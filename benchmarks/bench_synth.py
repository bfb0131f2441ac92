"""Benchmark: `cddrive synth` throughput, with and without camera images (default: the demo's world,
48 logs x 40 frames with LiDAR, 2 workers).

Measured in the same run: the world without camera images and without the challenging splits (what synth
wrote before images existed), with the front cameras (CAM_L0, CAM_F0, CAM_R0), and with the challenging
splits selected (`--worlds` picks the runs); the renderer's CPU cost per image in one process, before this
pass (per-pixel background copied per image, per-polygon clipping, fresh image memory) and now, on the same
frames, with the JPEG encode and its size; and the LiDAR ray caster against a naive per-ray Python caster
(same geometry, same sweeps, noise off).
Usage: python benchmarks/bench_synth.py [--logs 48] [--frames 40] [--workers 2 | 0 = serial, CPU time]
       [--out DIR] [--worlds none:off,front:off,front:off:all,none:on]
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipelines.core.executors import ExecutorConfig  # noqa: E402
from pipelines.core.geometry import global_to_local  # noqa: E402
from pipelines.synth.lidar import LidarConfig, cast_sweep  # noqa: E402
from pipelines.synth.stage import SynthConfig, city_of, generate_world, network_for  # noqa: E402
from pipelines.synth.world import WorldConfig, simulate_log  # noqa: E402


def naive_sweep(boxes: np.ndarray, kerbs: np.ndarray, cfg: LidarConfig) -> int:
    """Per-ray Python ray caster (ground, sidewalk, kerb faces, box sides/tops); returns the hit count."""
    n = 0
    ox, oz = cfg.sensor_x_m, cfg.sensor_z_m
    els = np.deg2rad(np.linspace(cfg.min_elevation_deg, cfg.max_elevation_deg, cfg.n_rings))
    for ia in range(cfg.n_azimuths):
        az = -math.pi + 2 * math.pi * ia / cfg.n_azimuths
        dx, dy = math.cos(az), math.sin(az)
        tk = math.inf
        for (p, q) in kerbs:
            px, py, ex, ey = p[0] - ox, p[1], q[0] - p[0], q[1] - p[1]
            den = dx * ey - dy * ex
            if abs(den) < 1e-9:
                continue
            t, u = (px * ey - py * ex) / den, (px * dy - py * dx) / den
            if t > 0.3 and 0 <= u <= 1:
                tk = min(tk, t)
        for el in els:
            te = math.tan(el)
            best = math.inf
            for b in boxes:
                c, s = math.cos(b[6]), math.sin(b[6])
                cx, cy = b[0] - ox, b[1]
                lx, ly = -(c * cx + s * cy), -(-s * cx + c * cy)
                ddx, ddy = dx * c + dy * s, -dx * s + dy * c
                t0, t1 = -math.inf, math.inf
                for o, d, h in ((lx, ddx, b[3] / 2), (ly, ddy, b[4] / 2)):
                    if abs(d) < 1e-12:
                        if abs(o) > h:
                            t0, t1 = math.inf, -math.inf
                        continue
                    a1, a2 = (-h - o) / d, (h - o) / d
                    t0, t1 = max(t0, min(a1, a2)), min(t1, max(a1, a2))
                if t1 <= max(t0, 0):
                    continue
                t0 = max(t0, 0)
                z = oz + t0 * te
                zb, zt = b[2] - b[5] / 2, b[2] + b[5] / 2
                if zb <= z <= zt:
                    best = min(best, t0)
                elif z > zt and te != 0:
                    tt = (zt - oz) / te
                    if t0 <= tt <= t1:
                        best = min(best, tt)
            tg = oz / -te if te < 0 else math.inf
            if te < 0 and tk < math.inf and 0 <= oz + tk * te <= cfg.kerb_height_m:
                tg = tk
            elif tg > tk and te < 0:
                tg = (oz - cfg.kerb_height_m) / -te
            th = min(tg, best)
            x, y = ox + th * dx, th * dy
            if 0.5 < th < cfg.max_range_m and not (-1.127 < x < 4.049 and abs(y) < 1.1485):
                n += 1
    return n


def lidar_baseline(n_sweeps: int = 2) -> tuple[float, float, int, int]:
    cfg = SynthConfig()
    net = network_for("us-nv-las-vegas-strip", cfg.seed, cfg.network)
    wcfg = dataclasses.replace(cfg.world_config(), frames_per_log=n_sweeps, lidar=False)
    sim = simulate_log(net, wcfg, np.random.default_rng([0, 0]))
    lcfg = dataclasses.replace(wcfg.lidar_config, range_noise_m=0.0)
    scenes = []
    for f in range(n_sweeps):
        x, y, yaw = sim.ego[sim.frame_steps[f], :3]
        objs = sim.frames_objects[f]
        loc = global_to_local(np.concatenate([objs["xy"], objs["yaw"][:, None]], 1), np.array([x, y, yaw]))
        keep = np.hypot(loc[:, 0], loc[:, 1]) < 60
        size = objs["size"][keep]
        boxes = np.concatenate([loc[keep, :2], size[:, 2:3] / 2, size, loc[keep, 2:3]], 1)
        k = net.kerbs
        near = np.hypot(k[:, 0, 0] - x, k[:, 0, 1] - y) < 75
        kl = global_to_local(np.concatenate([k[near].reshape(-1, 2), np.zeros((2 * near.sum(), 1))], 1),
                             np.array([x, y, yaw]))[:, :2].reshape(-1, 2, 2)
        scenes.append((boxes, np.asarray(objs["name"][keep], dtype=str), kl))
    t = time.perf_counter()
    vec = [cast_sweep(b, n, k, lcfg, np.random.default_rng(0)).shape[1] for b, n, k in scenes]
    t_vec = (time.perf_counter() - t) / n_sweeps
    t = time.perf_counter()
    naive = [naive_sweep(b, k, lcfg) for b, _, k in scenes]
    t_naive = (time.perf_counter() - t) / n_sweeps
    return t_vec, t_naive, int(np.sum(vec)), int(np.sum(naive))


def _background_per_pixel(width: int, height: int, camera_height_m: float):
    """The renderer's background before it was banded: per pixel (elevation and slant range of each pixel's
    ray), built once and copied per image."""
    from PIL import Image
    from pipelines.synth import camera as cam

    rot, _ = cam.camera_extrinsics("CAM_F0")  # level cameras: the same background for every camera
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    d = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(cam.INTRINSICS).T @ rot.T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    sky = np.clip(np.arcsin(np.clip(d[..., 2], -1, 1)) / 0.6, 0, 1)[..., None]
    img = (1 - sky) * np.asarray(cam.SKY_HORIZON) + sky * np.asarray(cam.SKY_ZENITH)
    ground = d[..., 2] < -1e-6
    with np.errstate(divide="ignore"):
        haze = np.clip(np.where(ground, camera_height_m / np.maximum(-d[..., 2], 1e-9), np.inf) / 1500.0, 0, 1)
    img = np.where(ground[..., None], (1 - haze[..., None]) * np.asarray(cam.TERRAIN) + haze[..., None]
                   * np.asarray(cam.HAZE), img)
    return Image.fromarray(np.ascontiguousarray(img.astype(np.uint8)))


def render_frame_before(scene, ego_pose, objects, t_s, names, cfg, background) -> dict:
    """The renderer before this pass, on the same camera-frame polygons (`camera_views`): the per-pixel
    background copied per image, then per polygon a near-plane clip (when it crosses the plane), a projection
    and a fill; a fresh image each (no memory reuse)."""
    from PIL import ImageDraw
    from pipelines.synth import camera as cam

    fx, cx, fy, cy = cam.INTRINSICS[0, 0], cam.INTRINSICS[0, 2], cam.INTRINSICS[1, 1], cam.INTRINSICS[1, 2]
    w, h, near = cfg.width_px, cfg.height_px, cfg.near_m
    out = {}
    for name, views in cam.camera_views(scene, ego_pose, objects, t_s, names, cfg).items():
        img = background.copy()
        draw = ImageDraw.Draw(img)
        for q, offsets, colours in views:
            for i in range(len(offsets) - 1):
                poly = q[offsets[i]:offsets[i + 1]]
                z = poly[:, 2]
                x, y = fx * poly[:, 0] + cx * z, fy * poly[:, 1] + cy * z  # u z, v z
                if z.max() < near or x.max() < 0 or (x - w * z).min() > 0 or y.max() < 0 or (y - h * z).min() > 0:
                    continue
                c = cam.clip_near(poly, near) if z.min() < near else poly
                if len(c) >= 3:
                    pts = np.stack([fx * c[:, 0] / c[:, 2] + cx, fy * c[:, 1] / c[:, 2] + cy], 1)
                    draw.polygon(pts.ravel().tolist(), fill=tuple(colours[i].tolist()))
        out[name] = img
    return out


def camera_cost(n_frames: int = 20) -> dict[str, float]:
    """CPU ms per image of the renderer before this pass and now, and of the JPEG encode (and its size), over
    the front cameras of n_frames frames of one log of the demo world, in one process: two passes of each,
    in the order before, now, now, before."""
    from pipelines.scenes.images import encode_jpeg
    from pipelines.synth.camera import FRONT_CAMERAS, image_memory_reuse, render_frame, scene_geometry
    from pipelines.synth.world import frame_time_s

    cfg = SynthConfig(logs=48, frames_per_log=n_frames, cameras="front")
    net = network_for(city_of(1, cfg.maps), cfg.seed, cfg.network)
    wcfg = dataclasses.replace(cfg.world_config(), lidar=False)
    sim = simulate_log(net, wcfg, np.random.default_rng([cfg.seed, 1]))
    scene = scene_geometry(net, wcfg.camera)
    background = _background_per_pixel(wcfg.camera.width_px, wcfg.camera.height_px, 1.6)
    frames = [(sim.ego[st, :3], sim.frames_objects[f], frame_time_s(sim, wcfg, f))
              for f, st in enumerate(sim.frame_steps)]
    n = len(frames) * len(FRONT_CAMERAS)

    def run(render) -> tuple[float, float, float]:
        t_render = t_encode = size = 0.0
        for pose, objs, t_s in frames:
            t = time.process_time()
            images = render(pose, objs, t_s)
            t_render += time.process_time() - t
            t = time.process_time()
            size += sum(len(encode_jpeg(im, wcfg.camera.jpeg_quality)) for im in images.values())
            t_encode += time.process_time() - t
            del images
        return 1e3 * t_render / n, 1e3 * t_encode / n, size / n / 1e3

    def before() -> tuple[float, float, float]:
        return run(lambda p, o, t: render_frame_before(scene, p, o, t, FRONT_CAMERAS, wcfg.camera, background))

    def after() -> tuple[float, float, float]:
        with image_memory_reuse(2 * len(FRONT_CAMERAS) + 1):
            return run(lambda p, o, t: render_frame(scene, p, o, t, FRONT_CAMERAS, wcfg.camera))

    # before, after, after, before: a drift of the machine's load over the four passes cancels in the means
    b1, a1, a2, b2 = before(), after(), after(), before()
    b, a = np.mean([b1, b2], axis=0), np.mean([a1, a2], axis=0)
    return {"n": 2 * n, "render_before_ms": b[0], "encode_before_ms": b[1], "render_ms": a[0],
            "encode_ms": a[1], "jpeg_kb": a[2], "quality": wcfg.camera.jpeg_quality}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--logs", type=int, default=48)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--workers", type=int, default=2, help="0: serially in this process (CPU time printed)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--worlds", default="none:off,front:off,none:on",
                    help="comma-separated cameras:nav-splits[:camera-frames] runs (cameras none|front|all, nav "
                         "off|on, camera frames history (default)|all), in order; ratios are to the first (repeat "
                         "it last to see the machine's drift)")
    args = ap.parse_args()
    base = args.out or Path(tempfile.mkdtemp(prefix="bench_synth_"))
    runs = [(w.split(":") + ["history"])[:3] for w in args.worlds.split(",")]
    first = None
    for k, (cameras, nav, frames) in enumerate(runs):
        out = base / f"{k}_{cameras}_{nav}_{frames}"
        cfg = SynthConfig(logs=args.logs, frames_per_log=args.frames, cameras=cameras, nav_splits=nav == "on",
                          camera_frames=frames)
        executor = ExecutorConfig(workers=args.workers) if args.workers else ExecutorConfig(kind="serial")
        t0, c0 = time.perf_counter(), time.process_time()
        summary = generate_world(cfg, out, executor, overwrite=True)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        first = first or wall
        c = summary["counts"]
        size_mb = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 1e6
        nav_note = (f", {c.get('synth_navtrain_scenes', 0)} + {c.get('synth_navtest_scenes', 0)} nav scenes"
                    if nav == "on" else "")
        how = f"{args.workers} workers" if args.workers else f"one process, {cpu:.1f} s CPU"
        print(f"synth cameras {cameras} ({frames} frames), nav splits {nav}: {c['logs']} logs x {args.frames} frames, lidar on, "
              f"{how}: {wall:.1f} s ({wall / first:.2f}x the first), {c['images']} images"
              f"{nav_note}, {size_mb:.0f} MB written", flush=True)
        if args.out is None:
            shutil.rmtree(out, ignore_errors=True)
    c = camera_cost()
    print(f"camera image, CPU per 1920 x 1080 image ({c['n']} images of the demo world each, one process): before "
          f"render {c['render_before_ms']:.1f} ms + JPEG {c['encode_before_ms']:.1f} ms = "
          f"{c['render_before_ms'] + c['encode_before_ms']:.1f} ms; now render {c['render_ms']:.1f} ms + JPEG "
          f"{c['encode_ms']:.1f} ms = {c['render_ms'] + c['encode_ms']:.1f} ms "
          f"({(c['render_before_ms'] + c['encode_before_ms']) / (c['render_ms'] + c['encode_ms']):.2f}x); "
          f"JPEG q{c['quality']} 4:2:0, {c['jpeg_kb']:.0f} kB per image")
    t_vec, t_naive, n_vec, n_naive = lidar_baseline()
    print(f"lidar caster: vectorised {t_vec * 1e3:.1f} ms/sweep vs naive per-ray Python {t_naive * 1e3:.0f} ms/sweep "
          f"({t_naive / t_vec:.0f}x; points {n_vec} vs {n_naive})")
    if args.out is None:
        shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    main()
