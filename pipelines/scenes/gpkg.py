"""GeoPackage vector layers (read and write) with sqlite3 + shapely WKB, no GDAL at runtime.

What it computes: the feature and attribute tables of an OGC GeoPackage 1.3 file (the container nuPlan
ships its maps in) as struct-of-arrays `VectorLayer`s, and the inverse: a GeoPackage that GDAL/pyogrio
and nuplan-devkit v1.2's `GPKGMapsDB.load_vector_layer` open. Reproduces what the devkit sees through
`pyogrio.read_dataframe(path, layer, fid_as_index=True).to_crs(meta.projectedCoordSystem)`:

- rows in table (fid) order, the GPKG `fid` as the object id;
- geometry reprojected into the `meta` layer's `projectedCoordSystem` (the city's UTM zone, metres).
  A layer stored in that CRS is read exactly; a layer stored as EPSG:4326 lon/lat is projected with our
  own Krueger-series transverse Mercator (Karney 2011, 6th order, error far below 1 mm in a UTM zone);
- column dtypes as pyogrio returns them: INTEGER -> int64, but an INTEGER column holding NULLs -> float64
  with NaN (so `speed_limit_mps`/`lane_fid` NULLs behave as in the devkit); REAL -> float64 (NULL = NaN);
  BOOLEAN -> bool (object with None where NULL); TEXT and anything else -> object str (None = NULL).

The container layout follows `shared/spec/nuplan-formats.md` section 3: application_id 'GPKG',
user_version 10300, gpkg_spatial_ref_sys (-1, 0, 4326 and the UTM zone as OGC WKT1), gpkg_contents
with bounds, gpkg_geometry_columns, geometry blobs = GP header (little endian, XY envelope in the order
minx, maxx, miny, maxy) + ISO WKB. `LAYER_SCHEMAS` holds the full nuPlan column lists.
"""
from __future__ import annotations

import datetime as _dt
import logging
import re
import sqlite3
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import shapely

from pipelines.core.atomic import atomic_path
from pipelines.core.errors import ConfigError, DataFormatError, MissingDataError

log = logging.getLogger(__name__)

GPKG_APPLICATION_ID = 0x47504B47  # 'GPKG'
GPKG_USER_VERSION = 10300
WGS84_EPSG = 4326

# layer -> (geometry type, ((column, sqlite type), ...)); the columns after "fid" and "geom".
LAYER_SCHEMAS: dict[str, tuple[str, tuple[tuple[str, str], ...]]] = {
    "meta": ("", (("key", "TEXT"), ("value", "TEXT"))),
    "lanes_polygons": ("POLYGON", (
        ("lane_fid", "INTEGER"), ("lane_group_fid", "INTEGER"), ("lane_index", "INTEGER"),
        ("left_boundary_fid", "INTEGER"), ("right_boundary_fid", "INTEGER"), ("speed_limit_mps", "REAL"),
        ("from_edge_fid", "INTEGER"), ("to_edge_fid", "INTEGER"), ("lane_type_fid", "INTEGER"),
        ("width", "REAL"), ("creator_id", "TEXT"))),
    "lane_groups_polygons": ("POLYGON", (
        ("left_boundary_fid", "INTEGER"), ("right_boundary_fid", "INTEGER"), ("from_edge_fid", "INTEGER"),
        ("to_edge_fid", "INTEGER"), ("creator_id", "TEXT"))),
    "lane_connectors": ("LINESTRING", (
        ("exit_lane_fid", "INTEGER"), ("entry_lane_fid", "INTEGER"), ("exit_lane_group_fid", "INTEGER"),
        ("entry_lane_group_fid", "INTEGER"), ("lane_group_connector_fid", "INTEGER"),
        ("intersection_fid", "INTEGER"), ("turn_type_fid", "INTEGER"), ("traffic_light_stop_line_fids", "TEXT"),
        ("bulb_fids", "TEXT"), ("speed_limit_mps", "REAL"), ("creator_id", "TEXT"))),
    "gen_lane_connectors_scaled_width_polygons": ("POLYGON", (
        ("lane_connector_fid", "INTEGER"), ("baseline_path_fid", "INTEGER"), ("left_boundary_fid", "INTEGER"),
        ("right_boundary_fid", "INTEGER"), ("from_edge_fid", "INTEGER"), ("to_edge_fid", "INTEGER"))),
    "lane_group_connectors": ("POLYGON", (
        ("from_lane_group_fid", "INTEGER"), ("to_lane_group_fid", "INTEGER"), ("intersection_fid", "INTEGER"),
        ("left_boundary_fid", "INTEGER"), ("right_boundary_fid", "INTEGER"), ("creator_id", "TEXT"))),
    "baseline_paths": ("LINESTRING", (
        ("lane_fid", "INTEGER"), ("lane_connector_fid", "INTEGER"), ("path_type_fid", "INTEGER"),
        ("creator_id", "TEXT"))),
    "boundaries": ("LINESTRING", (
        ("boundary_type_fid", "INTEGER"), ("boundary_segment_fids", "TEXT"), ("creator_id", "TEXT"))),
    "intersections": ("POLYGON", (
        ("intersection_type_fid", "INTEGER"), ("is_mini", "BOOLEAN"), ("creator_id", "TEXT"))),
    "stop_polygons": ("POLYGON", (
        ("stop_polygon_type_fid", "INTEGER"), ("lane_group_fid", "INTEGER"), ("lane_fids", "TEXT"),
        ("lane_connector_fids", "TEXT"), ("traffic_light_fids", "TEXT"), ("creator_id", "TEXT"))),
    "crosswalks": ("POLYGON", (("intersection_fids", "TEXT"), ("lane_fids", "TEXT"), ("creator_id", "TEXT"))),
    "walkways": ("POLYGON", (("creator_id", "TEXT"),)),
    "carpark_areas": ("POLYGON", (("heading", "REAL"), ("creator_id", "TEXT"))),
    "generic_drivable_areas": ("POLYGON", (("creator_id", "TEXT"),)),
    "road_segments": ("POLYGON", (("lane_group_fids", "TEXT"), ("creator_id", "TEXT"))),
    "traffic_lights": ("POINT", (("lane_connector_fids", "TEXT"), ("ori_mean_yaw", "REAL"))),
}

