"""The CLI as a NAVSIM user meets it (issue 12), through Typer's runner on the pipeline's tiny world: exit codes
by the documented rule, strict JSON, the right blame, the 4 s horizon, --scene-filter alone, one metric cache
for every command, help text, and the smaller items."""
from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from cddrive_cli.app import app

runner = CliRunner()


def _strict_json(path: Path):
    def refuse(name):
        raise AssertionError(f"{path} holds a bare {name}")
    return json.loads(path.read_text(), parse_constant=refuse)


def _flat(text: str) -> str:
    """Help text without box drawing and line breaks (rich wraps long help lines)."""
    return re.sub(r"[\s│╭╮╰╯─]+", " ", text)


def test_help_keeps_bracketed_words():
    assert "Number of logs [default 20]." in _flat(runner.invoke(app, ["synth", "--help"]).output)
    assert "v1 (PDMS) or v2 (EPDMS) [v2]." in _flat(runner.invoke(app, ["cache-metrics", "--help"]).output)
    text = _flat(runner.invoke(app, ["pipeline", "--help"]).output)
    assert "([pipeline], [synth], [extract], [build_vocab], [cache_metrics], [cache_features], [train], [eval] sections)" in text
    assert "its [extract] section sets defaults" in _flat(runner.invoke(app, ["extract", "--help"]).output)


@pytest.fixture
def broken_root(pipeline_out, tmp_path):
    """The world's logs (one of the two synth_train logs truncated) and splits, without maps."""
    world = pipeline_out[0] / "world"
    root = tmp_path / "root"
    shutil.copytree(world / "navsim_logs", root / "navsim_logs")
    shutil.copytree(world / "splits", root / "splits")
    train = json.loads((world / "manifest.json").read_text())["counts"]["train_logs"]
    assert train == 2
    return root


def _train_logs(root: Path) -> list[Path]:
    import yaml
    names = yaml.safe_load((root / "splits/train_test_split/scene_filter/synth_train.yaml").read_text())["log_names"]
    return [root / "navsim_logs" / "synth" / f"{n}.pkl" for n in names]


def test_no_scene_succeeded_exits_2_with_the_first_failure(pipeline_out, broken_root, tmp_path):
    out = pipeline_out[0]
    res = runner.invoke(app, ["cache-metrics", "--split", "synth_train", "--data-root", str(broken_root),
                              "--maps-root", str(tmp_path / "typo"), "--vocab", str(out / "vocab"),
                              "--out", str(tmp_path / "t"), "--executor", "serial"])
    assert res.exit_code == 2, res.output
    assert "error: MissingMapError" in res.output and "no scene succeeded" in res.output
    assert "nan" not in res.output and "targets:" not in res.output and not (tmp_path / "t" / "targets").exists()


def test_score_blames_the_missing_maps(pipeline_out, broken_root, tmp_path, monkeypatch):
    monkeypatch.delenv("NUPLAN_MAPS_ROOT", raising=False)
    res = runner.invoke(app, ["score", "--split", "synth_test", "--data-root", str(broken_root),
                              "--trajectories", str(pipeline_out[0] / "vocab" / "vocabulary.npy"),
                              "--out", str(tmp_path / "s.parquet"), "--executor", "serial"])
    assert res.exit_code == 2, res.output
    assert "MissingMapError" in res.output and "EmptySelectionError" not in res.output
    assert (tmp_path / "s.failures.parquet").is_file()


def test_some_failures_exit_3_unless_max_failures_allows_them(pipeline_out, broken_root, tmp_path):
    out = pipeline_out[0]
    bad = _train_logs(broken_root)[0]
    bad.write_bytes(bad.read_bytes()[:100])  # a truncated download
    args = ["cache-metrics", "--split", "synth_train", "--data-root", str(broken_root), "--maps-root",
            str(out / "world" / "maps"), "--vocab", str(out / "vocab"), "--out", str(tmp_path / "t"),
            "--executor", "serial"]
    res = runner.invoke(app, args)
    assert res.exit_code == 3, res.output
    assert "1 of 6 scenes failed" in res.output and "--max-failures 0" in res.output
    summary = _strict_json(tmp_path / "t" / "summary.json")
    assert summary["n_scenes"] == 5 and 0 < summary["upper_bound"] <= 1
    _strict_json(tmp_path / "t" / "manifest.json")
    for budget in ("1", "20%"):
        again = runner.invoke(app, args + ["--max-failures", budget])
        assert again.exit_code == 0, again.output
    assert runner.invoke(app, args + ["--max-failures", "10%"]).exit_code == 3  # 1 of 6 is more than 10 %
    assert runner.invoke(app, args + ["--max-failures", "some"]).exit_code == 2


