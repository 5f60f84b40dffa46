"""APA-style tables of Friedman / Nemenyi results, like supplement Tables 2 and 3.

Layout: one column per metric; per experiment a section header with its n (number of
demonstrations = blocks), a "Friedman" row with the chi-square statistic and one
"<reference> vs <baseline>" row per baseline with the signed Nemenyi statistic (positive: the
reference ranks better). As in the supplement, a statistic that is not significant is set in
italics, and when the Friedman test of a metric is not significant no post-hoc result is reported
("N/A").
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal

from droid_rl.errors import DroidInputError
from droid_rl.stats.comparison import MetricComparison

__all__ = ["apa_table"]

_MISSING = "—"
_NA = "N/A"
_LATEX_SPECIAL = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
}


def _latex_escape(text: str) -> str:
    return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in text)


def _ordered_union(groups: list[list[str]]) -> list[str]:
    seen: dict[str, None] = {}
    for group in groups:
        for item in group:
            seen.setdefault(item, None)
    return list(seen)


def _validate(sections: object) -> tuple[str, list[str], list[str]]:
    if not isinstance(sections, Mapping) or len(sections) == 0:
        raise DroidInputError(
            "results: expected a non-empty mapping experiment -> {metric -> MetricComparison}"
        )
    references: set[str] = set()
    metric_lists: list[list[str]] = []
    baseline_lists: list[list[str]] = []
    for experiment, metrics in sections.items():
        if not isinstance(metrics, Mapping) or len(metrics) == 0:
            raise DroidInputError(
                f"results[{experiment!r}]: expected a non-empty mapping metric -> MetricComparison"
            )
        for metric, comparison in metrics.items():
            if not isinstance(comparison, MetricComparison):
                raise DroidInputError(
                    f"results[{experiment!r}][{metric!r}]: expected a MetricComparison "
                    f"(see droid_rl.stats.compare_methods), got {type(comparison).__name__}"
                )
            references.add(comparison.reference)
            baseline_lists.append(list(comparison.posthoc))
        metric_lists.append([str(m) for m in metrics])
    if len(references) != 1:
        raise DroidInputError(
            f"results: expected a single reference method, got {sorted(references)}"
        )
    return references.pop(), _ordered_union(metric_lists), _ordered_union(baseline_lists)


def _n_label(metrics: Mapping[str, MetricComparison], dash: str = "–") -> str:
    """The section's n; a range when metrics were computed on different numbers of blocks."""
    ns = sorted({c.n_blocks for c in metrics.values()})
    return f"{ns[0]}" if len(ns) == 1 else f"{ns[0]}{dash}{ns[-1]}"


def _md_escape(text: str) -> str:
    return str(text).replace("|", "\\|")


def _cells(
    metrics: Mapping[str, MetricComparison],
    metric_names: list[str],
    baselines: list[str],
    decimals: int,
) -> list[tuple[str, list[tuple[str, bool]]]]:
    """Rows of (label, [(text, italic)]) for one experiment, before markup."""
    by_name = {str(k): v for k, v in metrics.items()}

    def number(x: float) -> str:
        return f"{x:.{decimals}f}"

    friedman_row: list[tuple[str, bool]] = []
    for metric in metric_names:
        comp = by_name.get(metric)
        if comp is None:
            friedman_row.append((_MISSING, False))
        else:
            friedman_row.append((number(comp.friedman.statistic), not comp.friedman.significant))
    rows = [("Friedman", friedman_row)]
    reference = next(iter(by_name.values())).reference
    for baseline in baselines:
        row: list[tuple[str, bool]] = []
        for metric in metric_names:
            comp = by_name.get(metric)
            if comp is None or baseline not in comp.posthoc:
                row.append((_MISSING, False))
            elif not comp.friedman.significant:
                row.append((_NA, False))
            else:
                post = comp.posthoc[baseline]
                row.append((number(post.statistic), not post.significant))
        rows.append((f"{reference} vs {baseline}", row))
    return rows


def _note(
    sections: Mapping[str, Mapping[str, MetricComparison]], reference: str, *, latex: bool
) -> str:
    comps = [c for metrics in sections.values() for c in metrics.values()]
    dofs = sorted({c.friedman.dof for c in comps})
    alphas = sorted({c.friedman.alpha for c in comps})
    if latex:
        ref = _latex_escape(reference)
        alpha_sym, minus = r"$\alpha$", "$-$"
        z = r"$z = \Delta\bar{R} / \sqrt{k(k+1)/(6n)}$"
    else:
        ref, alpha_sym, minus = reference, "α", "−"
        z = "z = ΔR̄ / √(k(k+1)/(6n))"
    dof = str(dofs[0]) if len(dofs) == 1 else f"methods {minus} 1"
    alpha = f"{alphas[0]:g}" if len(alphas) == 1 else "as set per test"
    return (
        f"Friedman test ({alpha_sym} = {alpha}, d.o.f. = {dof}) with demonstrations as blocks, "
        "then "
        f"post-hoc Nemenyi tests ({alpha_sym} = {alpha}) of {ref} against each baseline. Post-hoc "
        f"entries are the signed statistic {z} from the mean ranks, positive where {ref} ranks "
        f"better. Italics: not significant; N/A: Friedman not significant, no post-hoc test."
    )