_GEOMETRY_TYPES = ("POINT", "LINESTRING", "POLYGON", "MULTIPOINT", "MULTILINESTRING", "MULTIPOLYGON",
                   "GEOMETRYCOLLECTION", "GEOMETRY")


@dataclass(frozen=True, eq=False)
class VectorLayer:
    """One GeoPackage table as struct-of-arrays.

    Attributes:
        name: table name.
        geometry_type: "POLYGON" | "LINESTRING" | "POINT" | ... ; "" for an attribute table (e.g. meta).
        fids: (N,) int64 GPKG feature ids, in table order.
        geometries: (N,) object array of shapely geometries (None = NULL) in the projected (UTM) frame,
            or None for an attribute table.
        columns: name -> (N,) array (int64 / float64 with NaN for NULL / bool / object str, None = NULL),
            in table column order.
    """

    name: str
    geometry_type: str
    fids: np.ndarray
    geometries: np.ndarray | None
    columns: dict[str, np.ndarray]

    def __len__(self) -> int:
        return int(len(self.fids))


# ---------------------------------------------------------------------------------------------------
# Transverse Mercator (UTM) on WGS 84: Krueger series to n^6 (Karney 2011, eqs. 35-36).
# ---------------------------------------------------------------------------------------------------
_WGS84_A_M = 6378137.0
_WGS84_F = 1.0 / 298.257223563
_UTM_K0 = 0.9996
_UTM_FALSE_EASTING_M = 500000.0
_UTM_FALSE_NORTHING_SOUTH_M = 10000000.0


def _krueger_constants() -> tuple[float, float, np.ndarray, np.ndarray]:
    n = _WGS84_F / (2.0 - _WGS84_F)
    e = np.sqrt(_WGS84_F * (2.0 - _WGS84_F))
    n2, n3, n4, n5, n6 = n**2, n**3, n**4, n**5, n**6
    big_a = _WGS84_A_M / (1.0 + n) * (1.0 + n2 / 4.0 + n4 / 64.0 + n6 / 256.0)
    alpha = np.array([
        n / 2 - 2 * n2 / 3 + 5 * n3 / 16 + 41 * n4 / 180 - 127 * n5 / 288 + 7891 * n6 / 37800,
        13 * n2 / 48 - 3 * n3 / 5 + 557 * n4 / 1440 + 281 * n5 / 630 - 1983433 * n6 / 1935360,
        61 * n3 / 240 - 103 * n4 / 140 + 15061 * n5 / 26880 + 167603 * n6 / 181440,
        49561 * n4 / 161280 - 179 * n5 / 168 + 6601661 * n6 / 7257600,
        34729 * n5 / 80640 - 3418889 * n6 / 1995840,
        212378941 * n6 / 319334400,
    ])
    beta = np.array([
        n / 2 - 2 * n2 / 3 + 37 * n3 / 96 - n4 / 360 - 81 * n5 / 512 + 96199 * n6 / 604800,
        n2 / 48 + n3 / 15 - 437 * n4 / 1440 + 46 * n5 / 105 - 1118711 * n6 / 3870720,
        17 * n3 / 480 - 37 * n4 / 840 - 209 * n5 / 4480 + 5569 * n6 / 90720,
        4397 * n4 / 161280 - 11 * n5 / 504 - 830251 * n6 / 7257600,
        4583 * n5 / 161280 - 108847 * n6 / 3991680,
        20648693 * n6 / 638668800,
    ])
    return float(e), float(big_a), alpha, beta


