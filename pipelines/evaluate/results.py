"""Per-scene evaluation results in NAVSIM's own CSV layout, and the NAVSIM submission pickle.

CSV layout (what NAVSIM's scripts write with pandas `to_csv`, so a user can diff the two files):
- v1 (refs/tags/v1.1 run_pdm_score.py): an unnamed index column, then token, valid,
  no_at_fault_collisions, drivable_area_compliance, ego_progress, time_to_collision_within_bound, comfort,
  driving_direction_compliance, score; a last row with token "average" (column means over valid rows,
  valid = all rows valid).
- v2 one-stage (main @ 0a380a9 run_pdm_score_one_stage.py): index, token, valid, no_at_fault_collisions,
  drivable_area_compliance, driving_direction_compliance, traffic_light_compliance, ego_progress,
  time_to_collision_within_bound, lane_keeping, history_comfort, two_frame_extended_comfort, score; a last
  row "average_all_frames".
A scene that failed (to plan or to score) is a row with valid False and empty metrics, as in NAVSIM; the
means skip empty cells (pandas skipna). Floats are written with repr (exact round trip).

Submission pickle (run_create_submission_pickle.py): a dict with team_name, authors, email, institution,
"country / region" and, v1, `predictions = [{token: Trajectory}]`, v2, `first_stage_predictions` /
`second_stage_predictions` (original / synthetic scenes). `Trajectory` is navsim.common.dataclasses.Trajectory
(poses (n, 3) float32, trajectory_sampling = nuplan TrajectorySampling); the file is written without
importing navsim or nuplan (the classes are referenced by module and name, as pickle does), so it loads
wherever navsim is installed.
"""
from __future__ import annotations

import csv
import io
import math
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from pipelines.core.atomic import write_bytes_atomic, write_text_atomic
from pipelines.core.errors import ConfigError, DataFormatError, MissingDataError
from pipelines.scenes.logs import numpy1_compatible_reduce

#: NAVSIM's per-scene columns (after token and valid), in its CSV order.
CSV_COLUMNS = {
    "v1": ("no_at_fault_collisions", "drivable_area_compliance", "ego_progress", "time_to_collision_within_bound",
           "comfort", "driving_direction_compliance", "score"),
    "v2": ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
           "traffic_light_compliance", "ego_progress", "time_to_collision_within_bound", "lane_keeping",
           "history_comfort", "two_frame_extended_comfort", "score"),
}
#: token of NAVSIM's summary row.
SUMMARY_TOKEN = {"v1": "average", "v2": "average_all_frames"}


@dataclass(frozen=True)
class SceneScores:
    """Per-scene results of one evaluated agent.

    Attributes:
        benchmark: "v1" | "v2".
        tokens: (N,) scene tokens (str).
        valid: (N,) bool, False where the scene failed to plan or score.
        values: NAVSIM column -> (N,) float64; NaN where invalid, or where undefined (v2 EC of a frame
            without a predecessor).
    """

    benchmark: str
    tokens: np.ndarray
    valid: np.ndarray
    values: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.benchmark not in CSV_COLUMNS:
            raise ConfigError(f"benchmark {self.benchmark!r}", expected="v1 or v2")
        n = len(self.tokens)
        if len(self.valid) != n or any(len(v) != n for v in self.values.values()):
            raise DataFormatError(f"per-scene columns of unequal length ({n} tokens)")

    def __len__(self) -> int:
        return len(self.tokens)

    @property
    def n_invalid(self) -> int:
        return int((~np.asarray(self.valid, bool)).sum())

    def column(self, name: str) -> np.ndarray:
        """(N,) float64 values of a NAVSIM column (NaN where invalid or undefined)."""
        if name not in self.values:
            raise DataFormatError(f"no column {name!r} in {self.benchmark} results",
                                  expected=f"one of {list(CSV_COLUMNS[self.benchmark])}")
        return np.asarray(self.values[name], dtype=np.float64)

    def means(self) -> dict[str, float]:
        """Column means over valid rows, skipping undefined cells (NAVSIM's summary row)."""
        return {c: _nanmean(self.column(c)) for c in CSV_COLUMNS[self.benchmark]}

    def take(self, index) -> "SceneScores":
        return SceneScores(self.benchmark, np.asarray(self.tokens)[index], np.asarray(self.valid)[index],
                           {k: np.asarray(v)[index] for k, v in self.values.items()})

    def align(self, tokens: Sequence[str]) -> "SceneScores":
        """The rows of `tokens`, in that order (DataFormatError naming a missing token)."""
        pos = {t: i for i, t in enumerate(self.tokens.tolist())}
        missing = [t for t in tokens if t not in pos]
        if missing:
            raise DataFormatError(f"{len(missing)} scene(s) missing from these results, e.g. {missing[:3]}",
                                  expected="results over the same scenes",
                                  fix="evaluate every compared agent on the same split")
        return self.take(np.asarray([pos[t] for t in tokens], dtype=np.int64))


