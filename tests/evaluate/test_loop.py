"""`run_eval` end to end on a tiny synthetic world: one scoring path, NAVSIM's CSV, tables recomputed from it,
recorded failures, the baselines' trajectories, the planner double with candidate-set variants."""
from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from eval_doubles import SERIAL, DoublePlanner, features_for, straight_vocabulary
from pipelines.core.errors import MissingMapError
from pipelines.core.failures import read_failures
from pipelines.core.geometry import local_to_global
from pipelines.evaluate.agents import (ConstantVelocityAgent, HumanAgent, PDMClosedAgent, PlannerAgent,
                                       VocabOracleAgent, single_output)
from pipelines.evaluate.bootstrap import BootstrapConfig
from pipelines.evaluate.loop import EvalConfig, run_eval
from pipelines.evaluate.results import CSV_COLUMNS, read_scores_csv
from pipelines.evaluate.sources import load_oracle_targets
from pipelines.evaluate.tables import PAPER_COLUMNS
from pipelines.pdm import stages
from pipelines.pdm.store import MetricCacheStore

CFG = {v: EvalConfig(v, batch_size=4, bootstrap=BootstrapConfig(200)) for v in ("v1", "v2")}


def _eval(test_split, world, caches, tmp_path, agent, version="v2", **kw):
    return run_eval(test_split, world / "maps", caches[version], tmp_path / agent.name, agent,
                    kw.pop("config", CFG[version]), executor=SERIAL, **kw)


@pytest.mark.parametrize("version", ["v2", "v1"])
def test_human_agent_scores_equal_cddrive_score_on_the_logged_trajectories(world, test_split, caches, tmp_path, version):
    res = _eval(test_split, world, caches, tmp_path, HumanAgent(), version)
    assert res.n_scenes == 10 and res.n_invalid == 0
    # the same trajectories from the logs, through `cddrive score`
    store = MetricCacheStore(caches[version], version)
    tokens = list(res.scores.tokens)
    rows = pa.table({"token": tokens, "candidate": ["h"] * len(tokens),
                     "poses": [store.load(t).human_future.tolist() for t in tokens]})
    pq.write_table(rows, tmp_path / "human.parquet")
    scored = stages.score_file(test_split, world / "maps", caches[version], tmp_path / "human.parquet",
                               tmp_path / "human_scores.parquet", stages.ScoreConfig(version), SERIAL)
    ref = pq.read_table(scored.out_path).to_pydict()
    by_token = {t: i for i, t in enumerate(ref["token"])}
    for col in CSV_COLUMNS[version]:
        ours = res.scores.column(col)
        theirs = np.array([np.nan if ref[col][by_token[t]] is None else ref[col][by_token[t]] for t in tokens])
        np.testing.assert_array_equal(ours, theirs, err_msg=col)
    if version == "v2":  # one-stage EC: the first scene of each log has none
        ec = res.scores.column("two_frame_extended_comfort")
        assert np.isnan(ec).sum() == 2 and np.isnan(ec[[0, 5]]).all()


def test_table_numbers_recompute_from_the_per_scene_csv(world, test_split, caches, tmp_path):
    res = _eval(test_split, world, caches, tmp_path, ConstantVelocityAgent())
    csv_text = (res.out_dir / "scores.csv").read_text().splitlines()
    assert csv_text[0].startswith(",token,valid,no_at_fault_collisions,drivable_area_compliance,"
                                  "driving_direction_compliance")
    assert csv_text[-1].split(",")[1] == "average_all_frames" and len(csv_text) == 12
    back = read_scores_csv(res.out_dir / "scores.csv")
    table = (res.out_dir / "table.csv").read_text().splitlines()
    head, row = table[0].split(","), table[1].split(",")
    for label, col in PAPER_COLUMNS["v2"]:
        vals = back.column(col)
        want = f"{100 * np.nanmean(vals):.1f}"
        assert row[head.index(label)] == want, label
        lo, hi = float(row[head.index(f"{label}_lo")]), float(row[head.index(f"{label}_hi")])
        assert lo <= float(want) <= hi
    assert row[head.index("n_invalid")] == "0" and row[head.index("n_scenes")] == "10"
    # EPDMS is the mean of per-scene scores, not a product of means
    assert float(row[head.index("EPDMS")]) == pytest.approx(100 * back.column("score").mean(), abs=0.05)
    md = (res.out_dir / "table.md").read_text()
    assert "no scene invalid" in md and "EPDMS" in md
    assert "\\begin{tabular}" in (res.out_dir / "table.tex").read_text()