_E, _BIG_A, _ALPHA, _BETA = _krueger_constants()
_J2 = 2.0 * np.arange(1, 7, dtype=np.float64)  # (6,) 2j


def utm_zone(epsg: int) -> tuple[int, bool]:
    """(zone number, is_north) of a WGS 84 / UTM EPSG code (326zz north, 327zz south)."""
    if 32601 <= epsg <= 32660:
        return epsg - 32600, True
    if 32701 <= epsg <= 32760:
        return epsg - 32700, False
    raise ConfigError(f"EPSG:{epsg} is not a WGS 84 / UTM zone", expected="32601-32660 or 32701-32760",
                      fix="nuPlan maps use the city's UTM zone, e.g. 32611 for Las Vegas")


def _central_meridian_rad(zone: int) -> float:
    return np.deg2rad(-183.0 + 6.0 * zone)


def _conformal_tau(tau: np.ndarray) -> np.ndarray:
    sigma = np.sinh(_E * np.arctanh(_E * tau / np.sqrt(1.0 + tau**2)))
    return tau * np.sqrt(1.0 + sigma**2) - sigma * np.sqrt(1.0 + tau**2)


def lonlat_to_utm(lonlat: np.ndarray, epsg: int) -> np.ndarray:
    """Project WGS 84 lon/lat degrees into a UTM zone.

    Args:
        lonlat: (..., 2) longitude, latitude in degrees.
        epsg: the target UTM EPSG code (326zz / 327zz).
    Returns:
        (..., 2) easting, northing in metres.
    """
    zone, north = utm_zone(epsg)
    ll = np.asarray(lonlat, dtype=np.float64)
    lam = np.deg2rad(ll[..., 0]) - _central_meridian_rad(zone)
    lam = (lam + np.pi) % (2.0 * np.pi) - np.pi
    tau_p = _conformal_tau(np.tan(np.deg2rad(ll[..., 1])))
    xi_p = np.arctan2(tau_p, np.cos(lam))
    eta_p = np.arcsinh(np.sin(lam) / np.sqrt(tau_p**2 + np.cos(lam) ** 2))
    xi = xi_p + np.sum(_ALPHA * np.sin(_J2 * xi_p[..., None]) * np.cosh(_J2 * eta_p[..., None]), axis=-1)
    eta = eta_p + np.sum(_ALPHA * np.cos(_J2 * xi_p[..., None]) * np.sinh(_J2 * eta_p[..., None]), axis=-1)
    x = _UTM_K0 * _BIG_A * eta + _UTM_FALSE_EASTING_M
    y = _UTM_K0 * _BIG_A * xi + (0.0 if north else _UTM_FALSE_NORTHING_SOUTH_M)
    return np.stack([x, y], axis=-1)


def utm_to_lonlat(xy: np.ndarray, epsg: int) -> np.ndarray:
    """Inverse of `lonlat_to_utm`.

    Args:
        xy: (..., 2) easting, northing in metres of the UTM zone `epsg`.
    Returns:
        (..., 2) longitude, latitude in degrees.
    """
    zone, north = utm_zone(epsg)
    xy = np.asarray(xy, dtype=np.float64)
    eta = (xy[..., 0] - _UTM_FALSE_EASTING_M) / (_UTM_K0 * _BIG_A)
    xi = (xy[..., 1] - (0.0 if north else _UTM_FALSE_NORTHING_SOUTH_M)) / (_UTM_K0 * _BIG_A)
    xi_p = xi - np.sum(_BETA * np.sin(_J2 * xi[..., None]) * np.cosh(_J2 * eta[..., None]), axis=-1)
    eta_p = eta - np.sum(_BETA * np.cos(_J2 * xi[..., None]) * np.sinh(_J2 * eta[..., None]), axis=-1)
    tau_p = np.sin(xi_p) / np.sqrt(np.sinh(eta_p) ** 2 + np.cos(xi_p) ** 2)
    lam = np.arctan2(np.sinh(eta_p), np.cos(xi_p))
    tau = tau_p.copy()
    e2m = 1.0 - _E**2
    for _ in range(6):  # Newton on tau' (tau) = tau_p; converges to 1e-16 in 2-3 steps
        t_i = _conformal_tau(tau)
        tau = tau + (tau_p - t_i) / np.sqrt(1.0 + t_i**2) * (1.0 + e2m * tau**2) / (e2m * np.sqrt(1.0 + tau**2))
    lon = np.rad2deg(lam + _central_meridian_rad(zone))
    lat = np.rad2deg(np.arctan(tau))
    return np.stack([lon, lat], axis=-1)


