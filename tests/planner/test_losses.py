"""WTA winner and every loss against hand-computed values; the decision rules; validation metrics."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipelines.planner.losses import (agent_loss, focal_loss, hungarian_match, imitation_loss, sigmoid_focal,
                                      sim_loss, wta_l1)
from pipelines.planner.scorer import decision_score
from pipelines.train.validation import auc, pdm_score_from_subscores


def test_wta_picks_the_nearest_prediction_and_sums_stages():
    gt = torch.zeros(1, 2, 3)
    anchors = torch.zeros(3, 2, 3)
    anchors[0, :, 0] = 10.0                                  # anchor 0 is the far one
    s1 = torch.zeros(1, 3, 2, 3)
    s1[0, 0] = 0.1                                           # stage 1: candidate 0 is the nearest prediction
    s1[0, 1] = 1.0
    s1[0, 2] = 2.0
    s2 = s1.clone()
    s2[0, 2] = 0.05                                          # stage 2: candidate 2 wins
    got = wta_l1([s1, s2], anchors, gt, "refined")
    assert abs(float(got) - (0.1 + 0.05)) < 1e-6
    # winner by anchor: anchors 1 and 2 tie at distance 0, argmin takes 1 -> |1.0| + |1.0|
    assert abs(float(wta_l1([s1, s2], anchors, gt, "anchor")) - 2.0) < 1e-6


def test_imitation_soft_cross_entropy_hand_value():
    gt = torch.zeros(1, 1, 3)
    cands = torch.zeros(1, 2, 1, 3)
    cands[0, 1, 0, 0] = 3.0; cands[0, 1, 0, 1] = 4.0          # distances 0 and 5
    logits = torch.tensor([[0.0, math.log(3.0)]])             # p = 1/4, 3/4
    y0, y1 = 1 / (1 + math.exp(-5)), math.exp(-5) / (1 + math.exp(-5))
    want = -(y0 * math.log(0.25) + y1 * math.log(0.75))
    assert abs(float(imitation_loss(logits, cands, torch.zeros(1, 1, 3))) - want) < 1e-6
    mask = torch.tensor([True, False])                        # vocab-only: one column, CE 0
    assert abs(float(imitation_loss(logits, cands, torch.zeros(1, 1, 3), mask))) < 1e-6


def test_sim_bce_hand_value_and_mask():
    logits = torch.tensor([[[0.0, 2.0], [0.0, 0.0]]])         # (B=1, C=2, M=2)
    target = torch.tensor([[[1.0, 0.5], [0.0, 1.0]]])
    valid = torch.tensor([[True, False]])
    sp = lambda x: math.log1p(math.exp(x))                    # noqa: E731  softplus
    m0 = sp(0.0) - 1.0 * 0.0                                  # BCE(l, y) = softplus(l) - y l
    m1 = sp(2.0) - 0.5 * 2.0
    assert abs(float(sim_loss(logits, target, valid)) - (m0 + m1)) < 1e-6
    assert float(sim_loss(logits, target, torch.zeros(1, 2, dtype=torch.bool))) == 0.0


def test_focal_losses_hand_values():
    logits = torch.tensor([[[[2.0]], [[0.0]]]])                # (1, 2 classes, 1, 1)
    target = torch.tensor([[[0]]])
    p = math.exp(2) / (math.exp(2) + 1)
    assert abs(float(focal_loss(logits, target, 0.5, 2.0)) - 0.5 * (1 - p) ** 2 * -math.log(p)) < 1e-6
    q = 1 / (1 + math.exp(-1.0))
    want = 0.25 * (1 - q) ** 2 * -math.log(q)
    assert abs(float(sigmoid_focal(torch.tensor([1.0]), torch.tensor([1.0]), 0.25, 2.0)) - want) < 1e-6


def test_hungarian_matches_permuted_agents_and_perfect_boxes_cost_nothing():
    gt = torch.zeros(1, 3, 5)
    gt[0, 0, :2] = torch.tensor([10.0, 0.0]); gt[0, 1, :2] = torch.tensor([-5.0, 5.0])
    valid = torch.tensor([[True, True, False]])
    states = torch.zeros(1, 3, 5)
    states[0, 2] = gt[0, 0]; states[0, 0] = gt[0, 1]; states[0, 1, :2] = 30.0
    logits = torch.tensor([[5.0, -5.0, 5.0]])
    pred, g = hungarian_match(states, logits, gt, valid)
    pairs = {(int(p), int(t)) for p, t in zip(pred[0], g[0]) if valid[0, t]}
    assert pairs == {(2, 0), (0, 1)}
    loss = agent_loss(states, logits, gt, valid)
    labels = torch.tensor([1.0, 0.0, 1.0])
    assert abs(float(loss) - float(sigmoid_focal(logits[0], labels))) < 1e-6      # box L1 = 0


def test_decision_rules_hand_values():
    names = ("no_at_fault_collisions", "drivable_area_compliance", "ego_progress", "time_to_collision_within_bound",
             "comfort")
    w = (0.5, 0.5, 1.0, 1.0, 1.0)
    im = torch.tensor([[0.0, math.log(3.0)]])                  # p_im = 0.25, 0.75
    s = torch.tensor([[[1.0, 0.5, 0.8, 1.0, 1.0], [0.5, 1.0, 0.4, 0.0, 1.0]]])
    lg = lambda x: math.log(max(x, 1e-6))                      # noqa: E731
    want_sum = [0.05 * lg(.25) + 0.5 * lg(1) + 0.5 * lg(.5) + lg(.8) + lg(1) + lg(1),
                0.05 * lg(.75) + 0.5 * lg(.5) + 0.5 * lg(1) + lg(.4) + lg(0) + lg(1)]
    np.testing.assert_allclose(decision_score(im, s, names, w, 0.05, "sum_log")[0].numpy(), want_sum, rtol=1e-5)
    want_wote = [0.05 * lg(.25) + 0.5 * lg(1) + 0.5 * lg(.5) + lg(5 * .8 + 5 * 1 + 2 * 1),
                 0.05 * lg(.75) + 0.5 * lg(.5) + 0.5 * lg(1) + lg(5 * .4 + 5 * 0 + 2 * 1)]
    np.testing.assert_allclose(decision_score(im, s, names, w, 0.05, "log_weighted_sum")[0].numpy(), want_wote, rtol=1e-5)
    want_lin = [0.05 * .25 + 0.5 + 0.25 + .8 + 1 + 1, 0.05 * .75 + .25 + .5 + .4 + 0 + 1]
    np.testing.assert_allclose(decision_score(im, s, names, w, 0.05, "linear")[0].numpy(), want_lin, rtol=1e-5)


def test_auc_matches_sklearn_and_pdm_aggregate():
    from sklearn.metrics import roc_auc_score
    rng = np.random.default_rng(0)
    s = np.round(rng.random(300), 2)                           # ties included
    y = rng.random(300) < s
    assert abs(auc(s, y) - roc_auc_score(y, s)) < 1e-12
    assert auc(s, np.ones(300, bool)) is None
    v1 = ("no_at_fault_collisions", "drivable_area_compliance", "ego_progress", "time_to_collision_within_bound",
          "comfort", "driving_direction_compliance")
    sub = torch.tensor([[1.0, 1.0, 0.5, 1.0, 0.0, 0.3]])
    assert abs(float(pdm_score_from_subscores(sub, v1, "v1")[0]) - (5 * 0.5 + 5 + 0) / 12) < 1e-6
    v2 = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
          "traffic_light_compliance", "ego_progress", "time_to_collision_within_bound", "lane_keeping", "history_comfort")
    sub = torch.tensor([[0.5, 1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0]])
    assert abs(float(pdm_score_from_subscores(sub, v2, "v2")[0]) - 0.5 * (5 + 0 + 2 + 2) / 14) < 1e-6