class _FailsOn:
    """Constant velocity, except that one scene raises and another returns NaN poses."""

    name = kind = "flaky"
    needs_features = False
    needs_cache = True
    privileged = False

    def __init__(self, raise_token, nan_token):
        self.raise_token, self.nan_token, self.inner = raise_token, nan_token, ConstantVelocityAgent()

    def plan(self, batch):
        if self.raise_token in batch.tokens:
            raise RuntimeError("planner crashed")
        out = self.inner.plan(batch)
        if self.nan_token in batch.tokens:
            traj = out.trajectory.clone()
            traj[batch.tokens.index(self.nan_token), 3, 0] = float("nan")
            out = single_output(traj.numpy(), 0.5)
        return out


def test_failed_scenes_are_invalid_rows_with_recorded_reasons(world, test_split, caches, tmp_path):
    tokens = MetricCacheStore(caches["v2"], "v2").tokens() if caches["v2"].exists() else None
    if tokens is None:
        _eval(test_split, world, caches, tmp_path, ConstantVelocityAgent())
        tokens = MetricCacheStore(caches["v2"], "v2").tokens()
    res = _eval(test_split, world, caches, tmp_path, _FailsOn(tokens[2], tokens[7]))
    assert res.n_scenes == 10 and res.n_invalid == 2
    scores = read_scores_csv(res.out_dir / "scores.csv")
    assert not scores.valid[2] and not scores.valid[7] and scores.valid.sum() == 8
    assert np.isnan(scores.column("score")[[2, 7]]).all()
    # the scene after a failed one has no predecessor for EC (NAVSIM pairs only adjacent scored frames)
    assert np.isnan(scores.column("two_frame_extended_comfort")[3])
    fails = {f.item: f for f in read_failures(res.out_dir / "failures.parquet")}
    assert "planner crashed" in fails[tokens[2]].reason and fails[tokens[2]].error_type == "RuntimeError"
    assert "NaN" in fails[tokens[7]].reason
    assert "2 invalid" in (res.out_dir / "table.md").read_text()
    assert set(pq.read_table(res.out_dir / "trajectories.parquet").column("token").to_pylist()) == \
        set(tokens) - {tokens[2], tokens[7]}


def test_baseline_trajectories(world, test_split, caches, tmp_path):
    cv = _eval(test_split, world, caches, tmp_path, ConstantVelocityAgent())
    store = MetricCacheStore(caches["v2"], "v2")
    traj = pq.read_table(cv.out_dir / "trajectories.parquet").to_pydict()
    for t, poses, dt in zip(traj["token"], traj["poses"], traj["interval_s"]):
        v = np.hypot(*store.load(t).initial_state[3:5])
        np.testing.assert_allclose(np.asarray(poses)[:, 0], v * 0.5 * np.arange(1, 9))
        assert dt == 0.5 and np.all(np.asarray(poses)[:, 1:] == 0)
    pdm = _eval(test_split, world, caches, tmp_path, PDMClosedAgent())
    traj = pq.read_table(pdm.out_dir / "trajectories.parquet").to_pydict()
    ctx = store.load(traj["token"][0])
    back = local_to_global(np.asarray(traj["poses"][0]), ctx.initial_state[:3])
    np.testing.assert_allclose(back, ctx.pdm_closed_poses[1:41], atol=1e-6)
    assert traj["interval_s"][0] == pytest.approx(0.1)
    assert pdm.scores.column("ego_progress").mean() > 0.99  # it is the EP reference itself


def test_vocab_oracle_v1_scores_equal_its_best_target(world, test_split, caches, tmp_path):
    vocab = straight_vocabulary()
    targets = tmp_path / "targets"
    stages.cache_metrics(test_split, world / "maps", caches["v1"], vocab, targets,
                         stages.MetricCacheStageConfig("v1"), SERIAL)
    oracle = VocabOracleAgent(vocab, load_oracle_targets(targets, "v1", vocab))
    res = _eval(test_split, world, caches, tmp_path, oracle, "v1")
    table = stages.read_targets(targets).to_pydict()
    best: dict[str, float] = {}
    for t, s in zip(table["token"], table["score"]):
        best[t] = max(best.get(t, -1.0), s)
    np.testing.assert_allclose(res.scores.column("score"), [best[t] for t in res.scores.tokens], atol=1e-12)
    with pytest.raises(Exception, match="vocab_sha256"):
        load_oracle_targets(targets, "v1", vocab[:, ::-1].copy())


