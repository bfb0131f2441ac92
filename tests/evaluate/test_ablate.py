"""`cddrive ablate` with a fake trainer and planner double: every table, resumability, seeds, bad config."""
from __future__ import annotations

import dataclasses
import json
import tomllib

import numpy as np
import pytest

from eval_doubles import SERIAL, DoublePlanner, features_for, straight_vocabulary
from pipelines.core.errors import CddriveError, ConfigError
from pipelines.evaluate import ablate
from pipelines.pdm.stages import MetricCacheStageConfig, build_metric_cache, vocabulary_hash
from pipelines.pdm.store import MetricCacheStore

VOCABS = {"feat": straight_vocabulary(), "feat512": straight_vocabulary(speeds=np.arange(0, 12, 1.0))}
SECTION = {
    "benchmark": "v1", "split": "synth_test", "features": "feat", "seeds": [0, 1], "preset": "synth-small",
    "baselines": ["constant-velocity"], "bootstrap": {"resamples": 100},
    "runs": [{"name": "cddrive"}, {"name": "k512", "features": "feat512", "train": {"vocab": "v512.npy"}},
             {"name": "no-hatna", "train": {"hatna": False}}, {"name": "regression", "train": {"refiner": "regression"}},
             {"name": "online-targets", "train": {"sim_targets": "vocab+refined", "model": {"d_model": 8}}}],
    "extra": [{"name": "cddrive-vocab-5", "run": "cddrive", "candidate_set": "vocab", "num_candidates": 5}],
}


class FakeTrainer:
    """Writes last.pt holding the resolved train config (what the planner double is built from)."""

    def __init__(self):
        self.calls = []

    def __call__(self, config_path, preset, resume):
        cfg = tomllib.loads(config_path.read_text())
        self.calls.append((cfg["train"]["out"], preset, resume))
        (config_path.parent / "last.pt").write_text(json.dumps({"preset": preset, **cfg}))


def _planner(ckpt, device):
    cfg = json.loads(open(ckpt).read())
    vocab = VOCABS["feat512" if "vocab" in cfg["train"] else "feat"]
    return DoublePlanner(vocab, "v1")


@pytest.fixture
def setup(world, test_split, caches, tmp_path):
    """Four scenes of synth_test (two per log), their v1 metric cache and the feature doubles."""
    from pipelines.evaluate.agents import ConstantVelocityAgent
    from pipelines.evaluate.loop import EvalConfig, run_eval
    run_eval(test_split, world / "maps", caches["v1"], tmp_path / "warm", ConstantVelocityAgent(), EvalConfig("v1"),
             executor=SERIAL)
    tokens = MetricCacheStore(caches["v1"], "v1").tokens()
    split = dataclasses.replace(test_split, scene_filter=test_split.scene_filter.replace(
        tokens=tuple(tokens[:2] + tokens[5:7])))
    cache = tmp_path / "cache_v1"  # a cache serves the scene filter it was built for (its content key)
    build_metric_cache(split, world / "maps", cache, MetricCacheStageConfig("v1"), SERIAL)
    store = MetricCacheStore(cache, "v1")
    feats = {k: features_for(store, store.tokens(), vocabulary_hash(v)) for k, v in VOCABS.items()}
    return split, cache, feats


def _run(cfg, world, tmp_path, setup, trainer):
    split, cache, feats = setup
    return ablate.run_ablate(cfg, split, world / "maps", tmp_path / "abl", features_loader=feats.__getitem__,
                             trainer=trainer, planner_loader=_planner, cache_dir=cache, executor=SERIAL)


