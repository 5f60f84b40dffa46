"""Experiment 4, a new demonstrator (docs/protocol.md "Experiment 4"): beyond the paper, does a
shared task part pay off where a demonstrator's data is scarce?

Per domain and seed, demonstrators are held out in folds (:meth:`Domain.exp4_folds`: CartPole
each of its four in turn, Mars two of its eight planners chosen by the seed). In each fold every
method is trained on the other demonstrators' training data only (a ``fold`` job per method and
fold; the same iterations, batch size, learning rate and networks as every method). Then, for
each held-out demonstrator, its episodes (both splits, in an order drawn from the seed) are cut
into the first ``k`` (the adaptation data) and the rest after the first ``max(k)`` (the test
episodes, the same for every ``k``):

- **zero-shot (k = 0)**: the demonstrator-agnostic policy of the fold's model, scored on the test
  episodes: the task part of the methods with policy distillation (DROID, Ablations 1-3 and 6)
  and the pooled models (AVRIL Batch, BC Pooled); the per-demonstrator methods without a task
  policy have none (not computable, with the reason);
- **few-shot (k = 1, 3, 10)**: the fold's model with one more demonstrator trained on the first
  ``k`` episodes (:func:`droid_rl.adaptation.add_demonstrator`; an ``adapt`` job per method and
  fold, the paper's four methods and the anchors), its new member scored on the test episodes.
  The adaptation budget is the same for every method: 300 iterations (never more than the
  domain's own training iterations), learning rate 1e-3, batch size ``min(256, rows)``.

The reference rows, the new demonstrator's own policy (ceiling) and uniform random (floor), are
scored on the same test episodes (an ``exp4_reference`` job each). Every record carries its
``shots`` (``k``; ``None`` for the reference rows) and lives apart from the paper's: in the unit's
``exp4`` and results.json's ``experiment4``. The statistics are one Friedman test per ``k`` and
metric, blocks (seed, test episode of a new demonstrator), and DROID's Nemenyi tests against
every other method of that ``k``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from droid_rl.adaptation import (
    ADAPT_BATCH_SIZE,
    ADAPT_ITERATIONS,
    ADAPT_LR,
    add_demonstrator,
)
from droid_rl.errors import DroidInputError
from droid_rl.methods import (
    ANCHORS,
    PAPER_METHODS,
    build_loss,
    get_method,
    network_inputs,
)
from droid_rl.protocol.analysis import block_table, comparison_data, verdict
from droid_rl.protocol.config import ProtocolConfig
from droid_rl.protocol.domains import Domain, NotComputable, get_domain
from droid_rl.protocol.experiments import CEILING, FLOOR, LABEL, METRIC_LABEL, REFERENCE
from droid_rl.protocol.report_format import num, wtl_counts
from droid_rl.protocol.results import JobResult, MethodResult, UnitOutput
from droid_rl.stats import MetricComparison, apa_table, compare_methods

__all__ = [
    "EXP4",
    "SHOTS",
    "Exp4Analysis",
    "adapt_job",
    "adapt_methods",
    "adaptation_iterations",
    "analyse_exp4",
    "exp4_figure",
    "exp4_reference_job",
    "exp4_results",
    "exp4_section",
    "fold_data",
    "fold_job",
    "fold_methods",
    "fold_rebuild",
    "zero_shot_reason",
]

#: Experiment 4's key in the records (not one of the paper's ``EXPERIMENTS``)
EXP4 = "new_demonstrator"
#: the adaptation data's sizes, in episodes (Mars: sols); 0 is the zero-shot row
SHOTS = (1, 3, 10)


def fold_methods(methods: list[str]) -> list[str]:
    """The methods a fold trains: every method of the unit (the ablations are scored at k = 0
    only)."""
    return list(methods)


def adapt_methods(methods: list[str]) -> list[str]:
    """The methods adapted to a new demonstrator: the paper's four and the anchors, of the
    unit's."""
    return [m for m in methods if m in PAPER_METHODS or m in ANCHORS]


