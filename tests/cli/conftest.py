"""Shared by the CLI tests: one tiny synthetic world run through `cddrive pipeline` (session-wide)."""
from __future__ import annotations

import pytest
from typer.testing import CliRunner

from cddrive_cli.app import app
from pipelines.train.runs import dump_toml
from pipelines.train.toy import TINY_MODEL

#: the training section of PIPELINE_TOML: two steps of a tiny model (a smoke run of the train stage)
TRAIN = {"preset": "synth-small", "epochs": 1, "batch_size": 4, "max_steps": 2, "num_workers": 0,
         "plot_every_epochs": 0, "val_max_scenes": 4, "model": TINY_MODEL}
PIPELINE_TOML = """
[pipeline]
out_dir = "{out}"
executor = "serial"
eval_agents = ["cddrive", "constant-velocity", "vocab-oracle"]
[synth]
logs = 3
frames_per_log = 18
maps = 1
seed = 3
lidar = true
test_fraction = 0.34
[build_vocab]
k = 6
draw_png = true
[eval]
bootstrap = {{ resamples = 50 }}
""" + dump_toml({"train": TRAIN})


@pytest.fixture(scope="session")
def pipeline_toml() -> str:
    """The pipeline TOML of `pipeline_out` (format it with out=<dir>)."""
    return PIPELINE_TOML


@pytest.fixture(scope="session")
def pipeline_train() -> dict:
    """The [train] section of `pipeline_toml` (a copy)."""
    return dict(TRAIN)


@pytest.fixture(scope="session")
def pipeline_out(tmp_path_factory):
    """(out dir, printed output) of the whole pipeline (synth with LiDAR -> ... -> two training steps -> eval) on
    3 logs x 18 frames (2 train logs, 1 test log), K = 6."""
    base = tmp_path_factory.mktemp("pipe")
    cfg = base / "p.toml"
    cfg.write_text(PIPELINE_TOML.format(out=base / "out"))
    result = CliRunner().invoke(app, ["pipeline", "--config", str(cfg)])
    assert result.exit_code == 0, result.output
    return base / "out", result.output
