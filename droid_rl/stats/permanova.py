"""Heterogeneity of demonstrators: pairwise PERMANOVA, Holm–Bonferroni corrected (supplement §2).

For every pair of groups (rover planners, CartPole demonstrators) the test asks whether the
centroid and dispersion of their path features are the same, using
:func:`skbio.stats.distance.permanova` on Euclidean distances between standardised features; the
family of pairwise p-values is corrected with Holm's method
(:func:`statsmodels.stats.multitest.multipletests`).
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np
import pandas as pd
from scipy.spatial.distance import pdist, squareform
from statsmodels.stats.multitest import multipletests

from droid_rl.errors import DroidInputError
from droid_rl.stats._validation import check_alpha

__all__ = ["PairwisePermanova", "permanova_pairwise"]


@dataclass(frozen=True)
class PairwisePermanova:
    """Pairwise PERMANOVA results; every matrix is symmetric [g, g] with the group labels as index
    and columns and NaN on the diagonal (a group is not tested against itself).

    Attributes:
        labels: the g group labels (sorted), as strings.
        p_adjusted: Holm-adjusted p-values.
        p_raw: unadjusted permutation p-values.
        statistic: PERMANOVA pseudo-F statistics.
        permutations: permutations per test (the smallest attainable p is 1 / (permutations + 1)).
        alpha: significance level of ``significant``.
    """

    labels: tuple[str, ...]
    p_adjusted: pd.DataFrame
    p_raw: pd.DataFrame
    statistic: pd.DataFrame
    permutations: int
    alpha: float

    @property
    def significant(self) -> pd.DataFrame:
        """Boolean matrix: adjusted p < alpha (the two groups differ); False on the diagonal."""
        return self.p_adjusted.lt(self.alpha)


def _standardise(x: np.ndarray) -> np.ndarray:
    """Z-score each feature over all samples; constant features become 0 (no distance)."""
    centred = x - x.mean(axis=0)
    std = x.std(axis=0, ddof=1)
    # Dividing a zero column by 1 keeps it zero instead of producing NaN.
    return centred / np.where(std > 0, std, 1.0)


def permanova_pairwise(
    features: np.ndarray,
    groups: np.ndarray,
    *,
    permutations: int = 999,
    seed: int = 0,
    alpha: float = 0.05,
) -> PairwisePermanova:
    """Pairwise PERMANOVA between every pair of groups, Holm-corrected.

    Features are standardised (z-scores over *all* samples, so every pair is measured on one common
    scale and features in different units weigh alike), Euclidean distances form a
    :class:`skbio.DistanceMatrix`, and for each pair of groups PERMANOVA runs on the sub-matrix of
    their samples. Each pair gets its own generator spawned from
    ``numpy.random.SeedSequence(seed)``, so the whole result is reproducible and the pairs'
    permutations are independent.

    Args:
        features: path features, shape [n, f] (n samples, f features), finite.
        groups: group label of each sample, shape [n]; at least 2 groups with >= 2 samples each.
        permutations: permutations per test (>= 1; 999 gives p-values down to 0.001).
        seed: seed of the permutations.
        alpha: significance level of :attr:`PairwisePermanova.significant`.

    Returns:
        :class:`PairwisePermanova` with adjusted p-values, raw p-values and pseudo-F matrices.
    """
    alpha = check_alpha(alpha)
    if (
        isinstance(permutations, bool)
        or not isinstance(permutations, (int, np.integer))
        or permutations < 1
    ):
        raise DroidInputError(f"permutations: expected an integer >= 1, got {permutations!r}")
    try:
        x = np.asarray(features, dtype=float)
    except (TypeError, ValueError) as exc:
        raise DroidInputError(
            f"features: expected a numeric array of shape [n, f], got {type(features).__name__}"
        ) from exc
    if x.ndim != 2 or x.shape[1] < 1:
        raise DroidInputError(f"features: expected shape [n, f], got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise DroidInputError("features: expected finite values, found NaN or inf")
    g = np.asarray(groups)
    if g.ndim != 1 or g.shape[0] != x.shape[0]:
        raise DroidInputError(f"groups: expected shape [n] = [{x.shape[0]}], got shape {g.shape}")
    labels_raw, codes, counts = np.unique(g, return_inverse=True, return_counts=True)
    labels = tuple(str(label) for label in labels_raw)
    if len(set(labels)) != len(labels):
        raise DroidInputError(
            f"groups: labels collide once converted to strings: {list(labels_raw)}"
        )
    if len(labels) < 2:
        raise DroidInputError(f"groups: expected at least 2 distinct groups, got {len(labels)}")
    if np.any(counts < 2):
        small = [labels[i] for i in np.flatnonzero(counts < 2)]
        raise DroidInputError(
            f"groups: expected at least 2 samples per group, groups {small} have fewer"
        )

    z = _standardise(x)
    distances = squareform(pdist(z, metric="euclidean"))
    if not np.any(distances > 0):
        raise DroidInputError("features: every sample is identical; PERMANOVA is undefined")

    pairs = list(combinations(range(len(labels)), 2))
    # A permutation p-value is at least 1 / (permutations + 1), and Holm multiplies the smallest by
    # the number of pairs: below this many permutations no pair could ever come out significant.
    floor = len(pairs) / (permutations + 1)
    if floor >= alpha:
        raise DroidInputError(
            f"permutations: with {len(pairs)} pairs the Holm-adjusted p-values cannot fall below "
            f"{len(pairs)}/(permutations + 1) = {floor:.3g} >= alpha = {alpha}; use at least "
            f"{int(np.ceil(len(pairs) / alpha))} permutations"
        )
    # imported here, on first use: scikit-bio's bundled OpenMP runtime reads OMP_NUM_THREADS
    # once, when it loads, so the value the caller set at run time (droid_rl.protocol.sweep) is
    # the one it sees, not whatever the environment held when droid_rl.stats was imported
    from skbio.stats.distance import DistanceMatrix, permanova

    children = np.random.SeedSequence(seed).spawn(len(pairs))
    raw = np.empty(len(pairs))
    fstat = np.empty(len(pairs))
    for index, ((a, b), child) in enumerate(zip(pairs, children)):
        members = np.flatnonzero((codes == a) | (codes == b))
        sub = DistanceMatrix(distances[np.ix_(members, members)], ids=[str(i) for i in members])
        result = permanova(
            sub,
            [labels[c] for c in codes[members]],
            permutations=int(permutations),
            seed=np.random.default_rng(child),
        )
        raw[index] = float(result["p-value"])
        fstat[index] = float(result["test statistic"])
    # Holm controls the family-wise error over all g(g−1)/2 pairwise tests.
    adjusted = multipletests(raw, alpha=alpha, method="holm")[1]

    def matrix(values: np.ndarray) -> pd.DataFrame:
        out = np.full((len(labels), len(labels)), np.nan)
        for (a, b), v in zip(pairs, values):
            out[a, b] = out[b, a] = v
        return pd.DataFrame(out, index=list(labels), columns=list(labels))

    return PairwisePermanova(
        labels=labels,
        p_adjusted=matrix(adjusted),
        p_raw=matrix(raw),
        statistic=matrix(fstat),
        permutations=int(permutations),
        alpha=alpha,
    )