def test_planner_double_unified_and_candidate_set_variants(world, test_split, caches, tmp_path):
    vocab = straight_vocabulary()
    _eval(test_split, world, caches, tmp_path, ConstantVelocityAgent())  # builds the cache
    store = MetricCacheStore(caches["v2"], "v2")
    feats = features_for(store, store.tokens())
    planner = DoublePlanner(vocab)
    uni = _eval(test_split, world, caches, tmp_path, PlannerAgent(planner), features=feats)
    cands = pq.read_table(uni.out_dir / "candidates.parquet").to_pydict()
    k = len(vocab)
    assert len(cands["token"]) == 10 * 2 * k
    assert set(cands["source"]) == {0, 1} and sum(cands["selected"]) == 10
    assert {f"pred_{m}" for m in planner.metric_names} <= set(cands)
    ade = (uni.out_dir / "ade.csv").read_text().splitlines()
    assert ade[0] == "token,ade_selected,min_ade_vocab,min_ade_refined,min_ade_other,min_ade_all"
    vocab_only = _eval(test_split, world, caches, tmp_path, PlannerAgent(planner, candidate_set="vocab"), features=feats)
    vc = pq.read_table(vocab_only.out_dir / "candidates.parquet").to_pydict()
    assert set(vc["source"]) == {0} and len(vc["token"]) == 10 * k
    sub = _eval(test_split, world, caches, tmp_path, PlannerAgent(planner, num_candidates=5, subset_seed=1),
                features=feats)
    sc = pq.read_table(sub.out_dir / "candidates.parquet").to_pydict()
    assert len(set(sc["anchor"])) == 5 and len(sc["token"]) == 10 * 10
    # the unified selection is at least as good by the planner's own score as either restriction
    uni_score = np.array(cands["decision_score"])[np.array(cands["selected"])]
    vo_score = np.array(vc["decision_score"])[np.array(vc["selected"])]
    assert np.all(uni_score >= vo_score - 1e-6)


def test_plan_only_writes_a_submission_without_scoring(world, test_split, caches, tmp_path, monkeypatch):
    from pipelines.evaluate.results import SubmissionInfo
    vocab = straight_vocabulary()
    _eval(test_split, world, caches, tmp_path, ConstantVelocityAgent())
    store = MetricCacheStore(caches["v2"], "v2")
    feats = features_for(store, store.tokens())
    info = SubmissionInfo("team", "a, b", "a@b.c", "uni", "nowhere")
    cfg = EvalConfig("v1", plan_only=True, submission=info)
    res = _eval(test_split, world, caches, tmp_path, PlannerAgent(DoublePlanner(vocab, "v1")), "v1", config=cfg,
                features=feats)
    assert res.scores is None and not (res.out_dir / "scores.csv").exists()
    assert (res.out_dir / "submission.pkl").is_file()
    with pytest.raises(Exception, match="privileged"):
        _eval(test_split, world, caches, tmp_path, HumanAgent(), "v1", config=EvalConfig("v1", submission=info))


def test_single_output_contract():
    out = single_output(np.zeros((2, 8, 3)), 0.5)
    assert out.candidates.shape == (2, 1, 8, 3) and out.selected.tolist() == [0, 0]
    assert out.sub_scores.shape == (2, 1, 0) and out.metric_names == () and not math.isnan(float(out.score.sum()))
    assert torch.equal(out.trajectory, out.candidates[:, 0])


def test_no_scene_that_can_be_cached_is_the_cache_error(world, test_split, tmp_path):
    """As every sharded command: when no scene of the split can be cached, the first failure is the error."""
    no_maps = tmp_path / "no_maps"
    no_maps.mkdir()
    with pytest.raises(MissingMapError, match="nuplan-maps-v1.0.json"):
        run_eval(test_split, no_maps, tmp_path / "cache", tmp_path / "out", ConstantVelocityAgent(), CFG["v2"],
                 executor=SERIAL)
    failures = read_failures(tmp_path / "cache" / "failures.parquet")
    assert len(failures) == 10 and all(f.error_type == "MissingMapError" for f in failures)