def zero_shot_reason(method: str) -> str | None:
    """Why ``method`` has no zero-shot policy, or ``None`` where it has one (a task policy from
    policy distillation, or one pooled policy)."""
    cfg = get_method(method)
    if cfg.policy_distillation or not cfg.per_demonstrator:
        return None
    return ("a policy per demonstrator and no task policy: nothing of it is meant for a "
            "demonstrator it has not seen")


def adaptation_iterations(domain: Domain, config: ProtocolConfig) -> int:
    """The adaptation budget's iterations: 300, never more than the domain's own training
    iterations (the quick and tiny sizes train for fewer)."""
    return min(ADAPT_ITERATIONS, domain.training_sizes(config)[0])


def _episodes(domain: Domain, data: dict, who: int):
    """All of demonstrator ``who``'s transitions (both splits) and their demonstration ids."""
    both = torch.cat([data["train"], data["heldout"]])
    mine = both[both["demonstrator"] == who]
    return mine, mine[domain.demonstration_key].numpy()


def fold_data(domain: Domain, data: dict, fold: tuple[int, ...], seed: int) -> dict:
    """One fold's data: ``train`` (the other demonstrators' training transitions, their ids
    renumbered ``0..n-1`` in order), ``net`` (network sizes and standardisation from it),
    ``member`` (an old id -> its member), and per held-out demonstrator ``new[i]``: ``shots``
    (``k`` -> its first ``k`` episodes), ``test`` (the episodes after the first ``max(k)``) and
    ``order`` (its episode ids in the drawn order). ``k`` runs over :data:`SHOTS` that leave a
    test episode."""
    train = data["train"]
    who = train["demonstrator"]
    kept = sorted(int(i) for i in torch.unique(who) if int(i) not in fold)
    member = {i: j for j, i in enumerate(kept)}
    rows = torch.as_tensor(np.isin(who.numpy(), kept))
    fold_train = train[rows].clone()
    fold_train.set("demonstrator", torch.as_tensor([member[int(i)] for i in fold_train["demonstrator"]],
                                                   dtype=who.dtype))
    net = network_inputs(fold_train, n_actions=domain.n_actions, n_demonstrators=len(kept))
    new = {}
    for i in fold:
        episodes, ids = _episodes(domain, data, i)
        order = np.unique(ids)
        np.random.default_rng([seed, i]).shuffle(order)
        shots = [k for k in SHOTS if k < len(order)]
        if not shots:
            continue
        test = torch.as_tensor(np.isin(ids, order[max(shots):]))
        new[i] = {"order": order.tolist(), "test": episodes[test],
                  "shots": {k: episodes[torch.as_tensor(np.isin(ids, order[:k]))] for k in shots}}
    return {"train": fold_train, "net": net, "member": member, "new": new}


def _fold(domain: Domain, data: dict, spec, config: ProtocolConfig) -> tuple[tuple[int, ...], dict]:
    folds = domain.exp4_folds(spec.seed, config)
    fold = tuple(folds[spec.demonstrator])
    return fold, fold_data(domain, data, fold, spec.seed)


def _policy(model, member: int | None):
    """``(act, log_probs)`` in the domains' calling convention (``(obs, who, *features)``) of one
    member of ``model``, whoever the rows are, or with ``member=None`` its demonstrator-agnostic
    policy (the task Q of policy distillation, or the one pooled policy)."""
    beta = model.inverse_temperature

    def q(obs, who, *feats):
        f = feats[0] if feats else None
        if member is None and model.has_task_policy:
            return model.task_q_values(obs, f)
        return model.q_values(obs, np.full(len(obs), 0 if member is None else member), f)

    def act(obs, who, *feats):
        return q(obs, who, *feats).argmax(-1)

    def log_probs(obs, who, *feats):
        return torch.log_softmax(beta * torch.from_numpy(q(obs, who, *feats)), dim=-1).numpy()

    return act, log_probs


