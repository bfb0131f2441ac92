import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pipelines.core.errors import DataFormatError, MissingDataError
from pipelines.scenes.pcd import decode_pcd, encode_pcd, read_pcd, write_pcd


def _cloud(rng, n):
    pts = np.zeros((6, n), dtype=np.float32)
    pts[:3] = rng.normal(0, 20, (3, n))
    pts[3] = rng.uniform(0, 255, n)
    pts[4] = rng.integers(0, 64, n)
    pts[5] = rng.integers(0, 5, n)
    return pts


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 500), st.integers(0, 2**31 - 1))
def test_round_trip(n, seed):
    pts = _cloud(np.random.default_rng(seed), n)
    back = decode_pcd(encode_pcd(pts))
    assert back.shape == (6, n) and back.dtype == np.float32
    assert np.array_equal(back, pts)


def test_header_is_nuplan_readable(tmp_path):
    path = write_pcd(tmp_path / "a.pcd", _cloud(np.random.default_rng(0), 10))
    head = path.read_bytes().split(b"DATA binary\n")[0].decode()
    assert "FIELDS x y z intensity ring lidar_info" in head and "COUNT 1 1 1 1 1 1" in head
    assert "VIEWPOINT 0 0 0 1 0 0 0" in head
    assert read_pcd(path).shape == (6, 10)


def test_bad_inputs(tmp_path):
    data = encode_pcd(_cloud(np.random.default_rng(0), 100))
    with pytest.raises(DataFormatError, match="truncated"):
        decode_pcd(data[:-10])
    with pytest.raises(DataFormatError, match="DATA"):
        decode_pcd(data.replace(b"DATA binary", b"DATA ascii "))
    with pytest.raises(DataFormatError):
        encode_pcd(np.zeros((3, 4)))
    with pytest.raises(MissingDataError):
        read_pcd(tmp_path / "missing.pcd")
