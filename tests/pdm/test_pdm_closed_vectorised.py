"""The vectorised PDM-Closed generator against the per-step one it replaced (reference_pdm_closed.py): the
same proposal and extension states, bit for bit, on random scenes built to hit the sequential corners
(shared leading-agent buffer, red lights, static and reversing objects, collided and remembered tracks,
exact distance ties decided by STRtree order, NaN progress from a zero speed limit)."""
from __future__ import annotations

import numpy as np
import pytest
import shapely

from pipelines.pdm.pdm_closed import Forecast, PDMClosedConfig, T0Objects, _Generator
from pipelines.pdm.route import PDMPath, parallel_path
from reference_pdm_closed import reference_generate

NAMES = np.array(["vehicle", "vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier", "generic_object"])


def _scene(seed: int):
    rng = np.random.default_rng(seed)
    cfg = PDMClosedConfig()
    ds = rng.uniform(0.3, 1.0)
    s = np.arange(0.0, rng.uniform(40, 160), ds)  # (C,) arc length
    heading = rng.uniform(-np.pi, np.pi) + rng.normal(0, 0.01) * s + 0.3 * np.sin(s / rng.uniform(10, 40))
    xy = np.cumsum(np.stack([np.cos(heading), np.sin(heading)], -1) * ds, axis=0) + rng.uniform(-1e3, 1e3, 2)
    raw = np.concatenate([xy, heading[:, None]], axis=-1)  # (C, 3)
    centerline = PDMPath(raw)
    paths = [centerline] + [PDMPath(parallel_path(raw, off)) for off in cfg.lateral_offsets_m]
    i0 = int(rng.integers(0, 5))
    ego = raw[i0].copy()
    ego[:2] += rng.normal(0, 0.5, 2)
    ego[2] += rng.normal(0, 0.1)
    state0 = np.zeros(11)
    state0[:3] = ego
    state0[3] = rng.uniform(0, 15)

    n = int(rng.integers(0, 60))
    at = rng.integers(0, len(raw), n)
    lateral = rng.uniform(-4, 4, n) * (rng.random(n) < 0.7)
    normal = raw[at, 2] + np.pi / 2
    boxes = np.stack([raw[at, 0] + lateral * np.cos(normal), raw[at, 1] + lateral * np.sin(normal),
                      raw[at, 2] + rng.normal(0, 0.2, n) + np.pi * (rng.random(n) < 0.15),
                      rng.uniform(0.5, 6, n), rng.uniform(0.5, 2.5, n)], axis=-1)
    speed = rng.uniform(0, 12, n) * (rng.random(n) < 0.7)
    speed = speed * np.where(rng.random(n) < 0.3, -1.0, 1.0)  # some oncoming: passing the proposals' rear axles
    vel = np.stack([np.cos(raw[at, 2]) * speed, np.sin(raw[at, 2]) * speed], -1)
    names = rng.choice(NAMES, n)
    tokens = np.array([f"track_{seed}_{i}" for i in range(n)])
    if n:  # exact duplicates (equal distances: the tie goes to the first in STRtree order), an object on the ego
        dup = rng.integers(0, n, int(rng.integers(1, 6)))
        boxes = np.concatenate([boxes, boxes[dup], [[*(ego[:2] + 1.461 * np.array([np.cos(ego[2]), np.sin(ego[2])])),
                                                     ego[2], 4.0, 2.0]]])
        vel = np.concatenate([vel, vel[dup] * (rng.random((len(dup), 1)) < 0.5), [[1.0, 0.0]]])
        names = np.concatenate([names, names[dup], ["vehicle"]])
        tokens = np.concatenate([tokens, [f"dup_{seed}_{i}" for i in range(len(dup))], [f"on_ego_{seed}"]])
    red_ids, red_polys = [], []
    for k in range(int(rng.integers(0, 8))):
        j = int(rng.integers(0, len(raw)))
        c = raw[j]
        red_ids.append(f"lc_{k}")
        red_polys.append(shapely.buffer(shapely.Point(c[0], c[1]), rng.uniform(1, 4), quad_segs=4))
    remembered = tuple(rng.choice(tokens, min(len(tokens), int(rng.integers(0, 3))), replace=False)) if n else ()
    forecast = Forecast(ego, T0Objects(boxes.reshape(-1, 5), vel.reshape(-1, 2), names, tokens), red_ids,
                        red_polys, cfg, remembered=remembered)
    limit = [None, 0.0, rng.uniform(3, 20)][int(rng.integers(0, 3)) if seed % 5 else 1]
    limit = cfg.fallback_target_velocity_mps if limit is None else limit
    target_v = np.asarray(cfg.speed_limit_fractions) * limit
    return paths, forecast, state0, target_v, cfg, int(rng.integers(0, 15))


