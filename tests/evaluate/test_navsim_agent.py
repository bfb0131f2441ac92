"""The NAVSIM agent adapter inside upstream NAVSIM (run with -m navsim in an environment that has it).

NAVSIM's Hydra instantiates our agent from examples/navsim/cddrive_agent.yaml; on the synthetic test scenes
its constant-velocity trajectories equal NAVSIM's own ConstantVelocityAgent's, and NAVSIM's pdm_score of them
equals the per-scene scores of `cddrive eval --agent constant-velocity` (v2: every sub-score but EC, which
NAVSIM computes between frames in its one-stage script; the score without EC).

The trained planner: `cddrive pipeline` on a synthetic world with LiDAR trains the tiny CdDrive for two steps
and evaluates it; planned through the adapter on the AgentInputs of NAVSIM's own SceneLoader, its
trajectories equal `cddrive eval`'s bit for bit, NAVSIM's pdm_score of them equals eval's per-scene
sub-scores, and NAVSIM's own submission path (run_create_submission_pickle.run_test_evaluation, which refuses
agents that require the scene) yields the same trajectories as `cddrive eval --submission` writes.
"""
from __future__ import annotations

import inspect
import json
import pickle
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from eval_doubles import SERIAL
from pipelines.train.runs import dump_toml
from pipelines.train.toy import TINY_MODEL

pytestmark = pytest.mark.navsim
REPO = Path(__file__).resolve().parents[2]
#: `cddrive pipeline` at NAVSIM's version: 3 logs x 18 frames with LiDAR (1 test log), K = 6, two training steps
#: of the tiny CdDrive, then `cddrive eval` of it on synth_test
PIPELINE_TOML = """
[pipeline]
out_dir = "{out}"
executor = "serial"
benchmark = "{benchmark}"
eval_agents = ["cddrive"]
[synth]
logs = 3
frames_per_log = 18
maps = 1
seed = 3
lidar = true
test_fraction = 0.34
[build_vocab]
k = 6
[eval]
bootstrap = {{ resamples = 0 }}
""" + dump_toml({"train": {"preset": "synth-small", "epochs": 1, "batch_size": 4, "max_steps": 2, "num_workers": 0,
                           "plot_every_epochs": 0, "val_max_scenes": 4, "model": TINY_MODEL}})


@pytest.fixture(scope="module")
def navsim_ref(world):
    pytest.importorskip("navsim")
    pytest.importorskip("nuplan")
    from pipelines.pdm.navsim_reference import NavsimReference
    return NavsimReference(world / "maps")


def _windows(world, test_split):
    from pipelines.scenes.filters import scene_windows
    from pipelines.scenes.logs import list_logs, load_frame_dicts, read_log
    for path in list_logs(test_split.log_dir, test_split.scene_filter.log_names):
        frames = load_frame_dicts(path)
        for w in scene_windows(read_log(path), test_split.scene_filter):
            yield w.token, frames[w.start:w.start + w.num_frames]


