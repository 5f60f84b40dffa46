"""Heterogeneous CartPole: AVRIL Batch, AVRIL Single, MSRD and DROID on generated demonstrations.

    python recipes/cartpole.py --quick --out out/cartpole

(the same as ``droid-rl train cartpole --quick --out out/cartpole``) writes
``out/cartpole/results.json``, ``out/cartpole/report.md`` and one model file per method, and
prints the table. The experiment is library code, :mod:`droid_rl.recipes.cartpole`; its flags:
``--help``.
"""

from __future__ import annotations

import sys

from droid_rl.errors import ConfigError
from droid_rl.recipes.cartpole import parse_args, run


def main(argv=None) -> dict:
    # the flags become one namespace: --quick shortens the episodes and the iterations; every
    # method gets the same data, networks, iterations, batch size and learning rate
    args = parse_args(argv)
    # then, in order (droid_rl.recipes.cartpole.run):
    #   1. demonstrations from 4 demonstrators with known rewards, split by episode
    #      (envs.cartpole.generate_demonstrations, droid_rl.data.make_demonstrations)
    #   2. per method: get_method(name).create(train) and train_offline(loss, train, training)
    #   3. its evaluation on the training and held-out episodes (droid_rl.evaluation.cartpole):
    #      log-likelihood, Frechet / KDE-KL / Hausdorff to the expert, true return, and the
    #      correlation of the learned reward with the true one
    #   4. downstream: CQL on the data relabelled with each learned reward, and with the true
    #      reward as the reference (droid_rl.downstream.train_cql)
    #   5. results.json and report.md in --out
    return run(args)


if __name__ == "__main__":
    try:
        main()
    except ConfigError as err:
        sys.exit(f"error: {err}")
