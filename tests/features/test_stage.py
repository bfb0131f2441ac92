"""`cache-features` end to end on a small world: the store holds exactly the inputs and targets it was built
from, resumes, refuses other configs and vocabularies, and bad inputs stop with a named error or are recorded."""
from __future__ import annotations

import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from feature_world import SERIAL, TOKENS, cloud, make_world
from pipelines.core.errors import DataFormatError, ManifestMismatchError, MissingDataError
from pipelines.core.failures import read_failures
from pipelines.features import builders as b
from pipelines.features.batch import FeatureBatch
from pipelines.features.config import FeatureConfig
from pipelines.features.dataset import FeatureDataset, collate_features, feature_loader
from pipelines.features.stage import FeatureStageConfig, cache_features
from pipelines.pdm.config import TARGET_SUBSCORES
from pipelines.pdm.stages import read_targets
from pipelines.scenes.logs import read_log
from pipelines.scenes.pcd import read_pcd


def build(world, out, **kw):
    root, split, maps, targets, vocab = world
    cfg = FeatureStageConfig(**{"features": FeatureConfig(cameras=kw.pop("cameras", "off")), **kw})
    return cache_features(split, root, maps, kw.pop("targets", targets), vocab, out, cfg, SERIAL)


@pytest.fixture(scope="module")
def store(world, tmp_path_factory):
    out = tmp_path_factory.mktemp("store") / "features"
    return build(world, out), out


def test_store_holds_the_scenes_inputs_and_targets(world, store):
    root, split, maps, targets, vocab = world
    result, out = store
    assert result.n_scenes == 3 and result.n_shards_built == 1 and not result.failures
    assert result.bytes_per_scene < 150_000
    ds = FeatureDataset(out)
    assert sorted(ds.tokens) == sorted(TOKENS) and ds.num_entries == 4 and not ds.has_cameras
    table = read_targets(targets)
    names = list(TARGET_SUBSCORES["v2"])   # the sub-scores only: not progress_m, the scores or the unstable bitmask
    assert list(ds.metric_names) == names and {"progress_m", "score", "unstable"} <= set(table.column_names)
    from vocab.extract import ExtractConfig, run_extract
    from vocab.trajectories import read_trajectories
    run_extract(split, root / "expert.parquet", ExtractConfig(), executor=SERIAL)
    expert = read_trajectories(root / "expert.parquet")
    log = next(iter(split.log_dir.glob("*.pkl"))).stem
    rows = table.to_pylist()
    for i, tok in enumerate(ds.tokens):
        s = ds[i]
        np.testing.assert_array_equal(s.trajectory, expert.future[list(expert.tokens).index(tok)])
        want = np.array([[r[n] for n in names] for r in sorted((r for r in rows if r["token"] == tok),
                                                                key=lambda r: r["vocab_index"])], np.float32)
        np.testing.assert_array_equal(s.pdm, want)
        assert s.pdm_valid and s.future_anchor == b.sample_future_anchor(tok, 4, 222)
        frame = next(f for f in read_log(split.log_dir / f"{log}.pkl").frames if f.token == tok)
        np.testing.assert_array_equal(s.lidar, b.lidar_histogram(read_pcd(root / "sensor_blobs/mini" / frame.lidar_path)))
        np.testing.assert_array_equal(s.status, b.status_vector(frame))
        assert s.bev[0:9, 124:133].min() == 7 and s.bev.max() == 7 and (s.bev == 1).sum() > 1000  # ego box, road
        boxes = frame.annotations.boxes
        near = (frame.annotations.names == "vehicle") & (np.abs(boxes[:, :2]) <= 32).all(axis=1)
        assert s.agent_valid.sum() == near.sum() >= 1
        np.testing.assert_array_equal(s.agent_states[0, :2], boxes[near][np.argmin(np.hypot(*boxes[near, :2].T)), :2]
                                      .astype(np.float32))
    batch = collate_features([ds[i] for i in range(3)])
    assert isinstance(batch, FeatureBatch) and batch.inputs.camera is None
    assert batch.inputs.lidar.shape == (3, 1, 256, 256) and batch.inputs.lidar.dtype == torch.float32
    assert batch.inputs.status.shape == (3, 8) and batch.targets.trajectory.dtype == torch.float32
    assert batch.targets.pdm.shape == (3, 4, len(names)) and batch.targets.pdm_valid.all()
    assert batch.targets.bev_semantic.shape == (3, 128, 256) and batch.targets.bev_semantic.dtype == torch.int64
    assert batch.targets.future_bev_semantic.dtype == torch.int64 and batch.targets.future_anchor.shape == (3,)
    assert batch.targets.agent_states.shape == (3, 30, 5) and batch.targets.agent_valid.dtype == torch.bool
    assert torch.equal(batch.inputs.lidar[0, 0], torch.from_numpy((ds[0].lidar / 5).astype(np.float32)))


