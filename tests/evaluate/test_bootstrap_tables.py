"""Bootstrap intervals, paired differences, seed spread; the tables' renderings; NAVSIM's CSV; the submission."""
from __future__ import annotations

import pickle
import sys
import types
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pipelines.core.errors import ConfigError, DataFormatError
from pipelines.evaluate.bootstrap import (BootstrapConfig, estimate, paired_difference, resample_indices,
                                          resampled_means)
from pipelines.evaluate.results import (CSV_COLUMNS, SceneScores, SubmissionInfo, read_scores_csv, scores_csv_text,
                                        submission_bytes)
from pipelines.evaluate.tables import (RowInput, build_table, metric_table, table_csv, table_latex, table_markdown)

B = BootstrapConfig(500, 0.95, 3)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.one_of(st.floats(0, 1), st.just(float("nan"))), min_size=1, max_size=30), st.integers(0, 99))
def test_resampled_means_equal_a_naive_loop(values, seed):
    v = np.asarray(values)
    idx = resample_indices(len(v), BootstrapConfig(20, seed=seed))
    fast = resampled_means(v, idx)
    for b in range(20):
        picked = v[idx[b]]
        picked = picked[~np.isnan(picked)]
        want = picked.mean() if picked.size else np.nan
        np.testing.assert_allclose(fast[b], want, equal_nan=True)


def test_interval_properties():
    rng = np.random.default_rng(0)
    const = estimate(np.full(50, 0.7), B)
    assert const.mean == pytest.approx(0.7) and const.lo == pytest.approx(0.7) and const.hi == pytest.approx(0.7)
    small, big = rng.random(40), rng.random(4000)
    e_small, e_big = estimate(small, B), estimate(big, B)
    assert e_small.lo <= e_small.mean <= e_small.hi
    assert (e_big.hi - e_big.lo) < (e_small.hi - e_small.lo) / 5   # ~ 1/sqrt(N)
    # normal approximation: half width ~ 1.96 sd / sqrt(N)
    assert (e_big.hi - e_big.lo) / 2 == pytest.approx(1.96 * big.std() / np.sqrt(big.size), rel=0.15)
    first, again = estimate(small, B), estimate(small, B)            # seeded
    assert (first.lo, first.hi) == (again.lo, again.hi)
    assert np.isnan(estimate(small, BootstrapConfig(0)).lo)
    with pytest.raises(ConfigError):
        BootstrapConfig(confidence=1.5)


def test_paired_difference_and_seeds():
    rng = np.random.default_rng(1)
    a = rng.random(200)
    same = paired_difference(a, a, B)
    assert same.mean == 0 and same.lo == 0 and same.hi == 0
    shifted = paired_difference(a + 0.01, a, B)   # a constant shift is certain, however noisy the scenes
    assert shifted.mean == pytest.approx(0.01) and shifted.lo == pytest.approx(0.01) and shifted.hi == pytest.approx(0.01)
    unpaired_width = estimate(a + 0.01, B).hi - estimate(a + 0.01, B).lo
    assert unpaired_width > 0.05
    seeds = np.stack([a, a + 0.1, a + 0.2])
    e = estimate(seeds, B)
    assert e.n_seeds == 3 and e.mean == pytest.approx(a.mean() + 0.1)
    assert e.seed_std == pytest.approx(np.std([a.mean(), a.mean() + 0.1, a.mean() + 0.2], ddof=1))
    with pytest.raises(DataFormatError):
        paired_difference(a, a[:10], B)


def _scores(version, tokens, valid, rng):
    vals = {c: np.where(valid, rng.integers(0, 3, len(tokens)) / 2.0, np.nan) for c in CSV_COLUMNS[version]}
    if version == "v2":
        vals["two_frame_extended_comfort"][0] = np.nan
    return SceneScores(version, np.asarray(tokens, dtype=object), np.asarray(valid), vals)


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_navsim_csv_round_trip_and_summary_row(tmp_path, version):
    rng = np.random.default_rng(2)
    s = _scores(version, [f"t{i:03d}" for i in range(7)], [True] * 5 + [False, True], rng)
    text = scores_csv_text(s)
    lines = text.splitlines()
    assert lines[0] == ",token,valid," + ",".join(CSV_COLUMNS[version])
    assert lines[6].startswith("5,t005,False,,,")                 # an invalid row: empty metrics
    summary = lines[-1].split(",")
    assert summary[1] == {"v1": "average", "v2": "average_all_frames"}[version] and summary[2] == "False"
    assert float(summary[-1]) == pytest.approx(np.nanmean(s.column("score")))
    (tmp_path / "s.csv").write_text(text)
    back = read_scores_csv(tmp_path / "s.csv")
    assert back.benchmark == version and list(back.tokens) == list(s.tokens)
    for c in CSV_COLUMNS[version]:
        np.testing.assert_array_equal(back.column(c), s.column(c))
    # NAVSIM's own file (pandas index column) reads the same; a header without the index too
    (tmp_path / "n.csv").write_text("\n".join(line.split(",", 1)[1] for line in lines) + "\n")
    assert list(read_scores_csv(tmp_path / "n.csv").tokens) == list(s.tokens)
    (tmp_path / "bad.csv").write_text(",token,valid,foo,score\n0,a,True,1,1\n")
    with pytest.raises(DataFormatError, match="columns"):
        read_scores_csv(tmp_path / "bad.csv")


