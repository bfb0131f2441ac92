"""Shapes of every module, the ImageNet key mapping, the paper preset's size, the splat geometry."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from pipelines.core.config import layer_config
from pipelines.core.errors import DataFormatError
from pipelines.features.batch import PlannerInputs, PlannerTargets
from pipelines.planner.config import PlannerConfig
from pipelines.planner.model import CdDrive, EgoStatusMLP
from pipelines.planner.output import SOURCE_REFINED, SOURCE_VOCAB
from pipelines.planner.perception import PerceptionModule
from pipelines.planner.planner import Planner
from pipelines.planner.resnet import ResNet, load_imagenet_weights
from pipelines.planner.transfuser import TransfuserBackbone
from pipelines.planner.world_model import splat_weights
from pipelines.train.toy import TINY_MODEL, toy_vocabulary

K = 16


def tiny(**over) -> PlannerConfig:
    return layer_config(PlannerConfig, {**TINY_MODEL, "vocab_size": K, **over})


def batch(b: int = 2, camera: bool = False, m: int = 5):
    g = torch.Generator().manual_seed(0)
    inp = PlannerInputs(torch.rand(b, 3, 256, 1024, generator=g) if camera else None,
                        torch.rand(b, 1, 256, 256, generator=g), torch.rand(b, 8, generator=g))
    tg = PlannerTargets(torch.randn(b, 8, 3, generator=g), torch.rand(b, K, m, generator=g), torch.ones(b, dtype=torch.bool),
                        torch.randint(0, 8, (b, 128, 256), generator=g), torch.randint(0, 8, (b, 128, 256), generator=g),
                        torch.randint(0, K, (b,), generator=g), torch.randn(b, 30, 5, generator=g),
                        torch.rand(b, 30, generator=g) > 0.7)
    return inp, tg


def test_resnet_stage_shapes():
    outs = ResNet(3, 8, (1, 1, 1, 1))(torch.rand(2, 3, 64, 128))
    assert [tuple(o.shape) for o in outs] == [(2, 8, 16, 32), (2, 16, 8, 16), (2, 32, 4, 8), (2, 64, 2, 4)]


@pytest.mark.parametrize("camera", [False, True])
def test_backbone_and_perception_shapes(camera):
    cfg = tiny(use_camera=camera)
    inp, _ = batch(camera=camera)
    f5, p3 = TransfuserBackbone(cfg)(inp.camera, inp.lidar)
    assert tuple(f5.shape) == (2, 64, 2, 2) and tuple(p3.shape) == (2, 8, 16, 16)
    p = PerceptionModule(cfg)(inp)
    assert tuple(p.tokens.shape) == (2, 4, 32) and tuple(p.status.shape) == (2, 32)
    assert tuple(p.ego_query.shape) == (2, 1, 32) and tuple(p.agent_query.shape) == (2, 30, 32)
    assert tuple(p.agent_states.shape) == (2, 30, 5) and tuple(p.agent_logits.shape) == (2, 30)
    assert float(p.agent_states.detach()[..., :2].abs().max()) <= 32 and float(p.agent_states.detach()[..., 2].abs().max()) <= np.pi
    assert tuple(p.bev_logits.shape) == (2, 8, 32, 64) and tuple(p.dense_bev.shape) == (2, 32, 16, 16)  # stride 4
    full = PerceptionModule(tiny(use_camera=camera, bev_semantic_stride=1))(inp)
    assert tuple(full.bev_logits.shape) == (2, 8, 128, 256)


def test_cdrive_train_and_test_shapes():
    torch.manual_seed(0)
    cfg = tiny()
    model = CdDrive(cfg, torch.from_numpy(toy_vocabulary(K)))
    inp, tg = batch()
    model.train()
    out = model(inp, tg)
    assert len(out.stages) == 2 and all(tuple(s.shape) == (2, K, 8, 3) for s in out.stages)
    assert tuple(out.candidates.shape) == (2, 16, 8, 3)                   # 8 vocab + 8 refined in training
    assert out.source.tolist() == [SOURCE_VOCAB] * 8 + [SOURCE_REFINED] * 8
    assert tuple(out.sim_logits.shape) == (2, 16, 5) and tuple(out.future_bev_logits.shape) == (2, 8, 32, 64)
    for b in range(2):  # the subset always holds the future anchor and the expert-nearest entry
        assert int(tg.future_anchor[b]) in out.anchor[b, :8].tolist()
    assert float(out.stages[-1][..., 2].detach().abs().max()) <= np.pi
    model.eval()
    with torch.no_grad():
        for cset, c in (("unified", 2 * K), ("vocab", K), ("refined", K)):
            o = model(inp, candidate_set=cset)
            assert tuple(o.candidates.shape) == (2, c, 8, 3) and tuple(o.imitation_logits.shape) == (2, c)
        o = model(inp)
        torch.testing.assert_close(o.candidates[:, :K], model.vocabulary[None].expand(2, -1, -1, -1))


def test_regression_refiner_is_one_deterministic_pass():
    torch.manual_seed(0)
    model = CdDrive(tiny(refiner="regression"), torch.from_numpy(toy_vocabulary(K))).eval()
    assert model.refiner.hatna is None
    inp, _ = batch()
    with torch.no_grad():
        a, b = model(inp).refined, model(inp).refined
    torch.testing.assert_close(a, b)


@pytest.mark.parametrize("residual", [False, True])
def test_refiner_ffn_residual(residual):
    """With the FFN's output layer zeroed, norm3(FFN(f)) = LayerNorm(0) is the same for every query (a layer
    without the residual forgets its input), while norm3(f + FFN(f)) = LayerNorm(f) keeps it."""
    from pipelines.planner.refiner import RefinerLayer
    torch.manual_seed(0)
    cfg = tiny(refiner_ffn_residual=residual)
    layer = RefinerLayer(cfg).eval()
    torch.nn.init.zeros_(layer.ffn[-1].weight)
    torch.nn.init.zeros_(layer.ffn[-1].bias)
    d, n = cfg.d_model, cfg.num_poses
    q = torch.randn(1, 3, d)
    points = torch.randn(1, 3, n, 2)
    value = torch.randn(1, d, 8, 8)
    with torch.no_grad():
        dxy, _ = layer(q, points, value, torch.randn(1, 2, d), torch.randn(1, 1, d), torch.zeros(1, 1, d), 32.0)
    same = torch.allclose(dxy[0, 0], dxy[0, 1]) and torch.allclose(dxy[0, 0], dxy[0, 2])
    assert dxy.shape == (1, 3, n, 2)
    assert same != residual


def test_ego_status_mlp_reorders_navsim_inputs():
    cfg = tiny(kind="ego_status_mlp", mlp_hidden=16)
    m = EgoStatusMLP(cfg)
    s = torch.arange(8, dtype=torch.float32)[None]
    first = m.mlp[0]
    with torch.no_grad():
        first.weight.zero_()
        first.bias.zero_()
        first.weight[0, 0] = 1.0    # NAVSIM's input 0 = velocity x = our status[4]
    h = torch.relu(first(torch.cat([s[:, 4:8], s[:, 0:4]], dim=-1)))
    assert float(h[0, 0].detach()) == 4.0
    assert tuple(m(PlannerInputs(None, torch.zeros(1, 1, 256, 256), s)).shape) == (1, 8, 3)


def _torchvision_resnet34_state(width=64) -> dict[str, torch.Tensor]:
    """The names and shapes torchvision's resnet34().state_dict() has (written out independently)."""
    g = torch.Generator().manual_seed(1)
    sd = {}

    def bn(prefix, c):
        sd[f"{prefix}.weight"] = torch.rand(c, generator=g)
        sd[f"{prefix}.bias"] = torch.rand(c, generator=g)
        sd[f"{prefix}.running_mean"] = torch.rand(c, generator=g)
        sd[f"{prefix}.running_var"] = torch.rand(c, generator=g)
        sd[f"{prefix}.num_batches_tracked"] = torch.tensor(7)

    sd["conv1.weight"] = torch.rand(width, 3, 7, 7, generator=g)
    bn("bn1", width)
    c_in = width
    for i, depth in enumerate((3, 4, 6, 3)):
        c = width * 2 ** i
        for j in range(depth):
            p = f"layer{i + 1}.{j}"
            sd[f"{p}.conv1.weight"] = torch.rand(c, c_in if j == 0 else c, 3, 3, generator=g)
            bn(f"{p}.bn1", c)
            sd[f"{p}.conv2.weight"] = torch.rand(c, c, 3, 3, generator=g)
            bn(f"{p}.bn2", c)
            if j == 0 and i > 0:
                sd[f"{p}.downsample.0.weight"] = torch.rand(c, c_in, 1, 1, generator=g)
                bn(f"{p}.downsample.1", c)
        c_in = c
    sd["fc.weight"] = torch.rand(1000, 8 * width, generator=g)
    sd["fc.bias"] = torch.rand(1000, generator=g)
    return sd