def utm_wkt(epsg: int) -> str:
    """OGC WKT1 of "WGS 84 / UTM zone NN{N,S}" (as GDAL writes it into gpkg_spatial_ref_sys)."""
    zone, north = utm_zone(epsg)
    cm = -183 + 6 * zone
    fn = 0 if north else 10000000
    return (
        f'PROJCS["WGS 84 / UTM zone {zone}{"N" if north else "S"}",{_WGS84_GEOGCS},'
        'PROJECTION["Transverse_Mercator"],PARAMETER["latitude_of_origin",0],'
        f'PARAMETER["central_meridian",{cm}],PARAMETER["scale_factor",0.9996],'
        f'PARAMETER["false_easting",500000],PARAMETER["false_northing",{fn}],'
        'UNIT["metre",1,AUTHORITY["EPSG","9001"]],AXIS["Easting",EAST],AXIS["Northing",NORTH],'
        f'AUTHORITY["EPSG","{epsg}"]]'
    )


_WGS84_GEOGCS = (
    'GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563,AUTHORITY["EPSG","7030"]],'
    'AUTHORITY["EPSG","6326"]],PRIMEM["Greenwich",0,AUTHORITY["EPSG","8901"]],'
    'UNIT["degree",0.0174532925199433,AUTHORITY["EPSG","9122"]],AUTHORITY["EPSG","4326"]]'
)
_WGS84_WKT = _WGS84_GEOGCS[:-len(',AUTHORITY["EPSG","4326"]]')] + (
    ',AXIS["Latitude",NORTH],AXIS["Longitude",EAST],AUTHORITY["EPSG","4326"]]')


def parse_epsg(text: str | None) -> int | None:
    """The EPSG code of an "EPSG:32611" / "epsg:32611" style CRS string, else None."""
    if not text:
        return None
    m = re.fullmatch(r"\s*epsg\s*:\s*(\d+)\s*", str(text), flags=re.IGNORECASE)
    return int(m.group(1)) if m else None


# ---------------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------------
def _connect_ro(path: Path) -> sqlite3.Connection:
    if not path.is_file():
        raise MissingDataError(f"GeoPackage {path} does not exist", expected="a map.gpkg file",
                               fix="check the path (or NUPLAN_MAPS_ROOT / --maps-root)")
    try:
        con = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
        app_id = con.execute("PRAGMA application_id").fetchone()[0]
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    except sqlite3.DatabaseError as exc:
        raise DataFormatError(f"{path} is not a readable GeoPackage/SQLite file ({exc})",
                              expected="an OGC GeoPackage (SQLite) file",
                              fix="re-download or regenerate the map file") from exc
    if "gpkg_contents" not in tables or "gpkg_spatial_ref_sys" not in tables:
        con.close()
        raise DataFormatError(f"{path} is SQLite but not a GeoPackage (application_id {app_id:#x}, "
                              "no gpkg_contents/gpkg_spatial_ref_sys)",
                              expected="an OGC GeoPackage with gpkg_contents", fix="regenerate the map file")
    return con


def _list_layers(con: sqlite3.Connection) -> list[str]:
    registered = con.execute("SELECT table_name, data_type FROM gpkg_contents").fetchall()
    names = [n for n, t in registered if t in ("features", "attributes")]
    known = {n for n, _ in registered}
    for (n,) in con.execute("SELECT name FROM sqlite_master WHERE type='table' ORDER BY rowid"):
        low = n.lower()
        if n in known or low.startswith(("gpkg_", "sqlite_", "rtree_", "gpkgext_")):
            continue
        names.append(n)  # unregistered user table (GDAL lists these too)
    return names


def list_layers(path: str | Path) -> list[str]:
    """Names of the vector (features) and attribute tables of a GeoPackage, registered ones first."""
    path = Path(path)
    con = _connect_ro(path)
    try:
        return _list_layers(con)
    finally:
        con.close()


def _envelope_bytes(flags: int) -> int:
    return (0, 32, 48, 48, 64, 0, 0, 0)[(flags >> 1) & 0x07]


def decode_gpkg_blobs(blobs: Sequence[bytes | None]) -> np.ndarray:
    """GeoPackage geometry blobs -> shapely geometries.

    Args:
        blobs: (N,) GP header + WKB each, or None (NULL).
    Returns:
        (N,) object array of shapely geometries (None for NULL; empty geometries stay empty).
    """
    wkbs: list[bytes | None] = []
    for b in blobs:
        if b is None:
            wkbs.append(None)
            continue
        b = bytes(b)
        if b[:2] != b"GP":
            wkbs.append(b)  # plain WKB (Spatialite-free writers); shapely validates it below
            continue
        wkbs.append(b[8 + _envelope_bytes(b[3]):])
    return shapely.from_wkb(np.array(wkbs, dtype=object), on_invalid="raise")


