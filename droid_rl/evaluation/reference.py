"""Reference policies that bracket every table of the protocol: a ceiling and a floor.

- **Ceiling**: the demonstrators' own soft-optimal policies, from the true rewards the data were
  generated with. They act greedily (``argmax_a Q_i(s, a)``), as every learned policy of the
  protocol does, and their log-probabilities are the Boltzmann ones that generated the data, so the
  log-likelihood row is the data's own.
- **Floor**: a uniform-random policy (actions drawn uniformly with a seeded generator,
  log-probability ``-log A`` everywhere).

Both have the ``act`` / ``log_probs`` signatures of :func:`droid_rl.evaluation.cartpole.episode_metrics`
(``(observation [k, 4], demonstrators [k])``) and :func:`droid_rl.evaluation.mars.sol_metrics`
(``(state [k, 9], planners [k], action_features [k, A, F])``), so they are scored by exactly the
code that scores the methods. They are reference rows, not entrants of any statistical test
(docs/protocol.md).
"""

from __future__ import annotations

import numpy as np
from scipy.special import log_softmax

from droid_rl.errors import DroidInputError

__all__ = ["CartPoleCeiling", "LunarLanderCeiling", "MarsCeiling", "UniformPolicy"]


class UniformPolicy:
    """The floor: uniform-random actions over ``n_actions``.

    Args:
        n_actions: action count (CartPole 2, Mars 4096).
        seed: seed of the action draws (a fresh generator per instance).
    """

    def __init__(self, n_actions: int, seed: int = 0) -> None:
        if isinstance(n_actions, bool) or not isinstance(n_actions, (int, np.integer)) or n_actions < 1:
            raise DroidInputError(f"n_actions: expected a positive integer, got {n_actions!r}")
        self.n_actions = int(n_actions)
        self.rng = np.random.default_rng(seed)

    def act(self, observation, demonstrators, action_features=None) -> np.ndarray:
        """``[k]`` int64 actions drawn uniformly, one per row of ``observation``."""
        return self.rng.integers(0, self.n_actions, size=len(observation), dtype=np.int64)

    def log_probs(self, observation, demonstrators, action_features=None) -> np.ndarray:
        """``[k, A]`` log-probabilities, ``-log A`` everywhere."""
        return np.full((len(observation), self.n_actions), -np.log(self.n_actions))


class CartPoleCeiling:
    """The CartPole demonstrators' own soft-optimal policies (:mod:`envs.cartpole.experts`).

    Args:
        beta, horizon: the experts' rationality and lookahead, as used to generate the data
            (default: the generator's defaults).
    """

    def __init__(self, beta: float | None = None, horizon: int | None = None) -> None:
        from envs.cartpole.experts import DEFAULT_BETA, DEFAULT_HORIZON

        self.beta = DEFAULT_BETA if beta is None else float(beta)
        self.horizon = DEFAULT_HORIZON if horizon is None else int(horizon)

    def q_values(self, observation, demonstrators) -> np.ndarray:
        """``[k, 2]`` planner Q values of each row's demonstrator."""
        from envs.cartpole.experts import planner_q

        obs = np.asarray(observation, dtype=np.float64)
        return planner_q(obs, np.asarray(demonstrators, dtype=np.int64), horizon=self.horizon)

    def act(self, observation, demonstrators) -> np.ndarray:
        """Greedy actions ``argmax_a Q_i(s, a)``, ``[k]`` int64."""
        return self.q_values(observation, demonstrators).argmax(-1).astype(np.int64)

    def log_probs(self, observation, demonstrators) -> np.ndarray:
        """``[k, 2]`` Boltzmann log-probabilities ``log softmax(beta Q_i(s, .))``."""
        return log_softmax(self.beta * self.q_values(observation, demonstrators), axis=-1)


class LunarLanderCeiling:
    """The Lunar Lander pilots' own Boltzmann controllers (:mod:`envs.lunarlander.pilots`): greedy
    actions for rollouts, the very probabilities that generated the data for the likelihood.

    Args:
        beta: the pilots' inverse temperature, as used to generate the data (default: the
            generator's).
    """

    def __init__(self, beta: float | None = None) -> None:
        from envs.lunarlander import DEFAULT_BETA

        self.beta = DEFAULT_BETA if beta is None else float(beta)

    def probabilities(self, observation, demonstrators) -> np.ndarray:
        """``[k, 4]`` the pilots' action probabilities."""
        from envs.lunarlander import action_probabilities

        return action_probabilities(np.asarray(observation), np.asarray(demonstrators, dtype=np.int64),
                                    beta=self.beta)

    def act(self, observation, demonstrators) -> np.ndarray:
        """The pilot's most probable action, ``[k]`` int64."""
        return self.probabilities(observation, demonstrators).argmax(-1).astype(np.int64)

    def log_probs(self, observation, demonstrators) -> np.ndarray:
        """``[k, 4]`` log-probabilities (a probability that underflows to 0 gives ``-inf``)."""
        with np.errstate(divide="ignore"):
            return np.log(self.probabilities(observation, demonstrators))