def _records(domain: Domain, rows: list[dict], *, seed: int, method: str, shots: int | None,
             fold: int) -> list[dict]:
    return [{"domain": domain.name, "seed": seed, "experiment": EXP4, "shots": shots,
             "fold": fold, "method": method, "demonstration": int(r[domain.demonstration_key]),
             "demonstrator": int(r[domain.demonstrator_key]), "metric": m, "value": float(r[m])}
            for r in rows for m in (*domain.metrics, *domain.extra_metrics) if m in r]


def _recovery(domain: Domain, model, member: int | None, test, i: int) -> float | None:
    """The new demonstrator's reward recovery: Pearson r of the learned reward (its member's
    posterior mean; at k = 0 the task or pooled reward) and its true reward at its test
    transitions (the demonstrated actions: every domain's true reward is known there, one that
    reads the next state too); ``None`` where the model has no such reward (BC, IQ-Learn, no task
    reward)."""
    from droid_rl.data import relabel_rewards
    from droid_rl.evaluation.metrics import reward_correlation

    if not model.has_reward:
        return None
    obs, action = test["observation"].numpy(), test["action"].numpy().reshape(-1)
    feats = test.get("action_features", None)
    feats = None if feats is None else feats.numpy()
    if member is None:
        if model.has_task_reward:
            learned = model.task_reward(obs, feats)[0]
        elif model.n_members == 1:
            learned = model.reward(obs, 0, feats)[0]
        else:
            return None
    else:
        learned = model.reward(obs, member, feats)[0]
    true = relabel_rewards(test, domain.true_reward(i))[("next", "reward")].numpy().reshape(-1)
    return reward_correlation(np.asarray(learned)[np.arange(len(action)), action], true)


def _scored(domain: Domain, model, member, part, data, i, config, *, seed, method, shots,
            fold) -> list[dict]:
    rows = domain.score(_policy(model, member), part["test"], data, seed=seed, config=config,
                        demonstrators=[i])
    out = _records(domain, rows, seed=seed, method=method, shots=shots, fold=fold)
    if domain.capabilities(config).reward_recovery:
        r = _recovery(domain, model, member, part["test"], i)
        if r is not None:
            out.append({"domain": domain.name, "seed": seed, "experiment": EXP4, "shots": shots,
                        "fold": fold, "method": method, "demonstration": None,
                        "demonstrator": i, "metric": "reward_recovery", "value": float(r)})
    return out


def fold_job(spec, data: dict, config: ProtocolConfig, *, train, recorder) -> MethodResult:
    """One method trained on one fold (``spec.demonstrator``: the fold's index), exactly as the
    method jobs train (``train``: :func:`droid_rl.protocol.jobs.train_method`, ``recorder`` its
    curve recorder class, passed in by the job runner), and its zero-shot records where it has a
    zero-shot policy. The model rides along for the fold's ``adapt`` job."""
    domain = get_domain(spec.domain)
    _, fd = _fold(domain, data, spec, config)
    curves = recorder(f"{domain.name}/seed{spec.seed}/exp4/fold{spec.demonstrator}/{spec.name}")
    iterations, batch = domain.training_sizes(config)
    model = train(spec.name, fd["net"], fd["train"], iterations=iterations, batch_size=batch,
                  seed=spec.seed, lr=config.lr, logger=curves, device=config.device)
    records = []
    if zero_shot_reason(spec.name) is None:
        for i, part in fd["new"].items():
            records += _scored(domain, model, None, part, data, i, config, seed=spec.seed,
                               method=spec.name, shots=0, fold=spec.demonstrator)
    return MethodResult(records, curves.rows, model=model)


def fold_rebuild(spec, data: dict, config: ProtocolConfig):
    """A stored fold job's result, its model rebuilt from its preset and the fold's network
    sizes."""
    domain = get_domain(spec.domain)
    _, fd = _fold(domain, data, spec, config)

    def rebuild(doc: dict) -> MethodResult:
        from droid_rl.evaluation.model import LearnedModel

        loss = build_loss(spec.name, **fd["net"], device=config.device)
        loss.load_state_dict(doc["model_state"])
        return MethodResult.from_plain(doc, model=LearnedModel(loss))

    return rebuild