def _srs_epsg(con: sqlite3.Connection, srs_id: int) -> int | None:
    row = con.execute("SELECT organization, organization_coordsys_id FROM gpkg_spatial_ref_sys WHERE srs_id=?",
                      (srs_id,)).fetchone()
    if row is None or srs_id in (0, -1):
        return None
    org, code = row
    return int(code) if str(org).upper() == "EPSG" else None


def _read_meta(con: sqlite3.Connection) -> dict[str, str]:
    tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    if "meta" not in tables:
        return {}
    return {str(k): ("" if v is None else str(v)) for k, v in con.execute('SELECT "key", "value" FROM "meta"')}


def read_meta(path: str | Path) -> dict[str, str]:
    """The key -> value rows of the `meta` attribute table ({} when the table is absent)."""
    path = Path(path)
    con = _connect_ro(path)
    try:
        return _read_meta(con)
    finally:
        con.close()


def _column_kind(decl: str) -> str:
    d = (decl or "").upper()
    if d in ("BOOLEAN", "BOOL"):
        return "bool"
    if "INT" in d:
        return "int"
    if any(t in d for t in ("REAL", "FLOA", "DOUB", "NUMERIC")):
        return "float"
    return "str"


def _column_array(values: list, kind: str) -> np.ndarray:
    has_null = any(v is None for v in values)
    if kind == "int":
        if has_null:
            return np.array([np.nan if v is None else v for v in values], dtype=np.float64)
        return np.array(values, dtype=np.int64).reshape(len(values))
    if kind == "float":
        return np.array([np.nan if v is None else v for v in values], dtype=np.float64).reshape(len(values))
    if kind == "bool":
        if has_null:
            return np.array([None if v is None else bool(v) for v in values], dtype=object)
        return np.array([bool(v) for v in values], dtype=bool).reshape(len(values))
    out = np.empty(len(values), dtype=object)
    out[:] = [None if v is None else (v if isinstance(v, str) else str(v)) for v in values]
    return out


def read_layer(path: str | Path, name: str) -> VectorLayer:
    """Read one table of a GeoPackage, geometry in the meta `projectedCoordSystem`.

    Args:
        path: the .gpkg file.
        name: table name, e.g. "lanes_polygons" or "meta".
    Returns:
        VectorLayer with (N,) arrays in fid order.
    Raises:
        MissingDataError if the file is absent; DataFormatError naming the file if it is not a
        GeoPackage, if the layer is missing, or if its CRS cannot be mapped to the projected CRS.
    """
    path = Path(path)
    con = _connect_ro(path)
    try:
        layers = _list_layers(con)
        if name not in layers:
            raise DataFormatError(f"layer {name!r} is missing from {path}", expected=f"one of {layers}",
                                  fix="regenerate the map with all nuPlan layers (cddrive synth) or check the file")
        geom_row = con.execute(
            "SELECT column_name, geometry_type_name, srs_id FROM gpkg_geometry_columns WHERE table_name=?",
            (name,)).fetchone()
        info = con.execute(f'PRAGMA table_info("{name}")').fetchall()  # (cid, name, type, notnull, dflt, pk)
        pk = [r[1] for r in info if r[5]]
        fid_col = pk[0] if len(pk) == 1 else "rowid"
        geom_col = geom_row[0] if geom_row else None
        attr = [(r[1], r[2]) for r in info if r[1] != fid_col and r[1] != geom_col]
        sel = [f'"{fid_col}"' if fid_col != "rowid" else "rowid"]
        if geom_col:
            sel.append(f'"{geom_col}"')
        sel += [f'"{c}"' for c, _ in attr]
        rows = con.execute(f'SELECT {", ".join(sel)} FROM "{name}" ORDER BY {sel[0]}').fetchall()
        cols = list(zip(*rows)) if rows else [()] * len(sel)
        fids = np.array(cols[0], dtype=np.int64).reshape(len(rows))
        geometries = None
        geometry_type = ""
        if geom_col:
            geometry_type = str(geom_row[1]).upper()
            try:
                geometries = decode_gpkg_blobs(cols[1])
            except Exception as exc:  # shapely.errors.GEOSException and struct errors
                raise DataFormatError(f"layer {name!r} of {path} holds an undecodable geometry ({exc})",
                                      expected="GeoPackage binary geometry (GP header + WKB)",
                                      fix="regenerate the map file") from exc
            geometries = _reproject(con, path, name, geometries, int(geom_row[2]))
        off = 2 if geom_col else 1
        columns = {c: _column_array(list(cols[off + i]), _column_kind(t)) for i, (c, t) in enumerate(attr)}
        return VectorLayer(name=name, geometry_type=geometry_type, fids=fids, geometries=geometries,
                           columns=columns)
    except sqlite3.DatabaseError as exc:
        raise DataFormatError(f"reading layer {name!r} of {path} failed ({exc})", expected="a valid GeoPackage",
                              fix="re-download or regenerate the map file") from exc
    finally:
        con.close()


