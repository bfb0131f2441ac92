import pickle
import re
import shutil

import numpy as np
import pytest

from pipelines.core.errors import DataFormatError, EmptySelectionError, MissingDataError
from pipelines.scenes.logs import frame_to_dict, list_logs, load_frame_dicts, read_log, write_log
from pipelines.scenes.model import CAMERA_NAMES

LOG = "2021.09.07.00.00.00_veh-99_00001_00020"


def _deep_equal(a, b):
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_deep_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(_deep_equal(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.shape == b.shape and (a.dtype.kind in "US" or np.allclose(a, b)) and (
            a.dtype.kind not in "US" or bool(np.all(a == b)))
    return a == b


@pytest.fixture()
def fixture_log(fixture_root):
    return fixture_root / "navsim_logs" / "mini" / f"{LOG}.pkl"


def test_reads_fixture_like_navsim(fixture_log):
    log = read_log(fixture_log)
    assert len(log) == 20 and log.name == LOG
    f = log.frames[3]
    assert f.token == "3117be3416acbba3"
    assert np.allclose(log.ego_pose[3], [664618.6026, 3997650.9845, 0.5236], atol=1e-4)
    assert np.allclose(log.ego_velocity[3], [10, 0])
    assert list(f.driving_command) == [0, 1, 0, 0]
    assert f.traffic_lights == ((4001, False), (4009, True))
    assert list(f.annotations.names) == ["vehicle", "vehicle"]
    assert set(f.cameras) == set(CAMERA_NAMES)
    assert np.all(np.diff(log.timestamps_us) == 500_000)


def test_round_trip_reproduces_file_content(fixture_log, tmp_path):
    raw = load_frame_dicts(fixture_log)
    log = read_log(fixture_log)
    out = write_log(tmp_path / f"{LOG}.pkl", log)
    again = load_frame_dicts(out)
    assert len(again) == len(raw)
    for a, b in zip(raw, again):
        assert a.keys() == b.keys()
        assert _deep_equal(a, b)
    log2 = read_log(out)
    assert np.array_equal(log2.ego_pose, log.ego_pose)
    assert [f.token for f in log2.frames] == [f.token for f in log.frames]


def test_frame_dict_types_match_openscene(fixture_log):
    d = frame_to_dict(read_log(fixture_log).frames[3])
    assert isinstance(d["timestamp"], int) and isinstance(d["lidar_path"], str)
    assert d["driving_command"].dtype == np.int64 and d["anns"]["gt_boxes"].shape == (2, 7)
    assert isinstance(d["traffic_lights"][0][0], int) and isinstance(d["traffic_lights"][0][1], bool)


def test_truncated_pickle_names_file_and_frame(fixture_log, tmp_path):
    data = fixture_log.read_bytes()
    bad = tmp_path / "truncated.pkl"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataFormatError) as exc:
        read_log(bad)
    msg = str(exc.value)
    assert "truncated.pkl" in msg
    assert re.search(r"failed at frame (9|10)\b", msg), msg


def test_garbage_file_is_a_format_error(tmp_path):
    bad = tmp_path / "garbage.pkl"
    bad.write_bytes(b"not a pickle at all")
    with pytest.raises(DataFormatError, match="garbage.pkl"):
        read_log(bad)


def test_malformed_frame_names_token(fixture_log, tmp_path):
    frames = load_frame_dicts(fixture_log)
    del frames[5]["ego2global_rotation"]
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(pickle.dumps(frames))
    with pytest.raises(DataFormatError) as exc:
        read_log(bad)
    assert "frame 5" in str(exc.value) and frames[5]["token"] in str(exc.value)


def test_missing_camera_is_rejected(fixture_log, tmp_path):
    frames = load_frame_dicts(fixture_log)
    del frames[0]["cams"]["CAM_B0"]
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(pickle.dumps(frames))
    with pytest.raises(DataFormatError, match="CAM_B0"):
        read_log(bad)


def test_missing_file_and_empty_folder(tmp_path):
    with pytest.raises(MissingDataError):
        read_log(tmp_path / "nope.pkl")
    with pytest.raises(EmptySelectionError):
        list_logs(tmp_path)
    with pytest.raises(MissingDataError):
        list_logs(tmp_path / "absent")


def test_list_logs_sorted_and_filtered(fixture_log, tmp_path):
    for name in ("b", "a", "c"):
        shutil.copy(fixture_log, tmp_path / f"{name}.pkl")
    (tmp_path / "notes.txt").write_text("x")
    assert [p.stem for p in list_logs(tmp_path)] == ["a", "b", "c"]
    assert [p.stem for p in list_logs(tmp_path, ["c", "zzz"])] == ["c"]


def test_written_pickles_use_numpy1_module_paths(fixture_log, tmp_path):
    """NAVSIM pins numpy 1.23 (no numpy._core): what we write must reference numpy.core only."""
    import pickletools

    out = write_log(tmp_path / "x.pkl", read_log(fixture_log))
    data = out.read_bytes()
    assert b"numpy._core" not in data
    modules = {arg for op, arg, _ in pickletools.genops(data) if isinstance(arg, str) and arg.startswith("numpy")}
    assert modules == {"numpy"}, modules
    again = load_frame_dicts(out)
    assert again[3]["ego2global_translation"].flags.writeable
    assert read_log(out).frames[3].token == "3117be3416acbba3"