@pytest.mark.parametrize("prefix", ["", "module.", "model."])
def test_imagenet_weights_load_by_torchvision_and_timm_names(tmp_path, prefix):
    sd = _torchvision_resnet34_state()
    path = tmp_path / "resnet34.pth"
    torch.save({prefix + k: v for k, v in sd.items()}, path)
    net = ResNet(3, 64, (3, 4, 6, 3))
    loaded = load_imagenet_weights(net, path)
    assert len(loaded) == len([k for k in sd if not k.startswith("fc.") and not k.endswith("num_batches_tracked")])
    own = net.state_dict()
    for k in ("conv1.weight", "layer3.5.bn2.running_var", "layer4.0.downsample.0.weight"):
        torch.testing.assert_close(own[k], sd[k])


def test_imagenet_weights_of_another_architecture_are_refused(tmp_path):
    sd = _torchvision_resnet34_state()
    sd["layer1.0.conv1.weight"] = torch.rand(64, 64, 1, 1)       # a bottleneck-style shape
    del sd["layer4.2.conv2.weight"]
    path = tmp_path / "bad.pth"
    torch.save(sd, path)
    with pytest.raises(DataFormatError, match="1 missing"):
        load_imagenet_weights(ResNet(3, 64, (3, 4, 6, 3)), path)
    (tmp_path / "junk.pth").write_bytes(b"not a torch file")
    with pytest.raises(DataFormatError, match="torch.load"):
        load_imagenet_weights(ResNet(3, 64, (3, 4, 6, 3)), tmp_path / "junk.pth")