def _reproject(con: sqlite3.Connection, path: Path, name: str, geoms: np.ndarray, srs_id: int) -> np.ndarray:
    stored = _srs_epsg(con, srs_id)
    target = parse_epsg(_read_meta(con).get("projectedCoordSystem"))
    if stored is None:
        raise DataFormatError(f"layer {name!r} of {path} uses srs_id {srs_id}, which has no EPSG definition",
                              expected="a real CRS (the city's UTM zone or EPSG:4326)",
                              fix="write the layer with the UTM srs (srs_id 0/-1 give inf/errors upstream too)")
    if target is None or target == stored:
        return geoms
    if stored == WGS84_EPSG:
        utm_zone(target)  # raises ConfigError for a non-UTM projectedCoordSystem
        return shapely.transform(geoms, lambda c: lonlat_to_utm(c, target))
    raise DataFormatError(f"layer {name!r} of {path} is stored in EPSG:{stored} but meta says EPSG:{target}",
                          expected="storage in the projected CRS or in EPSG:4326",
                          fix="rewrite the map with write_gpkg")


# ---------------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------------
def _sqlite_type_of(arr: np.ndarray) -> str:
    if arr.dtype == bool:
        return "BOOLEAN"
    if np.issubdtype(arr.dtype, np.integer):
        return "INTEGER"
    if np.issubdtype(arr.dtype, np.floating):
        return "REAL"
    vals = [v for v in arr.tolist() if v is not None]
    if vals and all(isinstance(v, bool) for v in vals):
        return "BOOLEAN"
    return "TEXT"


def _to_sql_values(arr: np.ndarray, sql_type: str, layer: str, col: str) -> list:
    kind = _column_kind(sql_type)
    if kind in ("int", "bool") and np.issubdtype(arr.dtype, np.floating):
        finite = np.isfinite(arr)
        if np.any(arr[finite] != np.round(arr[finite])):
            raise ConfigError(f"column {layer}.{col} ({sql_type}) holds non-integral floats",
                              expected="integers, NaN for NULL", fix="round the values or use a REAL column")
        return [int(v) if ok else None for v, ok in zip(arr.tolist(), finite.tolist())]
    if kind == "int":
        return [None if v is None else int(v) for v in arr.tolist()]
    if kind == "bool":
        return [None if v is None else int(bool(v)) for v in arr.tolist()]
    if kind == "float":
        return [None if (v is None or v != v) else float(v) for v in arr.tolist()]
    return [None if v is None else str(v) for v in arr.tolist()]


def encode_gpkg_blobs(geoms: np.ndarray, srs_id: int) -> list[bytes | None]:
    """Shapely geometries -> GeoPackage binary geometry blobs (GP header, XY envelope, ISO WKB).

    Args:
        geoms: (N,) object array of shapely geometries (None -> NULL).
        srs_id: the layer's srs_id written into each header.
    Returns:
        (N,) list of bytes or None.
    """
    geoms = np.asarray(geoms, dtype=object)
    wkb = shapely.to_wkb(geoms, byte_order=1, output_dimension=2)
    bounds = shapely.bounds(geoms)  # (N, 4) minx, miny, maxx, maxy (NaN for None/empty)
    empty = shapely.is_empty(geoms) | shapely.is_missing(geoms)
    env = bounds[:, [0, 2, 1, 3]]  # (N, 4) minx, maxx, miny, maxy
    head_env = struct.pack("<2sBBi", b"GP", 0, 0x03, srs_id)
    head_empty = struct.pack("<2sBBi", b"GP", 0, 0x11, srs_id)
    out: list[bytes | None] = []
    env_bytes = np.ascontiguousarray(env, dtype="<f8")
    for i, w in enumerate(wkb.tolist()):
        if w is None:
            out.append(None)
        elif empty[i]:
            out.append(head_empty + w)
        else:
            out.append(head_env + env_bytes[i].tobytes() + w)
    return out


