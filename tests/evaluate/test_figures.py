"""Figures: BEV plots, bars, HATNA and over-correction panels, token selection, the kink measure."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from matplotlib.image import imread

from eval_doubles import SERIAL, DoublePlanner, features_for, straight_vocabulary
from pipelines.core.errors import ConfigError
from pipelines.evaluate.agents import ConstantVelocityAgent, PlannerAgent
from pipelines.evaluate.bootstrap import BootstrapConfig
from pipelines.core.errors import DataFormatError
from pipelines.evaluate.figures import (CandidateSet, PlotConfig, kinks, overcorrection_cases, overcorrection_panel,
                                        plot_runs, refinement_stats, select_tokens)
from pipelines.evaluate.loop import EvalConfig, run_eval
from pipelines.evaluate.results import read_scores_csv
from pipelines.pdm.store import MetricCacheStore
from pipelines.planner.output import SOURCE_REFINED, SOURCE_VOCAB


class KinkyPlanner(DoublePlanner):
    """The double with zig-zag refined candidates (what uniform noise without HATNA can leave)."""

    def plan(self, inputs, candidate_set=None, anchors=None, seeds=None):
        out = super().plan(inputs, candidate_set, anchors, seeds)
        k = self.vocabulary.shape[0]
        zig = torch.tensor([0.0, 0.6, -0.6, 0.6, -0.6, 0.6, -0.6, 0.0])
        cands = out.candidates.clone()
        cands[:, k:, :, 1] += zig
        return type(out)(cands[torch.arange(cands.shape[0]), out.selected], out.selected, cands, out.candidate_source,
                         out.candidate_anchor, out.sub_scores, out.metric_names, out.imitation, out.score)


@pytest.fixture(scope="module")
def runs(world, test_split, caches, tmp_path_factory):
    base = tmp_path_factory.mktemp("figs")
    cfg = EvalConfig("v2", bootstrap=BootstrapConfig(50))
    cv = run_eval(test_split, world / "maps", caches["v2"], base / "cv", ConstantVelocityAgent(), cfg, executor=SERIAL)
    store = MetricCacheStore(caches["v2"], "v2")
    feats = features_for(store, store.tokens())
    vocab = straight_vocabulary()
    smooth = run_eval(test_split, world / "maps", caches["v2"], base / "hatna", PlannerAgent(DoublePlanner(vocab)), cfg,
                      features=feats, executor=SERIAL)
    kinky = run_eval(test_split, world / "maps", caches["v2"], base / "no_hatna", PlannerAgent(KinkyPlanner(vocab)),
                     cfg, features=feats, executor=SERIAL)
    return cv.out_dir, smooth.out_dir, kinky.out_dir, store


def test_bev_and_bars(runs, tmp_path):
    cv, smooth, _, _ = runs
    paths = plot_runs([smooth, cv], tmp_path, PlotConfig(tokens="worst:1"), labels=["cddrive", "cv"])
    names = sorted(p.name for p in paths)
    assert "subscores.png" in names and len([n for n in names if n.startswith("bev_cddrive_")]) == 1
    assert len([n for n in names if n.startswith("bev_cv_")]) == 1
    img = imread(tmp_path / "subscores.png")
    assert img.shape[:2] == (460, 1100)
    worst = select_tokens(read_scores_csv(smooth), "worst:1")
    assert (tmp_path / f"bev_cddrive_{worst[0]}.png").is_file()


def test_hatna_panel_picks_the_kinked_scenes(runs, tmp_path):
    _, smooth, kinky, _ = runs
    (path,) = plot_runs([smooth, kinky], tmp_path, PlotConfig(panels=("hatna",), panel_scenes=1))
    assert path.name == "hatna.png" and imread(path).shape[0] > 400
    with pytest.raises(ConfigError, match="two runs"):
        plot_runs([smooth], tmp_path, PlotConfig(panels=("hatna",)))


def test_kinks_hand_values():
    straight = np.stack([np.arange(1, 9.0), np.zeros(8), np.zeros(8)], -1)
    assert kinks(straight) == pytest.approx(0.0)
    corner = np.array([[1.0, 0, 0], [1.0, 1.0, 0]])          # origin -> (1, 0) -> (1, 1): a right angle
    assert kinks(corner) == pytest.approx(np.pi / 2)
    assert kinks(np.stack([straight, straight])).shape == (2,)


def test_overcorrection_cases_and_panel(runs, tmp_path):
    _, _, _, store = runs
    token = store.tokens()[3]
    ctx = store.load(token)
    human = ctx.human_future
    drift = human.copy()
    drift[:, 1] += np.linspace(0, 3, 8)                       # the refined candidate drifts 3 m sideways
    cs = CandidateSet(token, np.stack([human, drift]), np.array([SOURCE_VOCAB, SOURCE_REFINED]), np.array([7, 7]),
                      np.array([1.0, 0.5]), 0)
    cases = overcorrection_cases({token: cs}, {token: ctx})
    assert len(cases) == 1 and cases[0].anchor == 7 and cases[0].ade_vocab == pytest.approx(0.0)
    assert cases[0].ade_refined == pytest.approx(np.mean(np.linspace(0, 3, 8)))
    fig = overcorrection_panel(cases, {token: cs}, {token: ctx})
    assert len(fig.axes) == 1
    refined_selected = CandidateSet(token, cs.poses, cs.source, cs.anchor, cs.score, 1)
    assert overcorrection_cases({token: refined_selected}, {token: ctx}) == []


def test_select_tokens(runs):
    cv, _, _, _ = runs
    s = read_scores_csv(cv)
    worst = select_tokens(s, "worst:3")
    assert len(worst) == 3 and s.column("score")[list(s.tokens).index(worst[0])] == np.nanmin(s.column("score"))
    assert select_tokens(s, f"{s.tokens[1]},{s.tokens[4]}") == [s.tokens[1], s.tokens[4]]
    assert len(select_tokens(s, "random:4", seed=1)) == 4
    with pytest.raises(ConfigError, match="not scenes"):
        select_tokens(s, "nope")
    with pytest.raises(ConfigError, match="unknown panel"):
        PlotConfig(panels=("pie",))


def _unified(token: str, dx: float) -> CandidateSet:
    """Two straight anchors (0: 1 m/pose along x, 1: along y) and anchor 0 refined by dx metres along x."""
    t = np.arange(1, 9, dtype=np.float64)
    a0 = np.stack([t, 0 * t, 0 * t], -1)
    a1 = np.stack([0 * t, t, 0 * t], -1)
    r0 = a0 + np.array([dx, 0.0, 0.0])
    return CandidateSet(token, np.stack([a0, a1, r0]), np.array([SOURCE_VOCAB, SOURCE_VOCAB, SOURCE_REFINED]),
                        np.array([0, 1, 0]), np.zeros(3), 0)


def test_refinement_stats_hand_values():
    st = refinement_stats({"a": _unified("a", 1.0), "b": _unified("b", 3.0)})
    assert st["refined_candidates"] == 2 and st["scenes"] == 2
    assert st["mean_m"] == pytest.approx(2.0) and st["median_m"] == pytest.approx(2.0)
    # the x offset is 1 and 3 (std 1), the y offset 0 (std 0): mean over (n, 2) = 0.5
    assert st["offset_scene_std_m"] == pytest.approx(0.5)
    same = refinement_stats({"a": _unified("a", 2.0), "b": _unified("b", 2.0)})
    assert same["offset_scene_std_m"] == pytest.approx(0.0)


def test_refinement_stats_needs_the_anchors_beside_the_refined():
    cs = _unified("a", 1.0)
    only_refined = CandidateSet("a", cs.poses[2:], cs.source[2:], cs.anchor[2:], cs.score[2:], 0)
    with pytest.raises(DataFormatError, match="unified"):
        refinement_stats({"a": only_refined})


def test_refinement_panel(runs, tmp_path):
    _, smooth, kinky, _ = runs
    paths = plot_runs([smooth, kinky], tmp_path, PlotConfig(tokens="worst:1", panels=("refinement",)),
                      labels=["smooth", "kinky"])
    assert {p.name for p in paths} == {"refinement.png", "refinement.json"}
    import json
    stats = json.loads((tmp_path / "refinement.json").read_text())
    assert set(stats) == {"smooth", "kinky"} and stats["kinky"]["mean_m"] > stats["smooth"]["mean_m"]
