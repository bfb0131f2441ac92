"""Small expert-trajectory tables built in code, shared by the vocab tests."""
import numpy as np

from vocab.trajectories import ExpertTrajectories


def make_table(n_rows=5, n=8, h=4, seed=0, interval_s=0.5):
    rng = np.random.default_rng(seed)
    cmd = rng.integers(0, 4, n_rows)
    return ExpertTrajectories(
        tokens=np.array([f"{seed:04x}{i:012x}" for i in range(n_rows)], dtype=object),
        log_names=np.array([f"log{i % 2}" for i in range(n_rows)], dtype=object),
        map_locations=np.array(["us-ma-boston"] * n_rows, dtype=object),
        timestamps_us=np.arange(n_rows, dtype=np.int64) * 500_000,
        driving_command=cmd.astype(np.int8), driving_command_onehot=np.eye(4, dtype=np.int8)[cmd],
        future=rng.normal(size=(n_rows, n, 3)), history=rng.normal(size=(n_rows, h, 3)),
        velocity=rng.normal(size=(n_rows, 2)), acceleration=rng.normal(size=(n_rows, 2)), interval_s=interval_s)


def assert_tables_equal(a, b):
    for name in ("tokens", "log_names", "map_locations", "timestamps_us", "driving_command",
                 "driving_command_onehot", "future", "history", "velocity", "acceleration"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.interval_s == b.interval_s