def test_ablate_tables_resume_and_retrain_one_run(world, tmp_path, setup):
    cfg = ablate.ablate_config(SECTION)
    trainer = FakeTrainer()
    res = _run(cfg, world, tmp_path, setup, trainer)
    assert len(trainer.calls) == 10 and not res.missing_tables
    assert set(res.tables) == {"table3_candidates", "table4_hatna", "table5_refiner", "table_ade", "table_baselines",
                               "table_online_targets", "table_inference_variants"}
    t3 = res.tables["table3_candidates"]
    assert [r.labels for r in t3.rows] == [("Vocab-only", "18"), ("Vocab-only", "36"), ("Diffusion-only", "18"),
                                           ("Diffusion-only", "36"), ("CdDrive", "18+18")]
    assert t3.value_columns == ("NC", "DAC", "EP", "TTC", "Comf.", "PDMS")
    assert all(c.n_seeds == 2 for r in t3.rows for c in r.cells)
    assert [r.labels for r in res.tables["table5_refiner"].rows] == [
        ("Regression", "w/o Vocab"), ("Diffusion", "w/o Vocab"), ("Regression", "w/ Vocab"), ("Diffusion", "w/ Vocab")]
    ade = res.tables["table_ade"]
    assert ade.value_columns == ("ADE",) and not ade.higher_is_better and ade.rows[0].cells[0].mean > 0
    base = [r.labels[0] for r in res.tables["table_baselines"].rows]
    assert base[0] == "CdDrive (unified)" and "Constant velocity" in base
    for name in res.tables:
        for ext in (".csv", ".md", ".tex"):
            assert (tmp_path / "abl" / "tables" / f"{name}{ext}").is_file()
    md = (tmp_path / "abl" / "ablations.md").read_text()
    assert "± : standard deviation over training seeds" in md and "Paired differences" in md
    resolved = tomllib.loads((tmp_path / "abl" / "runs" / "online-targets" / "seed1" / "train.toml").read_text())
    assert resolved["train"]["seed"] == 1 and resolved["train"]["sim_targets"] == "vocab+refined"
    assert resolved["train"]["model"]["d_model"] == 8   # `cddrive train` reads [train] and [train.model]
    no_hatna = tomllib.loads((tmp_path / "abl" / "runs" / "no-hatna" / "seed0" / "train.toml").read_text())
    assert no_hatna["train"]["model"]["hatna"] is False and no_hatna["train"]["out"].endswith("no-hatna/seed0")
    # a rerun trains and evaluates nothing
    again = _run(cfg, world, tmp_path, setup, trainer)
    assert len(trainer.calls) == 10 and not again.trained and not again.evaluated
    assert again.tables["table4_hatna"].rows[0].cells[-1] == res.tables["table4_hatna"].rows[0].cells[-1]
    # changing one run retrains that run only and re-evaluates its rows only
    changed = dict(SECTION, runs=[dict(r, train={"hatna": False, "lr": 3e-4}) if r["name"] == "no-hatna" else r
                                  for r in SECTION["runs"]])
    third = _run(ablate.ablate_config(changed), world, tmp_path, setup, trainer)
    assert {c[0].split("/runs/")[1] for c in trainer.calls[10:]} == {"no-hatna/seed0", "no-hatna/seed1"}
    assert sorted(third.evaluated) == ["eval no-hatna-unified seed 0", "eval no-hatna-unified seed 1"]


def test_ablate_bad_config_and_failed_training(tmp_path):
    with pytest.raises(ConfigError, match="duplicate run names"):
        ablate.ablate_config({"runs": [{"name": "a"}, {"name": "a"}]})
    with pytest.raises(ConfigError, match="unknown baseline"):
        ablate.ablate_config({"baselines": ["oracle"]})
    with pytest.raises(ConfigError, match="names run"):
        ablate.ablate_config({"runs": [{"name": "cddrive"}], "extra": [{"name": "x", "run": "nope"}]})
    with pytest.raises(ConfigError, match="unknown config key"):
        ablate.ablate_config({"runs": [{"name": "cddrive", "epochs": 3}]})
    bad = ablate.ablate_config({"runs": [{"name": "cddrive"}, {"name": "wide", "train": {"width": 8}}]})
    with pytest.raises(ConfigError, match="run 'wide': unknown train key 'width'"):
        ablate.run_ablate(bad, None, None, tmp_path / "bad", trainer=lambda *a: pytest.fail("trained"))
    cfg = ablate.ablate_config({"runs": [{"name": "cddrive"}]})
    with pytest.raises(CddriveError, match="exited with code 1"):
        ablate.ensure_trained(cfg, cfg.runs[0], 0, tmp_path, ablate.subprocess_trainer(["false"]))
    assert not json.loads((tmp_path / "runs" / "cddrive" / "seed0" / ablate.TRAIN_DONE).read_text())["finished"]


def test_dump_toml_round_trips():
    data = {"train": {"seed": 1, "lr": 1e-4, "hatna": False, "out": "runs/x", "sizes": [1, 2]},
            "model": {"decoder": {"layers": 2}}, "top": 3}
    assert tomllib.loads(ablate.dump_toml(data)) == data