def _layer_schema(layer: VectorLayer) -> tuple[str, list[tuple[str, str]]]:
    gtype = layer.geometry_type.upper() if layer.geometry_type else ""
    schema = LAYER_SCHEMAS.get(layer.name)
    cols: list[tuple[str, str]] = []
    if schema is not None:
        if schema[0] and gtype and gtype != schema[0]:
            log.warning("layer %s written as %s (nuPlan uses %s)", layer.name, gtype, schema[0])
        gtype = gtype or schema[0]
        cols = list(schema[1])
    seen = {c for c, _ in cols}
    for c, arr in layer.columns.items():
        if c not in seen:
            cols.append((c, _sqlite_type_of(np.asarray(arr))))
    if gtype and gtype not in _GEOMETRY_TYPES:
        raise ConfigError(f"layer {layer.name}: unknown geometry type {gtype!r}", expected=str(_GEOMETRY_TYPES))
    return gtype, cols


def _check_layer(layer: VectorLayer) -> None:
    n = len(layer.fids)
    if layer.geometries is not None and len(layer.geometries) != n:
        raise ConfigError(f"layer {layer.name}: {len(layer.geometries)} geometries for {n} fids",
                          expected="one geometry per fid")
    for c, arr in layer.columns.items():
        if len(arr) != n:
            raise ConfigError(f"layer {layer.name}: column {c} has {len(arr)} values for {n} fids",
                              expected="one value per fid")
    if len(np.unique(layer.fids)) != n:
        raise ConfigError(f"layer {layer.name}: duplicate fids", expected="unique integer fids")


def write_gpkg(path: str | Path, layers: Mapping[str, VectorLayer], *, epsg: int,
               meta: Mapping[str, str] | None = None, storage_epsg: int | None = None) -> Path:
    """Write vector/attribute layers as a GeoPackage that GDAL and nuplan-devkit open (atomically).

    Args:
        path: target .gpkg (replaced atomically).
        layers: name -> VectorLayer; geometries in the projected frame `epsg`. Known nuPlan layers get
            their full `LAYER_SCHEMAS` column list (absent columns are NULL), extra columns are appended.
            A "meta" VectorLayer (as read) is written as it is, with `meta` overrides applied.
        epsg: the projected CRS (the city's UTM zone); written as meta `projectedCoordSystem`.
        meta: extra/overriding meta rows (key -> value). `projectedCoordSystem` = "EPSG:<epsg>" and
            `geographicCoordSystem` = "EPSG:4326" are added when absent.
        storage_epsg: CRS the geometries are stored in: `epsg` (default, exact) or 4326 (lon/lat, as the
            real nuPlan files reportedly are; the reader projects back).
    Returns:
        The path written.
    """
    path = Path(path)
    utm_zone(epsg)
    storage = epsg if storage_epsg is None else int(storage_epsg)
    if storage not in (epsg, WGS84_EPSG):
        raise ConfigError(f"storage_epsg {storage}", expected=f"{epsg} or 4326")
    meta_rows: dict[str, str] = {}
    meta_fids: list[int] | None = None
    if "meta" in layers:
        ml = layers["meta"]
        meta_rows = {str(k): ("" if v is None else str(v))
                     for k, v in zip(ml.columns["key"].tolist(), ml.columns["value"].tolist())}
        meta_fids = [int(f) for f in ml.fids]
    meta_rows.setdefault("projectedCoordSystem", f"EPSG:{epsg}")
    meta_rows.setdefault("geographicCoordSystem", f"EPSG:{WGS84_EPSG}")
    meta_rows.update({str(k): str(v) for k, v in (meta or {}).items()})
    if parse_epsg(meta_rows["projectedCoordSystem"]) != epsg:
        raise ConfigError(f"meta projectedCoordSystem {meta_rows['projectedCoordSystem']!r} != EPSG:{epsg}",
                          expected="the same projected CRS", fix="pass a consistent epsg")
    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"
    with atomic_path(path) as tmp:
        tmp.unlink()
        con = sqlite3.connect(tmp)
        try:
            _write_all(con, layers, epsg, storage, meta_rows, meta_fids, now)
            con.commit()
        finally:
            con.close()
    return path


