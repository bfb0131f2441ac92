import os
from dataclasses import dataclass

import pytest

from pipelines.core.atomic import atomic_path, write_json_atomic
from pipelines.core.config import config_hash, layer_config
from pipelines.core.errors import ConfigError, ManifestMismatchError, MissingDataError
from pipelines.core.executors import ExecutorConfig, run_tasks
from pipelines.core.failures import Failure, read_failures, write_failures
from pipelines.core.manifest import read_manifest, write_manifest


@dataclass(frozen=True)
class Cfg:
    k: int = 256
    weight: float = 1.0
    name: str = "x"
    dims: tuple[int, ...] = (8, 3)
    seed: int | None = None


def test_layering_order_and_coercion():
    cfg = layer_config(Cfg, {"k": 16, "weight": 2, "dims": [4, 3]}, {"k": 32, "name": None})
    assert cfg == Cfg(k=32, weight=2.0, name="x", dims=(4, 3))
    assert isinstance(cfg.weight, float)


def test_unknown_and_mistyped_keys():
    with pytest.raises(ConfigError, match="unknown config key 'kk'"):
        layer_config(Cfg, {"kk": 1})
    with pytest.raises(ConfigError, match="'k'"):
        layer_config(Cfg, {"k": "many"})


def test_config_hash_is_stable_and_sensitive():
    assert config_hash(Cfg()) == config_hash(Cfg())
    assert config_hash(Cfg()) != config_hash(Cfg(k=8))


def test_manifest_round_trip_and_mismatch(tmp_path):
    write_manifest(tmp_path, "build-vocab", Cfg(), dims={"K": 256, "num_poses": 8})
    m = read_manifest(tmp_path, stage="build-vocab")
    assert m.dims["K"] == 256 and m.config["k"] == 256
    with pytest.raises(ManifestMismatchError, match="extract"):
        read_manifest(tmp_path, stage="extract")
    with pytest.raises(ManifestMismatchError, match="num_poses"):
        m.require(num_poses=10)
    with pytest.raises(MissingDataError):
        read_manifest(tmp_path / "nothing")


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("interrupted")
    assert target.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["out.bin"]
    write_json_atomic(target, {"a": 1})
    assert target.read_text().strip().startswith("{")


def _square_or_fail(x):
    if x == 3:
        raise ValueError("three is bad")
    return x * x


@pytest.mark.parametrize("kind,workers", [("serial", 1), ("process", 2)])
def test_run_tasks_collects_results_and_errors(kind, workers):
    out = dict(run_tasks(_square_or_fail, range(6), ExecutorConfig(kind=kind, workers=workers)))
    assert {k: v for k, v in out.items() if k != 3} == {0: 0, 1: 1, 2: 4, 4: 16, 5: 25}
    assert isinstance(out[3], ValueError)


def test_executor_config_validation():
    with pytest.raises(ConfigError):
        ExecutorConfig(kind="dask")
    with pytest.raises(ConfigError):
        ExecutorConfig(workers=-1)


def test_failures_file_round_trip(tmp_path):
    fails = [Failure.from_exception("extract", "log_a", ValueError("bad pose"))]
    write_failures(tmp_path / "failures.parquet", fails)
    assert read_failures(tmp_path / "failures.parquet") == fails
    write_failures(tmp_path / "empty.parquet", [])
    assert read_failures(tmp_path / "empty.parquet") == []


@pytest.mark.ray
def test_ray_executor_when_installed():
    """The optional Ray engine gives the same outcomes as the process pool (skipped without `cddrive[ray]`)."""
    import math

    ray = pytest.importorskip("ray")
    try:  # a function Ray workers can import (test modules are not on their path); a cluster of its own
        out = dict(run_tasks(math.sqrt, [0.0, 1.0, 4.0, -1.0], ExecutorConfig(kind="ray", workers=2,
                                                                             ray_address="local")))
    finally:
        ray.shutdown()
    assert {k: v for k, v in out.items() if k >= 0} == {0.0: 0.0, 1.0: 1.0, 4.0: 2.0}
    assert isinstance(out[-1.0], ValueError)


