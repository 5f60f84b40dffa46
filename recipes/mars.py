"""Mars rover path planning: AVRIL Batch, AVRIL Single, MSRD and DROID on generated sols.

    python recipes/mars.py --quick --out out/mars

(the same as ``droid-rl train mars --quick --out out/mars``) writes ``results.json``,
``report.md``, ``heldout_sol.png``, one model file per method and the dataset (``data/``) under
``--out``. The experiment is library code, :mod:`droid_rl.recipes.mars`; its flags: ``--help``.
"""

from __future__ import annotations

import sys

from droid_rl.errors import ConfigError
from droid_rl.recipes.mars import parse_args, run


def main(argv=None) -> dict:
    # the flags become one namespace: --quick takes fewer sols and iterations; every method gets
    # the same data, networks, iterations, batch size and learning rate
    args = parse_args(argv)
    # then, in order (droid_rl.recipes.mars.run):
    #   1. the sol dataset: Mars-like terrains, 8 rover planners with known rewards, two
    #      decisions per sol, split into training and held-out sols (envs.mars)
    #   2. per method: get_method(name).create(train) and train_offline(loss, train, training);
    #      the networks score all 4096 candidate waypoints from [state, features(s, a)]
    #   3. its evaluation on the training and held-out sols (droid_rl.evaluation.mars):
    #      midpoint and final distances, Hausdorff, log-likelihood, true return, and the
    #      correlation of the learned reward with the true one
    #   4. one held-out sol drawn with the planner's path and every method's
    #   5. results.json and report.md in --out
    return run(args)


if __name__ == "__main__":
    try:
        main()
    except ConfigError as err:
        sys.exit(f"error: {err}")
