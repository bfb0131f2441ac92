"""The synthetic world: procedural maps, traffic, an expert ego driver and LiDAR, written in NAVSIM's formats.

Modules: roads (network), mapwrite (nuPlan layers), traffic (IDM agents), expert (ego), lidar (ray caster),
world (one log -> frames), stage (`generate_world`, sharded by log).
"""