def test_paper_preset_size_matches_models_md_estimate():
    torch.manual_seed(0)
    model = CdDrive(PlannerConfig(), torch.zeros(256, 8, 3))
    n = sum(p.numel() for p in model.parameters())
    assert 60e6 < n < 70e6                       # models.md section 6: about 65.6M
    assert sum(p.numel() for p in model.perception.backbone.image_encoder.parameters()) == 21_284_672


def test_splat_weights_geometry():
    # ego origin on a 8 x 8 grid over [-32, 32]^2: the corner shared by cells (3, 3), (3, 4), (4, 3), (4, 4)
    w = splat_weights(torch.zeros(1, 2), 8)[0].view(8, 8)
    assert torch.allclose(w[3:5, 3:5], torch.full((2, 2), 0.25)) and abs(float(w.sum()) - 1) < 1e-6
    # a cell centre (x = -28, y = 4) -> row 0, col 4, weight 1
    w = splat_weights(torch.tensor([[-28.0, 4.0]]), 8)[0].view(8, 8)
    assert abs(float(w[0, 4]) - 1) < 1e-6 and abs(float(w.sum()) - 1) < 1e-6
    assert float(splat_weights(torch.tensor([[100.0, 0.0]]), 8).sum()) == 0.0   # off the map: nothing


def test_planner_plan_output_contract():
    torch.manual_seed(0)
    model = CdDrive(tiny(), torch.from_numpy(toy_vocabulary(K)))
    p = Planner(model, model.cfg)
    inp, _ = batch(3)
    out = p.plan(inp)
    assert tuple(out.trajectory.shape) == (3, 8, 3) and tuple(out.candidates.shape) == (3, 2 * K, 8, 3)
    assert tuple(out.sub_scores.shape) == (3, 2 * K, 5) and out.metric_names == model.cfg.metric_names
    assert out.candidate_anchor.tolist() == list(range(K)) * 2
    rows = torch.arange(3)
    torch.testing.assert_close(out.trajectory, out.candidates[rows, out.selected])
    assert torch.equal(out.selected, out.score.argmax(1))
    torch.testing.assert_close(out.imitation.sum(1), torch.ones(3))
