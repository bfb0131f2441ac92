"""Where data lives: NAVSIM's layout and environment variables, overridable by flags.

  $OPENSCENE_DATA_ROOT/navsim_logs/<data_split>/<log>.pkl
  $OPENSCENE_DATA_ROOT/sensor_blobs/<data_split>/<log>/{CAM_*,MergedPointCloud}/...
  $NUPLAN_MAPS_ROOT/nuplan-maps-v1.0.json, <location>/<version>/map.gpkg
  split YAMLs: <splits_dir>/train_test_split/<name>.yaml (default splits_dir: $OPENSCENE_DATA_ROOT/splits)
  caches shared by commands (the metric cache): $CDDRIVE_CACHE_ROOT, else $NAVSIM_EXP_ROOT/cddrive (next to
  NAVSIM's own experiments and caches), else $XDG_CACHE_HOME/cddrive, else ~/.cache/cddrive
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from pipelines.core.errors import ConfigError, MissingDataError

ENV_DATA_ROOT = "OPENSCENE_DATA_ROOT"
ENV_MAPS_ROOT = "NUPLAN_MAPS_ROOT"
ENV_CACHE_ROOT = "CDDRIVE_CACHE_ROOT"
ENV_NAVSIM_EXP_ROOT = "NAVSIM_EXP_ROOT"


def cache_root() -> Path:
    """The folder under which commands keep (and find) shared caches; see the module docstring."""
    if os.environ.get(ENV_CACHE_ROOT):
        return Path(os.environ[ENV_CACHE_ROOT]).expanduser()
    if os.environ.get(ENV_NAVSIM_EXP_ROOT):
        return Path(os.environ[ENV_NAVSIM_EXP_ROOT]).expanduser() / "cddrive"
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "cddrive"


@dataclass(frozen=True)
class DataPaths:
    data_root: Path
    maps_root: Path
    splits_dir: Path

    @classmethod
    def resolve(cls, data_root: str | Path | None = None, maps_root: str | Path | None = None,
                splits_dir: str | Path | None = None) -> "DataPaths":
        """Flags win over environment variables; the maps root defaults to `<data_root>/maps`."""
        root = data_root or os.environ.get(ENV_DATA_ROOT)
        if not root:
            raise ConfigError("no OpenScene data root given",
                              fix=f"pass --data-root or set {ENV_DATA_ROOT} (the folder holding navsim_logs/)")
        root = Path(root).expanduser()
        if not root.is_dir():
            raise MissingDataError(f"data root {root} does not exist",
                                   fix=f"pass --data-root or set {ENV_DATA_ROOT} to an existing folder")
        maps = maps_root or os.environ.get(ENV_MAPS_ROOT) or root / "maps"
        return cls(data_root=root, maps_root=Path(maps).expanduser(),
                   splits_dir=Path(splits_dir).expanduser() if splits_dir else root / "splits")
