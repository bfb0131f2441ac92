"""A synthetic `RoadNetwork` as nuPlan GeoPackage vector layers (`pipelines.scenes.gpkg.VectorLayer`).

What it computes: one `VectorLayer` per nuPlan table, with the columns of `gpkg.LAYER_SCHEMAS`, following
the id rules of shared/spec/nuplan-formats.md sections 4 and 8: `lane_fid == fid`; `exit_lane_fid` is the
lane a connector leaves FROM and `entry_lane_fid` the lane it goes INTO; `traffic_light_stop_line_fids` is
the empty string for unlit connectors; one `baseline_paths` row per lane and per connector (in driving
direction); one `gen_lane_connectors_scaled_width_polygons` row per connector; roadblock polygons are the
union of their lanes; intersection polygons cover their connectors; fids are unique across all layers.
Geometry is in the city's UTM frame (metres).
"""
from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import LineString, Point

from pipelines.scenes.gpkg import LAYER_SCHEMAS, VectorLayer
from .roads import FID_BASE, RoadNetwork

CREATOR = "cddrive-synth"
_NP_TYPES = {"INTEGER": np.int64, "REAL": np.float64, "BOOLEAN": bool, "TEXT": object}


def _layer(name: str, fids: list[int], geoms: list, rows: list[dict]) -> VectorLayer:
    """Build a VectorLayer from per-row dicts; missing or None values are NULL."""
    gtype, schema = LAYER_SCHEMAS[name]
    n = len(fids)
    columns: dict[str, np.ndarray] = {}
    for col, sql in schema:
        vals = [r.get(col) for r in rows]
        if any(v is None for v in vals):
            if sql == "INTEGER":
                arr = np.array([np.nan if v is None else float(v) for v in vals], dtype=np.float64)
            elif sql == "REAL":
                arr = np.array([np.nan if v is None else float(v) for v in vals], dtype=np.float64)
            else:
                arr = np.empty(n, dtype=object)
                arr[:] = vals
        else:
            arr = np.array(vals, dtype=_NP_TYPES[sql]) if n else np.empty(0, dtype=_NP_TYPES[sql])
            if sql == "TEXT":
                obj = np.empty(n, dtype=object)
                obj[:] = vals
                arr = obj
        columns[col] = arr
    g = None
    if gtype:
        g = np.empty(n, dtype=object)
        g[:] = geoms
    return VectorLayer(name=name, geometry_type=gtype, fids=np.asarray(fids, dtype=np.int64), geometries=g,
                       columns=columns)