def test_json_is_strict_nan_becomes_null(tmp_path):
    import json

    import numpy as np
    path = write_json_atomic(tmp_path / "s.json", {"upper_bound": float("nan"), "means": {"ec": np.float32(0.5)},
                                                   "rows": np.array([1.0, np.inf]), "n": np.int64(3)})
    data = json.loads(path.read_text(), parse_constant=lambda name: pytest.fail(f"bare {name} in JSON"))
    assert data == {"upper_bound": None, "means": {"ec": 0.5}, "rows": [1.0, None], "n": 3}


def test_failure_budget_rule():
    from pipelines.core.failures import FailureBudget
    default = FailureBudget.parse("0")
    assert not default.exceeded(0, 100) and default.exceeded(1, 100)
    assert FailureBudget.parse("10").allowed(1000) == 10 and FailureBudget.parse("10").allowed(4) == 4
    share = FailureBudget.parse("2.5%")
    assert share.allowed(1000) == 25 and not share.exceeded(25, 1000) and share.exceeded(26, 1000)
    assert share.exceeded(1, 39) and str(share) == "2.5%"
    for bad in ("ten", "-1", "150%"):
        with pytest.raises(ConfigError):
            FailureBudget.parse(bad)


def test_no_success_error_keeps_the_first_failures_type_and_message():
    from pipelines.core.errors import MissingMapError
    from pipelines.core.failures import no_success_error
    fails = [Failure("metric-cache", "log/a", "MissingMapError", "scene a: no map us-ma-boston"),
             Failure("metric-cache", "log/b", "ValueError", "scene b: boom")]
    err = no_success_error(fails, "scene", "x/failures.parquet")
    assert isinstance(err, MissingMapError)
    assert str(err).startswith("scene a: no map us-ma-boston") and "2 failure(s)" in str(err)
    assert "x/failures.parquet" in str(err)


def test_failures_of_lost_workers_are_infrastructure_never_bad_input():
    from pipelines.core.errors import DataFormatError, InfrastructureError, WorkerLostError
    from pipelines.core.failures import error_of, is_infrastructure, no_success_error

    lost = Failure("metric-cache", "log_a", "WorkerLostError", "WorkerCrashedError: the Ray worker died; fix: rerun")
    err = no_success_error([lost], "scene", "x/failures.parquet")
    assert isinstance(err, WorkerLostError) and isinstance(err, InfrastructureError)
    assert str(err).startswith("WorkerCrashedError: the Ray worker died") and "no scene succeeded" in str(err)
    # failures files of older runs recorded Ray's or the pool's own type names
    for name in ("WorkerCrashedError", "BrokenProcessPool", "NodeDiedError"):
        old = Failure("metric-cache", "log_a", name, "the worker died")
        assert is_infrastructure(old)
        assert isinstance(error_of(old), WorkerLostError) and str(error_of(old)).startswith(f"{name}: ")
    # anything else of not ours is still bad input, and the headline names its real type
    bad = Failure("metric-cache", "log_b", "ValueError", "scene b: boom")
    assert not is_infrastructure(bad)
    assert type(error_of(bad)) is DataFormatError and str(error_of(bad)).startswith("ValueError: scene b: boom")


def test_manifests_record_the_ray_cluster_of_the_run(tmp_path, monkeypatch):
    import json
    import sys
    import types

    from pipelines.core import executors

    write_manifest(tmp_path / "pool", "stage-x", Cfg())
    assert "ray_cluster" not in json.loads((tmp_path / "pool" / "manifest.json").read_text())
    cluster = {"address": "10.0.0.5:6379", "how": "joined", "source": "--ray-address", "nodes": 2, "cpus": 32,
               "ray_version": "2.x", "max_retries": 3}
    monkeypatch.setattr(executors, "_RAY_CLUSTER", cluster)
    write_manifest(tmp_path / "after", "stage-x", Cfg())  # Ray no longer connected (or never imported)
    assert "ray_cluster" not in json.loads((tmp_path / "after" / "manifest.json").read_text())
    monkeypatch.setitem(sys.modules, "ray", types.SimpleNamespace(is_initialized=lambda: True))  # connected
    write_manifest(tmp_path / "ray", "stage-x", Cfg())
    assert json.loads((tmp_path / "ray" / "manifest.json").read_text())["ray_cluster"] == cluster
    assert read_manifest(tmp_path / "ray").ray_cluster == cluster
