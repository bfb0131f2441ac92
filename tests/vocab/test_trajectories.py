"""The expert-trajectory Parquet table: schema, round trips, validation."""
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings, strategies as st

from pipelines.core.errors import DataFormatError, InvalidTrajectoryError, MissingDataError
from tables import assert_tables_equal, make_table
from vocab.trajectories import (SCHEMA_VERSION, ExpertTrajectories, command_index, read_trajectories, to_arrow,
                                write_trajectories)


@settings(max_examples=15, deadline=None)
@given(n_rows=st.integers(1, 40), n=st.integers(1, 12), h=st.integers(1, 5), seed=st.integers(0, 1000),
       dt=st.sampled_from([0.1, 0.25, 0.5]))
def test_round_trip_file_any_shape(tmp_path_factory, n_rows, n, h, seed, dt):
    table = make_table(n_rows, n, h, seed, dt)
    path = tmp_path_factory.mktemp("t") / "t.parquet"
    write_trajectories(path, table)
    back = read_trajectories(path)
    assert_tables_equal(table, back)
    assert back.num_poses == n and back.num_history_poses == h


def test_round_trip_directory_of_shards_keeps_order(tmp_path):
    table = make_table(23)
    files = write_trajectories(tmp_path / "d", table, shard_rows=5)
    assert [f.name for f in files] == [f"part-{i:05d}.parquet" for i in range(5)]
    assert_tables_equal(table, read_trajectories(tmp_path / "d"))


def test_file_metadata_states_schema_and_sampling(tmp_path):
    write_trajectories(tmp_path / "t.parquet", make_table(3, n=6, h=2, interval_s=0.25))
    meta = pq.read_schema(tmp_path / "t.parquet").metadata
    assert meta[b"cddrive.schema"] == b"expert_trajectories"
    assert meta[b"cddrive.schema_version"] == str(SCHEMA_VERSION).encode()
    assert (meta[b"cddrive.num_poses"], meta[b"cddrive.num_history_poses"]) == (b"6", b"2")
    assert float(meta[b"cddrive.interval_s"]) == 0.25
    schema = pq.read_schema(tmp_path / "t.parquet")
    assert schema.field("future_poses").type == pa.list_(pa.list_(pa.float64(), 3), 6)


def test_nan_pose_rejected_with_token():
    table = make_table(4)
    fut = table.future.copy()
    fut[2, 5, 1] = np.nan
    with pytest.raises(InvalidTrajectoryError, match=str(table.tokens[2])):
        ExpertTrajectories(**{**vars(table), "future": fut})


def test_misshaped_poses_rejected():
    table = make_table(4)
    with pytest.raises(InvalidTrajectoryError, match="shape"):
        ExpertTrajectories(**{**vars(table), "future": table.future[..., :2]})
    with pytest.raises(InvalidTrajectoryError, match="shape"):
        ExpertTrajectories(**{**vars(table), "velocity": table.velocity[:3]})


def test_nan_in_file_rejected_on_read(tmp_path):
    arrow = to_arrow(make_table(3))
    flat = np.array(arrow.column("future_poses").combine_chunks().flatten().flatten())
    flat[7] = np.nan
    col = pa.FixedSizeListArray.from_arrays(pa.FixedSizeListArray.from_arrays(pa.array(flat), 3), 8)
    bad = arrow.set_column(arrow.schema.get_field_index("future_poses"), arrow.schema.field("future_poses"), col)
    pq.write_table(bad, tmp_path / "bad.parquet")
    with pytest.raises(InvalidTrajectoryError, match="non-finite future poses"):
        read_trajectories(tmp_path / "bad.parquet")


def test_wrong_version_and_foreign_files_rejected(tmp_path):
    arrow = to_arrow(make_table(3))
    meta = dict(arrow.schema.metadata)
    meta[b"cddrive.schema_version"] = b"99"
    pq.write_table(arrow.replace_schema_metadata(meta), tmp_path / "v99.parquet")
    with pytest.raises(DataFormatError, match="schema version 99"):
        read_trajectories(tmp_path / "v99.parquet")
    pq.write_table(pa.table({"x": [1, 2]}), tmp_path / "foreign.parquet")
    with pytest.raises(DataFormatError, match="not a cddrive expert-trajectory table"):
        read_trajectories(tmp_path / "foreign.parquet")
    (tmp_path / "junk.parquet").write_bytes(b"not parquet")
    with pytest.raises(DataFormatError, match="not a readable Parquet file"):
        read_trajectories(tmp_path / "junk.parquet")


def test_metadata_disagreeing_with_column_shape_rejected(tmp_path):
    arrow = to_arrow(make_table(3, n=8))
    meta = dict(arrow.schema.metadata)
    meta[b"cddrive.num_poses"] = b"6"
    pq.write_table(arrow.replace_schema_metadata(meta), tmp_path / "t.parquet")
    with pytest.raises(InvalidTrajectoryError, match="future_poses"):
        read_trajectories(tmp_path / "t.parquet")


def test_duplicate_tokens_rejected(tmp_path):
    write_trajectories(tmp_path / "d" / "part-00000.parquet", make_table(3, seed=1))
    write_trajectories(tmp_path / "d" / "part-00001.parquet", make_table(3, seed=1))
    with pytest.raises(DataFormatError, match="duplicated scene tokens"):
        read_trajectories(tmp_path / "d")


def test_shards_with_different_sampling_rejected(tmp_path):
    write_trajectories(tmp_path / "d" / "part-00000.parquet", make_table(3, n=8, seed=1))
    write_trajectories(tmp_path / "d" / "part-00001.parquet", make_table(3, n=6, seed=2))
    with pytest.raises(DataFormatError, match="same sampling"):
        read_trajectories(tmp_path / "d")


def test_missing_table_and_empty_directory(tmp_path):
    with pytest.raises(MissingDataError, match="does not exist"):
        read_trajectories(tmp_path / "nope.parquet")
    (tmp_path / "empty").mkdir()
    with pytest.raises(MissingDataError, match="no part-"):
        read_trajectories(tmp_path / "empty")


def test_command_index():
    onehot = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, 0]])
    assert command_index(onehot).tolist() == [0, 1, 2, 3, 3]
