"""Make docs/synth_front_cameras.png: the three front cameras of one synthetic scene, as TransFuser stitches them.

Simulates logs of the demo's world (seed 0) in memory, picks the first frame that approaches a lit junction
(its stop line 15-45 m ahead) with other vehicles in view, renders CAM_L0, CAM_F0, CAM_R0, crops L0/R0
[28:-28, 416:-416] and F0 [28:-28], stitches them and resizes to 1024 x 256 (NAVSIM's TransFuser feature).
Usage: python docs/make_synth_figure.py [--out docs/synth_front_cameras.png]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipelines.core.geometry import global_to_local  # noqa: E402
from pipelines.synth.camera import FRONT_CAMERAS, render_frame, scene_geometry  # noqa: E402
from pipelines.synth.stage import SynthConfig, city_of, network_for  # noqa: E402
from pipelines.synth.world import frame_time_s, simulate_log  # noqa: E402


def stitched(images: dict) -> Image.Image:
    a = {k: np.asarray(v) for k, v in images.items()}
    st = np.concatenate([a["CAM_L0"][28:-28, 416:-416], a["CAM_F0"][28:-28], a["CAM_R0"][28:-28, 416:-416]], 1)
    return Image.fromarray(st).resize((1024, 256), Image.BILINEAR)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("synth_front_cameras.png"))
    args = ap.parse_args()
    cfg = SynthConfig()
    wcfg = cfg.world_config()
    for i in range(48):
        net = network_for(city_of(i, cfg.maps), cfg.seed, cfg.network)
        sim = simulate_log(net, wcfg, np.random.default_rng([cfg.seed, i]))
        for f, st in enumerate(sim.frame_steps):
            ln = net.lanes[int(sim.ego_lane[st])]
            if ln.kind != "lane" or not any(net.lanes[c].lit for c in ln.successors):
                continue
            to_line = float(np.hypot(*(ln.xy[-1] - sim.ego[st, :2])))
            objs = sim.frames_objects[f]
            loc = global_to_local(np.c_[objs["xy"], objs["yaw"]], sim.ego[st, :3])
            cars = np.sum((objs["name"] == "vehicle") & (loc[:, 0] > 8) & (loc[:, 0] < 45) & (np.abs(loc[:, 1]) < 12))
            if not (15.0 < to_line < 45.0 and cars >= 3):
                continue
            images = render_frame(scene_geometry(net), sim.ego[st, :3], objs, frame_time_s(sim, wcfg, f), FRONT_CAMERAS)
            stitched(images).save(args.out, optimize=True)
            print(f"log {i} frame {f}: {args.out} ({args.out.stat().st_size // 1024} KB)")
            return
    raise SystemExit("no frame approaching a lit junction with vehicles in view")


if __name__ == "__main__":
    main()
