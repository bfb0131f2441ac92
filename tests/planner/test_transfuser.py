"""NAVSIM's TransFuser agent on CdDrive's trunk: shapes, the head's hand-computed output, the loss weights,
the anchor pose encoding, and that its trunk is CdDrive's (same parameter names)."""
from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from pipelines.features.batch import PlannerInputs, PlannerTargets
from pipelines.planner.config import PlannerConfig
from pipelines.planner.losses import transfuser_losses
from pipelines.planner.model import CdDrive, TransfuserPlanner, build_model
from pipelines.planner.perception import PerceptionModule, front_half
from pipelines.planner.planner import Planner
from pipelines.train.perception_cache import trunk_state
from pipelines.train.toy import TINY_MODEL


def tiny(**over) -> PlannerConfig:
    base = {k: tuple(v) if isinstance(v, list) else v for k, v in TINY_MODEL.items()}
    return PlannerConfig(**{**base, "vocab_size": 16, **over})


def inputs(b: int = 3) -> PlannerInputs:
    g = torch.Generator().manual_seed(0)
    return PlannerInputs(None, torch.rand(b, 1, 256, 256, generator=g), torch.rand(b, 8, generator=g))


def targets(b: int = 3, k: int = 16, m: int = 5) -> PlannerTargets:
    return PlannerTargets(torch.zeros(b, 8, 3), torch.zeros(b, k, m), torch.ones(b, dtype=torch.bool),
                          torch.zeros(b, 128, 256, dtype=torch.long), torch.zeros(b, 128, 256, dtype=torch.long),
                          torch.zeros(b, dtype=torch.long), torch.zeros(b, 30, 5), torch.zeros(b, 30, dtype=torch.bool))


def test_shapes():
    model = TransfuserPlanner(tiny(kind="transfuser")).train()
    out = model(inputs(), targets())
    assert tuple(out.trajectory.shape) == (3, 8, 3)
    assert out.trajectory[..., 2].abs().max() < math.pi
    assert tuple(out.perception.bev_logits.shape) == (3, 8, 32, 64)      # stride 4 of 128 x 256
    assert tuple(out.perception.agent_states.shape) == (3, 30, 5)
    assert out.perception.dense_bev is None                                 # no refiner, no dense map
    assert model.eval()(inputs()).perception.bev_logits is None


def test_head_hand_computed():
    model = TransfuserPlanner(tiny(kind="transfuser"))
    last = model.trajectory_head[-1]
    torch.nn.init.zeros_(last.weight)
    bias = torch.arange(24, dtype=torch.float32) / 10 - 1.0
    with torch.no_grad():
        last.bias.copy_(bias)
    traj = model.eval()(inputs(2)).trajectory
    want = bias.view(8, 3).clone()
    want[:, 2] = math.pi * torch.tanh(want[:, 2])
    assert torch.allclose(traj, want.expand(2, 8, 3), atol=1e-6)


def test_loss_weights_are_navsims():
    cfg = tiny(kind="transfuser")
    model = TransfuserPlanner(cfg).train()
    t = targets()
    out = model(inputs(), t)
    terms = transfuser_losses(out, t, cfg)
    l1 = (out.trajectory - t.trajectory).abs().mean()
    assert torch.allclose(terms.traj, 10 * l1)
    half = transfuser_losses(out, t, replace(cfg, tf_trajectory_weight=5.0, tf_bev_weight=0.0))
    assert torch.allclose(half.traj, 5 * l1) and float(half.bev.detach()) == 0.0
    assert torch.allclose(terms.total, terms.traj + terms.bev + terms.agent)


def test_trunk_is_cddrives():
    tf = build_model(tiny(kind="transfuser"), None)
    cd = CdDrive(tiny(), torch.zeros(16, 8, 3))
    assert {k: v.shape for k, v in trunk_state(tf).items()} == {k: v.shape for k, v in trunk_state(cd).items()}
    assert len(trunk_state(tf)) > 20
    assert all(k.split(".")[1] in PerceptionModule.TRUNK_MODULES for k in trunk_state(cd))


def test_front_half_keeps_the_rows_ahead():
    logits = torch.arange(8.0).view(1, 1, 8, 1).expand(1, 1, 8, 2)         # row i holds i
    out = front_half(logits, (4, 2))
    assert out[0, 0, :, 0].tolist() == [4.0, 5.0, 6.0, 7.0]
    assert front_half(logits, (4, 2), x_flip=True)[0, 0, :, 0].tolist() == [7.0, 6.0, 5.0, 4.0]


def test_anchor_pose_encoding_makes_the_query_depend_on_the_anchor():
    cfg = tiny(anchor_embedding=False, anchor_pose_encoding=True)
    model = CdDrive(cfg, torch.randn(16, 8, 3)).eval()
    assert model.refiner.anchor_encoder is not None
    p = model.perception(inputs(1), with_semantic=False)
    a = model.refiner(model.vocabulary, p.dense_bev, p.agent_query, p.ego_query)[-1]
    with torch.no_grad():
        model.refiner.anchor_encoder[-1].bias.add_(1.0)
    b = model.refiner(model.vocabulary, p.dense_bev, p.agent_query, p.ego_query)[-1]
    assert not torch.allclose(a, b)
    assert model.refiner.anchor_embedding is None


def test_transfuser_planner_plans_one_trajectory(tmp_path):
    cfg = tiny(kind="transfuser")
    model = build_model(cfg, None)
    planner = Planner(model, cfg)
    assert planner.kind == "transfuser" and planner.num_anchors == 0
    out = planner.plan(inputs(2))
    assert tuple(out.trajectory.shape) == (2, 8, 3) and out.candidates.shape[1] == 1
    with pytest.raises(ValueError):
        build_model(tiny(), None)                                           # CdDrive needs its vocabulary