def test_metric_table_best_bold_deltas_and_invalid_note():
    rng = np.random.default_rng(3)
    tokens = [f"t{i}" for i in range(60)]
    a = _scores("v1", tokens, [True] * 60, rng)
    b = _scores("v1", tokens, [True] * 58 + [False] * 2, rng)
    t = metric_table("Table 3", ("Method", "#Traj."), [(("Vocab-only", "256"), [a]), (("CdDrive", "256+256"), [b])],
                     config=B, reference=("CdDrive", "256+256"))
    assert t.value_columns == ("NC", "DAC", "EP", "TTC", "Comf.", "PDMS")
    md = table_markdown(t)
    assert "invalid" in md and "Vocab-only / 256 0" in md and "CdDrive / 256+256 2" in md
    assert "Paired differences in PDMS against CdDrive / 256+256" in md
    pdms = [round(r.cells[-1].mean, 1) for r in t.rows]
    best_row = t.rows[int(np.argmax(pdms))].labels[0]
    assert any(line.startswith(f"| {best_row} ") and line.rstrip(" |").endswith("**") for line in md.splitlines())
    csv = table_csv(t).splitlines()
    assert csv[0].endswith("delta_PDMS,delta_PDMS_lo,delta_PDMS_hi") and csv[2].endswith(",,,")
    tex = table_latex(t)
    assert r"\#Traj." in tex and r"\textbf{" in tex and tex.count(r"\\") == 3
    with pytest.raises(DataFormatError, match="same scenes"):
        build_table("x", ("m",), ("ADE",), [RowInput(("a",), {"ADE": np.ones(3)}, 3, 0),
                                             RowInput(("b",), {"ADE": np.ones(4)}, 4, 0)])


def test_ade_table_lower_is_better():
    t = build_table("ADE", ("Refinement strategy",), ("ADE",),
                    [RowInput(("Regression",), {"ADE": np.full(5, 1.46)}, 5, 0),
                     RowInput(("Diffusion",), {"ADE": np.full(5, 1.05)}, 5, 0)],
                    config=B, scale=1.0, decimals=2, unit="m", higher_is_better=False)
    md = table_markdown(t)
    assert "**1.05 [1.05, 1.05]**" in md and "ADE ↓" in md and "lower is better" in md


def test_submission_pickle_loads_as_navsim_objects(monkeypatch):
    @dataclass
    class TrajectorySampling:
        num_poses: int = 8
        time_horizon: float = 4.0
        interval_length: float = 0.5

    @dataclass
    class Trajectory:
        poses: np.ndarray
        trajectory_sampling: TrajectorySampling

    for name, cls in (("navsim.common.dataclasses", Trajectory),
                      ("nuplan.planning.simulation.trajectory.trajectory_sampling", TrajectorySampling)):
        parts = name.split(".")
        for i in range(1, len(parts)):  # the parent packages import too
            monkeypatch.setitem(sys.modules, ".".join(parts[:i]), types.ModuleType(".".join(parts[:i])))
        mod = types.ModuleType(name)
        setattr(mod, cls.__name__, cls)
        monkeypatch.setitem(sys.modules, name, mod)
    info = SubmissionInfo("t", "a", "e", "i", "c")
    poses = np.arange(24, dtype=np.float64).reshape(8, 3)
    v1 = pickle.loads(submission_bytes(info, "v1", {"tok": (poses, 0.5)}))
    assert set(v1) == {"team_name", "authors", "email", "institution", "country / region", "predictions"}
    traj = v1["predictions"][0]["tok"]
    assert isinstance(traj, Trajectory) and traj.poses.dtype == np.float32 and np.array_equal(traj.poses, poses)
    assert traj.trajectory_sampling == TrajectorySampling(8, 4.0, 0.5)
    v2 = pickle.loads(submission_bytes(info, "v2", {"a": (poses, 0.5)}, {"b": (poses[:4], 0.5)}))
    assert list(v2["first_stage_predictions"][0]) == ["a"]
    assert v2["second_stage_predictions"][0]["b"].trajectory_sampling.num_poses == 4
    with pytest.raises(ConfigError, match="empty"):
        submission_bytes(SubmissionInfo("t"), "v1", {})