def test_adapter_in_navsim(world, test_split, caches, tmp_path, navsim_ref):
    from hydra.utils import instantiate
    from navsim.agents.abstract_agent import AbstractAgent
    from navsim.agents.constant_velocity_agent import ConstantVelocityAgent as NavsimCV
    from navsim.common.dataclasses import Scene, SensorConfig
    from omegaconf import OmegaConf

    from pipelines.evaluate.agents import ConstantVelocityAgent
    from pipelines.evaluate.loop import EvalConfig, run_eval

    cfg = OmegaConf.load(REPO / "examples" / "navsim" / "cddrive_agent.yaml")
    cfg.agent = "constant-velocity"
    agent = instantiate(cfg)
    assert isinstance(agent, AbstractAgent) and agent.name() == "CdDriveAgent[constant-velocity]"
    agent.initialize()
    version = navsim_ref.version
    ours = run_eval(test_split, world / "maps", caches[version], tmp_path / "cv", ConstantVelocityAgent(),
                    EvalConfig(version), executor=SERIAL).scores
    row = {t: i for i, t in enumerate(ours.tokens)}
    for token, frames in _windows(world, test_split):
        scene = Scene.from_scene_dict_list(frames, None, num_history_frames=4, num_future_frames=10,
                                           sensor_config=SensorConfig.build_no_sensors())
        agent_input = scene.get_agent_input()
        mine, theirs = agent.compute_trajectory(agent_input), NavsimCV().compute_trajectory(agent_input)
        np.testing.assert_allclose(mine.poses, theirs.poses, atol=1e-6)
        got = navsim_ref.score(navsim_ref.metric_cache(frames), np.asarray(mine.poses, dtype=np.float64))
        i = row[token]
        for name in ("no_at_fault_collisions", "drivable_area_compliance", "ego_progress",
                     "time_to_collision_within_bound"):
            assert got[name] == pytest.approx(ours.column(name)[i], abs=1e-6), (token, name)
        if version == "v1":
            assert got["score"] == pytest.approx(ours.column("score")[i], abs=1e-6)
    with pytest.raises(Exception, match="needs agent.checkpoint_path"):
        instantiate(OmegaConf.merge(cfg, {"agent": "cddrive"}))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(pipeline output dir, NavsimReference on its maps): world/, runs/cddrive/last.pt, eval/cddrive/."""
    pytest.importorskip("navsim")
    pytest.importorskip("nuplan")
    from cddrive_cli.app import app
    from pipelines.pdm.navsim_reference import NavsimReference, navsim_version
    base = tmp_path_factory.mktemp("navsim_pipeline")
    (base / "p.toml").write_text(PIPELINE_TOML.format(out=base / "out", benchmark=navsim_version()))
    result = CliRunner().invoke(app, ["pipeline", "--config", str(base / "p.toml")])
    assert result.exit_code == 0, result.output
    return base / "out", NavsimReference(base / "out" / "world" / "maps")


def _navsim_loader_args(split, blobs, sensor_config, scene_loader):
    """SceneLoader / run_test_evaluation keyword arguments for NAVSIM main (original_sensor_path, synthetic_*) and
    v1.1 (sensor_blobs_path) alike, with NAVSIM's SceneFilter of the split (the fields that version has)."""
    import dataclasses

    from navsim.common.dataclasses import SceneFilter
    names = {f.name for f in dataclasses.fields(SceneFilter)}
    ours = {f.name: getattr(split.scene_filter, f.name) for f in dataclasses.fields(split.scene_filter)}
    fields = {k: list(v) if isinstance(v, tuple) else v for k, v in ours.items() if k in names}
    args = {"data_path": split.log_dir, "scene_filter": SceneFilter(**fields), "sensor_config": sensor_config,
            "sensor_blobs_path": blobs, "original_sensor_path": blobs, "synthetic_sensor_path": blobs,
            "synthetic_scenes_path": blobs}
    params = inspect.signature(scene_loader).parameters
    return {k: v for k, v in args.items() if k in params}