def network_layers(net: RoadNetwork) -> dict[str, VectorLayer]:
    """All nuPlan tables of one synthetic map.

    Args:
        net: the network.
    Returns:
        table name -> VectorLayer (every table of LAYER_SCHEMAS except `meta`, which the writer adds).
    """
    lanes = [ln for ln in net.lanes.values() if ln.kind == "lane"]
    conns = [ln for ln in net.lanes.values() if ln.kind == "connector"]
    out: dict[str, VectorLayer] = {}
    out["lanes_polygons"] = _layer("lanes_polygons", [ln.fid for ln in lanes], [ln.polygon() for ln in lanes], [
        {"lane_fid": ln.fid, "lane_group_fid": ln.group_fid, "lane_index": ln.lane_index,
         "left_boundary_fid": ln.left_boundary_fid, "right_boundary_fid": ln.right_boundary_fid,
         "speed_limit_mps": ln.speed_limit_mps, "from_edge_fid": ln.predecessors[0] if ln.predecessors else None,
         "to_edge_fid": ln.successors[0] if ln.successors else None, "lane_type_fid": 0, "width": ln.width_m,
         "creator_id": CREATOR} for ln in lanes])
    rbs = [rb for rb in net.roadblocks.values() if rb.kind == "roadblock"]
    rbcs = [rb for rb in net.roadblocks.values() if rb.kind == "roadblock_connector"]
    out["lane_groups_polygons"] = _layer("lane_groups_polygons", [rb.fid for rb in rbs], [rb.polygon for rb in rbs], [
        {"left_boundary_fid": rb.left_boundary_fid, "right_boundary_fid": rb.right_boundary_fid,
         "from_edge_fid": None, "to_edge_fid": None, "creator_id": CREATOR} for rb in rbs])
    turn_code = {"straight": 0, "left": 1, "right": 2}
    out["lane_connectors"] = _layer("lane_connectors", [c.fid for c in conns], [LineString(c.xy) for c in conns], [
        {"exit_lane_fid": c.predecessors[0], "entry_lane_fid": c.successors[0],
         "exit_lane_group_fid": net.lanes[c.predecessors[0]].group_fid,
         "entry_lane_group_fid": net.lanes[c.successors[0]].group_fid, "lane_group_connector_fid": c.group_fid,
         "intersection_fid": c.intersection_fid, "turn_type_fid": turn_code.get(c.turn, 0),
         "traffic_light_stop_line_fids": str(c.stop_fid) if (c.lit and c.stop_fid is not None) else "",
         "bulb_fids": "", "speed_limit_mps": c.speed_limit_mps, "creator_id": CREATOR} for c in conns])
    poly_fids = [FID_BASE["connector_polygon"] + i + 1 for i in range(len(conns))]
    base_fid = {ln.fid: FID_BASE["baseline"] + i + 1 for i, ln in enumerate(lanes + conns)}
    out["gen_lane_connectors_scaled_width_polygons"] = _layer(
        "gen_lane_connectors_scaled_width_polygons", poly_fids, [c.polygon() for c in conns], [
            {"lane_connector_fid": c.fid, "baseline_path_fid": base_fid[c.fid],
             "left_boundary_fid": c.left_boundary_fid, "right_boundary_fid": c.right_boundary_fid,
             "from_edge_fid": c.predecessors[0], "to_edge_fid": c.successors[0]} for c in conns])
    out["lane_group_connectors"] = _layer("lane_group_connectors", [rb.fid for rb in rbcs], [rb.polygon for rb in rbcs], [
        {"from_lane_group_fid": rb.from_fid, "to_lane_group_fid": rb.to_fid, "intersection_fid": rb.intersection_fid,
         "left_boundary_fid": None, "right_boundary_fid": None, "creator_id": CREATOR} for rb in rbcs])
    everything = lanes + conns
    out["baseline_paths"] = _layer("baseline_paths", [base_fid[ln.fid] for ln in everything],
                                   [LineString(ln.xy) for ln in everything], [
        {"lane_fid": ln.fid if ln.kind == "lane" else None,
         "lane_connector_fid": ln.fid if ln.kind == "connector" else None,
         "path_type_fid": 0 if ln.kind == "lane" else 1, "creator_id": CREATOR} for ln in everything])
    bfids = sorted(net.boundaries)
    out["boundaries"] = _layer("boundaries", bfids, [net.boundaries[f] for f in bfids], [
        {"boundary_type_fid": 0, "boundary_segment_fids": "", "creator_id": CREATOR} for _ in bfids])
    ints = list(net.intersections.values())
    out["intersections"] = _layer("intersections", [i.fid for i in ints], [i.polygon for i in ints], [
        {"intersection_type_fid": 1 if i.lit else 0, "is_mini": False, "creator_id": CREATOR} for i in ints])
    sfids = sorted(net.stops)
    stop_conns: dict[int, list[int]] = {}
    for c in conns:
        if c.stop_fid is not None:
            stop_conns.setdefault(c.stop_fid, []).append(c.fid)
    out["stop_polygons"] = _layer("stop_polygons", sfids, [net.stops[f][0] for f in sfids], [
        {"stop_polygon_type_fid": 2, "lane_group_fid": net.lanes[net.stops[f][1]].group_fid,
         "lane_fids": str(net.stops[f][1]), "lane_connector_fids": ",".join(map(str, stop_conns.get(f, []))),
         "traffic_light_fids": "", "creator_id": CREATOR} for f in sfids])
    cws = list(net.crosswalks.values())
    out["crosswalks"] = _layer("crosswalks", [c.fid for c in cws], [c.polygon for c in cws], [
        {"intersection_fids": "", "lane_fids": ",".join(map(str, c.lane_fids)), "creator_id": CREATOR} for c in cws])
    wf = sorted(net.walkways)
    out["walkways"] = _layer("walkways", wf, [net.walkways[f] for f in wf], [{"creator_id": CREATOR} for _ in wf])
    cf = sorted(net.carparks)
    out["carpark_areas"] = _layer("carpark_areas", cf, [net.carparks[f][0] for f in cf], [
        {"heading": net.carparks[f][1], "creator_id": CREATOR} for f in cf])
    out["generic_drivable_areas"] = _layer("generic_drivable_areas", [], [], [])
    seg_fids = [FID_BASE["road_segment"] + i + 1 for i in range(len(rbs))]
    out["road_segments"] = _layer("road_segments", seg_fids, [rb.polygon for rb in rbs], [
        {"lane_group_fids": str(rb.fid), "creator_id": CREATOR} for rb in rbs])
    tl_rows, tl_geoms, tl_fids = [], [], []
    for f in sfids:
        poly, lane_fid, _ = net.stops[f]
        ln = net.lanes[lane_fid]
        tl_fids.append(FID_BASE["traffic_light"] + len(tl_fids) + 1)
        tl_geoms.append(Point(ln.xy[-1]))
        tl_rows.append({"lane_connector_fids": ",".join(map(str, stop_conns.get(f, []))),
                        "ori_mean_yaw": float(ln.heading[-1])})
    out["traffic_lights"] = _layer("traffic_lights", tl_fids, tl_geoms, tl_rows)
    return out


def drivable_union(net: RoadNetwork) -> shapely.Geometry:
    """NAVSIM's drivable area of the whole map: lanes, connectors, roadblocks, intersections, carparks."""
    polys = [rb.polygon for rb in net.roadblocks.values() if rb.kind == "roadblock"]
    polys += [ln.polygon() for ln in net.lanes.values() if ln.kind == "connector"]
    polys += [i.polygon for i in net.intersections.values()]
    polys += [p for p, _ in net.carparks.values()]
    return shapely.union_all(polys)