def _write_all(con: sqlite3.Connection, layers: Mapping[str, VectorLayer], epsg: int, storage: int,
               meta_rows: dict[str, str], meta_fids: list[int] | None, now: str) -> None:
    con.execute(f"PRAGMA application_id = {GPKG_APPLICATION_ID}")
    con.execute(f"PRAGMA user_version = {GPKG_USER_VERSION}")
    con.execute("CREATE TABLE gpkg_spatial_ref_sys (srs_name TEXT NOT NULL, srs_id INTEGER NOT NULL PRIMARY KEY, "
                "organization TEXT NOT NULL, organization_coordsys_id INTEGER NOT NULL, definition TEXT NOT NULL, "
                "description TEXT)")
    zone, north = utm_zone(epsg)
    utm_name = f"WGS 84 / UTM zone {zone}{'N' if north else 'S'}"
    con.executemany("INSERT INTO gpkg_spatial_ref_sys VALUES (?,?,?,?,?,?)", [
        ("Undefined cartesian SRS", -1, "NONE", -1, "undefined", "undefined cartesian coordinate reference system"),
        ("Undefined geographic SRS", 0, "NONE", 0, "undefined", "undefined geographic coordinate reference system"),
        ("WGS 84 geodetic", WGS84_EPSG, "EPSG", WGS84_EPSG, _WGS84_WKT, "longitude/latitude coordinates in decimal degrees"),
        (utm_name, epsg, "EPSG", epsg, utm_wkt(epsg), utm_name),
    ])
    con.execute("CREATE TABLE gpkg_contents (table_name TEXT NOT NULL PRIMARY KEY, data_type TEXT NOT NULL, "
                "identifier TEXT UNIQUE, description TEXT DEFAULT '', last_change DATETIME NOT NULL DEFAULT "
                "(strftime('%Y-%m-%dT%H:%M:%fZ','now')), min_x DOUBLE, min_y DOUBLE, max_x DOUBLE, max_y DOUBLE, "
                "srs_id INTEGER, CONSTRAINT fk_gc_r_srs_id FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys(srs_id))")
    con.execute("CREATE TABLE gpkg_geometry_columns (table_name TEXT NOT NULL, column_name TEXT NOT NULL, "
                "geometry_type_name TEXT NOT NULL, srs_id INTEGER NOT NULL, z TINYINT NOT NULL, m TINYINT NOT NULL, "
                "CONSTRAINT pk_geom_cols PRIMARY KEY (table_name, column_name), "
                "CONSTRAINT fk_gc_tn FOREIGN KEY (table_name) REFERENCES gpkg_contents(table_name), "
                "CONSTRAINT fk_gc_srs FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys (srs_id))")
    # meta attribute table
    con.execute('CREATE TABLE "meta" ("fid" INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, "key" TEXT, "value" TEXT)')
    items = list(meta_rows.items())
    fids = meta_fids if meta_fids is not None and len(meta_fids) == len(items) else list(range(1, len(items) + 1))
    con.executemany('INSERT INTO "meta" VALUES (?,?,?)', [(f, k, v) for f, (k, v) in zip(fids, items)])
    con.execute("INSERT INTO gpkg_contents (table_name, data_type, identifier, last_change) VALUES (?,?,?,?)",
                ("meta", "attributes", "meta", now))
    for name, layer in layers.items():
        if name == "meta":
            continue
        if layer.name != name:
            raise ConfigError(f"layer key {name!r} != VectorLayer.name {layer.name!r}", expected="the same name")
        _check_layer(layer)
        _write_layer(con, layer, epsg, storage, now)


def _write_layer(con: sqlite3.Connection, layer: VectorLayer, epsg: int, storage: int, now: str) -> None:
    gtype, cols = _layer_schema(layer)
    name = layer.name
    n = len(layer.fids)
    decl = ['"fid" INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL']
    if gtype:
        decl.append(f'"geom" {gtype}')
    decl += [f'"{c}" {t}' for c, t in cols]
    con.execute(f'CREATE TABLE "{name}" ({", ".join(decl)})')
    values: list[list] = [[int(f) for f in layer.fids]]
    bounds: tuple = (None, None, None, None)
    if gtype:
        geoms = layer.geometries if layer.geometries is not None else np.full(n, None, dtype=object)
        geoms = np.asarray(geoms, dtype=object)
        if storage != epsg:
            geoms = shapely.transform(geoms, lambda c: utm_to_lonlat(c, epsg))
        values.append(encode_gpkg_blobs(geoms, storage))
        if n and not np.all(shapely.is_empty(geoms) | shapely.is_missing(geoms)):
            b = shapely.total_bounds(geoms)
            bounds = tuple(float(v) for v in b)
    for c, t in cols:
        if c in layer.columns:
            values.append(_to_sql_values(np.asarray(layer.columns[c]), t, name, c))
        else:
            values.append([None] * n)
    ph = ",".join("?" * len(values))
    con.executemany(f'INSERT INTO "{name}" VALUES ({ph})', list(zip(*values)))
    con.execute("INSERT INTO gpkg_contents (table_name, data_type, identifier, last_change, min_x, min_y, max_x, "
                "max_y, srs_id) VALUES (?,?,?,?,?,?,?,?,?)",
                (name, "features" if gtype else "attributes", name, now, *bounds, storage if gtype else None))
    if gtype:
        con.execute("INSERT INTO gpkg_geometry_columns VALUES (?,?,?,?,0,0)", (name, "geom", gtype, storage))