def _nanmean(a: np.ndarray) -> float:
    a = a[~np.isnan(a)]
    return float(a.mean()) if a.size else float("nan")


def _cell(v: float) -> str:
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else repr(float(v))


def scores_csv_text(scores: SceneScores) -> str:
    """The per-scene CSV in NAVSIM's layout (index column, token, valid, metrics, score; the summary row)."""
    cols = CSV_COLUMNS[scores.benchmark]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["", "token", "valid", *cols])
    data = [scores.column(c) for c in cols]
    for i, (tok, ok) in enumerate(zip(scores.tokens.tolist(), np.asarray(scores.valid, bool).tolist())):
        w.writerow([i, tok, ok, *(_cell(d[i]) for d in data)])
    means = scores.means()
    w.writerow([len(scores), SUMMARY_TOKEN[scores.benchmark], bool(np.all(scores.valid)),
                *(_cell(means[c]) for c in cols)])
    return buf.getvalue()


def write_scores_csv(path: str | Path, scores: SceneScores) -> Path:
    return write_text_atomic(path, scores_csv_text(scores))


def read_scores_csv(path: str | Path) -> SceneScores:
    """Read a per-scene CSV in NAVSIM's layout (ours or NAVSIM's own); the summary row is dropped.

    Raises:
        MissingDataError: no such file. DataFormatError: a header that is neither version's layout.
    """
    path = Path(path)
    if path.is_dir():
        path = path / SCORES_CSV
    if not path.is_file():
        raise MissingDataError(f"no per-scene results at {path}", fix="run `cddrive eval` first")
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise DataFormatError(f"{path} is empty", expected="NAVSIM's per-scene CSV")
    header = rows[0][1:] if rows[0][:1] == [""] else rows[0]
    offset = len(rows[0]) - len(header)
    version = next((v for v, cols in CSV_COLUMNS.items() if tuple(header) == ("token", "valid", *cols)), None)
    if version is None:
        raise DataFormatError(f"{path} has columns {header}",
                              expected="NAVSIM's v1 (PDMS) or v2 one-stage (EPDMS) per-scene layout")
    cols = CSV_COLUMNS[version]
    body = [r[offset:] for r in rows[1:] if r and r[offset] != SUMMARY_TOKEN[version]]
    tokens = np.asarray([r[0] for r in body], dtype=object)
    valid = np.asarray([r[1] == "True" for r in body], dtype=bool)
    values = {c: np.asarray([float(r[2 + j]) if r[2 + j] != "" else np.nan for r in body], dtype=np.float64)
              for j, c in enumerate(cols)}
    return SceneScores(version, tokens, valid, values)


SCORES_CSV = "scores.csv"


# --------------------------------------------------------------------------------------------------
# submission pickle
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SubmissionInfo:
    """The team fields of NAVSIM's submission pickle (run_create_submission_pickle.yaml requires them)."""

    team_name: str = ""
    authors: str = ""
    email: str = ""
    institution: str = ""
    country: str = ""

    def check(self) -> None:
        missing = [k for k, v in vars(self).items() if not v]
        if missing:
            raise ConfigError(f"submission fields {missing} are empty",
                              expected="team_name, authors, email, institution and country (the leaderboard "
                                       "requires them)",
                              fix="set them in the [eval.submission] section of --config")


