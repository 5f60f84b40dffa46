"""Record CartPole operators into local Minari datasets, for ``droid-rl benchmark --data``
(docs/own_data.md#rollouts-in-your-environment).

Each operator is a heuristic controller of gymnasium's ``CartPole-v1``, recorded with
``minari.DataCollector`` into its own dataset (one dataset per operator, the layout of
docs/own_data.md section 2), under ``--root`` (used as ``MINARI_DATASETS_PATH``: nothing is
downloaded, nothing is written elsewhere). The collector stores every episode's reset seed, so
the benchmark can replay each held-out demonstration from its own initial state (paired mode).

The operators (:data:`OPERATORS`), chosen to behave clearly differently:

- ``left`` / ``right``: balance the pole and hold the cart near -0.5 m / +0.5 m, 10 % random
  actions (the rule of docs/own_data.md's operators, with a firmer pull to their spot);
- ``jittery``: the same balancing rule about 0 m, with 25 % random actions;
- ``spin``: push the way the pole is falling (angular velocity only), 10 % random actions; it drops
  the pole within about 100-200 steps where the others keep it up to the cap.

Episode ``k`` of operator ``i`` resets with seed ``seed * 100_000 + 1000 * i + k`` and draws its
random actions from ``numpy.random.default_rng([seed, i, k])``.

    python studies/own_data_cartpole.py --root out/own_data/minari   # 4 operators x 20 episodes
    python studies/own_data_cartpole.py --root /tmp/m --episodes 3 --max-steps 50 --operators left spin

It prints the ``droid-rl benchmark`` command to run on the datasets; it does not run it.
"""

from __future__ import annotations

import argparse
import os
import shlex
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

from droid_rl.errors import ConfigError

ENV_ID = "CartPole-v1"
NAMESPACE = "cartpole-operators"


@dataclass(frozen=True)
class Operator:
    """A heuristic CartPole controller.

    Attributes:
        rule: ``"balance"``: push right (1) when ``10 theta + 2 theta_dot + 0.5 (x - x_pref) +
            x_dot > 0`` (pole angle in rad, cart position in m, their rates per second), else left
            (0); ``"spin"``: push the way the pole turns, right when ``theta_dot > 0``.
        x_pref: the cart position the ``"balance"`` rule holds, metres.
        random_share: per-step probability of a uniformly random action instead of the rule's.
    """

    rule: str
    x_pref: float = 0.0
    random_share: float = 0.1

    def act(self, obs: np.ndarray, rng: np.random.Generator) -> int:
        """The action at ``obs`` ``[4]`` (x, x_dot, theta, theta_dot)."""
        if rng.random() < self.random_share:
            return int(rng.integers(2))
        x, x_dot, theta, theta_dot = (float(v) for v in obs)
        if self.rule == "spin":
            return int(theta_dot > 0)
        return int(10 * theta + 2 * theta_dot + 0.5 * (x - self.x_pref) + x_dot > 0)


OPERATORS = {
    "left": Operator("balance", x_pref=-0.5),
    "right": Operator("balance", x_pref=0.5),
    "jittery": Operator("balance", random_share=0.25),
    "spin": Operator("spin"),
}


def dataset_id(name: str) -> str:
    """The Minari id of operator ``name``'s dataset."""
    return f"{NAMESPACE}/{name}-v0"


def reset_seed(seed: int, operator_index: int, episode: int) -> int:
    """The reset seed of episode ``episode`` of the ``operator_index``-th operator."""
    return seed * 100_000 + 1000 * operator_index + episode


def record(
    root: Path,
    *,
    operators: Sequence[str] = tuple(OPERATORS),
    episodes: int = 20,
    max_steps: int = 500,
    seed: int = 0,
    overwrite: bool = False,
) -> list[str]:
    """Record ``episodes`` episodes of each operator into ``root`` (``MINARI_DATASETS_PATH``).

    Returns:
        The dataset ids, in operator order (operator ``k`` is demonstrator ``k`` when they are read
        back in that order).
    """
    unknown = [o for o in operators if o not in OPERATORS]
    if unknown or len(set(operators)) < 2:
        raise ConfigError(
            f"--operators: expected at least 2 distinct names of {sorted(OPERATORS)}, got "
            f"{list(operators)}"
        )
    if episodes < 2 or max_steps < 1:
        raise ConfigError("--episodes/--max-steps: expected >= 2 episodes (one to hold out) and "
                          ">= 1 step")
    os.environ["MINARI_DATASETS_PATH"] = str(Path(root).resolve())
    import minari

    ids = []
    for i, name in enumerate(operators):
        ident = dataset_id(name)
        if ident in minari.list_local_datasets():
            if not overwrite:
                raise ConfigError(f"--root: {ident} already exists in {root}; pass --overwrite "
                                  "or another --root")
            minari.delete_dataset(ident)
        collector = minari.DataCollector(gym.make(ENV_ID, max_episode_steps=max_steps))
        operator = OPERATORS[name]
        for k in range(episodes):
            obs, _ = collector.reset(seed=reset_seed(seed, i, k))
            rng = np.random.default_rng([seed, i, k])
            while True:
                obs, _, terminated, truncated, _ = collector.step(operator.act(obs, rng))
                if terminated or truncated:
                    break
        with warnings.catch_warnings():  # Minari's advice to add an author e-mail, a permalink...
            warnings.simplefilter("ignore", UserWarning)
            collector.create_dataset(
                ident, algorithm_name=f"operator {name}: {operator}",
                author="droid-rl studies/own_data_cartpole.py",
                code_permalink="studies/own_data_cartpole.py",
                description=f"{episodes} CartPole-v1 episodes of the heuristic operator {name!r}",
            )
        collector.close()
        ids.append(ident)
    return ids


def benchmark_command(root: Path, ids: Sequence[str], cache: Path, out: Path) -> str:
    """The shell command that benchmarks the methods on the recorded datasets."""
    return shlex.join(["env", f"MINARI_DATASETS_PATH={Path(root).resolve()}", "droid-rl",
                       "benchmark", "--data", *ids, "--env", ENV_ID, "--cache", str(cache),
                       "--out", str(out)])


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, required=True,
                        help="folder of the Minari datasets (MINARI_DATASETS_PATH)")
    parser.add_argument("--operators", nargs="+", default=list(OPERATORS),
                        help=f"which operators (default: all of {list(OPERATORS)})")
    parser.add_argument("--episodes", type=int, default=20, help="episodes per operator (20)")
    parser.add_argument("--max-steps", type=int, default=500, help="episode cap (500)")
    parser.add_argument("--seed", type=int, default=0, help="seed of resets and noise (0)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing datasets")
    parser.add_argument("--cache", type=Path, default=Path("out/own_data_cartpole/cache"),
                        help="the printed benchmark command's --cache")
    parser.add_argument("--out", type=Path, default=Path("out/own_data_cartpole/report"),
                        help="the printed benchmark command's --out")
    args = parser.parse_args(argv)
    ids = record(args.root, operators=args.operators, episodes=args.episodes,
                 max_steps=args.max_steps, seed=args.seed, overwrite=args.overwrite)
    print(f"recorded {len(ids)} datasets of {args.episodes} episodes under {args.root}:")
    print(benchmark_command(args.root, ids, args.cache, args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
