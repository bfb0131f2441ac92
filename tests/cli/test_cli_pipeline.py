"""The CLI end to end through Typer's runner: the whole pipeline on a tiny synthetic world (synth -> extract ->
build-vocab -> cache-metrics -> cache-features -> train (a few steps of a tiny model, `cddrive train` in a child
process) -> eval), a rerun that reuses every finished stage, `cddrive eval` of the trained checkpoint, `cddrive
ablate` training and evaluating its runs for real, the single commands on the outputs, and bad inputs that must
fail with a clear message (exit code 2)."""
from __future__ import annotations

import json

import numpy as np
import pyarrow.csv as pcsv
import pyarrow.parquet as pq
from typer.testing import CliRunner

from cddrive_cli.app import app
from pipelines.core.executors import ExecutorConfig
from pipelines.train.runs import dump_toml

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
    assert (out / "targets_v2_test" / "manifest.json").is_file()
    for split in ("synth_train", "synth_test"):
        assert (out / "features" / split / "manifest.json").is_file()
    run = out / "runs" / "cddrive"
    assert (run / "last.pt").is_file() and json.loads((run / "train.done.json").read_text())["finished"]
    steps = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert max(r["step"] for r in steps) == 2
    table = (out / "eval" / "table.md").read_text()
    for agent in ("cddrive", "constant-velocity", "vocab-oracle"):
        assert agent in table and (out / "eval" / agent / "scores.csv").is_file()
    assert "EPDMS" in text and "cddrive" in text


def test_pipeline_rerun_reuses_the_world(pipeline_out, pipeline_toml, tmp_path):
    out, _ = pipeline_out
    cfg = tmp_path / "p.toml"
    cfg.write_text(pipeline_toml.format(out=out))
    before = (out / "world" / "manifest.json").stat().st_mtime_ns
    ckpt_before = (out / "runs" / "cddrive" / "last.pt").stat().st_mtime_ns
    result = runner.invoke(app, ["pipeline", "--config", str(cfg)])
    assert result.exit_code == 0, result.output
    assert "reusing the world" in result.output
    assert (out / "world" / "manifest.json").stat().st_mtime_ns == before
    assert "reusing the finished run" in result.output and "reused finished evaluations" in result.output
    assert (out / "runs" / "cddrive" / "last.pt").stat().st_mtime_ns == ckpt_before


def test_eval_of_the_trained_checkpoint(pipeline_out, tmp_path):
    out, _ = pipeline_out
    common = ["eval", "--split", "synth_test", "--data-root", str(out / "world"), "--executor", "serial",
              "--bootstrap", "20", "--cache-dir", str(out / "metric_cache_v2_test")]
    ckpt = str(out / "runs" / "cddrive" / "last.pt")
    feats = str(out / "features" / "synth_test")
    res = runner.invoke(app, [*common, "--checkpoint", ckpt, "--features", feats, "--out", str(tmp_path / "u")])
    assert res.exit_code == 0, res.output
    uni = pq.read_table(tmp_path / "u" / "candidates.parquet").to_pydict()
    n = len(set(uni["token"]))
    assert n > 0 and len(uni["token"]) == n * 12 and set(uni["source"]) == {0, 1}     # K + K = 12 candidates
    # the same scene gets the same plan in another run (seeded per token), the variant is passed to the planner
    again = runner.invoke(app, [*common, "--checkpoint", ckpt, "--features", feats, "--out", str(tmp_path / "u2"),
                                "--batch-size", "1"])
    assert again.exit_code == 0, again.output
    # (batch 1 and batch 32 differ in float32 rounding only: plans agree to ~1e-7 m, scores to ~1e-7)
    first, second = (pcsv.read_csv(tmp_path / d / "scores.csv").to_pydict() for d in ("u", "u2"))
    assert first.keys() == second.keys() and first["token"] == second["token"] and first["valid"] == second["valid"]
    for name in set(first) - {"token", "valid"}:
        np.testing.assert_allclose(np.array(first[name], dtype=float), np.array(second[name], dtype=float),
                                   atol=1e-6, rtol=0, err_msg=name)
    res = runner.invoke(app, [*common, "--checkpoint", ckpt, "--features", feats, "--out", str(tmp_path / "r"),
                              "--candidate-set", "refined", "--num-candidates", "3"])
    assert res.exit_code == 0, res.output
    sub = pq.read_table(tmp_path / "r" / "candidates.parquet").to_pydict()
    assert set(sub["source"]) == {1} and len(set(sub["anchor"])) == 3 and len(sub["token"]) == n * 3
    # mismatches: another benchmark version, a store of another split
    res = runner.invoke(app, [*common, "--checkpoint", ckpt, "--features", feats, "--out", str(tmp_path / "v1"),
                              "--benchmark", "v1"])
    assert res.exit_code == 2 and "trained on v2 PDM targets" in " ".join(res.output.split())
    res = runner.invoke(app, [*common, "--checkpoint", ckpt, "--features", str(out / "features" / "synth_train"),
                              "--out", str(tmp_path / "x")])
    assert res.exit_code == 2 and "have no cached features" in " ".join(res.output.split())


