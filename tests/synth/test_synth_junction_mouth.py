"""Intersection polygons reach into each arm's mouth out to the shoulder (pipelines/synth/roads.py)."""
from __future__ import annotations

import numpy as np
import shapely

from pipelines.synth.roads import NetworkConfig
from pipelines.synth.stage import network_for

SMALL_NET = NetworkConfig(grid_nodes_x=3, grid_nodes_y=3)


def test_junction_mouth_paved_to_shoulder():
    """A point 1.5 m outside the outermost lane edge, 3 m into an arm from the junction, is on an intersection
    polygon (a slightly wide turn's corner stays paved); the whole polygon set is plain Polygons."""
    net = network_for("us-ma-boston", 5, SMALL_NET)
    assert all(i.polygon.geom_type == "Polygon" for i in net.intersections.values())
    inter = shapely.union_all([i.polygon for i in net.intersections.values()])
    connected = {lf for ln in net.lanes.values() if ln.kind == "connector" for lf in ln.successors}
    checked = 0
    for ln in net.lanes.values():
        if ln.kind == "connector" or ln.fid not in connected or ln.right_fid is not None or ln.length < 10.0:
            continue
        i = int(np.searchsorted(ln.s, 3.0))
        h = ln.heading[i]
        right = np.array([np.sin(h), -np.cos(h)])
        p = ln.xy[i] + (0.5 * ln.width_m + 1.5) * right
        assert inter.contains(shapely.Point(p)), (ln.fid, p)
        checked += 1
    assert checked > 0
