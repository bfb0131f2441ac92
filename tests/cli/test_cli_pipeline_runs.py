"""`cddrive pipeline` with [[runs]] and a validation split, as examples/cpu_benchmark.toml uses it: a world with
synth_fit / synth_val, a TransFuser run, a CdDrive run on its frozen cached trunk, an ego MLP, and one table
with their rows; a run that refers to a later one and an unknown eval agent are refused before anything runs."""
from __future__ import annotations

import json

import yaml
from typer.testing import CliRunner

from cddrive_cli.app import app
from pipelines.train.runs import dump_toml
from pipelines.train.toy import TINY_MODEL

runner = CliRunner()
SMOKE = {"epochs": 1, "batch_size": 4, "max_steps": 2, "num_workers": 0, "plot_every_epochs": 0, "val_max_scenes": 4}
HEAD = """
[pipeline]
out_dir = "{out}"
executor = "serial"
vocab_split = "synth_fit"
targets_split = "synth_fit"
val_split = "synth_val"
eval_agents = {agents}
[synth]
logs = 4
frames_per_log = 16
maps = 1
seed = 4
lidar = true
cameras = "none"
nav_splits = false
test_fraction = 0.25
val_fraction = 0.34
[build_vocab]
k = 6
[eval]
bootstrap = {{ resamples = 20 }}
"""


def runs_toml(out, agents, order=("transfuser", "cddrive", "ego-status-mlp")) -> str:
    model = {**TINY_MODEL, "use_camera": False}
    runs = {"transfuser": {"preset": "transfuser-small", "train": {**SMOKE, "model": {**model, "kind": "transfuser"}}},
            "cddrive": {"preset": "cddrive-cpu",
                        "train": {**SMOKE, "init_perception": "run:transfuser", "model": {**model, "train_anchors": 2, "scorer_train_vocab": 3, "scorer_train_refined": 3}}},
            "ego-status-mlp": {"preset": "ego-status-mlp", "train": SMOKE}}
    text = HEAD.format(out=out, agents=json.dumps(list(agents)))
    for name in order:
        text += "\n[[runs]]\n" + dump_toml({"name": name, "preset": runs[name]["preset"]})
        text += dump_toml({"runs": {"train": runs[name]["train"]}}).replace("[runs.train", "[runs.train")
    return text


def test_pipeline_with_runs_and_a_validation_split(tmp_path):
    agents = ["cddrive", "cddrive-vocab", "transfuser", "ego-status-mlp", "constant-velocity"]
    cfg = tmp_path / "p.toml"
    cfg.write_text(runs_toml(tmp_path / "out", agents))
    result = runner.invoke(app, ["pipeline", "--config", str(cfg)])
    assert result.exit_code == 0, result.output
    out = tmp_path / "out"
    tts = out / "world" / "splits" / "train_test_split" / "scene_filter"
    fit, val, train = (set(yaml.safe_load((tts / f"{s}.yaml").read_text())["log_names"])
                       for s in ("synth_fit", "synth_val", "synth_train"))
    assert fit and val and fit.isdisjoint(val) and fit | val == train
    for store in ("synth_fit", "synth_val", "synth_test"):
        assert (out / "features" / store / "manifest.json").is_file(), store
    cd = json.loads((out / "runs" / "cddrive" / "manifest.json").read_text())
    assert cd["inputs"]["init_perception"]["kind"] == "transfuser"
    assert "perception" in cd["inputs"]["perception_cache"]["directory"]
    assert cd["config"]["val_max_scenes"] == 4
    table = (out / "eval" / "table.md").read_text()
    for agent in agents:
        assert agent in table, agent


def test_pipeline_refuses_bad_runs_before_running(tmp_path):
    cfg = tmp_path / "p.toml"
    cfg.write_text(runs_toml(tmp_path / "out", ["cddrive"], order=("cddrive", "transfuser")))
    result = runner.invoke(app, ["pipeline", "--config", str(cfg)])
    assert result.exit_code == 2 and "run:transfuser" in result.output
    cfg.write_text(runs_toml(tmp_path / "out", ["cddrive", "nobody"]))
    result = runner.invoke(app, ["pipeline", "--config", str(cfg)])
    assert result.exit_code == 2 and "nobody" in result.output
    assert not (tmp_path / "out").exists()