def test_dataloader_workers_and_token_selection(store):
    _, out = store
    ds = FeatureDataset(out, tokens=[TOKENS[2], TOKENS[0]])
    assert ds.tokens == [TOKENS[2], TOKENS[0]]
    batches = list(feature_loader(ds, batch_size=2, num_workers=2, shuffle=False))
    assert len(batches) == 1 and batches[0].tokens == (TOKENS[2], TOKENS[0])
    with pytest.raises(MissingDataError, match="not in"):
        FeatureDataset(out, tokens=[TOKENS[0], "nosuchtoken00000"])


def test_rerun_reuses_shards_and_other_configs_are_refused(world, store, tmp_path):
    result, out = store
    again = build(world, out)
    assert again.n_shards_reused == 1 and again.n_shards_built == 0 and again.n_scenes == 3
    root, split, maps, targets, vocab = world
    with pytest.raises(ManifestMismatchError, match="feature config"):
        cache_features(split, root, maps, targets, vocab, out,
                       FeatureStageConfig(features=FeatureConfig(cameras="off", future_seed=1)), SERIAL)
    with pytest.raises(ManifestMismatchError, match="vocabulary"):
        cache_features(split, root, maps, targets, vocab * 2, tmp_path / "f2", FeatureStageConfig(), SERIAL)


def test_missing_and_truncated_point_clouds(world, fixture_root, tmp_path):
    _, _, maps, targets, vocab = world
    split = make_world(tmp_path, fixture_root)
    log = read_log(next(split.log_dir.glob("*.pkl")))
    frame = next(f for f in log.frames if f.token == TOKENS[1])
    pcd = tmp_path / "sensor_blobs" / "mini" / frame.lidar_path
    pcd.unlink()
    cfg = FeatureStageConfig(features=FeatureConfig(cameras="off"))
    with pytest.raises(MissingDataError, match=str(pcd)):
        cache_features(split, tmp_path, maps, targets, vocab, tmp_path / "f", cfg, SERIAL)
    assert not list((tmp_path / "f" / "shards").glob("*.arrow"))  # nothing half-written
    skip = FeatureStageConfig(features=FeatureConfig(cameras="off"), skip_missing=True)
    res = cache_features(split, tmp_path, maps, targets, vocab, tmp_path / "f", skip, SERIAL)
    assert res.n_scenes == 2 and res.skipped_by_reason() == {"MissingDataError": 1}
    assert read_failures(tmp_path / "f" / "failures.parquet")[0].item.endswith(TOKENS[1])
    from pipelines.scenes.pcd import encode_pcd
    pcd.write_bytes(encode_pcd(cloud(0))[:-7])
    with pytest.raises(DataFormatError, match="truncated"):
        cache_features(split, tmp_path, maps, targets, vocab, tmp_path / "g", cfg, SERIAL)