def adapt_job(spec, data: dict, fold: MethodResult, config: ProtocolConfig) -> JobResult:
    """The few-shot rows of one method and fold: for each held-out demonstrator and each ``k``,
    the fold's model (``fold.model``) with one more demonstrator trained on the first ``k``
    episodes, its new member scored on the test episodes (a pooled model: its one policy)."""
    domain = get_domain(spec.domain)
    _, fd = _fold(domain, data, spec, config)
    iterations = adaptation_iterations(domain, config)
    records = []
    for i, part in fd["new"].items():
        for k, shots in part["shots"].items():
            adapted = add_demonstrator(fold.model, shots, iterations=iterations,
                                       batch_size=min(ADAPT_BATCH_SIZE, len(shots)), lr=ADAPT_LR,
                                       seed=spec.seed)
            member = fold.model.n_members if adapted.n_members > fold.model.n_members else 0
            records += _scored(domain, adapted, member, part, data, i, config, seed=spec.seed,
                               method=spec.name, shots=k, fold=spec.demonstrator)
    return JobResult(records)


def exp4_reference_job(spec, data: dict, config: ProtocolConfig) -> JobResult:
    """One reference row (ceiling: each new demonstrator's own policy; floor: uniform random)
    scored on every fold's test episodes (``shots`` ``None``: it depends on no ``k``)."""
    domain = get_domain(spec.domain)
    policy = domain.reference_policies(data, spec.seed)[spec.name]
    records = []
    for f, fold in enumerate(domain.exp4_folds(spec.seed, config)):
        fd = fold_data(domain, data, tuple(fold), spec.seed)
        for i, part in fd["new"].items():
            rows = domain.score(policy, part["test"], data, seed=spec.seed, config=config,
                                demonstrators=[i])
            records += _records(domain, rows, seed=spec.seed, method=spec.name, shots=None, fold=f)
    return JobResult(records)


# ------------------------------------------------------------------------------------------------
# the statistics and the report


@dataclass(frozen=True)
class Exp4Analysis:
    """Experiment 4 of one domain over its seeds.

    Attributes:
        shots: the ``k`` with records, 0 (zero-shot) first.
        entrants: ``k`` -> the methods with records at that ``k`` (DROID last, where trained).
        tables: ``k`` -> metric -> ``[n_blocks, n_entrants]`` block table.
        references: ``k`` -> metric -> reference row -> its values over the same blocks' test
            episodes (means taken over every test episode it has).
        comparisons: ``k`` -> metric -> Friedman and DROID's Nemenyi tests.
        not_computable: the methods without a zero-shot policy, and why.
        recovery: ``k`` -> method -> mean reward recovery of the new demonstrators.
        notes: tests left out, in words.
        records: every Experiment 4 record of the domain.
        folds: seed -> its folds (held-out demonstrators).
    """

    shots: list[int]
    entrants: dict[int, list[str]]
    tables: dict[int, dict[str, np.ndarray]]
    references: dict[int, dict[str, dict[str, list[float]]]]
    comparisons: dict[int, dict[str, MetricComparison]]
    not_computable: list[NotComputable]
    recovery: dict[int, dict[str, float]]
    notes: list[str]
    records: list[dict]
    folds: dict[int, list[list[int]]]