def test_score_refuses_short_horizons_and_writes_typed_metadata(pipeline_out, tmp_path):
    out = pipeline_out[0]
    xy = np.load(out / "vocab" / "vocabulary.npy")[:, :, :2]
    np.save(tmp_path / "xy.npy", xy)  # DiffusionDrive's layout: headings from the direction of travel
    args = ["score", "--split", "synth_test", "--data-root", str(out / "world"), "--trajectories",
            str(tmp_path / "xy.npy"), "--out", str(tmp_path / "s.parquet"), "--executor", "serial"]
    res = runner.invoke(app, args + ["--interval", "0.1"])
    assert res.exit_code == 2 and "cover 0.8 s" in res.output and "--allow-short" in res.output
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    table = pq.read_table(tmp_path / "s.parquet")
    meta = {k.decode(): v.decode() for k, v in table.schema.metadata.items() if k.startswith(b"cddrive.")}
    assert meta["cddrive.schema"] == "candidate_scores" and meta["cddrive.benchmark"] == "v2"
    assert float(meta["cddrive.interval_s"]) == 0.5 and meta["cddrive.schema_version"] == "1"
    assert table.schema.field("candidate").type == "int64"
    assert sorted(set(table.column("candidate").to_pylist())) == list(range(6))
    summary = _strict_json(tmp_path / "s.summary.json")
    n = summary["n_scenes"]
    ec = summary["scenes_per_mean"]["two_frame_extended_comfort"]
    assert summary["scenes_per_mean"]["score"] == n and 0 < ec < n  # the first scene of a run has no EC
    assert re.search(rf"two_frame_extended_comfort\s*\S\s*[\d.]+\s*\S\s*{ec}\b", res.output)
    short = runner.invoke(app, args + ["--interval", "0.1", "--allow-short", "--out", str(tmp_path / "short.parquet")])
    assert short.exit_code == 0, short.output


def test_scene_filter_alone_names_the_filter(pipeline_out, tmp_path):
    world = pipeline_out[0] / "world"
    flt = world / "splits" / "train_test_split" / "scene_filter" / "synth_train.yaml"
    shutil.copy(flt, tmp_path / "my_filter.yaml")
    res = runner.invoke(app, ["extract", "--scene-filter", str(tmp_path / "my_filter.yaml"), "--data-split", "synth",
                              "--data-root", str(world), "--out", str(tmp_path / "x.parquet"), "--executor", "serial"])
    assert res.exit_code == 0, res.output
    manifest = _strict_json(tmp_path / "x.manifest.json")
    assert manifest["inputs"]["split"] == "my_filter"
    assert manifest["inputs"]["split_source"] == str(tmp_path / "my_filter.yaml")
    res = runner.invoke(app, ["build-vocab", "--trajectories", str(tmp_path / "x.parquet"), "--out",
                              str(tmp_path / "v"), "--k", "4", "--no-png"])
    assert res.exit_code == 0, res.output
    assert _strict_json(tmp_path / "v" / "vocabulary.json")["split"] == "my_filter"
    alone = runner.invoke(app, ["extract", "--scene-filter", str(flt), "--data-root", str(world),
                                "--out", str(tmp_path / "y.parquet")])
    assert alone.exit_code == 2 and "--data-split" in alone.output


def test_cache_metrics_and_score_share_one_metric_cache(pipeline_out, tmp_path):
    out = pipeline_out[0]
    common = ["--split", "synth_test", "--data-root", str(out / "world"), "--executor", "serial"]
    first = runner.invoke(app, ["cache-metrics", "--vocab", str(out / "vocab"), "--out", str(tmp_path / "t")] + common)
    assert first.exit_code == 0, first.output
    cache = Path(re.search(r"^metric cache: (/\S+)$", first.output, re.M).group(1))
    assert "metric_cache" in cache.parts and cache.is_dir()
    shards = {p: p.stat().st_mtime_ns for p in (cache / "shards").glob("*.scenes.arrow")}
    assert shards
    second = runner.invoke(app, ["score", "--trajectories", str(out / "vocab" / "vocabulary.npy"),
                                 "--out", str(tmp_path / "s.parquet")] + common)
    assert second.exit_code == 0, second.output
    assert f"metric cache: {cache}" in second.output
    assert {p: p.stat().st_mtime_ns for p in shards} == shards  # reused, not rebuilt
    assert "metric cache v2: 1 logs in" not in second.output  # no log was cached again


def test_a_failed_build_vocab_leaves_no_progress_bar(pipeline_out, tmp_path):
    res = runner.invoke(app, ["build-vocab", "--trajectories", str(pipeline_out[0] / "expert" / "synth_train.parquet"),
                              "--out", str(tmp_path / "v"), "--k", "100000"])
    assert res.exit_code == 2
    assert "━" not in res.output and "/3" not in res.output
    assert "metric cache v2: 2 logs in" in pipeline_out[1]  # the metric cache's progress counts logs
