"""K-means over trajectories: determinism, recovery of clear clusters, feature space, bad K."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pipelines.core.errors import ConfigError, InvalidTrajectoryError
from vocab.kmeans import KMeansConfig, features_to_trajectories, fit_kmeans, trajectory_features


def prototypes():
    t = np.arange(1, 9)[:, None]
    straight = np.concatenate([5 * t, 0 * t, 0 * t], 1)
    slow = np.concatenate([1 * t, 0 * t, 0 * t], 1)
    left = np.concatenate([4 * t, 0.15 * t ** 2, 0.06 * t], 1)
    right = np.concatenate([4 * t, -0.15 * t ** 2, -0.06 * t], 1)
    return np.stack([straight, slow, left, right])  # (4, 8, 3)


def noisy(n_per=60, seed=0, scale=0.05):
    rng = np.random.default_rng(seed)
    protos = prototypes()
    data = np.repeat(protos, n_per, axis=0) + rng.normal(0, scale, (4 * n_per, 8, 3))
    return data, np.repeat(np.arange(4), n_per)


@pytest.mark.parametrize("algorithm", ["minibatch", "full"])
def test_deterministic_for_a_seed_and_seed_matters(algorithm):
    data = np.random.default_rng(3).normal(0, 5, (1500, 8, 3))
    cfg = KMeansConfig(k=12, algorithm=algorithm, seed=7)
    a, b = fit_kmeans(data, cfg), fit_kmeans(data, cfg)
    assert np.array_equal(a.centers, b.centers) and np.array_equal(a.labels, b.labels) and a.inertia == b.inertia
    c = fit_kmeans(data, KMeansConfig(k=12, algorithm=algorithm, seed=8))
    assert not np.array_equal(a.centers, c.centers)


@pytest.mark.parametrize("algorithm", ["minibatch", "full"])
def test_recovers_well_separated_clusters(algorithm):
    data, truth = noisy()
    fit = fit_kmeans(data, KMeansConfig(k=4, algorithm=algorithm, n_init=3, batch_size=64))
    protos = prototypes()
    # Every prototype has a centre within the noise level, and labels agree with the truth up to naming.
    d = np.linalg.norm((fit.centers[:, None] - protos[None]).reshape(4, 4, -1), axis=-1)  # (K, 4)
    assert d.min(axis=0).max() < 0.2
    mapping = d.argmin(axis=1)
    assert (mapping[fit.labels] == truth).all()
    assert fit.centers.shape == (4, 8, 3) and fit.labels.shape == (240,)


def test_inertia_is_feature_space_sse():
    data, _ = noisy(seed=1)
    fit = fit_kmeans(data, KMeansConfig(k=4, algorithm="full", heading_weight=2.0))
    feats = trajectory_features(data, 2.0)
    centers = trajectory_features(fit.centers, 2.0)
    sse = ((feats - centers[fit.labels]) ** 2).sum()
    assert np.isclose(fit.inertia, sse, rtol=1e-6)


@settings(max_examples=20, deadline=None)
@given(w=st.sampled_from([0.0, 0.5, 1.0, 10.0]), seed=st.integers(0, 1000))
def test_feature_round_trip(w, seed):
    traj = np.random.default_rng(seed).normal(size=(5, 8, 3))
    f = trajectory_features(traj, w)
    assert f.shape == (5, 24 if w else 16)
    back = features_to_trajectories(f, 8, w)
    assert np.allclose(back[..., :2], traj[..., :2])
    if w:
        assert np.allclose(back[..., 2], traj[..., 2])


def test_heading_weight_zero_uses_member_mean_heading():
    data, truth = noisy(seed=2)
    fit = fit_kmeans(data, KMeansConfig(k=4, algorithm="full", heading_weight=0.0))
    for k in range(4):
        assert np.allclose(fit.centers[k, :, 2], data[fit.labels == k, :, 2].mean(axis=0))


def test_heading_weight_changes_the_clustering():
    rng = np.random.default_rng(0)
    # Same positions, two heading groups: only a large heading weight separates them.
    xy = np.repeat(prototypes()[:1, :, :2], 200, axis=0) + rng.normal(0, 0.3, (200, 8, 2))
    h = np.where(np.arange(200)[:, None] < 100, -0.5, 0.5) * np.ones((200, 8))
    data = np.concatenate([xy, h[..., None]], axis=-1)
    heavy = fit_kmeans(data, KMeansConfig(k=2, algorithm="full", heading_weight=20.0))
    assert {tuple(np.unique(heavy.labels[:100])), tuple(np.unique(heavy.labels[100:]))} == {(0,), (1,)}


def test_k_larger_than_data_says_how_to_fix():
    with pytest.raises(ConfigError, match=r"only 10 trajectories.*--k 10 or less"):
        fit_kmeans(np.zeros((10, 8, 3)), KMeansConfig(k=11))


def test_bad_input_and_config():
    with pytest.raises(InvalidTrajectoryError, match="shape"):
        fit_kmeans(np.zeros((10, 8, 2)), KMeansConfig(k=2))
    bad = np.zeros((10, 8, 3))
    bad[4, 2, 0] = np.nan
    with pytest.raises(InvalidTrajectoryError, match="trajectory 4"):
        fit_kmeans(bad, KMeansConfig(k=2))
    for kwargs in ({"k": 0}, {"algorithm": "spectral"}, {"n_init": 0}, {"heading_weight": -1.0}):
        with pytest.raises(ConfigError):
            KMeansConfig(**kwargs)