def test_trained_planner_through_the_adapter_is_cddrive_eval(trained):
    from hydra.utils import instantiate
    from navsim.common.dataloader import SceneLoader
    from navsim.planning.script import run_create_submission_pickle as submission_script
    from omegaconf import OmegaConf

    from pipelines.evaluate.results import CSV_COLUMNS, SubmissionInfo, read_scores_csv, submission_bytes
    from pipelines.planner.planner import NOISE_SEED_SCHEME
    from pipelines.scenes.filters import resolve_split, scene_windows
    from pipelines.scenes.logs import list_logs, load_frame_dicts, read_log

    out, ref = trained
    eval_dir = out / "eval" / "cddrive"
    manifest = json.loads((eval_dir / "manifest.json").read_text())
    assert manifest["inputs"]["noise_seed"] == NOISE_SEED_SCHEME and manifest["inputs"]["forward"] == "per-scene"
    table = pq.read_table(eval_dir / "trajectories.parquet").to_pydict()
    ours = {t: np.asarray(p, dtype=np.float64) for t, p in zip(table["token"], table["poses"])}
    scores = read_scores_csv(eval_dir)
    row = {t: i for i, t in enumerate(scores.tokens)}
    version = ref.version
    # every sub-score of eval's CSV but EC (NAVSIM's one-stage script adds it between frames) and v2's EC-weighted score
    compared = [c for c in CSV_COLUMNS[version]
                if c != "two_frame_extended_comfort" and (version == "v1" or c != "score")]

    cfg = OmegaConf.load(REPO / "examples" / "navsim" / "cddrive_agent.yaml")
    cfg.agent, cfg.checkpoint_path, cfg.device = "cddrive", str(out / "runs" / "cddrive" / "last.pt"), "cpu"
    agent = instantiate(cfg)
    assert agent.requires_scene is False and agent.name() == "CdDriveAgent[cddrive]"
    agent.initialize()
    split = resolve_split("synth_test", out / "world")
    blobs = out / "world" / "sensor_blobs" / split.data_split
    loader = SceneLoader(**_navsim_loader_args(split, blobs, agent.get_sensor_config(), SceneLoader))
    assert sorted(loader.tokens) == sorted(ours) and len(ours) >= 3

    planned = {}
    for path in list_logs(split.log_dir, split.scene_filter.log_names):   # NAVSIM's caches, a log's scenes in order
        frames = load_frame_dicts(path)
        windows = scene_windows(read_log(path), split.scene_filter)
        caches = ref.log_metric_caches([frames[w.start:w.start + w.num_frames] for w in windows])
        for w, (cache, _) in zip(windows, caches):
            trajectory = agent.compute_trajectory(loader.get_agent_input_from_token(w.token))
            poses = np.asarray(trajectory.poses, dtype=np.float64)
            assert np.array_equal(poses, ours[w.token]), (w.token, np.abs(poses - ours[w.token]).max())
            planned[w.token] = poses
            got = ref.score(cache, poses)
            for name in compared:
                assert got[name] == pytest.approx(scores.column(name)[row[w.token]], abs=1e-6), (w.token, name)
    assert sorted(planned) == sorted(ours)

    # NAVSIM's submission path: the agent (requires_scene False) on its own SceneLoader's AgentInputs
    args = _navsim_loader_args(split, blobs, agent.get_sensor_config(), submission_script.run_test_evaluation)
    if getattr(args["scene_filter"], "reactive_synthetic_initial_tokens", []) is None:
        # main iterates the filter's reactive second-stage tokens (None fails): a one-stage split lists none
        import dataclasses
        args["scene_filter"] = dataclasses.replace(args["scene_filter"], reactive_synthetic_initial_tokens=[])
    params = inspect.signature(submission_script.run_test_evaluation).parameters
    result = submission_script.run_test_evaluation(agent=agent, **({"cfg": OmegaConf.create({})} if "cfg" in params
                                                                   else {}), **args)
    first_stage = result[0] if isinstance(result, tuple) else result   # main: (first, second); v1.1: one dict
    assert sorted(first_stage) == sorted(ours)   # NAVSIM logs and skips a token whose agent call raised
    key = "predictions" if version == "v1" else "first_stage_predictions"
    navsim_pickle = pickle.loads(pickle.dumps({"team_name": "t", key: [first_stage]}))
    info = SubmissionInfo("t", "a", "a@b.c", "i", "c")
    eval_pickle = pickle.loads(submission_bytes(info, version, {t: (p, 0.5) for t, p in ours.items()}))
    for token, trajectory in navsim_pickle[key][0].items():
        theirs = eval_pickle[key][0][token]
        assert np.array_equal(np.asarray(trajectory.poses), np.asarray(theirs.poses)), token
        assert trajectory.trajectory_sampling.num_poses == theirs.trajectory_sampling.num_poses == 8
