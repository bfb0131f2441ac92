"""nuPlan map API as NAVSIM uses it: map root, lazy per-process map loading, lane graph and proximal queries.

Reproduces the semantics of nuplan-devkit v1.2 `nuplan/common/maps/nuplan_map/` (`NuPlanMap`, `NuPlanLane`,
`NuPlanLaneConnector`, `NuPlanRoadBlock`, `NuPlanRoadBlockConnector`, `utils.get_all_rows_with_value`,
`compute_linestring_heading`) and `GPKGMapsDB`'s file layout (`shared/spec/nuplan-formats.md` sections 1-6),
restated over numpy arrays instead of GeoDataFrames:

- object ids are the string form of the GPKG integer `fid`; every list (interior edges, incoming/outgoing
  edges, proximal objects) is in table (fid) order, as the devkit's row filters return it;
- `proximal` = `get_proximal_map_objects`: objects of a table whose geometry *intersects* the axis-aligned
  square [x - r, x + r] x [y - r, y + r]; for LANE_CONNECTOR that is the `lane_connectors` layer geometry (the
  baseline LINESTRING), as in the devkit;
- `objects_containing` = `get_all_map_objects`: geometry *contains* the point; for LANE_CONNECTOR the polygon
  table `gen_lane_connectors_scaled_width_polygons` is queried and its `lane_connector_fid` returned;
- `discrete_path` = the baseline vertices with headings of successive vertices (the last copies the previous);
- `adjacent_edges` = lanes of the same roadblock whose `lane_index` is one less (left) / one more (right).

Coordinates: the city's UTM zone (metres), the global frame of the logs. Maps load lazily: `load_map` is cached
once per process (functools.lru_cache) and a layer is read from disk the first time it is used.
"""
from __future__ import annotations

import json
import logging
import math
import os
import threading
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import shapely

from pipelines.core.atomic import atomic_path, write_json_atomic
from pipelines.core.errors import ConfigError, DataFormatError, MissingMapError
from pipelines.scenes import gpkg
from pipelines.scenes.gpkg import LAYER_SCHEMAS, VectorLayer

log = logging.getLogger(__name__)

MAP_VERSION = "nuplan-maps-v1.0"
MAPS_ROOT_ENV = "NUPLAN_MAPS_ROOT"
CITY_EPSG: dict[str, int] = {
    "us-nv-las-vegas-strip": 32611,
    "us-pa-pittsburgh-hazelwood": 32617,
    "us-ma-boston": 32619,
    "sg-one-north": 32648,
}
CITY_MAP_VERSIONS: dict[str, str] = {
    "us-nv-las-vegas-strip": "9.15.1915",
    "us-pa-pittsburgh-hazelwood": "9.17.1937",
    "us-ma-boston": "9.12.1817",
    "sg-one-north": "9.17.1964",
}
LOCATIONS: tuple[str, ...] = tuple(CITY_EPSG)

# Table names (the GPKG layer names).
LANES = "lanes_polygons"
ROADBLOCKS = "lane_groups_polygons"
LANE_CONNECTORS = "lane_connectors"
LANE_CONNECTOR_POLYGONS = "gen_lane_connectors_scaled_width_polygons"
ROADBLOCK_CONNECTORS = "lane_group_connectors"
BASELINE_PATHS = "baseline_paths"
BOUNDARIES = "boundaries"
INTERSECTIONS = "intersections"
STOP_LINES = "stop_polygons"
CROSSWALKS = "crosswalks"
WALKWAYS = "walkways"
CARPARK_AREAS = "carpark_areas"
GENERIC_DRIVABLE_AREAS = "generic_drivable_areas"
ROAD_SEGMENTS = "road_segments"
TRAFFIC_LIGHTS = "traffic_lights"
DRIVABLE_AREA = "drivable_area"  # composite, not a table

# nuPlan SemanticMapLayer name -> GPKG table (NuPlanMap._vector_layer_mapping).
SEMANTIC_LAYER_TABLES: dict[str, str] = {
    "LANE": LANES,
    "ROADBLOCK": ROADBLOCKS,
    "INTERSECTION": INTERSECTIONS,
    "STOP_LINE": STOP_LINES,
    "CROSSWALK": CROSSWALKS,
    "DRIVABLE_AREA": DRIVABLE_AREA,
    "LANE_CONNECTOR": LANE_CONNECTORS,
    "ROADBLOCK_CONNECTOR": ROADBLOCK_CONNECTORS,
    "BASELINE_PATHS": BASELINE_PATHS,
    "BOUNDARIES": BOUNDARIES,
    "WALKWAYS": WALKWAYS,
    "CARPARK_AREA": CARPARK_AREAS,
}
# Layers with map-object getters (the only ones get_proximal_map_objects accepts).
MAP_OBJECT_LAYERS: tuple[str, ...] = ("LANE", "LANE_CONNECTOR", "ROADBLOCK", "ROADBLOCK_CONNECTOR", "STOP_LINE",
                                      "CROSSWALK", "INTERSECTION", "WALKWAYS", "CARPARK_AREA")
