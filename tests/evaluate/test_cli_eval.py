"""`cddrive eval` through Typer's runner: a baseline end to end, and bad input with a clear message (exit 2)."""
from __future__ import annotations

import pytest
from typer.testing import CliRunner

from cddrive_cli.app import app
from eval_doubles import DoublePlanner, features_for, straight_vocabulary
from pipelines.evaluate import sources
from pipelines.pdm.stages import MetricCacheStageConfig, default_cache_dir
from pipelines.pdm.store import MetricCacheStore
from pipelines.scenes.filters import resolve_split

runner = CliRunner()


def _run(world, tmp_path, *args):
    return runner.invoke(app, ["eval", "--split", "synth_test", "--data-root", str(world), "--executor", "serial",
                               "--bootstrap", "100", *args])


def _shared_cache(world):
    """The default metric cache of synth_test (v2) under the session's $CDDRIVE_CACHE_ROOT."""
    split = resolve_split("synth_test", world)
    return default_cache_dir(split, world / "maps", MetricCacheStageConfig("v2"))


@pytest.fixture
def cli_cache(world, tmp_path_factory):
    """Run the constant-velocity agent once; its cache serves the planner cases."""
    out = tmp_path_factory.mktemp("cli") / "cv"
    result = _run(world, out, "--agent", "constant-velocity", "--out", str(out))
    assert result.exit_code == 0, result.output
    return out


def test_eval_constant_velocity_prints_the_table(world, cli_cache):
    out = cli_cache
    text = (out / "table.md").read_text()
    assert "constant-velocity" in text and "EPDMS" in text
    assert (out / "scores.csv").is_file() and (out / "manifest.json").is_file()
    assert (_shared_cache(world) / "manifest.json").is_file()   # the cache every command finds


@pytest.mark.parametrize("args,message", [
    (["--agent", "random-walk"], "unknown agent 'random-walk'"),
    (["--agent", "cddrive"], "needs --checkpoint"),
    ([], "no agent given"),
    (["--agent", "vocab-oracle"], "needs --vocab and --targets"),
    (["--agent", "human", "--checkpoint", "x.pt"], "takes no checkpoint"),
    (["--agent", "human", "--benchmark", "v3"], "unknown benchmark version"),
    (["--agent", "constant-velocity", "--batched-forward"], "batched_forward for agent constant-velocity"),
])
def test_bad_agent_flags(world, tmp_path, args, message):
    result = _run(world, tmp_path, "--out", str(tmp_path / "o"), *args)
    assert result.exit_code == 2 and message in " ".join(result.output.split()), result.output


def test_checkpoint_and_features_mismatches(world, tmp_path, cli_cache, monkeypatch):
    cache = _shared_cache(world)
    store = MetricCacheStore(cache, "v2")
    vocab = straight_vocabulary()
    planners = {"v1.pt": DoublePlanner(vocab, "v1"), "v2.pt": DoublePlanner(vocab, "v2"),
                "mlp.pt": DoublePlanner(vocab, "v2", preset="ego-status-mlp")}
    feats = {"good": features_for(store, store.tokens(), planners["v2.pt"].vocab_sha256),
             "other_vocab": features_for(store, store.tokens(), "0123456789abcdef"),
             "other_split": features_for(store, [], None)}
    monkeypatch.setattr(sources, "load_planner", lambda ckpt, device: planners[ckpt])
    import cddrive_cli.cmd_eval as cmd
    monkeypatch.setattr(cmd, "open_feature_source", lambda path: feats[path.name])
    common = ["--cache-dir", str(cache), "--out", str(tmp_path / "o")]
    cases = [(["--checkpoint", "v1.pt", "--features", "good"], "trained on v1 PDM targets"),
             (["--checkpoint", "v2.pt", "--features", "other_vocab"], "holds vocabulary 0123456789abcdef"),
             (["--checkpoint", "v2.pt", "--features", "other_split"], "have no cached features"),
             (["--checkpoint", "v2.pt"], "needs planner inputs"),
             (["--agent", "ego-status-mlp", "--checkpoint", "v2.pt", "--features", "good"], "of preset 'synth-small'"),
             (["--checkpoint", "v2.pt", "--features", "good", "--device", "cuda"], "CUDA is not available")]
    for args, message in cases:
        if "cuda" in args and __import__("torch").cuda.is_available():
            continue
        result = _run(world, tmp_path, *common, *args)
        assert result.exit_code == 2 and message in " ".join(result.output.split()), (args, result.output)
    ok = _run(world, tmp_path, *common, "--agent", "ego-status-mlp", "--checkpoint", "mlp.pt", "--features", "good")
    assert ok.exit_code == 0, ok.output
    assert "ego-status-mlp" in (tmp_path / "o" / "table.md").read_text()


def test_plot_and_ablate_commands(cli_cache, tmp_path):
    result = runner.invoke(app, ["plot", "--scores", str(cli_cache), "--panel", "bars", "--out", str(tmp_path / "f")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "f" / "subscores.png").is_file()
    bad = runner.invoke(app, ["plot", "--scores", str(cli_cache), "--panel", "pie", "--out", str(tmp_path / "f")])
    assert bad.exit_code == 2 and "unknown panel" in " ".join(bad.output.split())
    (tmp_path / "a.toml").write_text("[eval]\nbenchmark = 'v2'\n")
    result = runner.invoke(app, ["ablate", "--config", str(tmp_path / "a.toml"), "--out", str(tmp_path / "ab")])
    assert result.exit_code == 2 and "no [ablate] section" in " ".join(result.output.split())