class MarsCeiling:
    """The Mars planners' own soft-optimal policies (:mod:`envs.mars.planners`) on a sol dataset.

    At step 0 the soft-optimal Q needs a look-ahead over the sol's terrain
    (:func:`envs.mars.planners.soft_q0`), which the observation does not carry: the sol is found
    from the start and goal positions in the state (metres) among the sols of ``sols``. At step 1
    the choice is the last one, so ``Q_1 = R_i(s_1, .)`` from the observation alone.

    Args:
        sols: the :class:`envs.mars.SolDataset` the demonstrations were generated from.
        planners: the planners used to generate them (default ``default_planners(sols.n_planners)``).
        top_k, n_samples: as used by the generator.
    """

    def __init__(self, sols, planners=None, *, top_k: int | None = None, n_samples: int | None = None) -> None:
        from envs.mars.features import N_SAMPLES
        from envs.mars.planners import TOP_K, default_planners

        self.sols = sols
        self.planners = default_planners(sols.n_planners) if planners is None else tuple(planners)
        self.top_k = TOP_K if top_k is None else int(top_k)
        self.n_samples = N_SAMPLES if n_samples is None else int(n_samples)
        self._ids = np.array(sorted(s.sol for s in sols))
        self._start_goal = np.array([[*sols.sol(i).start, *sols.sol(i).goal] for i in self._ids])
        self._q0: dict[tuple[int, int], np.ndarray] = {}

    def _sol_of(self, state: np.ndarray) -> int:
        from envs.mars.state import STATE_NAMES

        idx = [STATE_NAMES.index(n) for n in ("x_m", "y_m", "goal_x_m", "goal_y_m")]
        # states are float32, the sols' positions float64: match within a millimetre
        gap = np.abs(self._start_goal - state[idx].astype(np.float64)).max(axis=1)
        k = int(gap.argmin())
        if gap[k] > 1e-3:
            raise DroidInputError(
                f"state: no sol of the dataset starts at {state[idx[:2]].tolist()} with goal "
                f"{state[idx[2:]].tolist()} (the ceiling's step-0 look-ahead needs the sol)")
        return int(self._ids[k])

    def _soft_q0(self, sol: int, planner: int) -> np.ndarray:
        from envs.mars.planners import soft_q0

        key = (sol, planner)
        if key not in self._q0:
            s = self.sols.sol(sol)
            terrain = self.sols.terrain(sol)
            self._q0[key] = soft_q0(terrain, s.start, s.goal, self.planners[planner], grid=self.sols.grid(sol),
                                    top_k=self.top_k, n_samples=self.n_samples).q0
        return self._q0[key]

    def q_values(self, state, planners, action_features) -> np.ndarray:
        """``[k, A]`` soft-optimal Q of each row's planner (float64)."""
        from envs.mars.planners import true_reward
        from envs.mars.state import STEP

        state = np.asarray(state)
        planners = np.asarray(planners, dtype=np.int64).reshape(-1)
        feats = np.asarray(action_features)
        out = np.empty(feats.shape[:2])
        for k in range(len(state)):
            p = int(planners[k])
            if round(float(state[k, STEP])) == 0:
                out[k] = self._soft_q0(self._sol_of(state[k]), p)
            else:  # the last decision: Q_1(s_1, e) = R_i(s_1, e)
                out[k] = true_reward(feats[k], state[k], self.planners[p])
        return out

    def act(self, state, planners, action_features) -> np.ndarray:
        """Greedy waypoints ``argmax_a Q_i(s, a)``, ``[k]`` int64."""
        return self.q_values(state, planners, action_features).argmax(-1).astype(np.int64)

    def log_probs(self, state, planners, action_features) -> np.ndarray:
        """``[k, A]`` Boltzmann log-probabilities ``log softmax(beta_i Q_i(s, .))``."""
        q = self.q_values(state, planners, action_features)
        beta = np.array([self.planners[int(p)].beta for p in np.asarray(planners).reshape(-1)])
        return log_softmax(beta[:, None] * q, axis=-1)
