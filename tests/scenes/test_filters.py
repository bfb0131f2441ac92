import numpy as np
import pytest

from pipelines.core.errors import ConfigError, DataFormatError
from pipelines.scenes.filters import SceneFilter, limit_scenes, resolve_split, scene_windows, write_split
from pipelines.scenes.logs import read_log

LOG = "2021.09.07.00.00.00_veh-99_00001_00020"
NAVSIM_TOKENS = ["3117be3416acbba3", "1ad9b974c7ee29d6", "ec1119b75b6c2527", "4d27ec1826a0c0f6",
                 "7a4331da0d82dbd4", "8fc5d92daf88e736", "a6cf070c240e020b"]


@pytest.fixture()
def log(fixture_root):
    return read_log(fixture_root / "navsim_logs" / "mini" / f"{LOG}.pkl")


def test_windows_match_navsim_scene_loader(log):
    wins = scene_windows(log, SceneFilter(frame_interval=1))
    assert [w.token for w in wins] == NAVSIM_TOKENS
    assert [w.token for w in scene_windows(log, SceneFilter())] == ["3117be3416acbba3"]


def test_future_and_history_trajectory_like_navsim(log):
    w = scene_windows(log, SceneFilter())[0]
    fut = w.future_trajectory(8)
    assert fut.shape == (8, 3)
    assert np.allclose(fut[:, 0], np.arange(1, 9) * 5.0, atol=1e-6) and np.allclose(fut[:, 1:], 0, atol=1e-6)
    hist = w.history_trajectory()
    assert np.allclose(hist[:, 0], [-15, -10, -5, 0], atol=1e-6)
    assert w.last_token == log.frames[13].token


def test_token_filter_and_has_route(log):
    wins = scene_windows(log, SceneFilter(frame_interval=1, tokens=("a6cf070c240e020b", "nope")))
    assert [w.token for w in wins] == ["a6cf070c240e020b"]
    # a window needs its current frame's route only when has_route is set
    frames = list(log.frames)
    import dataclasses
    frames[3] = dataclasses.replace(frames[3], roadblock_ids=())
    from pipelines.scenes.model import Log
    no_route = Log(log.name, tuple(frames))
    assert [w.token for w in scene_windows(no_route, SceneFilter(frame_interval=1))] == NAVSIM_TOKENS[1:]
    assert len(scene_windows(no_route, SceneFilter(frame_interval=1, has_route=False))) == 7


def test_max_scenes_across_logs(log):
    f = SceneFilter(frame_interval=1, max_scenes=9)
    out = list(limit_scenes(iter([scene_windows(log, f), scene_windows(log, f), scene_windows(log, f)]), f))
    assert [len(w) for w in out] == [7, 2]


def test_yaml_round_trip_and_navsim_style(tmp_path):
    f = SceneFilter(frame_interval=1, log_names=("a", "b"), tokens=("t1",), max_scenes=3)
    path = f.to_yaml(tmp_path / "f.yaml")
    assert SceneFilter.from_yaml(path) == f
    text = path.read_text()
    assert "_target_: navsim.common.dataclasses.SceneFilter" in text
    # a NAVSIM-style file with hydra keys and a token list
    (tmp_path / "navtrain.yaml").write_text(
        "_target_: navsim.common.dataclasses.SceneFilter\n_convert_: 'all'\nnum_history_frames: 4\n"
        "num_future_frames: 10\nframe_interval: 1\nhas_route: true\nmax_scenes: null\nlog_names: null\n"
        "tokens:\n  - '3117be3416acbba3'\n  - 'a6cf070c240e020b'\n")
    nav = SceneFilter.from_yaml(tmp_path / "navtrain.yaml")
    assert nav.tokens == ("3117be3416acbba3", "a6cf070c240e020b") and nav.frame_interval == 1


def test_unknown_key_and_bad_values(tmp_path):
    (tmp_path / "x.yaml").write_text("num_history_frames: 4\nbogus: 1\n")
    with pytest.raises(DataFormatError, match="bogus"):
        SceneFilter.from_yaml(tmp_path / "x.yaml")
    with pytest.raises(ConfigError):
        SceneFilter(num_history_frames=0)


def test_resolve_split_layouts(tmp_path):
    (tmp_path / "navsim_logs" / "synth").mkdir(parents=True)
    write_split(tmp_path / "splits", "synth_train", "synth", SceneFilter(frame_interval=1, log_names=("l1",)))
    split = resolve_split("synth_train", tmp_path)
    assert split.log_dir == tmp_path / "navsim_logs" / "synth"
    assert split.scene_filter.log_names == ("l1",) and split.scene_filter.frame_interval == 1
    builtin = resolve_split("mini", tmp_path)
    assert builtin.data_split == "mini" and builtin.scene_filter == SceneFilter()
    with pytest.raises(ConfigError, match="synth_train"):
        resolve_split("navtrian", tmp_path)


def test_a_scene_filter_alone_or_with_a_split_names_the_run(tmp_path):
    flt = SceneFilter(frame_interval=2, tokens=("a", "b")).to_yaml(tmp_path / "navtrain.yaml")
    alone = resolve_split(None, tmp_path, scene_filter_path=flt, data_split="trainval")
    assert (alone.name, alone.data_split, alone.source) == ("navtrain", "trainval", str(flt))
    assert alone.log_dir == tmp_path / "navsim_logs" / "trainval" and alone.scene_filter.tokens == ("a", "b")
    both = resolve_split("trainval", tmp_path, scene_filter_path=flt)
    assert (both.name, both.data_split, both.source) == ("trainval+navtrain", "trainval", str(flt))
    with pytest.raises(ConfigError, match="--data-split"):
        resolve_split(None, tmp_path, scene_filter_path=flt)
    with pytest.raises(ConfigError, match="--scene-filter"):
        resolve_split(None, tmp_path)