class _Global:
    """Stands for a class pickled by reference (module, name) without importing its module."""

    def __init__(self, module: str, name: str):
        self.module, self.name = module, name


_TRAJECTORY = _Global("navsim.common.dataclasses", "Trajectory")
_SAMPLING = _Global("nuplan.planning.simulation.trajectory.trajectory_sampling", "TrajectorySampling")


@dataclass(frozen=True, eq=False)
class _Instance:
    """An instance of a by-reference class restored from its __dict__ (how pickle restores a dataclass)."""

    cls: _Global
    state: dict


class _SubmissionPickler(pickle._Pickler):  # type: ignore[name-defined]  # the Python pickler: its dispatch is open
    """Writes `_Global` as a class reference and `_Instance` as cls.__new__(cls) + __dict__ update (NEWOBJ,
    BUILD); numpy arrays in a form numpy 1.x (NAVSIM's pin) and 2 both load."""

    dispatch = dict(pickle._Pickler.dispatch)  # type: ignore[attr-defined]

    def reducer_override(self, obj):  # noqa: D102
        return numpy1_compatible_reduce(obj)

    def _save_global_ref(self, obj: _Global) -> None:
        self.save(obj.module)
        self.save(obj.name)
        self.write(pickle.STACK_GLOBAL)
        self.memoize(obj)

    def _save_instance(self, obj: _Instance) -> None:
        self.save(obj.cls)
        self.save(())
        self.write(pickle.NEWOBJ)
        self.memoize(obj)
        self.save(obj.state)
        self.write(pickle.BUILD)

    dispatch[_Global] = _save_global_ref
    dispatch[_Instance] = _save_instance


def trajectory_object(poses: np.ndarray, interval_s: float) -> _Instance:
    """A navsim Trajectory (poses float32 (n, 3), TrajectorySampling(num_poses, time_horizon, interval_length))."""
    poses = np.ascontiguousarray(poses, dtype=np.float32)
    n = int(poses.shape[0])
    sampling = _Instance(_SAMPLING, {"num_poses": n, "time_horizon": float(round(n * interval_s, 6)),
                                     "interval_length": float(interval_s)})
    return _Instance(_TRAJECTORY, {"poses": poses, "trajectory_sampling": sampling})


def submission_bytes(info: SubmissionInfo, benchmark: str, first_stage: Mapping[str, tuple[np.ndarray, float]],
                     second_stage: Mapping[str, tuple[np.ndarray, float]] | None = None) -> bytes:
    """NAVSIM's submission pickle.

    Args:
        info: team fields.
        benchmark: v1 (`predictions`) or v2 (`first_stage_predictions`, `second_stage_predictions`).
        first_stage: token -> (poses (n, 3) local, interval_s) of the original scenes.
        second_stage: the same for synthetic (stage-two) scenes (v2 only).
    """
    info.check()
    first = {t: trajectory_object(p, dt) for t, (p, dt) in first_stage.items()}
    payload = {"team_name": info.team_name, "authors": info.authors, "email": info.email,
               "institution": info.institution, "country / region": info.country}
    if benchmark == "v1":
        payload["predictions"] = [first]
    else:
        payload["first_stage_predictions"] = [first]
        payload["second_stage_predictions"] = [{t: trajectory_object(p, dt)
                                                for t, (p, dt) in (second_stage or {}).items()}]
    buf = io.BytesIO()
    _SubmissionPickler(buf, protocol=4).dump(payload)
    return buf.getvalue()


def write_submission(path: str | Path, info: SubmissionInfo, benchmark: str,
                     first_stage: Mapping[str, tuple[np.ndarray, float]],
                     second_stage: Mapping[str, tuple[np.ndarray, float]] | None = None) -> Path:
    return write_bytes_atomic(path, submission_bytes(info, benchmark, first_stage, second_stage))
