"""Stages: metric cache build (sharded, resumable, failures recorded), vocabulary targets, `score`."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipelines.core.errors import ManifestMismatchError, MissingMapError
from pipelines.core.executors import ExecutorConfig
from pipelines.core.failures import read_failures
from pipelines.pdm import stages, store
from pipelines.scenes.filters import SceneFilter, Split, max_scene_tokens

SERIAL = ExecutorConfig(kind="serial")
TOKENS = ("3117be3416acbba3", "a6cf070c240e020b")


@pytest.fixture
def split(fixture_root, tmp_path):
    logs = tmp_path / "navsim_logs" / "mini"
    logs.mkdir(parents=True)
    for p in (fixture_root / "navsim_logs" / "mini").glob("*.pkl"):
        shutil.copy(p, logs / p.name)
    return Split("mini", "mini", logs, SceneFilter(frame_interval=1, tokens=TOKENS), "test")


def test_build_resume_and_version_guard(split, fixture_root, tmp_path):
    cache = tmp_path / "cache"
    res = stages.build_metric_cache(split, fixture_root / "maps", cache, stages.MetricCacheStageConfig("v2"), SERIAL)
    assert res.n_scenes == 2 and res.n_logs == 1 and not res.failures
    s = store.MetricCacheStore(cache, "v2")
    assert sorted(s.tokens()) == sorted(TOKENS)
    mtime = store.shard_path(cache, split.log_dir.glob("*.pkl").__next__().stem).stat().st_mtime_ns
    again = stages.build_metric_cache(split, fixture_root / "maps", cache, stages.MetricCacheStageConfig("v2"), SERIAL)
    assert again.n_skipped_logs == 1 and again.n_scenes == 0
    assert store.shard_path(cache, next(split.log_dir.glob("*.pkl")).stem).stat().st_mtime_ns == mtime
    with pytest.raises(ManifestMismatchError):
        stages.build_metric_cache(split, fixture_root / "maps", cache, stages.MetricCacheStageConfig("v1"), SERIAL)


def test_missing_map_is_recorded_per_scene(split, tmp_path):
    empty_maps = tmp_path / "no_maps"
    empty_maps.mkdir()
    cache = tmp_path / "cache"
    with pytest.raises(MissingMapError, match="no scene succeeded: 2 failure"):  # the first failure as headline
        stages.build_metric_cache(split, empty_maps, cache, stages.MetricCacheStageConfig("v2"), SERIAL)
    fails = read_failures(cache / "failures.parquet")  # every scene still recorded with its reason
    assert {f.item.split("/")[1] for f in fails} == set(TOKENS)
    assert all(f.error_type == "MissingMapError" and f.item.split("/")[1] in f.reason for f in fails)
    with pytest.raises(MissingMapError):
        stages.build_metric_cache(split, empty_maps, tmp_path / "c2",
                                  stages.MetricCacheStageConfig("v2", fail_fast=True), SERIAL)


def test_cache_metrics_targets_and_upper_bound(split, fixture_root, tmp_path):
    t = np.arange(1, 9) * 0.5
    vocab = np.stack([np.stack([v * t, np.zeros(8), np.zeros(8)], axis=-1) for v in (0.0, 5.0, 10.0)])
    out = tmp_path / "targets"
    res = stages.cache_metrics(split, fixture_root / "maps", tmp_path / "cache", vocab, out,
                               stages.MetricCacheStageConfig("v2"), SERIAL)
    table = stages.read_targets(out)
    assert table.num_rows == 2 * 3
    cols = set(table.column_names)
    assert {"token", "vocab_index", "no_at_fault_collisions", "traffic_light_compliance", "progress_m", "score",
            "score_unfiltered", "lane_keeping", "history_comfort"} <= cols
    score = np.asarray(table.column("score"))
    assert np.all(np.isfinite(score)) and np.all((0 <= score) & (score <= 1))
    best = {}
    for tok, s in zip(table.column("token").to_pylist(), score):
        best[tok] = max(best.get(tok, -1), s)
    assert res.upper_bound == pytest.approx(np.mean(list(best.values())))
    human = pa.concat_tables([pq.read_table(p) for p in (out / "human").glob("*.parquet")])
    assert sorted(human.column("token").to_pylist()) == sorted(TOKENS)
    # staying still scores below driving at 10 m/s (EP)
    rows = table.to_pylist()
    by = {(r["token"], r["vocab_index"]): r for r in rows}
    assert by[(TOKENS[0], 0)]["ego_progress"] < by[(TOKENS[0], 2)]["ego_progress"]


def test_score_file_npy_and_parquet(split, fixture_root, tmp_path):
    t = np.arange(1, 9) * 0.5
    traj = np.stack([np.stack([10 * t, np.zeros(8), np.zeros(8)], axis=-1)])
    np.save(tmp_path / "cv.npy", traj)
    cfg = stages.ScoreConfig("v2")
    res = stages.score_file(split, fixture_root / "maps", tmp_path / "cache", tmp_path / "cv.npy",
                            tmp_path / "scores.parquet", cfg, SERIAL)
    assert res.n_scenes == 2 and res.n_rows == 2 and 0 < res.means["score"] <= 1
    rows = pa.table({"token": [TOKENS[0], TOKENS[0], "unknowntoken0000"], "candidate": ["a", "b", "c"],
                     "poses": [traj[0].ravel().tolist(), (traj[0] * 0).ravel().tolist(), traj[0].ravel().tolist()]})
    pq.write_table(rows, tmp_path / "in.parquet")
    res2 = stages.score_file(split, fixture_root / "maps", tmp_path / "cache", tmp_path / "in.parquet",
                             tmp_path / "scores2.parquet", cfg, SERIAL)
    assert res2.n_rows == 2 and any("unknowntoken0000" in f.item for f in res2.failures)
    out = pq.read_table(tmp_path / "scores2.parquet").to_pylist()
    assert [r["candidate"] for r in out] == ["a", "b"]


def test_score_file_pairs_consecutive_frames_for_ec(fixture_root, tmp_path):
    """v2 one-stage: each frame's EC compares its candidate with the same candidate 0.5 s earlier; the first
    frame of a log has no predecessor (EC null, 14-weight score)."""
    logs = tmp_path / "navsim_logs" / "mini"
    logs.mkdir(parents=True)
    for p in (fixture_root / "navsim_logs" / "mini").glob("*.pkl"):
        shutil.copy(p, logs / p.name)
    consecutive = ("3117be3416acbba3", "1ad9b974c7ee29d6", "ec1119b75b6c2527")
    split = Split("mini", "mini", logs, SceneFilter(frame_interval=1, tokens=consecutive), "test")
    t = np.arange(1, 9) * 0.5
    np.save(tmp_path / "cv.npy", np.stack([np.stack([10 * t, np.zeros(8), np.zeros(8)], axis=-1)]))
    res = stages.score_file(split, fixture_root / "maps", tmp_path / "cache", tmp_path / "cv.npy",
                            tmp_path / "s.parquet", stages.ScoreConfig("v2"), SERIAL)
    rows = {r["token"]: r for r in pq.read_table(tmp_path / "s.parquet").to_pylist()}
    assert rows[consecutive[0]]["two_frame_extended_comfort"] is None
    assert rows[consecutive[1]]["two_frame_extended_comfort"] == 1.0  # the same straight cruise, 0.5 s later
    assert rows[consecutive[2]]["two_frame_extended_comfort"] == 1.0
    assert res.means["two_frame_extended_comfort"] == 1.0
    v1 = stages.score_file(split, fixture_root / "maps", tmp_path / "cache1", tmp_path / "cv.npy",
                           tmp_path / "s1.parquet", stages.ScoreConfig("v1"), SERIAL)
    assert "two_frame_extended_comfort" not in v1.means and "comfort" in v1.means


def test_targets_are_not_reused_for_another_vocabulary(split, fixture_root, tmp_path):
    t = np.arange(1, 9) * 0.5
    vocab = np.stack([np.stack([v * t, np.zeros(8), np.zeros(8)], axis=-1) for v in (5.0, 10.0)])
    out, cache = tmp_path / "targets", tmp_path / "cache"
    cfg = stages.MetricCacheStageConfig("v2")
    stages.cache_metrics(split, fixture_root / "maps", cache, vocab, out, cfg, SERIAL)
    again = stages.cache_metrics(split, fixture_root / "maps", cache, vocab, out, cfg, SERIAL)  # resumes
    assert again.n_scenes == 2
    with pytest.raises(ManifestMismatchError, match="--overwrite"):
        stages.cache_metrics(split, fixture_root / "maps", cache, vocab[:1], out, cfg, SERIAL)
    with pytest.raises(ManifestMismatchError, match="vocab_sha256"):  # same K, other entries
        stages.cache_metrics(split, fixture_root / "maps", cache, vocab[::-1], out, cfg, SERIAL)
    redone = stages.cache_metrics(split, fixture_root / "maps", cache, vocab[:1], out,
                                  stages.MetricCacheStageConfig("v2", overwrite=True), SERIAL)
    assert redone.vocab_size == 1 and stages.read_targets(out).num_rows == 2


def test_max_scenes_is_applied_across_logs_in_order(fixture_root, tmp_path):
    src = next((fixture_root / "navsim_logs" / "mini").glob("*.pkl"))
    paths = [tmp_path / f"{name}.pkl" for name in ("a", "b", "c")]
    for p in paths:
        shutil.copy(src, p)
    kept = max_scene_tokens(paths, SceneFilter(frame_interval=1, max_scenes=9))
    assert [len(kept[str(p)]) for p in paths] == [7, 2, 0]


def test_pdm_closed_memory_is_recorded_and_a_cache_of_the_other_is_refused(split, fixture_root, tmp_path):
    cache = tmp_path / "cache"
    per_scene = stages.MetricCacheStageConfig("v2", pdm_closed_memory="per-scene")
    stages.build_metric_cache(split, fixture_root / "maps", cache, per_scene, SERIAL)
    assert store.MetricCacheStore(cache, "v2").manifest.dims["pdm_closed_memory"] == "per-scene"
    with pytest.raises(ManifestMismatchError, match="pdm_closed_memory = 'per-scene'") as err:
        stages.build_metric_cache(split, fixture_root / "maps", cache, stages.MetricCacheStageConfig("v2"), SERIAL)
    assert "another --cache-dir" in str(err.value)
    t = np.arange(1, 9) * 0.5
    np.save(tmp_path / "cv.npy", np.stack([np.stack([10 * t, np.zeros(8), np.zeros(8)], axis=-1)]))
    with pytest.raises(ManifestMismatchError, match="pdm_closed_memory"):
        stages.score_file(split, fixture_root / "maps", cache, tmp_path / "cv.npy", tmp_path / "s.parquet",
                          stages.ScoreConfig("v2"), SERIAL)
    res = stages.score_file(split, fixture_root / "maps", cache, tmp_path / "cv.npy", tmp_path / "s.parquet",
                            stages.ScoreConfig("v2", pdm_closed_memory="per-scene"), SERIAL)
    assert res.n_rows == 2
    # --overwrite rebuilds it in place with the other setting
    rebuilt = stages.build_metric_cache(split, fixture_root / "maps", cache,
                                        stages.MetricCacheStageConfig("v2", overwrite=True), SERIAL)
    assert rebuilt.n_scenes == 2 and store.MetricCacheStore(cache, "v2", "navsim").tokens()
    with pytest.raises(Exception, match="pdm_closed_memory"):
        stages.MetricCacheStageConfig("v2", pdm_closed_memory="forever")


def test_a_float64_vocabulary_is_scored_as_its_file_holds_it(split, fixture_root, tmp_path):
    """cache-metrics and score give the same rows for the same float64 file (no float32 rounding on the way)."""
    from vocab.vocabulary import load_vocabulary
    t = np.arange(1, 9) * 0.5
    vocab = np.stack([np.stack([v * t + 1e-7, 1e-7 * t, np.full(8, 1e-7)], axis=-1) for v in (5.0, 10.0 + 1e-6)])
    np.save(tmp_path / "v64.npy", vocab)
    poses = load_vocabulary(tmp_path / "v64.npy").poses
    assert poses.dtype == np.float64
    res = stages.cache_metrics(split, fixture_root / "maps", tmp_path / "cache", poses, tmp_path / "targets",
                               stages.MetricCacheStageConfig("v2"), SERIAL, vocab_source="v64.npy")
    assert res.manifest_path is not None and '"vocab_dtype": "float64"' in res.manifest_path.read_text()
    stages.score_file(split, fixture_root / "maps", tmp_path / "cache", tmp_path / "v64.npy",
                      tmp_path / "scores.parquet", stages.ScoreConfig("v2"), SERIAL)
    targets = {(r["token"], r["vocab_index"]): r for r in stages.read_targets(tmp_path / "targets").to_pylist()}
    scores = pq.read_table(tmp_path / "scores.parquet").to_pylist()
    for r in scores:
        mine = targets[(r["token"], int(r["candidate"]))]
        assert (mine["progress_m"], mine["ego_progress"], mine["score"]) == (r["progress_m"], r["ego_progress"],
                                                                             r["score"])


def test_targets_carry_unstable_flags_and_the_human_agent_row(fixture_root, tmp_path):
    from pipelines.pdm.config import get_config
    from pipelines.pdm.scorer import score_trajectories
    from pipelines.pdm.unstable import UNSTABLE_BITS
    logs = tmp_path / "navsim_logs" / "mini"
    logs.mkdir(parents=True)
    for p in (fixture_root / "navsim_logs" / "mini").glob("*.pkl"):
        shutil.copy(p, logs / p.name)
    consecutive = ("3117be3416acbba3", "1ad9b974c7ee29d6")
    split = Split("mini", "mini", logs, SceneFilter(frame_interval=1, tokens=consecutive), "test")
    t = np.arange(1, 9) * 0.5
    vocab = np.stack([np.stack([v * t, np.zeros(8), np.zeros(8)], axis=-1) for v in (0.0, 10.0)])
    out = tmp_path / "targets"
    res = stages.cache_metrics(split, fixture_root / "maps", tmp_path / "cache", vocab, out,
                               stages.MetricCacheStageConfig("v2"), SERIAL)
    table = pq.read_table(next((out / "targets").glob("*.parquet")))
    assert table.schema.field("unstable").type == pa.int32()
    assert json.loads(table.schema.metadata[b"cddrive.unstable_bits"]) == UNSTABLE_BITS
    assert table.column("unstable").to_pylist() == [0] * 4  # nothing on a knife edge on the fixture
    summary = json.loads((out / "summary.json").read_text())
    assert summary["unstable"] == {"rows": 0, "scenes": 0}
    # HumanAgent: the logged future as the agent, in the same batch; EC against its own previous scene
    agent = {r["token"]: r for r in pq.read_table(next((out / "human_agent").glob("*.parquet"))).to_pylist()}
    assert sorted(agent) == sorted(consecutive)
    assert agent[consecutive[0]]["two_frame_extended_comfort"] is None
    assert agent[consecutive[1]]["two_frame_extended_comfort"] == 1.0
    cache = store.MetricCacheStore(tmp_path / "cache", "v2")
    ctx = cache.load(consecutive[0])
    alone = score_trajectories(ctx, ctx.human_future[None], 0.5, get_config("v2"))
    for name in ("no_at_fault_collisions", "ego_progress", "progress_m", "history_comfort", "score"):
        assert agent[consecutive[0]][name] == float(getattr(alone, name)[0]), name
    assert summary["human_agent"]["n_scenes"] == 2 and summary["human_agent"]["n_scenes_with_ec"] == 1
    assert 0 < summary["human_agent"]["score"] <= 1
    human = {r["token"]: r for r in pq.read_table(next((out / "human").glob("*.parquet"))).to_pylist()}
    assert human[consecutive[0]]["ego_progress"] == 1.0  # the filter's single-proposal run
    assert res.n_scenes == 2
