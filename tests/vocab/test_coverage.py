"""Coverage: min-ADE / FDE to the ADE-nearest entry; statistics; the build-vocab stage end to end."""
import csv
import io

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pipelines.core.errors import ConfigError, ManifestMismatchError
from pipelines.core.manifest import read_manifest
from vocab.build import BuildVocabConfig, run_build_vocab, run_evaluate_vocab
from vocab.coverage import CSV_COLUMNS, coverage_csv, coverage_rows, nearest_entries
from matplotlib.image import imread
from vocab.trajectories import write_trajectories

from tables import make_table


def brute_force(expert, vocab):
    ade = np.array([[np.linalg.norm(e[:, :2] - v[:, :2], axis=1).mean() for v in vocab] for e in expert])
    k = ade.argmin(axis=1)
    fde = np.array([np.linalg.norm(expert[i, -1, :2] - vocab[k[i], -1, :2]) for i in range(len(expert))])
    return k, ade.min(axis=1), fde


@settings(max_examples=25, deadline=None)
@given(n_rows=st.integers(1, 30), k=st.integers(1, 12), n=st.integers(1, 9), chunk=st.integers(1, 7),
       seed=st.integers(0, 10_000))
def test_matches_brute_force_across_chunks(n_rows, k, n, chunk, seed):
    rng = np.random.default_rng(seed)
    expert, vocab = rng.normal(0, 5, (n_rows, n, 3)), rng.normal(0, 5, (k, n, 3))
    got = nearest_entries(expert, vocab, chunk_rows=chunk)
    kk, ade, fde = brute_force(expert, vocab)
    assert np.array_equal(got.nearest, kk)
    assert np.allclose(got.min_ade, ade) and np.allclose(got.min_fde, fde)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_permuting_the_vocabulary_permutes_indices_only(seed):
    rng = np.random.default_rng(seed)
    expert, vocab = rng.normal(0, 5, (20, 8, 3)), rng.normal(0, 5, (9, 8, 3))
    perm = rng.permutation(9)
    a, b = nearest_entries(expert, vocab), nearest_entries(expert, vocab[perm])
    assert np.array_equal(perm[b.nearest], a.nearest)
    assert np.allclose(a.min_ade, b.min_ade) and np.allclose(a.min_fde, b.min_fde)


def test_fde_is_of_the_ade_nearest_entry_not_the_min_over_entries():
    expert = np.zeros((1, 2, 3))
    expert[0, :, 0] = [1.0, 2.0]
    close_on_average = expert.copy()
    close_on_average[0, 0, 0], close_on_average[0, 1, 0] = 1.0, 2.9   # ADE 0.45, FDE 0.9
    close_at_end = expert.copy()
    close_at_end[0, 0, 0], close_at_end[0, 1, 0] = 3.0, 2.0          # ADE 1.0, FDE 0
    got = nearest_entries(expert, np.concatenate([close_on_average, close_at_end]))
    assert got.nearest[0] == 0 and np.isclose(got.min_ade[0], 0.45) and np.isclose(got.min_fde[0], 0.9)


def test_vocabulary_containing_the_expert_covers_it_exactly():
    expert = np.random.default_rng(0).normal(size=(10, 8, 3))
    got = nearest_entries(expert, expert[::-1])
    assert np.allclose(got.min_ade, 0) and np.array_equal(got.nearest, np.arange(10)[::-1])


def test_rows_per_command_and_csv():
    rng = np.random.default_rng(0)
    expert, vocab = rng.normal(0, 5, (40, 8, 3)), rng.normal(0, 5, (6, 8, 3))
    near = nearest_entries(expert, vocab)
    cmd = np.array([0] * 10 + [1] * 30)  # no right / unknown: those groups are left out
    rows = coverage_rows(near, cmd)
    assert [r.group for r in rows] == ["all", "left", "straight"] and [r.count for r in rows] == [40, 10, 30]
    assert np.isclose(rows[1].min_ade_mean_m, near.min_ade[:10].mean())
    assert np.isclose(rows[0].min_fde_p90_m, np.percentile(near.min_fde, 90))
    assert rows[0].min_ade_p50_m <= rows[0].min_ade_p90_m <= rows[0].min_ade_p99_m
    parsed = list(csv.DictReader(io.StringIO(coverage_csv(rows))))
    assert tuple(parsed[0]) == CSV_COLUMNS and parsed[2]["group"] == "straight" and parsed[2]["count"] == "30"


def test_mismatched_sampling_is_refused():
    with pytest.raises(ManifestMismatchError, match="8 poses, the vocabulary 6"):
        nearest_entries(np.zeros((2, 8, 3)), np.zeros((3, 6, 3)))


# ------------------------------------------------------------------ the stage
def test_build_vocab_stage_writes_everything(tmp_path):
    table = make_table(300, seed=4)
    write_trajectories(tmp_path / "t.parquet", table)
    res = run_build_vocab(tmp_path / "t.parquet", tmp_path / "v", BuildVocabConfig(k=16, png_width_px=200,
                                                                                 png_height_px=240))
    names = sorted(p.name for p in (tmp_path / "v").iterdir())
    assert names == ["coverage.csv", "manifest.json", "vocabulary.json", "vocabulary.npy", "vocabulary.png"]
    assert np.load(tmp_path / "v" / "vocabulary.npy").shape == (16, 8, 3)
    assert imread(tmp_path / "v" / "vocabulary.png").shape[:2] == (240, 200)
    m = read_manifest(tmp_path / "v", stage="build-vocab")
    assert m.dims == {"K": 16, "num_poses": 8, "interval_s": 0.5} and m.counts["trajectories"] == 300
    assert res.vocabulary.manifest.n_trajectories == 300 and res.coverage[0].group == "all"
    # Coverage of an existing vocabulary (e.g. WoTE's file) reproduces the same numbers.
    again = run_evaluate_vocab(tmp_path / "t.parquet", tmp_path / "v" / "vocabulary.npy", tmp_path / "e",
                               draw_png=False)
    assert np.isclose(again.coverage[0].min_ade_mean_m, res.coverage[0].min_ade_mean_m, atol=1e-5)


def test_build_vocab_k_too_large(tmp_path):
    write_trajectories(tmp_path / "t.parquet", make_table(20))
    with pytest.raises(ConfigError, match=r"only 20 trajectories.*--k 20 or less"):
        run_build_vocab(tmp_path / "t.parquet", tmp_path / "v", BuildVocabConfig(k=21))
    assert not (tmp_path / "v").exists()