def test_ablate_trains_and_evaluates_its_runs(pipeline_out, pipeline_train, tmp_path):
    """`cddrive ablate` on the pipeline's stores: real `cddrive train` runs (in this process, through the CLI),
    real checkpoints evaluated, the tables written; a rerun reuses everything."""
    from pipelines.evaluate import ablate
    from pipelines.scenes.filters import resolve_split
    out, _ = pipeline_out
    base = tmp_path / "base.toml"
    base.write_text(dump_toml({"train": {k: v for k, v in pipeline_train.items() if k != "preset"}}))
    cfg = ablate.ablate_config({
        "benchmark": "v2", "split": "synth_test", "features": str(out / "features" / "synth_test"),
        "train_features": str(out / "features" / "synth_train"), "val_features": str(out / "features" / "synth_test"),
        "train_config": str(base), "bootstrap": {"resamples": 20}, "baselines": ["constant-velocity"],
        "runs": [{"name": "cddrive"}, {"name": "regression", "train": {"refiner": "regression"}},
                 {"name": "ego-status-mlp", "preset": "ego-status-mlp", "train": {"epochs": 1}}]})
    calls = []

    def trainer(config_path, preset, resume):
        calls.append(preset)
        res = runner.invoke(app, ["train", "--config", str(config_path), "--preset", preset]
                            + (["--resume"] if resume else []))
        assert res.exit_code == 0, res.output

    split = resolve_split("synth_test", out / "world")
    kw = dict(trainer=trainer, cache_dir=out / "metric_cache_v2_test",
              executor=ExecutorConfig("serial"))
    res = ablate.run_ablate(cfg, split, out / "world" / "maps", tmp_path / "abl", **kw)
    assert calls == ["synth-small", "synth-small", "ego-status-mlp"]
    assert {"table5_refiner", "table_ade", "table_baselines"} <= set(res.tables)
    base_rows = [r.labels[0] for r in res.tables["table_baselines"].rows]
    assert base_rows[0] == "CdDrive (unified)" and "Ego-status MLP" in base_rows and "Constant velocity" in base_rows
    mlp = json.loads((tmp_path / "abl" / "runs" / "ego-status-mlp" / "seed0" / "config.json").read_text())
    assert mlp["model"]["kind"] == "ego_status_mlp" and mlp["epochs"] == 1
    reg = json.loads((tmp_path / "abl" / "runs" / "regression" / "seed0" / "config.json").read_text())
    assert reg["model"]["refiner"] == "regression"
    again = ablate.run_ablate(cfg, split, out / "world" / "maps", tmp_path / "abl", **kw)
    assert len(calls) == 3 and not again.trained and not again.evaluated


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
