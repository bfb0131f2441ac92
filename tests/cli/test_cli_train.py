"""`cddrive train` through the Typer app: a toy run, resume, and clear errors (exit code 2)."""
from __future__ import annotations

import json

from typer.testing import CliRunner

from cddrive_cli.app import app
from pipelines.train.toy import TINY_MODEL


def _toml(path):
    def v(x):
        return json.dumps(x) if not isinstance(x, bool) else str(x).lower()
    lines = ["[train]", "epochs = 1", "batch_size = 4", "num_workers = 0", "plot_every_epochs = 0", "", "[train.model]"]
    lines += [f"{k} = {v(x)}" for k, x in TINY_MODEL.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_train_toy_run_resume_and_errors(tmp_path):
    cfg = _toml(tmp_path / "tiny.toml")
    runner = CliRunner()
    out = tmp_path / "run"
    r = runner.invoke(app, ["train", "--out", str(out), "--preset", "synth-small", "--config", str(cfg),
                            "--toy-scenes", "8", "--max-steps", "1"])
    assert r.exit_code == 0, r.output
    assert "checkpoint:" in r.output and (out / "last.pt").is_file() and (out / "loss_curves.png").is_file()
    resolved = json.loads((out / "config.json").read_text())
    assert resolved["preset"] == "synth-small" and resolved["model"]["d_model"] == 32 and resolved["batch_size"] == 4
    r = runner.invoke(app, ["train", "--out", str(out), "--preset", "synth-small", "--config", str(cfg),
                            "--toy-scenes", "8"])
    assert r.exit_code == 2 and "--resume" in r.output
    r = runner.invoke(app, ["train", "--out", str(out), "--preset", "synth-small", "--config", str(cfg),
                            "--toy-scenes", "8", "--resume"])
    assert r.exit_code == 0, r.output
    assert json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])["step"] == 2
    r = runner.invoke(app, ["train", "--out", str(tmp_path / "x"), "--preset", "fast", "--toy-scenes", "8"])
    assert r.exit_code == 2 and "unknown preset" in r.output
    r = runner.invoke(app, ["train", "--out", str(tmp_path / "y"), "--preset", "synth-small"])
    assert r.exit_code == 2 and "--features" in r.output
