"""The CLI end to end through Typer's runner: the pipeline on a tiny synthetic world, then the single
commands on its outputs, and bad inputs that must fail with a clear message (exit code 2)."""
from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
from typer.testing import CliRunner

from cddrive_cli.app import app

runner = CliRunner()


def test_pipeline_writes_every_stage_and_prints_tables(pipeline_out):
    out, text = pipeline_out
    assert (out / "world" / "manifest.json").is_file()
    assert (out / "expert" / "synth_train.parquet").is_file()
    vocab = np.load(out / "vocab" / "vocabulary.npy")
    assert vocab.shape == (6, 8, 3) and vocab.dtype == np.float32
    assert (out / "vocab" / "vocabulary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((out / "targets_v2" / "summary.json").read_text())
    assert 0.0 < summary["upper_bound"] <= 1.0
    targets = pq.read_table(sorted((out / "targets_v2" / "targets").glob("*.parquet"))[0])
    assert {"token", "vocab_index", "no_at_fault_collisions", "ego_progress", "score"} <= set(targets.column_names)
    assert "min-ADE" in text and "upper bound" in text
    assert (out / "targets_v2" / "upper_bound.csv").is_file()


def test_pipeline_rerun_reuses_the_world(pipeline_out, pipeline_toml, tmp_path):
    out, _ = pipeline_out
    cfg = tmp_path / "p.toml"
    cfg.write_text(pipeline_toml.format(out=out))
    before = (out / "world" / "manifest.json").stat().st_mtime_ns
    result = runner.invoke(app, ["pipeline", "--config", str(cfg)])
    assert result.exit_code == 0, result.output
    assert "reusing the world" in result.output
    assert (out / "world" / "manifest.json").stat().st_mtime_ns == before


def test_score_command_on_the_world(pipeline_out, tmp_path):
    out, _ = pipeline_out
    res = runner.invoke(app, ["score", "--split", "synth_test", "--data-root", str(out / "world"),
                              "--trajectories", str(out / "vocab" / "vocabulary.npy"),
                              "--out", str(tmp_path / "scores.parquet"), "--executor", "serial"])
    assert res.exit_code == 0, res.output
    table = pq.read_table(tmp_path / "scores.parquet")
    assert table.num_rows % 6 == 0 and table.num_rows > 0
    assert np.all(np.isfinite(table.column("score").to_numpy()))


def test_v1_targets_are_kept_apart_from_v2(pipeline_out, tmp_path):
    out, _ = pipeline_out
    # a v2 cache cannot be scored as v1
    res = runner.invoke(app, ["cache-metrics", "--split", "synth_train", "--data-root", str(out / "world"),
                              "--vocab", str(out / "vocab" / "vocabulary.npy"), "--out", str(tmp_path / "t1"),
                              "--cache-dir", str(out / "metric_cache_v2"), "--benchmark", "v1",
                              "--executor", "serial"])
    assert res.exit_code == 2
    assert "v2" in res.output and "v1" in res.output


def test_bad_inputs_fail_clearly(pipeline_out, tmp_path):
    out, _ = pipeline_out
    res = runner.invoke(app, ["extract", "--split", "navtrian", "--data-root", str(out / "world"),
                              "--out", str(tmp_path / "x.parquet")])
    assert res.exit_code == 2 and "unknown split" in res.output and "synth_train" in res.output
    res = runner.invoke(app, ["build-vocab", "--trajectories", str(out / "expert" / "synth_train.parquet"),
                              "--out", str(tmp_path / "v"), "--k", "100000"])
    assert res.exit_code == 2 and "100000" in res.output
    res = runner.invoke(app, ["extract", "--split", "synth_train", "--data-root", str(tmp_path / "nowhere"),
                              "--out", str(tmp_path / "x.parquet")])
    assert res.exit_code == 2 and "OPENSCENE_DATA_ROOT" in res.output
