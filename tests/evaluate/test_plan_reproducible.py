"""A scene's plan is a function of its own planner inputs: the same at every `cddrive eval` batch size, with the
diffusion noise seeded by a digest of those inputs (what the NAVSIM adapter computes from an AgentInput too).

The planner is a real tiny CdDrive (`tiny_checkpoint`: 4 training steps on the toy task) planning toy-task
inputs under the scene tokens of the evaluation world, scored against the world's metric cache.
"""
from __future__ import annotations

import hashlib
import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from eval_doubles import SERIAL
from pipelines.core.errors import DataFormatError
from pipelines.evaluate.agents import ConstantVelocityAgent, PlannerAgent, SceneBatch
from pipelines.evaluate.bootstrap import BootstrapConfig
from pipelines.evaluate.loop import EvalConfig, run_eval
from pipelines.evaluate.results import read_scores_csv
from pipelines.evaluate.sources import InMemoryFeatures
from pipelines.features.batch import PlannerInputs
from pipelines.pdm.store import MetricCacheStore
from pipelines.planner.output import concat_outputs
from pipelines.planner.planner import NOISE_SEED_SCHEME, Planner, input_seeds
from pipelines.train.toy import ToyDataset, toy_vocabulary

NO_BOOTSTRAP = BootstrapConfig(0)


def _toy_inputs(n: int, seed: int = 7, camera: bool = False) -> PlannerInputs:
    """(n, ...) toy-task planner inputs: a LiDAR band along the arc the status' speed and command describe."""
    ds = ToyDataset(n, toy_vocabulary(16), seed=seed, camera=camera)
    rows = [ds[i].inputs for i in range(n)]
    cam = torch.cat([r.camera for r in rows]) if camera else None
    return PlannerInputs(cam, torch.cat([r.lidar for r in rows]), torch.cat([r.status for r in rows]))


@pytest.fixture(scope="module")
def tokens(world, test_split, caches, tmp_path_factory):
    """The 10 scene tokens of synth_test (v1 metric cache built by a constant-velocity eval)."""
    run_eval(test_split, world / "maps", caches["v1"], tmp_path_factory.mktemp("cv") / "cv", ConstantVelocityAgent(),
             EvalConfig("v1", bootstrap=NO_BOOTSTRAP), executor=SERIAL)
    return list(MetricCacheStore(caches["v1"], "v1").tokens())


def _read(out_dir):
    traj = pq.read_table(out_dir / "trajectories.parquet").to_pydict()
    cands = pq.read_table(out_dir / "candidates.parquet").to_pydict()
    return traj, cands, read_scores_csv(out_dir), json.loads((out_dir / "manifest.json").read_text())


def test_eval_batch_sizes_1_7_and_default_plan_and_score_every_scene_identically(world, test_split, caches, tokens,
                                                                                  tiny_checkpoint, tmp_path):
    default = EvalConfig().batch_size
    assert len(tokens) == 10 and default not in (1, 7) and default >= len(tokens)  # 10 x 1, 7 + 3, one batch of 10
    feats = InMemoryFeatures.from_inputs(tokens, _toy_inputs(len(tokens)))
    agent = PlannerAgent(Planner.load(tiny_checkpoint))
    runs = {}
    for bs in (1, 7, default):
        res = run_eval(test_split, world / "maps", caches["v1"], tmp_path / f"b{bs}", agent,
                       EvalConfig("v1", batch_size=bs, bootstrap=NO_BOOTSTRAP), features=feats, executor=SERIAL)
        assert res.n_planned == 10 and res.n_invalid == 0
        runs[bs] = _read(res.out_dir)
    ref_traj, ref_cands, ref_scores, manifest = runs[1]
    assert manifest["inputs"]["noise_seed"] == NOISE_SEED_SCHEME and manifest["inputs"]["forward"] == "per-scene"
    assert len(set(map(str, ref_traj["poses"]))) > 1   # the scenes' plans differ from each other
    for bs in (7, default):
        traj, cands, scores, _ = runs[bs]
        assert traj["token"] == ref_traj["token"]
        for t, a, b in zip(traj["token"], traj["poses"], ref_traj["poses"]):
            assert np.array_equal(np.array(a), np.array(b)), (bs, t, np.abs(np.array(a) - np.array(b)).max())
        assert cands == ref_cands, bs   # every candidate's poses, predicted sub-scores, decision score, selection
        for col, values in ref_scores.values.items():
            np.testing.assert_array_equal(scores.values[col], values, err_msg=f"batch {bs}: {col}")


def test_batched_forward_is_opt_in_recorded_and_close(world, test_split, caches, tokens, tiny_checkpoint, tmp_path):
    feats = InMemoryFeatures.from_inputs(tokens, _toy_inputs(len(tokens)))
    planner = Planner.load(tiny_checkpoint)
    cfg = EvalConfig("v1", batch_size=7, bootstrap=NO_BOOTSTRAP)
    one = run_eval(test_split, world / "maps", caches["v1"], tmp_path / "one", PlannerAgent(planner), cfg,
                   features=feats, executor=SERIAL)
    many = run_eval(test_split, world / "maps", caches["v1"], tmp_path / "many",
                    PlannerAgent(planner, batched_forward=True), cfg, features=feats, executor=SERIAL)
    (_, c1, _, _), (_, c2, _, m2) = _read(one.out_dir), _read(many.out_dir)
    assert m2["inputs"]["forward"] == "batched" and m2["inputs"]["noise_seed"] == NOISE_SEED_SCHEME
    # the same noise, the same network: the candidates agree to float rounding (not necessarily to the bit)
    np.testing.assert_allclose(np.array(c2["poses"]), np.array(c1["poses"]), atol=1e-3)
    np.testing.assert_allclose(c2["decision_score"], c1["decision_score"], atol=1e-4)


