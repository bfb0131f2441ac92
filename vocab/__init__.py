"""Trajectory vocabularies: the expert-trajectory table, K-means, the vocabulary file, coverage.

Modules:
    trajectories  the expert-trajectory Parquet table (schema, writer, validating reader)
    extract       stage `cddrive extract`: scenes of a split -> expert-trajectory table
    kmeans        K-means (full and mini-batch, scikit-learn) in the flattened (x, y, w * heading) space
    vocabulary    the vocabulary file: (K, n, 3) float32 .npy + JSON manifest; WoTE/DiffusionDrive loader
    coverage      min-ADE / FDE of the expert trajectories to their nearest vocabulary entry
    plot          the vocabulary drawn top-down (matplotlib)
    build         stage `cddrive build-vocab`: table -> vocabulary + coverage report
"""