def analyse_exp4(domain: str, runs: list[UnitOutput], methods: list[str],
                 config: ProtocolConfig) -> Exp4Analysis | None:
    """Experiment 4's tests of ``domain`` from its units' ``exp4`` records (``None`` where they
    have none); ``methods``: the units' methods, in order."""
    records = [r for run in runs for r in run.exp4]
    if not records:
        return None
    d = get_domain(domain)
    tested = [r for r in records if r["metric"] != "reward_recovery"]
    shots = sorted({r["shots"] for r in tested if r["shots"] is not None})
    entrants, tables, references, comparisons, recovery, notes = {}, {}, {}, {}, {}, []
    for k in shots:
        present = {r["method"] for r in tested if r["shots"] == k}
        mine = [m for m in methods if m in present and m != REFERENCE]
        mine += [REFERENCE] if REFERENCE in present else []
        entrants[k], tables[k], references[k], comparisons[k] = mine, {}, {}, {}
        for metric in d.metrics:
            table, dropped = block_table([r for r in tested if r["shots"] == k], domain, EXP4,
                                         metric, mine)
            tables[k][metric] = table
            if dropped:
                notes.append(f"k = {k}, {METRIC_LABEL[metric]}: {dropped} block(s) with a "
                             "non-finite value left out")
            references[k][metric] = {
                ref: [r["value"] for r in tested if r["method"] == ref and r["metric"] == metric
                      and np.isfinite(r["value"])]
                for ref in (CEILING, FLOOR)}
            if REFERENCE not in mine:
                continue
            try:
                comparisons[k][metric] = compare_methods(
                    table, [LABEL[m] for m in mine], reference=LABEL[REFERENCE],
                    higher_is_better=d.higher_is_better[metric])
            except DroidInputError as err:
                notes.append(f"k = {k}, {METRIC_LABEL[metric]}: not tested ({err})")
        recovery[k] = {m: float(np.nanmean([r["value"] for r in records
                                            if r["metric"] == "reward_recovery"
                                            and r["shots"] == k and r["method"] == m]))
                       for m in mine
                       if any(r["metric"] == "reward_recovery" and r["shots"] == k
                              and r["method"] == m for r in records)}
    not_computable = [NotComputable(f"zero-shot policy of {LABEL[m]}", zero_shot_reason(m))
                      for m in methods if m in {r["method"] for r in records}
                      and zero_shot_reason(m) is not None]
    folds = {s: [list(f) for f in d.exp4_folds(s, config)] for s in config.seeds}
    return Exp4Analysis(shots, entrants, tables, references, comparisons, not_computable,
                        recovery, notes, records, folds)


def exp4_results(results: dict, analyses: dict[str, Exp4Analysis]) -> dict:
    """results.json with Experiment 4 (``experiment4``): per domain its folds, entrants, tests
    (k -> metric -> comparison), DROID's verdicts, what is not computable, and every record."""
    out = dict(results)
    out["experiment4"] = {
        d: {"folds": {str(s): f for s, f in a.folds.items()},
            "shots": a.shots,
            "entrants": {str(k): v for k, v in a.entrants.items()},
            "comparisons": {str(k): {m: comparison_data(c) for m, c in comps.items()}
                            for k, comps in a.comparisons.items()},
            "verdicts": verdicts(a),
            "reward_recovery": {str(k): v for k, v in a.recovery.items()},
            "not_computable": [dataclasses.asdict(n) for n in a.not_computable],
            "notes": a.notes,
            "records": a.records}
        for d, a in analyses.items()
    }
    return out


def verdicts(a: Exp4Analysis) -> list[dict]:
    """DROID against every other method of each ``k``, per metric: ``shots``, ``method``,
    ``metric``, ``verdict``."""
    return [{"shots": k, "method": m, "metric": metric, "verdict": verdict(c, LABEL[m]),
             "counted": True}
            for k, comps in a.comparisons.items() for metric, c in comps.items()
            for m in a.entrants[k] if m != REFERENCE]


def _mean_sem(values) -> tuple[float, float]:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if not len(v):
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0


def _label(method: str, k: int) -> str:
    return f"{LABEL[method]} (task part)" if k == 0 and get_method(method).policy_distillation \
        else LABEL[method]