def apa_table(
    results: Mapping[str, Mapping[str, MetricComparison]],
    *,
    fmt: Literal["markdown", "latex"] = "markdown",
    title: str | None = None,
    decimals: int = 2,
    note: bool = True,
    first_column: str = "Benchmark Method",
) -> str:
    """Render Friedman / Nemenyi results as an APA-style table (supplement Tables 2 and 3).

    Args:
        results: experiment name -> (metric name -> :class:`MetricComparison`), in display order,
            e.g. ``{"Diverse Demonstration Modeling": {"Frechet Distance": cmp, ...}, ...}``.
            Columns are the union of the metrics; rows per experiment are "Friedman" and one
            "<reference> vs <baseline>" row per baseline. Every comparison must share the reference.
        fmt: "markdown" (GitHub pipe table) or "latex" (a booktabs ``table`` environment).
        title: optional caption/title (the domain, e.g. "CartPole").
        decimals: decimal places of the statistics.
        note: append the explanatory note (tests, α, d.o.f., sign convention, italics, N/A).
        first_column: header of the row-label column.

    Returns:
        The table as a string. Italic = not significant; "N/A" = no post-hoc analysis because the
        Friedman test of that metric was not significant; "—" = metric or baseline absent.
    """
    if fmt not in ("markdown", "latex"):
        raise DroidInputError(f"fmt: expected 'markdown' or 'latex', got {fmt!r}")
    if isinstance(decimals, bool) or not isinstance(decimals, int) or not 0 <= decimals <= 10:
        raise DroidInputError(f"decimals: expected an integer in [0, 10], got {decimals!r}")
    reference, metric_names, baselines = _validate(results)
    if fmt == "markdown":
        return _markdown(
            results, reference, metric_names, baselines, decimals, title, note, first_column
        )
    return _latex(results, reference, metric_names, baselines, decimals, title, note, first_column)


_Results = Mapping[str, Mapping[str, MetricComparison]]


def _markdown(
    results: _Results,
    reference: str,
    metric_names: list[str],
    baselines: list[str],
    decimals: int,
    title: str | None,
    note: bool,
    first_column: str,
) -> str:
    def cell(text: str, italic: bool) -> str:
        return f"*{text}*" if italic else text

    lines: list[str] = []
    if title:
        lines += [f"**{title}**", ""]
    lines.append("| " + " | ".join(_md_escape(h) for h in [first_column, *metric_names]) + " |")
    lines.append("|" + "|".join([":---"] + ["---:"] * len(metric_names)) + "|")
    for experiment, metrics in results.items():
        header = f"**{_md_escape(experiment)} (n = {_n_label(metrics)})**"
        lines.append("| " + " | ".join([header] + [""] * len(metric_names)) + " |")
        for label, row in _cells(metrics, metric_names, baselines, decimals):
            lines.append(
                "| " + " | ".join([_md_escape(label)] + [cell(t, i) for t, i in row]) + " |"
            )
    if note:
        lines += ["", f"*Note.* {_note(results, reference, latex=False)}"]
    return "\n".join(lines) + "\n"


def _latex(
    results: _Results,
    reference: str,
    metric_names: list[str],
    baselines: list[str],
    decimals: int,
    title: str | None,
    note: bool,
    first_column: str,
) -> str:
    def cell(text: str, italic: bool) -> str:
        if text == _MISSING:
            return "---"
        text = text.replace("-", "$-$", 1) if text.startswith("-") else text
        return rf"\textit{{{text}}}" if italic else text

    ncols = 1 + len(metric_names)
    lines = [r"\begin{table}[ht]", r"\centering"]
    if title:
        lines.append(rf"\caption{{{_latex_escape(title)}}}")
    lines.append(r"\begin{tabular}{l" + "r" * len(metric_names) + "}")
    lines.append(r"\toprule")
    lines.append(" & ".join(_latex_escape(h) for h in [first_column, *metric_names]) + r" \\")
    for experiment, metrics in results.items():
        lines.append(r"\midrule")
        header = rf"\textbf{{{_latex_escape(str(experiment))} ($n = {_n_label(metrics, '--')}$)}}"
        lines.append(rf"\multicolumn{{{ncols}}}{{l}}{{{header}}} \\")
        for label, row in _cells(metrics, metric_names, baselines, decimals):
            lines.append(" & ".join([_latex_escape(label)] + [cell(t, i) for t, i in row]) + r" \\")
    lines.append(r"\bottomrule")
    lines.append(r"\end{tabular}")
    if note:
        lines.append(
            r"\par\smallskip{\footnotesize \textit{Note.} "
            + _note(results, reference, latex=True)
            + "}"
        )
    lines.append(r"\end{table}")
    return "\n".join(lines) + "\n"
