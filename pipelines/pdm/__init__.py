"""NAVSIM's PDM metrics (v1 PDMS, v2 EPDMS), vectorised: metric cache, simulation, sub-metrics, aggregation."""
