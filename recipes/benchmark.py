"""The paper's experimental protocol (docs/protocol.md, supplement §§2-3): every method, three
experiments, Friedman/Nemenyi and PERMANOVA statistics, one report.

    python recipes/benchmark.py --quick --out out/benchmark
    python recipes/benchmark.py --help        # every size can be overridden

Top to bottom, for each domain (CartPole, Mars path planning) and seed — one *unit* of jobs
(``droid_rl.protocol.jobs``; the domains behind one interface in ``droid_rl.protocol.domains``):

1. generate the demonstrations (known per-demonstrator rewards) and split them into training and
   held-out demonstrations;
2. train every method offline with the same networks, iterations, learning rate, batch and data:
   AVRIL Batch, AVRIL Single, MSRD, DROID, and on Mars also Ablations 1-6 (supplement §3.2.7);
3. Experiment 1, *diverse demonstration modelling*: each method's per-demonstrator policy rolled
   out against every training demonstration (same initial state / same sol), scored with the
   domain's metric functions (``droid_rl.evaluation.cartpole.episode_metrics`` /
   ``mars.sol_metrics``);
4. Experiment 2, *policy transferability*: the same on the held-out demonstrations;
5. reward recovery: correlation of the learned and true rewards at the held-out states;
6. Experiment 3, *reward generalisability* (paper methods only): for each demonstrator ``i``,
   offline CQL on the training data relabelled with the method's learned reward of ``i``, scored
   on ``i``'s held-out demonstrations with the same metric functions. CQL on the *true* reward of
   ``i`` is run too, as a reference row (not part of the tests);

then, per domain, pooling seeds (a block is one ``(seed, demonstration)``;
``droid_rl.protocol.analysis``):

7. the Friedman test per experiment and metric with demonstrations as blocks, and the Nemenyi
   post-hoc test of DROID against each baseline (APA tables like supplement Tables 2-3), and of
   DROID against each ablation (experiments 1-2 on Mars, like Tables 4-5);
8. Shapiro-Wilk and Levene checks of the parametric assumptions;
9. the heterogeneity of the demonstrators: pairwise PERMANOVA (Holm) on path features;
10. ``results.json`` (every metric of every demonstration, method, experiment, domain, seed),
    ``report.md`` (tables and a plain-words summary generated from the statistics) and
    ``figures/*.png`` (``droid_rl.protocol.report``, ``.figures``).

The same sweep runs as ``droid-rl benchmark ARGS``. Choices the paper leaves open are explained in
``docs/protocol.md``.
"""

from __future__ import annotations

import sys

from droid_rl.errors import ConfigError
from droid_rl.protocol import ProtocolConfig, parse_args, run_protocol


def main(argv=None) -> dict:
    # the flags become one config: --quick picks ProtocolConfig.quick(), else .paper(), and every
    # flag given overrides its field
    config: ProtocolConfig = parse_args(argv)
    # then, in order (droid_rl.protocol.sweep.run_protocol):
    #   units = jobs.build_graph(config)            one unit of jobs per (domain, seed)
    #   outputs = backends.run_graph(units, config) on config.backend; finished units read back
    #   stats = analysis.analyse(domain, ...)       per domain, pooling its seeds
    #   figures.draw_figures(...), report.results_of / render_report / write_outputs
    return run_protocol(config)


if __name__ == "__main__":
    try:
        main()
    except ConfigError as err:
        sys.exit(f"error: {err}")
