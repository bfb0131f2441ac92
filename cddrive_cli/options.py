"""Flags shared by several commands (one definition, one help text)."""
from __future__ import annotations

import typer

SPLIT = typer.Option(..., "--split", help="Split name (navtrain, navtest, mini, synth_train, ...) or a split YAML.")
DATA_ROOT = typer.Option(None, "--data-root", help="OpenScene data root [$OPENSCENE_DATA_ROOT].")
MAPS_ROOT = typer.Option(None, "--maps-root", help="nuPlan maps root [$NUPLAN_MAPS_ROOT, else <data root>/maps].")
SPLITS_DIR = typer.Option(None, "--splits-dir", help="Folder holding train_test_split/ [<data root>/splits].")
SCENE_FILTER = typer.Option(None, "--scene-filter", help="Scene-filter YAML overriding the split's.")
DATA_SPLIT = typer.Option(None, "--data-split", help="Log folder under navsim_logs/ overriding the split's.")
EXECUTOR = typer.Option("process", "--executor", help="process (local pool), serial or ray.")
WORKERS = typer.Option(0, "--workers", help="Parallel workers (0 = one per core).")
RAY_ADDRESS = typer.Option(None, "--ray-address", help="Ray cluster to join (with --executor ray).")