def _documented_seed(status: np.ndarray, lidar: np.ndarray, camera: np.ndarray | None = None) -> int:
    """The digest as `input_seeds`' docstring specifies it, written out again for one scene."""
    h = hashlib.blake2b(digest_size=8, person=b"cddrive-noise")
    for name, a in (("status", status), ("lidar", lidar)) + ((("camera", camera),) if camera is not None else ()):
        h.update(name.encode())
        h.update(b"".join(int(d).to_bytes(8, "little", signed=True) for d in a.shape))
        h.update(np.asarray(a, dtype="<f4").tobytes(order="C"))
    return int.from_bytes(h.digest(), "big") >> 1


def test_input_seeds_are_the_documented_digest_of_exactly_the_inputs_read():
    inputs = _toy_inputs(4, camera=True)
    seeds = input_seeds(inputs, camera=False)
    assert seeds.dtype == torch.int64 and len(set(seeds.tolist())) == 4 and (seeds >= 0).all()
    for i in range(4):
        assert int(seeds[i]) == _documented_seed(inputs.status[i].numpy(), inputs.lidar[i].numpy())
        with_cam = _documented_seed(inputs.status[i].numpy(), inputs.lidar[i].numpy(), inputs.camera[i].numpy())
        assert int(input_seeds(inputs, camera=True)[i]) == with_cam != int(seeds[i])
    # a row's seed is its own: alone, in another batch order, or with its neighbours changed
    alone = input_seeds(PlannerInputs(None, inputs.lidar[2:3].clone(), inputs.status[2:3].clone()), camera=False)
    assert alone.tolist() == seeds[2:3].tolist()
    order = torch.tensor([3, 1, 0, 2])
    shuffled = PlannerInputs(inputs.camera[order], inputs.lidar[order], inputs.status[order])
    assert input_seeds(shuffled, camera=True).tolist() == input_seeds(inputs, camera=True)[order].tolist()
    # one bit of one pixel or status entry moves that scene's seed only; an unread camera moves nothing
    lidar = inputs.lidar.clone()
    lidar[1, 0, 100, 37] = torch.nextafter(lidar[1, 0, 100, 37], torch.tensor(2.0))
    status = inputs.status.clone()
    status[3, 5] = -0.0 if status[3, 5] == 0 else status[3, 5] * (1 + 2 ** -20)
    camera = inputs.camera.clone()
    camera[0] += 0.25
    changed = input_seeds(PlannerInputs(camera, lidar, status), camera=False)
    assert (changed != seeds).tolist() == [False, True, False, True]
    assert input_seeds(PlannerInputs(camera, inputs.lidar, inputs.status), camera=True)[0] != \
        input_seeds(inputs, camera=True)[0]
    with pytest.raises(DataFormatError, match="without a camera"):
        input_seeds(PlannerInputs(None, inputs.lidar, inputs.status), camera=True)


def test_planner_seeds_its_noise_from_the_inputs_by_default(tiny_checkpoint):
    planner = Planner.load(tiny_checkpoint)
    inputs = _toy_inputs(3)
    default = planner.plan(inputs)
    digest = planner.plan(inputs, seeds=input_seeds(inputs, camera=False))
    zeros = planner.plan(inputs, seeds=torch.zeros(3, dtype=torch.int64))
    assert torch.equal(default.candidates, digest.candidates) and torch.equal(default.score, digest.score)
    refined = default.candidate_source == 1
    assert not torch.equal(default.candidates[:, refined], zeros.candidates[:, refined])   # the noise matters


def test_per_scene_agent_output_is_the_concatenation_of_single_scene_plans(tiny_checkpoint):
    agent = PlannerAgent(Planner.load(tiny_checkpoint))
    inputs = _toy_inputs(5)
    whole = agent.plan(SceneBatch(tuple("abcde"), None, inputs))
    singles = [agent.plan(SceneBatch((t,), None, PlannerInputs(None, inputs.lidar[i:i + 1], inputs.status[i:i + 1])))
               for i, t in enumerate("abcde")]
    cat = concat_outputs(singles)
    for name in ("trajectory", "selected", "candidates", "sub_scores", "imitation", "score", "candidate_source",
                 "candidate_anchor"):
        assert torch.equal(getattr(whole, name), getattr(cat, name)), name
    assert whole.trajectory.shape == (5, 8, 3) and whole.metric_names == singles[0].metric_names
    with pytest.raises(DataFormatError, match="candidate layouts"):
        concat_outputs([singles[0], PlannerAgent(agent.planner, candidate_set="vocab").plan(
            SceneBatch(("a",), None, PlannerInputs(None, inputs.lidar[:1], inputs.status[:1])))])


def test_decision_rule_at_inference(tiny_checkpoint):
    """--decision re-ranks the same candidates with another rule: same candidates and sub-scores, other decision
    scores; the agent is named after the rule and records it; a trajectory planner or an unknown rule is refused."""
    from pipelines.core.errors import ConfigError
    planner = Planner.load(tiny_checkpoint)
    batch = SceneBatch(("a", "b", "c"), None, _toy_inputs(3))
    default, linear = PlannerAgent(planner), PlannerAgent(planner, decision="linear")
    assert linear.name == "cddrive-linear" and linear.provenance["decision"] == "linear"
    a, b = default.plan(batch), linear.plan(batch)
    assert torch.equal(a.candidates, b.candidates) and torch.equal(a.sub_scores, b.sub_scores)
    assert not torch.allclose(a.score, b.score)
    with pytest.raises(ConfigError, match="decision rule"):
        PlannerAgent(planner, decision="max")
