"""droid_rl.stats against independent computations: textbook formulas, Demšar's (2006) critical
values, the normal distribution, and Holm's step-down rule written out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as ss

from droid_rl.errors import DroidInputError
from droid_rl.stats import (
    AssumptionCheck,
    MetricComparison,
    PairwisePermanova,
    apa_table,
    compare_methods,
    friedman,
    homoscedasticity,
    mean_ranks,
    nemenyi_vs,
    normality,
    permanova_pairwise,
)

METHODS = ["AVRIL Batch", "AVRIL Single", "MSRD", "DROID"]

# Within-block ranks written by hand (10 demonstrations x 4 methods, no ties; rank 1 = smallest).
RANKS = np.array(
    [
        [2, 3, 4, 1],
        [3, 2, 4, 1],
        [2, 4, 3, 1],
        [4, 3, 2, 1],
        [1, 3, 4, 2],
        [3, 4, 2, 1],
        [2, 3, 4, 1],
        [4, 2, 3, 1],
        [3, 4, 1, 2],
        [2, 4, 3, 1],
    ]
)
# Column sums by hand: 26, 32, 30, 12 (total 100 = n k (k+1) / 2). Mean ranks 2.6, 3.2, 3.0, 1.2.
RANK_SUMS = np.array([26.0, 32.0, 30.0, 12.0])
# Latin-square ranks: every method has rank sum 20, so the Friedman statistic is exactly 0.
BALANCED_RANKS = np.array([[1, 2, 3, 4], [2, 3, 4, 1], [3, 4, 1, 2], [4, 1, 2, 3]] * 2)


def _values(ranks: np.ndarray) -> np.ndarray:
    """A metric table with the given within-row ranks: a monotone map of the rank plus a per-block
    offset (blocks differ in difficulty, which a blocked test must ignore)."""
    offsets = 10.0 * np.arange(ranks.shape[0])[:, None]
    return offsets + np.sqrt(ranks.astype(float)) * 1.7


# ---------------------------------------------------------------------------------- Friedman


def test_friedman_equals_textbook_formula() -> None:
    n, k = RANKS.shape
    assert RANK_SUMS.sum() == n * k * (k + 1) / 2  # the hand-written sums are consistent
    np.testing.assert_array_equal(RANKS.sum(axis=0), RANK_SUMS)
    chi2 = 12.0 / (n * k * (k + 1)) * np.sum(RANK_SUMS**2) - 3.0 * n * (k + 1)
    assert chi2 == pytest.approx(14.64)  # 0.06 * 2744 - 150, by hand
    res = friedman(_values(RANKS), METHODS)
    assert res.statistic == pytest.approx(chi2, rel=1e-12)
    assert res.dof == k - 1 == 3
    assert res.p_value == pytest.approx(ss.chi2.sf(chi2, 3), rel=1e-12)
    assert res.significant and res.n_blocks == n and res.n_methods == k
    assert res.mean_ranks == pytest.approx(dict(zip(METHODS, RANK_SUMS / n)))
    assert mean_ranks(_values(RANKS), METHODS) == pytest.approx(dict(zip(METHODS, RANK_SUMS / n)))


def test_friedman_three_methods_closed_form_p_value() -> None:
    # dof = 2: the chi-square survival function is exp(-x / 2).
    ranks = np.array(
        [[3, 2, 1], [2, 3, 1], [3, 1, 2], [3, 2, 1], [1, 3, 2], [3, 2, 1], [1, 3, 2], [3, 2, 1]]
    )
    sums = np.array([19.0, 18.0, 11.0])  # by hand
    np.testing.assert_array_equal(ranks.sum(axis=0), sums)
    n, k = ranks.shape
    chi2 = 12.0 / (n * k * (k + 1)) * np.sum(sums**2) - 3.0 * n * (k + 1)  # = 4.75
    res = friedman(_values(ranks), ["A", "B", "DROID"])
    assert res.statistic == pytest.approx(4.75)
    assert res.statistic == pytest.approx(chi2)
    assert res.p_value == pytest.approx(math.exp(-4.75 / 2))
    assert not res.significant  # p = 0.093 > 0.05


def test_friedman_balanced_table_is_zero_and_not_significant() -> None:
    res = friedman(_values(BALANCED_RANKS), METHODS)
    assert res.statistic == pytest.approx(0.0, abs=1e-12)
    assert res.p_value == pytest.approx(1.0)
    assert not res.significant


# ----------------------------------------------------------------------------------- Nemenyi


def test_demsar_critical_values_match_the_studentized_range_convention() -> None:
    # Demšar (2006), Table 5(a): q_0.05 for k = 2..10 (Nemenyi critical values).
    demsar = {
        2: 1.960,
        3: 2.343,
        4: 2.569,
        5: 2.728,
        6: 2.850,
        7: 2.949,
        8: 3.031,
        9: 3.102,
        10: 3.164,
    }
    for k, q in demsar.items():
        assert ss.studentized_range.ppf(0.95, k, np.inf) / math.sqrt(2) == pytest.approx(
            q, abs=1.5e-3
        )


def test_nemenyi_equals_mean_rank_computation() -> None:
    n, k = RANKS.shape
    r = RANK_SUMS / n
    se = math.sqrt(k * (k + 1) / (6.0 * n))  # = sqrt(1/3)
    res = nemenyi_vs(_values(RANKS), METHODS, higher_is_better=False)
    assert list(res) == ["AVRIL Batch", "AVRIL Single", "MSRD"]
    for j, name in enumerate(METHODS[:3]):
        comp = res[name]
        z = (r[j] - r[3]) / se  # DROID has the lower (better) mean rank: positive
        assert comp.statistic == pytest.approx(z, rel=1e-12)
        assert comp.statistic > 0 and comp.reference_better
        assert comp.p_value == pytest.approx(
            ss.studentized_range.sf(abs(z) * math.sqrt(2), k, np.inf), rel=1e-9
        )
        assert comp.mean_rank_reference == pytest.approx(1.2)
        assert comp.mean_rank_baseline == pytest.approx(r[j])
        # Demšar's critical difference CD = q_0.05 * se with q_0.05 = 2.569 for k = 4: a pair is
        # significant exactly when its mean-rank difference exceeds CD
        # (here 1.4 < 1.483 < 1.8, 2.0).
        cd = 2.569 * se
        assert comp.significant == (r[j] - r[3] > cd)
    assert [res[m].significant for m in METHODS[:3]] == [False, True, True]


def test_nemenyi_sign_follows_metric_direction() -> None:
    lower = nemenyi_vs(_values(RANKS), METHODS, higher_is_better=False)
    higher = nemenyi_vs(_values(RANKS), METHODS, higher_is_better=True)
    for name in lower:
        assert higher[name].statistic == pytest.approx(-lower[name].statistic)
        assert higher[name].p_value == pytest.approx(lower[name].p_value)
        assert not higher[name].reference_better


def test_nemenyi_two_methods_reduces_to_a_normal_test() -> None:
    # k = 2: z = ΔR̄ sqrt(n), and the studentized range of two normals gives p = 2 (1 − Φ(z)).
    ranks = np.array([[1, 2]] * 7 + [[2, 1]] * 3)
    n = ranks.shape[0]
    delta = (3 * 2 + 7 * 1) / n - (7 * 2 + 3 * 1) / n  # DROID (col 0) minus baseline: -0.4
    res = nemenyi_vs(_values(ranks), ["DROID", "B"], higher_is_better=False)["B"]
    z = -delta * math.sqrt(n)
    assert res.statistic == pytest.approx(z)
    assert res.p_value == pytest.approx(2 * ss.norm.sf(z), rel=1e-6)


def test_nemenyi_reference_position_does_not_matter() -> None:
    values = _values(RANKS)
    order = [3, 0, 2, 1]
    shuffled = nemenyi_vs(values[:, order], [METHODS[i] for i in order], higher_is_better=False)
    base = nemenyi_vs(values, METHODS, higher_is_better=False)
    for name in base:
        assert shuffled[name].statistic == pytest.approx(base[name].statistic)
        assert shuffled[name].p_value == pytest.approx(base[name].p_value)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: friedman(np.array([[1.0, np.nan, 2.0]] * 4), ["a", "b", "c"]), "finite"),
        (lambda: friedman(np.ones((2, 3)) + np.arange(3), ["a", "b", "c"]), "at least 3 blocks"),
        (
            lambda: friedman(np.random.default_rng(0).random((5, 2)), ["a", "b"]),
            "at least 3 methods",
        ),
        (lambda: friedman(np.random.default_rng(0).random((5, 3)), ["a", "b"]), "method_names"),
        (lambda: friedman(np.random.default_rng(0).random((5, 3)), ["a", "a", "b"]), "unique"),
        (lambda: friedman(np.arange(6.0), ["a", "b", "c"]), "n_blocks, n_methods"),
        (lambda: friedman(np.ones((5, 3)), ["a", "b", "c"]), "tied"),
        (
            lambda: friedman(np.random.default_rng(0).random((5, 3)), ["a", "b", "c"], alpha=1.5),
            "alpha",
        ),
        (
            lambda: nemenyi_vs(np.ones((5, 1)), ["DROID"], higher_is_better=True),
            "at least 2 methods",
        ),
        (
            lambda: nemenyi_vs(
                np.random.default_rng(0).random((5, 3)), ["a", "b", "c"], higher_is_better=True
            ),
            "reference",
        ),
        (
            lambda: nemenyi_vs(
                np.random.default_rng(0).random((5, 2)), ["DROID", "b"], higher_is_better="yes"
            ),
            "higher_is_better",
        ),
        (
            lambda: nemenyi_vs(
                np.random.default_rng(0).random((2, 2)), ["DROID", "b"], higher_is_better=True
            ),
            "blocks",
        ),
    ],
)
def test_bad_tables_raise(call, match: str) -> None:
    with pytest.raises(DroidInputError, match=match):
        call()


# ------------------------------------------------------------------------------- assumptions


def test_assumption_checks_detect_what_they_test() -> None:
    rng = np.random.default_rng(11)
    normal = normality(rng.standard_normal(200))
    skewed = normality(rng.exponential(size=200))
    assert isinstance(normal, AssumptionCheck) and normal.test == "shapiro-wilk"
    assert 0.0 < normal.statistic <= 1.0
    assert not normal.rejected and skewed.rejected
    same = homoscedasticity(
        [rng.standard_normal(60), rng.standard_normal(60), rng.standard_normal(60)]
    )
    different = homoscedasticity([rng.standard_normal(60), 5.0 * rng.standard_normal(60)])
    assert not same.rejected and different.rejected
    assert different.statistic > same.statistic


def test_assumption_checks_reject_bad_input() -> None:
    with pytest.raises(DroidInputError, match="x"):
        normality([1.0, 2.0])
    with pytest.raises(DroidInputError, match="finite"):
        normality([1.0, np.nan, 2.0, 3.0])
    with pytest.raises(DroidInputError, match="at least 2 groups"):
        homoscedasticity([np.arange(5.0)])
    with pytest.raises(DroidInputError, match="groups\\[1\\]"):
        homoscedasticity([np.arange(5.0), np.array([1.0])])
    with pytest.raises(DroidInputError, match="ndarray"):
        homoscedasticity(np.zeros((5, 3)))


# -------------------------------------------------------------------------------- APA tables


@pytest.fixture(scope="module")
def results() -> dict[str, dict[str, MetricComparison]]:
    significant = compare_methods(_values(RANKS), METHODS, higher_is_better=False)
    balanced = compare_methods(_values(BALANCED_RANKS), METHODS, higher_is_better=False)
    log_lik = compare_methods(_values(RANKS), METHODS, higher_is_better=True)
    return {
        "Diverse Demonstration Modeling": {
            "Frechet Distance": significant,
            "Log Likelihood": log_lik,
        },
        "Reward": {"Frechet Distance": balanced, "Log Likelihood": log_lik},
    }


def test_apa_markdown_marks_significance_like_the_supplement(results) -> None:
    text = apa_table(results, title="CartPole")
    lines = text.splitlines()
    se = math.sqrt(4 * 5 / 60)
    z_batch, z_single, z_msrd = 1.4 / se, 2.0 / se, 1.8 / se  # 2.42 (n.s.), 3.46, 3.12
    assert lines[0] == "**CartPole**"
    assert "| Benchmark Method | Frechet Distance | Log Likelihood |" in lines
    assert "| **Diverse Demonstration Modeling (n = 10)** |  |  |" in lines
    diverse = lines.index("| **Diverse Demonstration Modeling (n = 10)** |  |  |")
    # The Reward section mixes tables of 8 and 10 demonstrations: n is shown as a range.
    reward = lines.index("| **Reward (n = 8–10)** |  |  |")
    # Significant Friedman in roman; significant post-hoc in roman, non-significant in italics;
    # the log-likelihood column has the same ranks read "higher is better": negative signs.
    assert lines[diverse + 1] == "| Friedman | 14.64 | 14.64 |"
    assert lines[diverse + 2] == f"| DROID vs AVRIL Batch | *{z_batch:.2f}* | *-{z_batch:.2f}* |"
    assert lines[diverse + 3] == f"| DROID vs AVRIL Single | {z_single:.2f} | -{z_single:.2f} |"
    assert lines[diverse + 4] == f"| DROID vs MSRD | {z_msrd:.2f} | -{z_msrd:.2f} |"
    # Non-significant Friedman: italic statistic and no post-hoc analysis.
    assert lines[reward + 1] == "| Friedman | *0.00* | 14.64 |"
    assert lines[reward + 2] == f"| DROID vs AVRIL Batch | N/A | *-{z_batch:.2f}* |"
    assert lines[reward + 3].startswith("| DROID vs AVRIL Single | N/A |")
    assert "d.o.f. = 3" in text and "Italics: not significant" in text


def test_apa_latex(results) -> None:
    text = apa_table(results, fmt="latex", title="Mars_Path Planning", decimals=3)
    se = math.sqrt(4 * 5 / 60)
    assert text.startswith(r"\begin{table}")
    assert r"\caption{Mars\_Path Planning}" in text
    assert r"\toprule" in text and r"\bottomrule" in text and r"\end{tabular}" in text
    assert r"\multicolumn{3}{l}{\textbf{Reward ($n = 8--10$)}} \\" in text
    assert r"Friedman & \textit{0.000} & 14.640 \\" in text
    assert rf"DROID vs AVRIL Batch & N/A & \textit{{$-${1.4 / se:.3f}}} \\" in text
    assert rf"DROID vs AVRIL Single & {2.0 / se:.3f} & $-${2.0 / se:.3f} \\" in text


def test_apa_table_rejects_bad_input(results) -> None:
    with pytest.raises(DroidInputError, match="fmt"):
        apa_table(results, fmt="html")
    with pytest.raises(DroidInputError, match="MetricComparison"):
        apa_table({"Reward": {"KL": 3.0}})
    with pytest.raises(DroidInputError, match="results"):
        apa_table({})
    other = compare_methods(
        _values(RANKS), ["A", "B", "C", "Mine"], higher_is_better=False, reference="Mine"
    )
    with pytest.raises(DroidInputError, match="single reference"):
        apa_table({"x": {"KL": other}, **results})


# ---------------------------------------------------------------------------------- PERMANOVA


@pytest.fixture(scope="module")
def planner_features() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(21)
    a = rng.standard_normal((25, 4))
    b = rng.standard_normal((25, 4))  # same distribution as a
    c = rng.standard_normal((25, 4)) + np.array([2.5, 0.0, -2.0, 0.0])  # shifted centroid
    # Features in wildly different units, as path features are (metres, percent, radians).
    features = np.vstack([a, b, c]) * np.array([1.0, 100.0, 0.01, 5.0])
    groups = np.repeat(["planner_a", "planner_b", "planner_c"], 25)
    return features, groups


def test_permanova_separates_different_groups_only(planner_features) -> None:
    features, groups = planner_features
    res = permanova_pairwise(features, groups, permutations=199, seed=0)
    assert isinstance(res, PairwisePermanova)
    assert res.labels == ("planner_a", "planner_b", "planner_c")
    p = res.p_adjusted
    assert p.loc["planner_a", "planner_c"] < 0.05 and p.loc["planner_b", "planner_c"] < 0.05
    assert p.loc["planner_a", "planner_b"] > 0.05
    assert bool(res.significant.loc["planner_a", "planner_c"]) and not bool(
        res.significant.loc["planner_a", "planner_b"]
    )
    np.testing.assert_array_equal(p.to_numpy(), p.to_numpy().T)
    assert np.all(np.isnan(np.diag(p.to_numpy())))
    assert res.statistic.loc["planner_a", "planner_c"] > res.statistic.loc["planner_a", "planner_b"]


def test_holm_adjustment_is_the_step_down_rule(planner_features) -> None:
    features, groups = planner_features
    res = permanova_pairwise(features, groups, permutations=199, seed=3)
    iu = np.triu_indices(3, 1)
    raw = res.p_raw.to_numpy()[iu]
    adjusted = res.p_adjusted.to_numpy()[iu]
    assert np.all(adjusted >= raw - 1e-15)
    order = np.argsort(raw, kind="stable")
    assert np.all(np.diff(adjusted[order]) >= -1e-15)  # monotone in the raw p-values
    # Holm by hand: p_(i) -> max_{j <= i} min(1, (m - j + 1) p_(j)), m = 3 tests.
    m = raw.size
    running, expected = 0.0, np.empty(m)
    for rank, idx in enumerate(order):
        running = max(running, min(1.0, (m - rank) * raw[idx]))
        expected[idx] = running
    np.testing.assert_allclose(adjusted, expected)
    # Permutation p-values lie on the grid (1 + count) / (1 + permutations).
    np.testing.assert_allclose((raw * 200) % 1, 0.0, atol=1e-9)


def test_permanova_is_seeded_and_unit_free(planner_features) -> None:
    features, groups = planner_features
    first = permanova_pairwise(features, groups, permutations=99, seed=5)
    again = permanova_pairwise(features, groups, permutations=99, seed=5)
    rescaled = permanova_pairwise(
        features * np.array([1e3, 1e-2, 7.0, 1.0]), groups, permutations=99, seed=5
    )
    np.testing.assert_array_equal(first.p_raw.to_numpy(), again.p_raw.to_numpy())
    # Standardised features: the units of a feature do not change the test.
    np.testing.assert_allclose(first.statistic.to_numpy(), rescaled.statistic.to_numpy(), rtol=1e-9)
    np.testing.assert_array_equal(first.p_raw.to_numpy(), rescaled.p_raw.to_numpy())


def test_permanova_rejects_bad_input(planner_features) -> None:
    features, groups = planner_features
    with pytest.raises(DroidInputError, match="at least 2 distinct groups"):
        permanova_pairwise(features, np.repeat("x", len(groups)))
    with pytest.raises(DroidInputError, match="at least 2 samples per group"):
        permanova_pairwise(features, np.append(groups[:-1], "lonely"))
    with pytest.raises(DroidInputError, match="groups"):
        permanova_pairwise(features, groups[:-1])
    bad = features.copy()
    bad[0, 0] = np.nan
    with pytest.raises(DroidInputError, match="finite"):
        permanova_pairwise(bad, groups)
    with pytest.raises(DroidInputError, match="permutations"):
        permanova_pairwise(features, groups, permutations=0)


def test_permanova_refuses_too_few_permutations_for_holm() -> None:
    # 8 groups = 28 pairs: with 499 permutations the smallest Holm-adjusted p is 28/500 = 0.056,
    # so no pair could be significant at 0.05 — a silent loss of power, refused instead.
    rng = np.random.default_rng(0)
    x = rng.standard_normal((80, 3))
    groups = np.repeat(np.arange(8), 10)
    with pytest.raises(DroidInputError, match="permutations: with 28 pairs"):
        permanova_pairwise(x, groups, permutations=499)
