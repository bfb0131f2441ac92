"""`cddrive synth` through Typer's runner."""
from __future__ import annotations

import json

from typer.testing import CliRunner

from cddrive_cli.app import app


def test_synth_cli_writes_layout(tmp_path):
    root = tmp_path / "w"
    toml = tmp_path / "s.toml"
    toml.write_text("[synth]\nseed = 4\n[synth.network]\ngrid_nodes_x = 3\ngrid_nodes_y = 2\n")
    args = ["synth", "--out", str(root), "--logs", "2", "--frames-per-log", "14", "--maps", "1", "--no-lidar",
            "--cameras", "none", "--workers", "1", "--config", str(toml)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["stage"] == "synth" and manifest["config"]["seed"] == 4
    assert manifest["config"]["network"]["grid_nodes_y"] == 2
    assert len(list((root / "navsim_logs" / "synth").glob("*.pkl"))) == 2
    assert not (root / "sensor_blobs" / "synth").exists()
    for city in ("us-nv-las-vegas-strip", "us-ma-boston", "us-pa-pittsburgh-hazelwood", "sg-one-north"):
        assert list((root / "maps" / city).glob("*/map.gpkg"))
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 2 and "--overwrite" in again.output
    assert CliRunner().invoke(app, args + ["--overwrite"]).exit_code == 0
    bad = CliRunner().invoke(app, args + ["--overwrite", "--cameras", "side"])
    assert bad.exit_code == 2 and "none, front, all" in bad.output