# DRIVABLE_AREA (vector) = these tables concatenated (NuPlanMap._initialize_drivable_area).
DRIVABLE_AREA_TABLES: tuple[str, ...] = (ROAD_SEGMENTS, INTERSECTIONS, GENERIC_DRIVABLE_AREAS, CARPARK_AREAS)
# nuPlan StopLineType codes (stop_polygons.stop_polygon_type_fid).
STOP_LINE_TYPES: dict[int, str] = {0: "PED_CROSSING", 1: "STOP_SIGN", 2: "TRAFFIC_LIGHT", 3: "TURN_STOP",
                                   4: "YIELD", 5: "UNKNOWN"}


def table_name(layer: str) -> str:
    """A GPKG table name, accepting a nuPlan SemanticMapLayer name ("LANE") or a table name."""
    return SEMANTIC_LAYER_TABLES.get(layer, layer)


def _check_location(location: str) -> None:
    if location not in CITY_EPSG:
        raise ConfigError(f"unknown map location {location!r}", expected=f"one of {list(LOCATIONS)}",
                          fix="use a nuPlan city name (NAVSIM accepts exactly these four)")


def _id_str(value) -> str | None:
    """str of an integer id held as int / integral float; None for NULL/NaN."""
    if value is None:
        return None
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(value):
            return None
        return str(int(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    return str(value)


# ---------------------------------------------------------------------------------------------------
# Tables and map objects
# ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class MapTable:
    """One map layer with string ids, an id index, grouped-column indices and a lazy STRtree.

    Attributes:
        name: table name.
        geometry_type: "POLYGON" | "LINESTRING" | "POINT" | "".
        fids: (N,) str object ids (str of the GPKG fid), table order.
        fid_ints: (N,) int64 GPKG fids.
        geometries: (N,) object shapely geometries (UTM); None for attribute tables.
        columns: name -> (N,) array (see `gpkg.VectorLayer`).
    """

    name: str
    geometry_type: str
    fids: np.ndarray
    fid_ints: np.ndarray
    geometries: np.ndarray | None
    columns: dict[str, np.ndarray]
    _groups: dict = field(default_factory=dict, repr=False)

    @classmethod
    def from_layer(cls, layer: VectorLayer) -> "MapTable":
        fids = np.array([str(int(f)) for f in layer.fids], dtype=object).reshape(len(layer.fids))
        return cls(name=layer.name, geometry_type=layer.geometry_type, fids=fids,
                   fid_ints=np.asarray(layer.fids, dtype=np.int64), geometries=layer.geometries,
                   columns=layer.columns)

    def __len__(self) -> int:
        return int(len(self.fids))

    @cached_property
    def index(self) -> dict[str, int]:
        """fid str -> row."""
        return {f: i for i, f in enumerate(self.fids.tolist())}

    @cached_property
    def tree(self) -> shapely.STRtree:
        """STRtree over `geometries` (built on first use)."""
        geoms = self.geometries if self.geometries is not None else np.empty(0, dtype=object)
        return shapely.STRtree(geoms)

    def column(self, name: str) -> np.ndarray:
        try:
            return self.columns[name]
        except KeyError:
            raise DataFormatError(f"map layer {self.name!r} has no column {name!r}",
                                  expected=f"columns {list(self.columns)} to include {name!r}",
                                  fix="regenerate the map with the full nuPlan schema") from None

    def rows_where(self, column: str, value) -> np.ndarray:
        """Rows (ascending, i.e. table order) whose integer `column` equals int(value).

        Mirrors the devkit's `get_all_rows_with_value` (NULL/NaN never matches).
        Returns:
            (M,) int64 row indices.
        """
        groups = self._groups.get(column)
        if groups is None:
            col = self.column(column)
            if col.dtype == object:
                keys_list = [_id_str(v) for v in col.tolist()]
                ok = np.array([k is not None and k.lstrip("-").isdigit() for k in keys_list], dtype=bool)
                keys = np.array([int(k) if o else 0 for k, o in zip(keys_list, ok)], dtype=np.int64)
            elif np.issubdtype(col.dtype, np.floating):
                ok = np.isfinite(col)
                keys = np.where(ok, col, 0).astype(np.int64)
            else:
                ok = np.ones(len(col), dtype=bool)
                keys = col.astype(np.int64)
            rows = np.flatnonzero(ok)
            order = np.argsort(keys[rows], kind="stable")
            rows, k = rows[order], keys[rows][order]
            uniq, starts = np.unique(k, return_index=True)
            groups = dict(zip(uniq.tolist(), np.split(rows, starts[1:]) if len(rows) else []))
            self._groups[column] = groups
        try:
            key = int(value)
        except (TypeError, ValueError):
            return np.empty(0, dtype=np.int64)
        return groups.get(key, np.empty(0, dtype=np.int64))


def discrete_path(line: shapely.LineString) -> np.ndarray:
    """nuPlan's `discrete_path`: the polyline vertices with headings towards the next vertex.

    Args:
        line: LineString in driving direction, length > 0.
    Returns:
        (N, 3) x, y, heading (rad); the last heading copies the previous one.
    """
    xy = shapely.get_coordinates(line)  # (N, 2)
    d = np.diff(xy, axis=0)  # (N-1, 2)
    heading = np.arctan2(d[:, 1], d[:, 0])
    heading = np.append(heading, heading[-1])  # (N,)
    return np.column_stack([xy, heading])


@dataclass(frozen=True, eq=False)
class Lane:
    """A lane (nuPlan NuPlanLane). Ids are str fids; lists are in table order."""

    id: str
    roadblock_id: str | None
    lane_index: int
    speed_limit_mps: float | None
    polygon: shapely.Polygon
    baseline: shapely.LineString
    discrete_path: np.ndarray  # (N, 3) x, y, heading
    left_boundary: shapely.LineString | None
    right_boundary: shapely.LineString | None
    incoming_ids: tuple[str, ...]  # lane connectors entering this lane
    outgoing_ids: tuple[str, ...]  # lane connectors leaving this lane
    left_neighbor_id: str | None
    right_neighbor_id: str | None

    @property
    def length_m(self) -> float:
        return float(self.baseline.length)


@dataclass(frozen=True, eq=False)
class LaneConnector:
    """A lane connector (nuPlan NuPlanLaneConnector)."""

    id: str
    roadblock_connector_id: str | None
    speed_limit_mps: float | None
    polygon: shapely.Polygon
    baseline: shapely.LineString
    discrete_path: np.ndarray  # (N, 3)
    left_boundary: shapely.LineString | None
    right_boundary: shapely.LineString | None
    incoming_ids: tuple[str, ...]  # (exit lane,) = the lane it comes from
    outgoing_ids: tuple[str, ...]  # (entry lane,) = the lane it goes into
    stop_line_ids: tuple[str, ...]
    has_traffic_light: bool

    @property
    def length_m(self) -> float:
        return float(self.baseline.length)


@dataclass(frozen=True, eq=False)
class Roadblock:
    """A roadblock = lane group (nuPlan NuPlanRoadBlock)."""

    id: str
    polygon: shapely.Polygon
    interior_ids: tuple[str, ...]  # lanes
    incoming_ids: tuple[str, ...]  # roadblock connectors ending here
    outgoing_ids: tuple[str, ...]  # roadblock connectors starting here


@dataclass(frozen=True, eq=False)
class RoadblockConnector:
    """A roadblock connector = lane group connector (nuPlan NuPlanRoadBlockConnector)."""

    id: str
    polygon: shapely.Polygon
    interior_ids: tuple[str, ...]  # lane connectors
    incoming_ids: tuple[str, ...]  # (from roadblock,)
    outgoing_ids: tuple[str, ...]  # (to roadblock,)
    intersection_id: str | None


@dataclass(frozen=True, eq=False)
class StopLine:
    """A stop polygon (nuPlan NuPlanStopLine)."""

    id: str
    polygon: shapely.Polygon
    stop_line_type: str  # STOP_LINE_TYPES value


class UnknownMapObjectError(DataFormatError, KeyError):
    """A map object id is not in its layer."""

    def __str__(self) -> str:  # KeyError would quote the message
        return Exception.__str__(self)


class NuPlanMap:
    """One city's map (a map.gpkg), read lazily. Obtain it through `load_map` (cached per process).

    Attributes:
        location: city name; epsg: its UTM zone; path: the map.gpkg.
    """

    def __init__(self, path: str | Path, location: str, *, epsg: int | None = None,
                 maps_root: str | Path | None = None, map_version: str | None = None):
        self.path = Path(path)
        self.location = location
        self._reduce_args = (str(maps_root), location, map_version) if maps_root is not None else None
        meta = gpkg.read_meta(self.path)
        meta_epsg = gpkg.parse_epsg(meta.get("projectedCoordSystem"))
        self.epsg = int(epsg or meta_epsg or CITY_EPSG.get(location, 0))
        if meta_epsg is None:
            log.warning("%s has no meta projectedCoordSystem; assuming EPSG:%s", self.path, self.epsg)
        self._tables: dict[str, MapTable] = {}
        self._objects: dict[str, dict[str, object]] = {}
        self._lock = threading.RLock()

    def __repr__(self) -> str:
        return f"NuPlanMap({self.location!r}, {str(self.path)!r})"

    def __reduce__(self):
        if self._reduce_args is not None:
            return (load_map, self._reduce_args)
        return (NuPlanMap, (str(self.path), self.location))

    # -- layers -----------------------------------------------------------------------------------
    def layer(self, name: str) -> MapTable:
        """The table `name` (GPKG name or SemanticMapLayer name), read on first use and cached."""
        name = table_name(name)
        table = self._tables.get(name)
        if table is None:
            with self._lock:
                table = self._tables.get(name)
                if table is None:
                    table = MapTable.from_layer(gpkg.read_layer(self.path, name))
                    self._tables[name] = table
        return table

    def has_layer(self, name: str) -> bool:
        return table_name(name) in self._tables or table_name(name) in gpkg.list_layers(self.path)

    # -- spatial queries ----------------------------------------------------------------------------
    def proximal(self, layers: Sequence[str], x: float, y: float, radius: float) -> dict[str, np.ndarray]:
        """nuPlan `get_proximal_map_objects`: ids whose geometry intersects the square [x±r] x [y±r].

        Args:
            layers: table names (or SemanticMapLayer names); keys of the result as given.
            x, y: centre in the global (UTM) frame, metres. radius: half-size of the square, metres.
        Returns:
            layer -> (M,) str fid array in table order.
        """
        patch = shapely.box(x - radius, y - radius, x + radius, y + radius)
        out: dict[str, np.ndarray] = {}
        for name in layers:
            table = self.layer(name)
            if table.geometries is None or len(table) == 0:
                out[name] = np.empty(0, dtype=object)
                continue
            rows = np.sort(table.tree.query(patch, predicate="intersects"))
            out[name] = table.fids[rows]
        return out

    def objects_containing(self, layer: str, x: float, y: float) -> np.ndarray:
        """nuPlan `get_all_map_objects`: ids whose geometry contains the point (x, y).

        For LANE_CONNECTOR (`lane_connectors`) the connector polygons are tested, as in the devkit.
        Returns:
            (M,) str fid array in table order.
        """
        name = table_name(layer)
        point = shapely.Point(x, y)
        if name == LANE_CONNECTORS:
            table = self.layer(LANE_CONNECTOR_POLYGONS)
            rows = np.sort(table.tree.query(point, predicate="within")) if len(table) else np.empty(0, int)
            return np.array([_id_str(v) for v in table.column("lane_connector_fid")[rows].tolist()],
                            dtype=object).reshape(len(rows))
        if name == DRIVABLE_AREA:
            parts = [self.objects_containing(t, x, y) for t in DRIVABLE_AREA_TABLES]
            return np.concatenate(parts) if parts else np.empty(0, dtype=object)
        table = self.layer(name)
        if table.geometries is None or len(table) == 0:
            return np.empty(0, dtype=object)
        rows = np.sort(table.tree.query(point, predicate="within"))
        return table.fids[rows]

    def is_in_layer(self, layer: str, x: float, y: float) -> bool:
        """nuPlan `is_in_layer`: the point is inside some geometry of the layer.

        As in the devkit, LANE_CONNECTOR tests the `lane_connectors` (LINESTRING) geometry, TURN_STOP the stop
        polygons of type 3, and DRIVABLE_AREA the union of `DRIVABLE_AREA_TABLES`.
        """
        name = table_name(layer)
        point = shapely.Point(x, y)
        if name == "TURN_STOP":
            table = self.layer(STOP_LINES)
            rows = table.tree.query(point, predicate="within")
            return bool(np.any(table.column("stop_polygon_type_fid")[rows] == 3))
        if name == DRIVABLE_AREA:
            return any(self.is_in_layer(t, x, y) for t in DRIVABLE_AREA_TABLES)
        table = self.layer(name)
        return len(table) > 0 and table.geometries is not None and \
            len(table.tree.query(point, predicate="within")) > 0

    def nearest(self, layer: str, x: float, y: float) -> tuple[str | None, float | None]:
        """nuPlan `get_distance_to_nearest_map_object`: (id, distance in m) of the nearest geometry."""
        table = self.layer(layer)
        if table.geometries is None or len(table) == 0:
            return None, None
        d = shapely.distance(table.geometries, shapely.Point(x, y))  # (N,)
        i = int(np.nanargmin(d))
        return str(table.fids[i]), float(d[i])

    # -- map objects --------------------------------------------------------------------------------
    def _cached(self, kind: str, fid: str, build):
        cache = self._objects.setdefault(kind, {})
        obj = cache.get(fid)
        if obj is None:
            obj = build(fid)
            cache[fid] = obj
        return obj

    def _row(self, table: MapTable, fid: str, what: str) -> int:
        row = table.index.get(fid)
        if row is None:
            raise UnknownMapObjectError(f"{what} {fid!r} is not in layer {table.name!r} of {self.path}",
                                        expected=f"an id among the {len(table)} fids of {table.name}",
                                        fix="check the id (route roadblock ids may be roadblock connectors)")
        return row

    def _unique_row(self, table: MapTable, column: str, fid: str, what: str) -> int:
        rows = table.rows_where(column, fid)
        if len(rows) != 1:
            raise DataFormatError(f"{len(rows)} rows of {table.name}.{column} == {fid} in {self.path} ({what})",
                                  expected="exactly one row", fix="every lane/connector needs exactly one such row")
        return int(rows[0])

    def _boundary(self, value) -> shapely.LineString | None:
        fid = _id_str(value)
        if fid is None:
            return None
        table = self.layer(BOUNDARIES)
        row = table.index.get(fid)
        return None if row is None else table.geometries[row]

    def _baseline(self, column: str, fid: str) -> tuple[shapely.LineString, np.ndarray]:
        table = self.layer(BASELINE_PATHS)
        line = table.geometries[self._unique_row(table, column, fid, f"baseline of {fid}")]
        if line is None or not line.length > 0.0:
            raise DataFormatError(f"baseline of {fid} in {self.path} has zero length",
                                  expected="a LineString with length > 0", fix="regenerate the map")
        return line, discrete_path(line)

    @staticmethod
    def _speed(value) -> float | None:
        if value is None:
            return None
        v = float(value)
        return v if math.isfinite(v) else None

    def lane(self, fid) -> Lane:
        """The lane `fid` (str or int). Raises UnknownMapObjectError if absent."""
        return self._cached("lane", str(fid), self._build_lane)

    def _build_lane(self, fid: str) -> Lane:
        lanes = self.layer(LANES)
        row = self._row(lanes, fid, "lane")
        if "lane_fid" in lanes.columns and len(lanes.rows_where("lane_fid", fid)) == 0:
            raise UnknownMapObjectError(f"lane {fid!r} of {self.path} has lane_fid != fid",
                                        expected="lanes_polygons.lane_fid == fid (the devkit returns None)",
                                        fix="regenerate the map")
        cols = lanes.columns
        connectors = self.layer(LANE_CONNECTORS)
        baseline, path = self._baseline("lane_fid", fid)
        lane_index = int(cols["lane_index"][row])
        roadblock = _id_str(cols["lane_group_fid"][row])
        left = right = None
        if roadblock is not None:
            siblings = lanes.rows_where("lane_group_fid", roadblock)
            idx = lanes.column("lane_index")[siblings]
            lrows, rrows = siblings[idx == lane_index - 1], siblings[idx == lane_index + 1]
            left = str(lanes.fids[lrows[0]]) if len(lrows) else None
            right = str(lanes.fids[rrows[0]]) if len(rrows) else None
        return Lane(
            id=fid, roadblock_id=roadblock, lane_index=lane_index,
            speed_limit_mps=self._speed(cols["speed_limit_mps"][row]),
            polygon=lanes.geometries[row], baseline=baseline, discrete_path=path,
            left_boundary=self._boundary(cols.get("left_boundary_fid", [None] * len(lanes))[row]),
            right_boundary=self._boundary(cols.get("right_boundary_fid", [None] * len(lanes))[row]),
            incoming_ids=tuple(connectors.fids[connectors.rows_where("entry_lane_fid", fid)].tolist()),
            outgoing_ids=tuple(connectors.fids[connectors.rows_where("exit_lane_fid", fid)].tolist()),
            left_neighbor_id=left, right_neighbor_id=right,
        )

    def lane_connector(self, fid) -> LaneConnector:
        """The lane connector `fid`. Raises UnknownMapObjectError if absent."""
        return self._cached("lane_connector", str(fid), self._build_lane_connector)

    def _build_lane_connector(self, fid: str) -> LaneConnector:
        table = self.layer(LANE_CONNECTORS)
        row = self._row(table, fid, "lane connector")
        cols = table.columns
        polys = self.layer(LANE_CONNECTOR_POLYGONS)
        prow = self._unique_row(polys, "lane_connector_fid", fid, f"polygon of connector {fid}")
        baseline, path = self._baseline("lane_connector_fid", fid)
        stop_text = cols["traffic_light_stop_line_fids"][row]
        stop_ids = self._connector_stop_lines(stop_text, baseline)
        exit_lane, entry_lane = _id_str(cols["exit_lane_fid"][row]), _id_str(cols["entry_lane_fid"][row])
        return LaneConnector(
            id=fid, roadblock_connector_id=_id_str(cols["lane_group_connector_fid"][row]),
            speed_limit_mps=self._speed(cols["speed_limit_mps"][row]),
            polygon=polys.geometries[prow], baseline=baseline, discrete_path=path,
            left_boundary=self._boundary(polys.column("left_boundary_fid")[prow]),
            right_boundary=self._boundary(polys.column("right_boundary_fid")[prow]),
            incoming_ids=() if exit_lane is None else (exit_lane,),
            outgoing_ids=() if entry_lane is None else (entry_lane,),
            stop_line_ids=stop_ids, has_traffic_light=bool(stop_text),
        )

    def _connector_stop_lines(self, text: str | None, baseline: shapely.LineString) -> tuple[str, ...]:
        """NuPlanLaneConnector.stop_lines: listed stop polygons crossing the baseline, else the nearest to its start."""
        if not text:
            return ()
        ids = [s for s in str(text).replace(" ", "").split(",") if s]
        if not ids:
            return ()
        table = self.layer(STOP_LINES)
        polys = [table.geometries[self._row(table, s, "stop line")] for s in ids]
        crossing = tuple(s for s, p in zip(ids, polys) if p.intersects(baseline))
        if crossing:
            return crossing
        start = shapely.Point(shapely.get_coordinates(baseline)[0])
        return (ids[int(np.argmin([start.distance(p) for p in polys]))],)

    def roadblock(self, fid) -> Roadblock:
        """The roadblock (lane group) `fid`. Raises UnknownMapObjectError if absent."""
        return self._cached("roadblock", str(fid), self._build_roadblock)

    def _build_roadblock(self, fid: str) -> Roadblock:
        table = self.layer(ROADBLOCKS)
        row = self._row(table, fid, "roadblock")
        lanes, rbc = self.layer(LANES), self.layer(ROADBLOCK_CONNECTORS)
        return Roadblock(
            id=fid, polygon=table.geometries[row],
            interior_ids=tuple(lanes.fids[lanes.rows_where("lane_group_fid", fid)].tolist()),
            incoming_ids=tuple(rbc.fids[rbc.rows_where("to_lane_group_fid", fid)].tolist()),
            outgoing_ids=tuple(rbc.fids[rbc.rows_where("from_lane_group_fid", fid)].tolist()),
        )

    def roadblock_connector(self, fid) -> RoadblockConnector:
        """The roadblock connector (lane group connector) `fid`. Raises UnknownMapObjectError if absent."""
        return self._cached("roadblock_connector", str(fid), self._build_roadblock_connector)

    def _build_roadblock_connector(self, fid: str) -> RoadblockConnector:
        table = self.layer(ROADBLOCK_CONNECTORS)
        row = self._row(table, fid, "roadblock connector")
        cols = table.columns
        lcs = self.layer(LANE_CONNECTORS)
        src, dst = _id_str(cols["from_lane_group_fid"][row]), _id_str(cols["to_lane_group_fid"][row])
        return RoadblockConnector(
            id=fid, polygon=table.geometries[row],
            interior_ids=tuple(lcs.fids[lcs.rows_where("lane_group_connector_fid", fid)].tolist()),
            incoming_ids=() if src is None else (src,), outgoing_ids=() if dst is None else (dst,),
            intersection_id=_id_str(cols["intersection_fid"][row]) if "intersection_fid" in cols else None,
        )

    def stop_line(self, fid) -> StopLine:
        """The stop polygon `fid`. Raises UnknownMapObjectError if absent."""
        return self._cached("stop_line", str(fid), self._build_stop_line)

    def _build_stop_line(self, fid: str) -> StopLine:
        table = self.layer(STOP_LINES)
        row = self._row(table, fid, "stop line")
        code = table.columns.get("stop_polygon_type_fid")
        kind = STOP_LINE_TYPES.get(int(code[row]), "UNKNOWN") if code is not None and code[row] == code[row] \
            else "UNKNOWN"
        return StopLine(id=fid, polygon=table.geometries[row], stop_line_type=kind)

    def get_edge(self, fid) -> Lane | LaneConnector:
        """The lane or, failing that, the lane connector with id `fid`."""
        fid = str(fid)
        if fid in self.layer(LANES).index:
            return self.lane(fid)
        return self.lane_connector(fid)

    def get_map_object(self, layer: str, fid):
        """nuPlan `get_map_object`: the object of `layer` with id `fid`, or None if it is not there.

        Supports LANE, LANE_CONNECTOR, ROADBLOCK, ROADBLOCK_CONNECTOR and STOP_LINE (or their tables).
        """
        getters = {LANES: self.lane, LANE_CONNECTORS: self.lane_connector, ROADBLOCKS: self.roadblock,
                   ROADBLOCK_CONNECTORS: self.roadblock_connector, STOP_LINES: self.stop_line}
        name = table_name(layer)
        if name not in getters:
            raise ConfigError(f"no map-object getter for layer {layer!r}", expected=f"one of {list(getters)}")
        try:
            return getters[name](fid)
        except UnknownMapObjectError:
            return None

    def polygon(self, layer: str, fid) -> shapely.Geometry:
        """The geometry of object `fid` of any layer (e.g. an intersection or carpark polygon)."""
        table = self.layer(layer)
        return table.geometries[self._row(table, str(fid), "object")]


# ---------------------------------------------------------------------------------------------------
# Map root: paths, loading, writing
# ---------------------------------------------------------------------------------------------------
def resolve_maps_root(maps_root: str | Path | None) -> Path:
    """`maps_root`, or $NUPLAN_MAPS_ROOT when None. Raises MissingMapError when neither is set."""
    if maps_root is None or str(maps_root) == "":
        env = os.environ.get(MAPS_ROOT_ENV)
        if not env:
            raise MissingMapError("no nuPlan maps root given", expected=f"--maps-root or ${MAPS_ROOT_ENV}",
                                  fix=f"set {MAPS_ROOT_ENV}=/path/to/maps or pass --maps-root")
        maps_root = env
    return Path(maps_root).expanduser()


def map_path(maps_root: str | Path | None, location: str, map_version: str = MAP_VERSION) -> Path:
    """<root>/<location>/<json[location].version>/map.gpkg, via <root>/<map_version>.json.

    Raises:
        ConfigError for an unknown location; MissingMapError (naming the location, the expected path and
        NUPLAN_MAPS_ROOT / --maps-root) when the version file, its entry or the map file is missing.
    """
    _check_location(location)
    root = resolve_maps_root(maps_root)
    fix = f"set {MAPS_ROOT_ENV} or --maps-root to a nuPlan maps folder (or generate one with `cddrive synth`)"
    version_file = root / f"{map_version}.json"
    if not version_file.is_file():
        raise MissingMapError(f"map {location!r}: version file {version_file} not found",
                              expected=f"{version_file} naming {location}'s version folder", fix=fix)
    try:
        versions = json.loads(version_file.read_text())
        version = versions[location]["version"]
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataFormatError(f"{version_file} is not valid JSON ({exc})", expected="the nuPlan map version file",
                              fix="re-download the maps") from exc
    except (KeyError, TypeError):
        expected = root / location / CITY_MAP_VERSIONS[location] / "map.gpkg"
        raise MissingMapError(f"map {location!r} has no entry in {version_file}",
                              expected=f'{{"{location}": {{"version": ...}}}} and {expected}', fix=fix) from None
    path = root / location / str(version) / "map.gpkg"
    if not path.is_file():
        raise MissingMapError(f"map {location!r} not found at {path}", expected=f"{path}", fix=fix)
    return path


@lru_cache(maxsize=32)
def _load_map_cached(root: str, location: str, map_version: str) -> NuPlanMap:
    path = map_path(root, location, map_version)
    return NuPlanMap(path, location, epsg=None, maps_root=root, map_version=map_version)


def load_map(maps_root: str | Path | None, location: str, map_version: str = MAP_VERSION) -> NuPlanMap:
    """The map of `location`, created once per process (lru_cache); its layers load lazily."""
    _check_location(location)
    root = resolve_maps_root(maps_root)
    return _load_map_cached(str(root.resolve()), location, map_version)


def clear_map_cache() -> None:
    """Forget every map loaded in this process (e.g. after rewriting a map root in tests)."""
    _load_map_cached.cache_clear()


def empty_layer(name: str) -> VectorLayer:
    """A zero-row layer with the nuPlan schema of `name`."""
    gtype, cols = LAYER_SCHEMAS[name]
    dtype = {"INTEGER": np.int64, "REAL": np.float64, "BOOLEAN": bool, "TEXT": object}
    return VectorLayer(name=name, geometry_type=gtype, fids=np.empty(0, dtype=np.int64),
                       geometries=np.empty(0, dtype=object) if gtype else None,
                       columns={c: np.empty(0, dtype=dtype[t]) for c, t in cols})


def check_map_layers(layers: Mapping[str, VectorLayer]) -> list[str]:
    """The nuPlan invariants a map must satisfy for the devkit (nuplan-formats.md section 8).

    Returns:
        Problems found, one sentence each (empty when the map is consistent).
    """
    problems: list[str] = []

    def ids(name: str) -> np.ndarray:
        return np.asarray(layers[name].fids, dtype=np.int64) if name in layers else np.empty(0, np.int64)

    def col(name: str, c: str) -> np.ndarray | None:
        return layers[name].columns.get(c) if name in layers else None

    lane_fid = col(LANES, "lane_fid")
    if lane_fid is not None and len(lane_fid) and np.any(np.asarray(lane_fid, dtype=np.float64) != ids(LANES)):
        problems.append("lanes_polygons.lane_fid differs from fid (the devkit then finds no lane)")
    stop = col(LANE_CONNECTORS, "traffic_light_stop_line_fids")
    if LANE_CONNECTORS in layers and len(ids(LANE_CONNECTORS)) and (stop is None or any(v is None for v in stop)):
        problems.append("lane_connectors.traffic_light_stop_line_fids has NULLs (use '' for no light)")
    for a, b in ((LANES, LANE_CONNECTORS), (ROADBLOCKS, ROADBLOCK_CONNECTORS)):
        both = np.intersect1d(ids(a), ids(b))
        if len(both):
            problems.append(f"fids shared by {a} and {b}: {both[:5].tolist()} (ids must be unique)")
    for table, column in ((LANES, "lane_fid"), (LANE_CONNECTORS, "lane_connector_fid")):
        want = ids(table)
        if not len(want):
            continue
        have = col(BASELINE_PATHS, column)
        have = np.asarray(have if have is not None else [], dtype=np.float64)
        counts = {int(k): int(n) for k, n in zip(*np.unique(have[np.isfinite(have)], return_counts=True))}
        bad = [int(f) for f in want if counts.get(int(f), 0) != 1]
        if bad:
            problems.append(f"{table} without exactly one baseline_paths row ({column}): {bad[:5]}")
    if len(ids(LANE_CONNECTORS)):
        have = col(LANE_CONNECTOR_POLYGONS, "lane_connector_fid")
        have = np.asarray(have if have is not None else [], dtype=np.float64)
        counts = {int(k): int(n) for k, n in zip(*np.unique(have[np.isfinite(have)], return_counts=True))}
        bad = [int(f) for f in ids(LANE_CONNECTORS) if counts.get(int(f), 0) != 1]
        if bad:
            problems.append(f"lane_connectors without exactly one {LANE_CONNECTOR_POLYGONS} row: {bad[:5]}")
    if BASELINE_PATHS in layers and layers[BASELINE_PATHS].geometries is not None:
        lengths = shapely.length(layers[BASELINE_PATHS].geometries)
        if np.any(~(lengths > 0)):
            problems.append("baseline_paths holds zero-length or missing lines")
    return problems


@dataclass(frozen=True)
class RasterConfig:
    """Drivable-area raster cache written next to map.gpkg (`drivable_area.npy.npz`)."""

    resolution_m: float = 0.5  # metres per pixel (real nuPlan rasters: about 0.1)
    margin_m: float = 30.0  # padding around the drivable geometry


RASTER_SOURCE_TABLES: tuple[str, ...] = (ROADBLOCKS, ROADBLOCK_CONNECTORS, INTERSECTIONS, ROAD_SEGMENTS,
                                         GENERIC_DRIVABLE_AREAS, CARPARK_AREAS)


def rasterize_drivable(layers: Mapping[str, VectorLayer], config: RasterConfig = RasterConfig()
                       ) -> tuple[np.ndarray, list[list[float]]] | None:
    """Rasterise the drivable geometry (pixel centres inside the union), row 0 at the north edge.

    Returns:
        ((H, W) uint8 0/1, 4x4 transform_matrix mapping global (x, y, 0, 1) to (col, row)), or None if the map
        has no drivable geometry.
    """
    geoms = [g for t in RASTER_SOURCE_TABLES if t in layers and layers[t].geometries is not None
             for g in layers[t].geometries if g is not None and not g.is_empty]
    if not geoms:
        return None
    geoms_arr = np.array(geoms, dtype=object)  # (P,)
    res = float(config.resolution_m)
    x0, y0, x1, y1 = shapely.total_bounds(geoms_arr)
    x_min = math.floor((x0 - config.margin_m) / res) * res
    y_max = math.ceil((y1 + config.margin_m) / res) * res
    width = int(math.ceil((x1 + config.margin_m - x_min) / res))
    height = int(math.ceil((y_max - (y0 - config.margin_m)) / res))
    ys = y_max - (np.arange(height) + 0.5) * res  # (H,) row centres
    x_end = x_min + width * res
    lines = shapely.linestrings(np.stack([np.stack([np.full(height, x_min), ys], -1),
                                          np.stack([np.full(height, x_end), ys], -1)], axis=1))  # (H,)
    # scanline x polygon pairs via an STRtree, intersected pairwise (no union of the whole map needed)
    line_idx, poly_idx = shapely.STRtree(geoms_arr).query(lines, predicate="intersects")  # (M,), (M,)
    hits = shapely.intersection(lines[line_idx], geoms_arr[poly_idx])  # (M,)
    parts, part_of = shapely.get_parts(hits, return_index=True)  # (Q,), (Q,) index into hits
    rows = line_idx[part_of]  # (Q,)
    data = np.zeros((height, width), dtype=np.uint8)
    bounds = shapely.bounds(parts)  # (Q, 4); a segment's x-extent = the covered interval
    c0 = np.ceil((bounds[:, 0] - x_min) / res - 0.5)
    c1 = np.floor((bounds[:, 2] - x_min) / res - 0.5)
    keep = np.isfinite(c0) & np.isfinite(c1) & (c1 >= c0)
    for row, a, b in zip(rows[keep].tolist(), np.clip(c0[keep], 0, width - 1).astype(int).tolist(),
                         np.clip(c1[keep], 0, width - 1).astype(int).tolist()):
        data[row, a:b + 1] = 1
    transform = [[1.0 / res, 0.0, 0.0, -x_min / res], [0.0, -1.0 / res, 0.0, y_max / res],
                 [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    return data, transform


def write_map_root(root: str | Path, maps: Mapping[str, Mapping[str, VectorLayer]], *, raster: bool = True,
                   raster_config: RasterConfig = RasterConfig(), check: bool = True) -> Path:
    """Write a NUPLAN_MAPS_ROOT the devkit and NAVSIM accept: the version JSON and all four cities' map.gpkg.

    Args:
        root: the maps root to (over)write.
        maps: city -> {table name -> VectorLayer} (geometries in the city's UTM frame). Cities not given get a
            minimal valid map (meta + every nuPlan layer, empty). Missing layers of a given city are added empty.
        raster: also write `drivable_area.npy.npz` (uint8, key "data") and its JSON raster entry per city
            with drivable geometry.
        check: refuse maps that break the devkit's invariants (`check_map_layers`).
    Returns:
        The root path.
    """
    root = Path(root)
    for city in maps:
        _check_location(city)
    all_layers: dict[str, dict[str, VectorLayer]] = {}
    for city in LOCATIONS:  # build and check every city before writing anything
        given = dict(maps.get(city, {}))
        layers = {name: given.get(name, empty_layer(name)) for name in LAYER_SCHEMAS if name != "meta"}
        layers.update({k: v for k, v in given.items() if k not in layers})
        if check:
            problems = check_map_layers(layers)
            if problems:
                raise ConfigError(f"map for {city} breaks nuPlan invariants: " + "; ".join(problems),
                                  expected="a map the nuplan-devkit map API can read", fix="fix the map generator")
        all_layers[city] = layers
    versions: dict[str, dict] = {}
    for city, layers in all_layers.items():
        given = maps.get(city, {})
        version = CITY_MAP_VERSIONS[city]
        folder = root / city / version
        gpkg.write_gpkg(folder / "map.gpkg", layers, epsg=CITY_EPSG[city],
                        meta={"generator": "cddrive"} if "meta" not in given else None)
        entry: dict = {"version": version, "layers": {}}
        npz = folder / "drivable_area.npy.npz"
        rast = rasterize_drivable(layers, raster_config) if raster else None
        if rast is not None:
            data, transform = rast
            with atomic_path(npz) as tmp, open(tmp, "wb") as fh:
                np.savez_compressed(fh, data=data)
            entry["layers"][DRIVABLE_AREA] = {"shape": list(data.shape), "transform_matrix": transform}
        elif npz.exists():
            npz.unlink()  # a stale cache would win over the new map in the devkit
        versions[city] = entry
    write_json_atomic(root / f"{MAP_VERSION}.json", versions)
    clear_map_cache()
    return root
