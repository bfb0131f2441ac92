"""Binary PCD point clouds (OpenScene `MergedPointCloud/<token>.pcd`).

nuPlan's `LidarPointCloud.load_pcd` reads the fields x, y, z, intensity, ring, lidar_info and returns
float32 (6, N); NAVSIM's LidarIndex names the rows X, Y, Z, INTENSITY, RING, ID. The header lines are
VERSION, FIELDS, SIZE, TYPE, COUNT, WIDTH, HEIGHT, VIEWPOINT, POINTS, DATA; every COUNT is 1 and DATA is
`binary` (nuplan-formats.md 7.4). The merged cloud is in the ego (rear-axle) frame.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from pipelines.core.atomic import write_bytes_atomic
from pipelines.core.errors import DataFormatError, MissingDataError

PCD_FIELDS = ("x", "y", "z", "intensity", "ring", "lidar_info")
#: Storage types written: float32 coordinates/intensity, uint8 ring and lidar id (as OpenScene's files).
_WRITE_TYPES = (("F", 4), ("F", 4), ("F", 4), ("F", 4), ("U", 1), ("U", 1))
_NUMPY_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4",
                ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4", ("U", 8): "<u8", ("I", 8): "<i8"}


def encode_pcd(points: np.ndarray) -> bytes:
    """Encode a (6, N) point cloud as a binary PCD file.

    Args:
        points: (6, N) rows x, y, z, intensity, ring, lidar_info.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[0] != 6:
        raise DataFormatError(f"point cloud has shape {points.shape}", expected="(6, N)")
    n = points.shape[1]
    dtype = np.dtype([(name, _NUMPY_TYPES[t]) for name, t in zip(PCD_FIELDS, _WRITE_TYPES)])
    rec = np.empty(n, dtype=dtype)
    for i, name in enumerate(PCD_FIELDS):
        rec[name] = points[i]
    header = "\n".join([
        "# .PCD v0.7 - Point Cloud Data file format",
        "VERSION 0.7",
        "FIELDS " + " ".join(PCD_FIELDS),
        "SIZE " + " ".join(str(s) for _, s in _WRITE_TYPES),
        "TYPE " + " ".join(t for t, _ in _WRITE_TYPES),
        "COUNT " + " ".join("1" for _ in PCD_FIELDS),
        f"WIDTH {n}",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {n}",
        "DATA binary",
    ]) + "\n"
    return header.encode("ascii") + rec.tobytes()


def write_pcd(path: str | Path, points: np.ndarray, *, fsync: bool = True) -> Path:
    """Write a (6, N) cloud as binary PCD, atomically (`fsync`: see `pipelines.core.atomic.atomic_path`)."""
    return write_bytes_atomic(path, encode_pcd(points), fsync=fsync)


def decode_pcd(data: bytes, source: str = "<bytes>") -> np.ndarray:
    """Decode a binary PCD into float32 (6, N) (x, y, z, intensity, ring, lidar_info)."""
    header: dict[str, list[str]] = {}
    offset = 0
    while True:
        end = data.find(b"\n", offset)
        if end < 0:
            raise DataFormatError(f"PCD {source} ends inside its header", expected="a DATA line")
        line = data[offset:end].decode("ascii", errors="replace").strip()
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            break
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        n = int(header["POINTS"][0])
        [int(v) for v in header.get("VIEWPOINT", [])]
    except (KeyError, ValueError, IndexError) as exc:
        raise DataFormatError(f"PCD {source} has a malformed header: {exc}") from exc
    if header["DATA"][0].lower() != "binary":
        raise DataFormatError(f"PCD {source} has DATA {header['DATA'][0]}", expected="DATA binary")
    if any(c != 1 for c in counts):
        raise DataFormatError(f"PCD {source} has COUNT {counts}", expected="every COUNT = 1")
    if tuple(fields) != PCD_FIELDS:
        raise DataFormatError(f"PCD {source} has fields {fields}", expected=" ".join(PCD_FIELDS))
    try:
        dtype = np.dtype([(f, _NUMPY_TYPES[(t.upper(), s)]) for f, t, s in zip(fields, types, sizes)])
    except KeyError as exc:
        raise DataFormatError(f"PCD {source} has an unsupported TYPE/SIZE {exc}") from exc
    body = data[offset:]
    if len(body) < n * dtype.itemsize:
        raise DataFormatError(f"PCD {source} is truncated: {len(body)} bytes of data for {n} points",
                              expected=f"{n * dtype.itemsize} bytes")
    rec = np.frombuffer(body, dtype=dtype, count=n)
    return np.stack([rec[f].astype(np.float32) for f in fields])


def read_pcd(path: str | Path) -> np.ndarray:
    """Read a binary PCD file into float32 (6, N)."""
    path = Path(path)
    if not path.is_file():
        raise MissingDataError(f"point cloud {path} does not exist",
                               fix="check the sensor_blobs root (--sensor-root) and the split")
    return decode_pcd(path.read_bytes(), str(path))
