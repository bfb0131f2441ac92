"""NAVSIM/OpenScene logs, nuPlan GeoPackage maps, scene filters and point clouds: read and write."""
