"""Flags shared by several commands (one definition, one help text)."""
from __future__ import annotations

import typer

SPLIT = typer.Option(None, "--split", help="Split name (navtrain, navtest, mini, synth_train, ...) or a split YAML; "
                                           "may be left out when --scene-filter and --data-split are given.")
DATA_ROOT = typer.Option(None, "--data-root", help="OpenScene data root [$OPENSCENE_DATA_ROOT].")
MAPS_ROOT = typer.Option(None, "--maps-root", help="nuPlan maps root [$NUPLAN_MAPS_ROOT, else <data root>/maps].")
SPLITS_DIR = typer.Option(None, "--splits-dir", help="Folder holding train_test_split/ [<data root>/splits].")
SCENE_FILTER = typer.Option(None, "--scene-filter", help="Scene-filter YAML (NAVSIM's SceneFilter): overrides the "
                                                         "split's filter, or stands alone with --data-split.")
DATA_SPLIT = typer.Option(None, "--data-split", help="Log folder under navsim_logs/ overriding the split's.")
CACHE_DIR = typer.Option(None, "--cache-dir", help="Metric cache directory [one per data root, split and benchmark "
                                                   "under $CDDRIVE_CACHE_ROOT, else $NAVSIM_EXP_ROOT/cddrive, else "
                                                   "~/.cache/cddrive: cache-metrics and score find the same one].")
MAX_FAILURES = typer.Option("0", "--max-failures", help="Failed items (scenes, logs) a run may have and still exit 0: "
                                                        "a count (10) or a share (2%); beyond it the exit code is 3 "
                                                        "[0].")
EXECUTOR = typer.Option("process", "--executor", help="process (local pool), serial or ray.")
WORKERS = typer.Option(0, "--workers", help="Parallel workers (0 = one per core).")
THREADS_PER_WORKER = typer.Option(0, "--threads-per-worker", help="BLAS / OpenMP threads of each worker (0 = cores "
                                                                  "// workers, so the workers share the cores).")
RAY_ADDRESS = typer.Option(None, "--ray-address", help="Ray cluster (with --executor ray): host:port of a running "
                                                         "cluster's head, auto (the cluster `ray start` left running "
                                                         "here) or local (a new one for this run) [$RAY_ADDRESS, else "
                                                         "the cluster `ray start` left running here, else a new local "
                                                         "one].")
RAY_MAX_RETRIES = typer.Option(3, "--ray-max-retries", help="Reruns of a Ray task whose worker or node was lost (died, "
                                                            "killed for memory); a task's own errors are never "
                                                            "retried [3].")