def _means_lines(d: Domain, a: Exp4Analysis, k: int) -> list[str]:
    lines = ["| Method | " + " | ".join(f"{METRIC_LABEL[m]} {'↑' if d.higher_is_better[m] else '↓'}"
                                       for m in d.metrics) + " |",
             "|:---|" + "---:|" * len(d.metrics)]
    best = {}
    for m in d.metrics:
        t = a.tables[k][m]
        if len(t):
            mean = t.mean(0)
            best[m] = int(np.argmax(mean) if d.higher_is_better[m] else np.argmin(mean))
    for j, method in enumerate(a.entrants[k]):
        cells = []
        for m in d.metrics:
            t = a.tables[k][m]
            if not len(t):
                cells.append("—")
                continue
            mean, sem = _mean_sem(t[:, j])
            text = f"{num(mean)} ± {num(sem)}"
            cells.append(f"**{text}**" if best.get(m) == j else text)
        lines.append(f"| {_label(method, k)} | " + " | ".join(cells) + " |")
    for ref in (CEILING, FLOOR):
        cells = []
        for m in d.metrics:
            mean, sem = _mean_sem(a.references[k][m][ref])
            cells.append("—" if not np.isfinite(mean) else f"{num(mean)} ± {num(sem)}")
        if any(c != "—" for c in cells):
            lines.append(f"| *{LABEL[ref]}* | " + " | ".join(cells) + " |")
    return lines


def _sentence(d: Domain, a: Exp4Analysis) -> str:
    """The section's one sentence: DROID's log-likelihood on the new demonstrators at the largest
    ``k`` against the best other method, and its verdicts there."""
    metric = "log_likelihood" if "log_likelihood" in d.metrics else d.metrics[0]
    k = max(a.shots)
    if REFERENCE not in a.entrants.get(k, []):
        return "DROID was not trained here, so nothing is compared with it."
    t, names = a.tables[k][metric], a.entrants[k]
    if not len(t):
        return f"No {METRIC_LABEL[metric]} blocks at k = {k}."
    means = t.mean(0)
    droid = means[names.index(REFERENCE)]
    others = [(means[j], n) for j, n in enumerate(names) if n != REFERENCE]
    pick = max if d.higher_is_better[metric] else min
    best, who = pick(others) if others else (float("nan"), "—")
    mine = [v for v in verdicts(a) if v["shots"] == k and v["metric"] == metric]
    wins, ties, losses = (sum(v["verdict"] == x for v in mine) for x in ("win", "tie", "loss"))
    zero = ""
    if 0 in a.shots and REFERENCE in a.entrants[0]:
        z = a.tables[0][metric]
        if len(z):
            zero = (f" Its task part alone, with no data of the new {d.demonstrator_key} "
                    f"(k = 0), scores {num(z.mean(0)[a.entrants[0].index(REFERENCE)])}.")
    return (f"With k = {k} {d.demonstration_key}s of a new {d.demonstrator_key}, DROID's "
            f"{METRIC_LABEL[metric].lower()} on its other {d.demonstration_key}s is {num(droid)} "
            f"against {num(best)} for the best other method ({LABEL.get(who, who)}); "
            f"against the {len(mine)} other methods it wins {wins}, ties {ties} and loses {losses} "
            f"(Nemenyi after Friedman, α = 0.05).{zero}")


