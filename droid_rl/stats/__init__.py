"""Statistics of the experimental protocol (docs/protocol.md, supplement §§2–3).

* assumption checks: :func:`normality` (Shapiro–Wilk), :func:`homoscedasticity` (Levene);
* method comparison with demonstrations as blocks: :func:`friedman` (scipy), :func:`nemenyi_vs`
  (scikit-posthocs, signed statistic), :func:`compare_methods` (both), :func:`apa_table`
  (supplement Tables 2–3 as markdown or LaTeX);
* demonstrator heterogeneity: :func:`permanova_pairwise` (scikit-bio, Holm via statsmodels), and
  :func:`demonstrator_heterogeneity` on demonstrations, one sample per episode.
"""

from droid_rl.stats.assumptions import AssumptionCheck, homoscedasticity, normality
from droid_rl.stats.comparison import MetricComparison, compare_methods
from droid_rl.stats.friedman import FriedmanResult, friedman, mean_ranks
from droid_rl.stats.heterogeneity import (
    EpisodeFeatures,
    demonstrator_heterogeneity,
    episode_features,
)
from droid_rl.stats.nemenyi import NemenyiComparison, nemenyi_vs
from droid_rl.stats.permanova import PairwisePermanova, permanova_pairwise
from droid_rl.stats.tables import apa_table

__all__ = [
    "AssumptionCheck",
    "EpisodeFeatures",
    "FriedmanResult",
    "MetricComparison",
    "NemenyiComparison",
    "PairwisePermanova",
    "apa_table",
    "compare_methods",
    "demonstrator_heterogeneity",
    "episode_features",
    "friedman",
    "homoscedasticity",
    "mean_ranks",
    "nemenyi_vs",
    "normality",
    "permanova_pairwise",
]