@pytest.mark.parametrize("seed", range(60))
def test_generator_matches_per_step_reference(seed):
    paths, forecast, state0, target_v, cfg, best = _scene(seed)
    ref = reference_generate(paths, forecast, state0, target_v, cfg, best=best)
    gen = _Generator(paths, forecast, state0, target_v, cfg)
    gen.init()
    gen.run(np.arange(len(paths) * len(target_v)), len(paths), 1, cfg.proposal_steps)
    gen.run(np.array([best]), 1, cfg.proposal_steps + 1, cfg.trajectory_steps)
    assert gen.states.tobytes() == ref.tobytes()


def test_reference_scenes_reach_the_sequential_corners():
    """The random scenes do exercise ties, red lights and free road (else the test above proves little)."""
    ties = reds = free = 0
    for seed in range(60):
        paths, forecast, state0, target_v, cfg, best = _scene(seed)
        gen = _Generator(paths, forecast, state0, target_v, cfg)
        calls = []
        orig = gen._first_in_tree_order
        gen._first_in_tree_order = lambda *a: calls.append(1) or orig(*a)
        gen.init()
        gen.run(np.arange(len(paths) * len(target_v)), len(paths), 1, cfg.proposal_steps)
        ties += len(calls)
        reds += bool(forecast.red_tokens)
        free += bool(np.any(gen.lead[:, 2] > 0))
    assert ties > 0 and reds > 0 and free > 0


@pytest.mark.parametrize("x0, lateral_m, red_x", [(20, 1.6, 25), (30, -1.6, 40), (45, 2.2, 60)])
def test_generator_matches_reference_when_the_shared_buffer_carries(x0, lateral_m, red_x):
    """An oncoming vehicle passes the faster proposals' rear axles first: they then lead with the red light
    behind it and keep the speed a slower proposal of the path wrote into the shared buffer (upstream's quirk)."""
    cfg = PDMClosedConfig()
    x = np.arange(0.0, 150.0, 0.5)
    raw = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=-1)
    paths = [PDMPath(raw)] + [PDMPath(parallel_path(raw, off)) for off in cfg.lateral_offsets_m]
    state0 = np.zeros(11)
    state0[3] = 4.0
    forecast = Forecast(np.zeros(3), T0Objects(np.array([[x0, lateral_m, 0.0, 4.5, 2.0]]), np.array([[-5.0, 0.0]]),
                                               np.array(["vehicle"]), np.array(["oncoming"])),
                        ["lc"], [shapely.box(red_x, -2, red_x + 4, 2)], cfg)
    target_v = np.asarray(cfg.speed_limit_fractions) * 15.0
    ref = reference_generate(paths, forecast, state0, target_v, cfg, best=14)
    gen = _Generator(paths, forecast, state0, target_v, cfg)
    gen.init()
    gen.run(np.arange(15), 3, 1, cfg.proposal_steps)
    gen.run(np.array([14]), 1, cfg.proposal_steps + 1, cfg.trajectory_steps)
    assert gen.states.tobytes() == ref.tobytes()