def exp4_section(analyses: dict[str, Exp4Analysis], figures: dict[str, str]) -> list[str]:
    """The report's "Experiment 4: a new demonstrator" section: per domain the folds, per ``k``
    the means (with the ceiling and floor) and DROID's tests, what is not computable, the figure
    and one sentence."""
    lines = [
        "## Experiment 4: a new demonstrator",
        "",
        ("Beyond the paper (docs/protocol.md \"Experiment 4\"): demonstrators held out in folds, "
         "every method trained on the others' training data only, then scored on the new "
         "demonstrator's test episodes (those after its first 10, in an order drawn from the "
         "seed): with no data of it (k = 0: the task part of the methods that distil their "
         "policy, and the pooled models), and after adapting to its first k episodes "
         "(add_demonstrator: 300 iterations at most, lr 1e-3, batch size min(256, rows), the same "
         "for every method). One Friedman test per k and metric, blocks (seed, test episode); "
         "DROID's Nemenyi tests against every other method of that k (α = 0.05). None of it "
         "enters the paper's counts."),
        "",
    ]
    for domain, a in analyses.items():
        d = get_domain(domain)
        lines += [f"### Experiment 4 ({d.label})", "",
                  "Held out: " + "; ".join(f"seed {s}: " + ", ".join(
                      f"{d.demonstrator_key} {' and '.join(map(str, f))}" for f in folds)
                      for s, folds in a.folds.items()) + ".", "", _sentence(d, a), ""]
        for k in a.shots:
            n_blocks = max((len(t) for t in a.tables[k].values()), default=0)
            zero = " (zero-shot)" if k == 0 else ""
            lines += [f"k = {k}{zero}: means ± s.e.m. over {n_blocks} blocks", ""]
            lines += _means_lines(d, a, k) + [""]
            comps = a.comparisons.get(k)
            if comps:
                lines += [apa_table({f"k = {k}": {METRIC_LABEL[m]: c for m, c in comps.items()}},
                                    title=f"{d.label}, Experiment 4, k = {k}: DROID vs every "
                                          "other method"), ""]
                mine = [v for v in verdicts(a) if v["shots"] == k]
                if mine:
                    lines += ["| k | wins | ties | losses |", "|---:|---:|---:|---:|",
                              f"| {k} | " + " | ".join(wtl_counts(mine)) + " |", ""]
        if any(a.recovery.values()):
            lines += [f"Reward recovery of the new {d.demonstrator_key}s' true rewards (Pearson r "
                      "at their test transitions; mean over them): "
                      + "; ".join(f"k = {k}: " + ", ".join(f"{_label(m, k)} {num(v)}"
                                                           for m, v in rec.items())
                                  for k, rec in a.recovery.items() if rec) + ".", ""]
        if a.not_computable:
            lines += ["Not computable:", ""]
            lines += [f"- {n.what}: {n.reason}" for n in a.not_computable] + [""]
        if domain in figures:
            lines += [f"![{Path(figures[domain]).stem}](figures/{Path(figures[domain]).name})", ""]
        if a.notes:
            lines += ["Notes: " + "; ".join(a.notes) + ".", ""]
    return lines


def exp4_figure(domain: str, a: Exp4Analysis, folder: Path) -> Path | None:
    """``{domain}_experiment4.png``: log-likelihood on the new demonstrators against ``k`` per
    method, mean with a 95 % band (± 1.96 s.e.m. over the blocks), the ceiling and floor as
    lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = get_domain(domain)
    metric = "log_likelihood" if "log_likelihood" in d.metrics else d.metrics[0]
    methods = list(dict.fromkeys(m for k in a.shots for m in a.entrants[k]))
    if not methods:
        return None
    fig, ax = plt.subplots(figsize=(6, 4))
    for m in methods:
        ks, mean, half = [], [], []
        for k in a.shots:
            if m in a.entrants[k] and len(a.tables[k][metric]):
                mu, sem = _mean_sem(a.tables[k][metric][:, a.entrants[k].index(m)])
                ks.append(k)
                mean.append(mu)
                half.append(1.96 * sem)
        if not ks:
            continue
        mean, half = np.asarray(mean), np.asarray(half)
        ax.plot(ks, mean, marker="o", label=LABEL[m])
        ax.fill_between(ks, mean - half, mean + half, alpha=0.15)
    for ref, style in ((CEILING, "--"), (FLOOR, ":")):
        mu, _ = _mean_sem(a.references[a.shots[-1]][metric][ref])
        if np.isfinite(mu):
            ax.axhline(mu, color="grey", linestyle=style, label=LABEL[ref])
    ax.set_xscale("symlog", linthresh=1)
    ax.set_xticks(a.shots, [str(k) for k in a.shots])
    ax.set_xlabel(f"k ({d.demonstration_key}s of the new {d.demonstrator_key})")
    ax.set_ylabel(METRIC_LABEL[metric])
    ax.set_title(f"{d.label}: a new {d.demonstrator_key}")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = folder / f"{domain}_experiment4.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
