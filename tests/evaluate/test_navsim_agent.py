"""The NAVSIM agent adapter inside upstream NAVSIM (run with -m navsim in an environment that has it).

NAVSIM's Hydra instantiates our agent from examples/navsim/cddrive_agent.yaml; on the synthetic test scenes
its constant-velocity trajectories equal NAVSIM's own ConstantVelocityAgent's, and NAVSIM's pdm_score of them
equals the per-scene scores of `cddrive eval --agent constant-velocity` (v2: every sub-score but EC, which
NAVSIM computes between frames in its one-stage script; the score without EC).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from eval_doubles import SERIAL

pytestmark = pytest.mark.navsim
REPO = Path(__file__).resolve().parents[2]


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