def test_scene_without_targets(world, tmp_path):
    root, split, maps, targets, vocab = world
    part = tmp_path / "targets"
    shutil.copytree(targets, part)
    f = next((part / "targets").glob("*.parquet"))
    t = pq.read_table(f)
    pq.write_table(t.filter(np.asarray(t.column("token").to_pylist()) != TOKENS[2]), f)
    cfg = FeatureStageConfig(features=FeatureConfig(cameras="off"))
    with pytest.raises(MissingDataError, match=TOKENS[2]):
        cache_features(split, root, maps, part, vocab, tmp_path / "f", cfg, SERIAL)
    res = cache_features(split, root, maps, part, vocab, tmp_path / "f",
                         FeatureStageConfig(features=FeatureConfig(cameras="off"), skip_missing=True), SERIAL)
    assert res.n_scenes == 3 and res.skipped_by_reason() == {"MissingTargets": 1}
    ds = FeatureDataset(tmp_path / "f")
    valid = {ds[i].token: ds[i].pdm_valid for i in range(3)}
    assert valid == {TOKENS[0]: True, TOKENS[1]: True, TOKENS[2]: False}


def _write_cameras(root, split, tokens, colours=((200, 0, 0), (0, 200, 0), (0, 0, 200))):
    from PIL import Image
    log = read_log(next(split.log_dir.glob("*.pkl")))
    for fr in log.frames:
        if fr.token not in tokens:
            continue
        for name, colour in zip(b.CAMERA_ORDER, colours):
            path = root / "sensor_blobs" / "mini" / fr.cameras[name].data_path
            path.parent.mkdir(parents=True, exist_ok=True)
            img = np.zeros(b.RAW_CAMERA_SHAPE, np.uint8)
            img[:] = colour
            img[540:, :, :] //= 2  # the lower half darker
            Image.fromarray(img).save(path, quality=90)
    return log


def test_cameras_stitched_from_jpegs_and_missing_camera_named(world, fixture_root, tmp_path):
    _, _, maps, targets, vocab = world
    split = make_world(tmp_path, fixture_root)
    log = _write_cameras(tmp_path, split, TOKENS)
    res = cache_features(split, tmp_path, maps, targets, vocab, tmp_path / "f",
                         FeatureStageConfig(features=FeatureConfig(cameras="auto")), SERIAL)
    assert res.cameras and res.n_scenes == 3
    ds = FeatureDataset(tmp_path / "f")
    batch = collate_features([ds[i] for i in range(3)])
    cam = batch.inputs.camera
    assert cam.shape == (3, 3, 256, 1024) and cam.dtype == torch.float32 and 0 <= cam.min() and cam.max() <= 1
    from PIL import Image
    frame = next(f for f in log.frames if f.token == ds.tokens[0])
    imgs = [np.array(Image.open(tmp_path / "sensor_blobs/mini" / frame.cameras[n].data_path)) for n in b.CAMERA_ORDER]
    np.testing.assert_array_equal(ds[0].camera, b.stitch_cameras(*imgs))
    mean = cam[0].mean(dim=1)  # (3, 1024) over rows: red | green | blue blocks of 272 | 480 | 272 columns
    assert mean[0, :272].min() > 0.5 and mean[1, 272:752].min() > 0.5 and mean[2, 752:].min() > 0.5
    missing = tmp_path / "sensor_blobs/mini" / frame.cameras["CAM_R0"].data_path
    missing.unlink()
    with pytest.raises(MissingDataError, match=str(missing)):
        cache_features(split, tmp_path, maps, targets, vocab, tmp_path / "g",
                       FeatureStageConfig(features=FeatureConfig(cameras="on")), SERIAL)


def test_cli_prints_the_summary_and_writes_it(world, tmp_path, monkeypatch):
    from cddrive_cli.app import app
    root, split, maps, targets, vocab = world
    np.save(tmp_path / "vocab.npy", vocab.astype(np.float32))
    filt = tmp_path / "filter.yaml"
    split.scene_filter.to_yaml(filt)
    args = ["cache-features", "--split", "mini", "--data-root", str(root), "--maps-root", str(maps),
            "--scene-filter", str(filt), "--vocab", str(tmp_path / "vocab.npy"), "--targets", str(targets),
            "--out", str(tmp_path / "f"), "--executor", "serial"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "bytes / scene" in res.output and "cameras" in res.output
    assert (tmp_path / "f" / "summary.csv").is_file()
    np.save(tmp_path / "vocab.npy", (vocab * 2).astype(np.float32))
    bad = CliRunner().invoke(app, args)
    assert bad.exit_code == 2 and "ManifestMismatchError" in bad.output
