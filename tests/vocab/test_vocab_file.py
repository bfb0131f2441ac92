"""The vocabulary file: ours with a manifest, WoTE's (K, 8, 3) and DiffusionDrive's (K, 8, 2) files."""
import json

import numpy as np
import pytest

from pipelines.core.errors import DataFormatError, InvalidTrajectoryError, MissingDataError
from vocab.vocabulary import VocabularyManifest, heading_from_xy, load_vocabulary, save_vocabulary


def test_round_trip_with_manifest(tmp_path):
    poses = np.random.default_rng(0).normal(size=(16, 8, 3))
    m = VocabularyManifest(source="t.parquet", K=16, num_poses=8, interval_s=0.5, seed=0, algorithm="minibatch",
                           heading_weight=1.0, inertia=12.5, n_trajectories=100)
    npy, js = save_vocabulary(tmp_path / "vocabulary.npy", poses, m)
    raw = np.load(npy)
    assert raw.dtype == np.float32 and raw.shape == (16, 8, 3)
    data = json.loads(js.read_text())
    assert data["sampling"] == {"num_poses": 8, "interval_s": 0.5} and data["K"] == 16 and data["inertia"] == 12.5
    v = load_vocabulary(tmp_path)  # a directory works too
    assert v.K == 16 and v.heading_source == "file" and np.allclose(v.poses, poses, atol=1e-6)
    assert v.manifest.n_trajectories == 100 and v.manifest.algorithm == "minibatch"


def test_wote_file_without_manifest(tmp_path):
    poses = np.random.default_rng(1).normal(size=(256, 8, 3)).astype(np.float32)  # WoTE's anchors are float32
    np.save(tmp_path / "trajectory_anchors_256.npy", poses)
    v = load_vocabulary(tmp_path / "trajectory_anchors_256.npy")
    assert v.poses.shape == (256, 8, 3) and v.poses.dtype == np.float32 and v.interval_s == 0.5
    assert v.heading_source == "file" and np.array_equal(v.poses, poses)


def test_a_float64_file_keeps_its_poses(tmp_path):
    poses = np.random.default_rng(1).normal(size=(16, 8, 3))  # as np.save of cluster_centers_ gives
    np.save(tmp_path / "anchors64.npy", poses)
    v = load_vocabulary(tmp_path / "anchors64.npy")
    assert v.poses.dtype == np.float64 and np.array_equal(v.poses, poses)  # not rounded through float32
    np.save(tmp_path / "xy64.npy", poses[..., :2])
    assert load_vocabulary(tmp_path / "xy64.npy").poses.dtype == np.float64


def test_diffusiondrive_xy_file_gets_travel_headings(tmp_path):
    t = np.arange(1, 9, dtype=float)
    straight = np.stack([5 * t, 0 * t], 1)
    left = np.stack([5 * np.sin(t / 8), 5 * (1 - np.cos(t / 8))], 1) * 8  # circle arc, turning left
    stopped = np.zeros((8, 2))
    np.save(tmp_path / "kmeans_navsim_traj_20.npy", np.stack([straight, left, stopped]).astype(np.float32))
    v = load_vocabulary(tmp_path / "kmeans_navsim_traj_20.npy")
    assert v.poses.shape == (3, 8, 3) and v.heading_source == "derived_from_xy" and v.poses.dtype == np.float32
    assert np.allclose(v.poses[0, :, 2], 0) and np.allclose(v.poses[2, :, 2], 0)
    assert (np.diff(v.poses[1, :, 2]) > 0).all() and v.poses[1, 0, 2] > 0


def test_heading_from_xy_keeps_heading_when_standing_still():
    xy = np.array([[[1.0, 1.0], [1.0, 1.0], [1.0, 2.0]]])
    h = heading_from_xy(xy)
    assert np.allclose(h, [[np.pi / 4, np.pi / 4, np.pi / 2]])


def test_bad_files(tmp_path):
    with pytest.raises(MissingDataError):
        load_vocabulary(tmp_path / "none.npy")
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(DataFormatError, match="not a plain .npy"):
        load_vocabulary(tmp_path / "obj.npy")
    np.save(tmp_path / "flat.npy", np.zeros((4, 24)))
    with pytest.raises(InvalidTrajectoryError, match=r"shape \(4, 24\)"):
        load_vocabulary(tmp_path / "flat.npy")
    bad = np.zeros((4, 8, 3))
    bad[2, 1, 1] = np.inf
    np.save(tmp_path / "inf.npy", bad)
    with pytest.raises(InvalidTrajectoryError, match="entry 2"):
        load_vocabulary(tmp_path / "inf.npy")
    save_vocabulary(tmp_path / "v.npy", np.zeros((4, 8, 3)),
                    VocabularyManifest(source="s", K=4, num_poses=8, interval_s=0.5))
    np.save(tmp_path / "v.npy", np.zeros((5, 8, 3)))  # the array no longer matches its manifest
    with pytest.raises(DataFormatError, match="K=4"):
        load_vocabulary(tmp_path / "v.npy")


def test_an_unrelated_json_beside_a_plain_npy_is_ignored(tmp_path, caplog):
    np.save(tmp_path / "candidates.npy", np.zeros((3, 8, 3)))
    (tmp_path / "candidates.json").write_text(json.dumps({"names": ["a", "b", "c"]}))
    with caplog.at_level("DEBUG", logger="vocab.vocabulary"):
        v = load_vocabulary(tmp_path / "candidates.npy", interval_s=0.25)
    assert v.K == 3 and v.interval_s == 0.25 and v.manifest.source == "external file candidates.npy"
    assert "does not declare schema" in caplog.text
    (tmp_path / "candidates.json").write_text("not json at all")
    assert load_vocabulary(tmp_path / "candidates.npy").interval_s == 0.5
    ours = json.loads(save_vocabulary(tmp_path / "v.npy", np.zeros((3, 8, 3)),
                                      VocabularyManifest(source="s", K=3, num_poses=8, interval_s=0.25))[1].read_text())
    assert ours["schema"] == "cddrive.vocabulary" and ours["schema_version"] == 1
    broken = dict(ours)
    del broken["sampling"]
    (tmp_path / "v.json").write_text(json.dumps(broken))  # declares the schema, so it must be right
    with pytest.raises(DataFormatError, match="lacks or mistypes"):
        load_vocabulary(tmp_path / "v.npy")
