"""Downstream offline RL: a distributional dueling double-Q CQL policy trained on relabelled data.

Reward generalisability (docs/protocol.md, Experiment 3): relabel the demonstrations with a reward
(a method's learned posterior mean, or the ground truth as a reference) and train offline CQL on
them; the resulting policy is then rolled out like the imitation policies.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import scipy.signal
import torch
from tensordict import TensorDict, TensorDictBase
from tqdm.auto import tqdm

from droid_rl.data.buffer import make_replay_buffer
from droid_rl.errors import ConfigError, DemonstrationError
from droid_rl.methods import input_normalisation
from droid_rl.modules.distributional import make_cql_actor
from droid_rl.objectives.cql import DistributionalCQLLoss
from droid_rl.objectives.stacked_cql import StackedCQL
from droid_rl.objectives.target import ForeachSoftUpdate
from droid_rl.training import TrainingConfig, train_offline
from droid_rl.validation import check_number, move_to_device

__all__ = ["SUPPORTS", "CQLPolicy", "data_return_support", "return_support", "train_cql", "train_cql_stacked"]

#: how the C51 support is chosen: ``"reward_bound"`` (:func:`return_support`, every return the
#: rewards allow) or ``"data_returns"`` (:func:`data_return_support`, the data's own returns)
SUPPORTS = ("reward_bound", "data_returns")


def return_support(
    rewards: torch.Tensor, gamma: float, horizon: int | None = None, margin: float = 0.1
) -> tuple[float, float]:
    """A C51 support ``(v_min, v_max)`` covering every discounted return the rewards allow.

    A return of at most ``horizon`` steps lies in ``[min(r, 0), max(r, 0)] * sum_{t<H} gamma^t``
    (0 included for terminal cut-offs); without a horizon the infinite sum ``1 / (1 - gamma)``
    is used. The range is widened by ``margin`` of itself. A tight support matters: Mars
    episodes are 2 steps, and a 1 / (1 - gamma) support would put every return on one or two atoms.
    """
    if horizon is None:
        if gamma >= 1:
            raise ConfigError("horizon: required when gamma = 1 (the undiscounted return is unbounded)")
        scale = 1.0 / (1.0 - gamma)
    else:
        scale = float(horizon) if gamma == 1 else (1.0 - gamma**horizon) / (1.0 - gamma)
    lo = min(float(rewards.min()), 0.0) * scale
    hi = max(float(rewards.max()), 0.0) * scale
    pad = margin * max(hi - lo, 1e-3)
    return lo - pad, hi + pad


def data_return_support(demos: TensorDictBase, gamma: float, margin: float = 0.1) -> tuple[float, float]:
    """A C51 support ``(v_min, v_max)`` spanning the discounted returns-to-go of the data's own
    episodes, ``G_t = sum_k gamma^k r_{t+k}`` to each episode's end (``("next", "done")``), widened
    by ``margin`` of their range on each side.

    Where a few transitions carry a large reward and the rest small ones (Lunar Lander's +-100 at a
    landing or a crash against per-step shaping below 1), :func:`return_support`'s bound, the
    largest reward times the horizon's discount sum, is tens of times wider than any return the
    data has, so those returns fall on two or three of the atoms and the values of nearby actions
    differ by a small fraction of one atom (docs/findings/calibration.md, "Lunar Lander"). A
    return outside the data's (an unseen action's) is projected onto the support's end.

    ``demos``: validated demonstrations with ``("next", "reward")``, batch ``[T]``, episodes in
    storage order (as :func:`droid_rl.data.make_demonstrations` keeps them).
    """
    rewards = demos.get(("next", "reward")).reshape(-1).double().numpy()
    ends = np.flatnonzero(demos.get(("next", "done")).reshape(-1).numpy()) + 1
    lo, hi = np.inf, -np.inf
    for episode in np.split(rewards, ends):  # the split after the last end is empty
        if len(episode):  # G_t = r_t + gamma G_{t+1}: a first-order filter run backwards
            g = scipy.signal.lfilter([1.0], [1.0, -gamma], episode[::-1])
            lo, hi = min(lo, float(g.min())), max(hi, float(g.max()))
    pad = margin * max(hi - lo, 1e-3)
    return lo - pad, hi + pad


def _check_support(support: str) -> str:
    if support not in SUPPORTS:
        raise ConfigError(f"support: expected one of {list(SUPPORTS)}, got {support!r}")
    return support


def _check_tau(tau: float) -> float:
    # TorchRL's SoftUpdate would reject it with its own message about "eps" (1 - tau)
    return check_number("tau", tau, minimum=0.0, maximum=1.0, min_open=True)


def _standardised(demos: TensorDictBase) -> tuple[TensorDictBase, tuple]:
    """The transitions CQL trains on, inputs standardised as the imitation methods' are, and the
    statistics ``(obs_loc, obs_scale, feature_loc, feature_scale)`` (the last two ``None`` without
    per-action features)."""
    if ("next", "reward") not in demos.keys(include_nested=True):
        raise DemonstrationError("next/reward: required to train CQL; relabel the demonstrations first")
    obs = demos.get("observation")
    norm = input_normalisation(demos)  # the imitation methods' standardisation, computed alike
    obs_loc, obs_scale = norm["obs_loc"], norm["obs_scale"]
    data = demos.select("observation", "action", ("next", "observation"), ("next", "reward"),
                        ("next", "terminated"), ("next", "done")).clone()
    data.set("observation", (obs - obs_loc) / obs_scale)
    data.set(("next", "observation"), (demos.get(("next", "observation")) - obs_loc) / obs_scale)
    feature_loc = feature_scale = None
    if "action_features" in demos:
        feature_loc, feature_scale = norm["feature_loc"], norm["feature_scale"]
        data.set("action_features", (demos.get("action_features") - feature_loc) / feature_scale)
        data.set(("next", "action_features"),
                 (demos.get(("next", "action_features")) - feature_loc) / feature_scale)
    return data, (obs_loc, obs_scale, feature_loc, feature_scale)


def _cql_loss(demos: TensorDictBase, norm: tuple, *, n_actions: int, n_atoms: int, dueling: bool,
              double: bool, gamma: float, cql_weight: float, hidden: tuple[int, ...], seed: int,
              support: str = "reward_bound"):
    """The actor and its loss, initialised from ``seed``; the support covers the returns of
    ``demos``'s rewards (``support="reward_bound"``) or the data's own (``"data_returns"``)."""
    feature_dim = None if norm[2] is None else demos.get("action_features").shape[-1]
    torch.manual_seed(seed)
    if support == "data_returns":
        v_min, v_max = data_return_support(demos, gamma)
    else:
        # the longest remaining episode bounds every return (Mars: 2 steps; CartPole: up to 500)
        horizon = int(demos.get("step").max()) + 1
        v_min, v_max = return_support(demos.get(("next", "reward")), gamma, horizon)
    actor = make_cql_actor(demos.get("observation").shape[-1], n_actions, feature_dim=feature_dim,
                           n_atoms=n_atoms, v_min=v_min, v_max=v_max, dueling=dueling, hidden=hidden)
    return actor, DistributionalCQLLoss(actor, gamma=gamma, cql_weight=cql_weight, double=double)


@dataclass
class CQLPolicy:
    """A trained downstream policy: greedy in the expected value of its return distribution.

    Inputs are standardised with the statistics of the training data before the actor sees them.
    """

    actor: Any
    obs_loc: torch.Tensor
    obs_scale: torch.Tensor
    feature_loc: torch.Tensor | None = None
    feature_scale: torch.Tensor | None = None

    def _standardise(self, td: TensorDictBase) -> TensorDictBase:
        out = td.empty()
        out.set("observation", (td.get("observation") - self.obs_loc) / self.obs_scale)
        if self.feature_loc is not None:
            out.set("action_features", (td.get("action_features") - self.feature_loc) / self.feature_scale)
        return out

    @torch.no_grad()
    def _run(self, observation, action_features) -> TensorDictBase:
        device = self.obs_loc.device  # where the actor was trained (the statistics moved with it)
        def tensor(x) -> torch.Tensor:
            return torch.as_tensor(np.asarray(x), dtype=torch.float32, device=device)

        td = TensorDict({"observation": tensor(observation)}, batch_size=[len(observation)])
        if action_features is not None:
            td.set("action_features", tensor(action_features))
        return self.actor(self._standardise(td))

    def act(self, observation, action_features=None) -> np.ndarray:
        """Greedy actions for a batch: ``observation [B, d]`` (``action_features [B, A, F]``) -> ``[B]``."""
        return self._run(observation, action_features).get("action").cpu().numpy()

    def q_values(self, observation, action_features=None) -> np.ndarray:
        """Expected returns ``E[Z(s, .)]``, ``[B, A]``."""
        value = self._run(observation, action_features).get("action_value")
        support = getattr(self.actor, "support", None)
        if support is None:  # one atom: the values themselves
            return value.cpu().numpy()
        # value: log-probs [B, atoms, A]
        return (value.exp() * support.unsqueeze(-1)).sum(-2).cpu().numpy()

    def log_probs(self, observation, action_features=None) -> np.ndarray:
        """``log softmax(E[Z(s, .)])``, ``[B, A]``: the policy's likelihood of actions."""
        return torch.log_softmax(torch.from_numpy(self.q_values(observation, action_features)), -1).numpy()


def train_cql(
    demos: TensorDictBase,
    *,
    n_actions: int,
    iterations: int = 1000,
    lr: float = 1e-4,
    batch_size: int = 256,
    n_atoms: int = 51,
    dueling: bool = True,
    double: bool = True,
    gamma: float = 0.99,
    cql_weight: float = 1.0,
    tau: float = 0.005,
    hidden: tuple[int, ...] = (64, 64),
    seed: int = 0,
    support: Literal["reward_bound", "data_returns"] = "reward_bound",
    progress: bool = False,
    logger: Any | None = None,
    desc: str = "cql",
    checkpoint_dir: str | os.PathLike | None = None,
    checkpoint_interval: int = 100,
    resume: bool = True,
    device: torch.device | str = "cpu",
) -> CQLPolicy:
    """Train offline CQL (distributional, dueling, double Q) on demonstrations with rewards.

    Args:
        demos: validated demonstrations with ``("next", "reward")`` (see
            :func:`droid_rl.data.relabel_rewards`), batch ``[T]``.
        n_actions: action count.
        iterations: optimisation steps (supplement Table 1: 1000).
        lr, batch_size: Adam learning rate and batch size.
        n_atoms, dueling, double: the Rainbow parts (1 atom, no dueling, no double: plain CQL).
        gamma: discount.
        cql_weight: weight of the conservative regulariser.
        tau: soft target-update rate (TorchRL's ``SoftUpdate``).
        seed: seeds the network initialisation and the sampling.
        support: the C51 support: ``"reward_bound"``, every return the rewards allow
            (:func:`return_support`), or ``"data_returns"``, the data's own returns-to-go
            (:func:`data_return_support`; for rewards of a few large values among small ones).
        checkpoint_dir, checkpoint_interval, resume: checkpoint / resume the training (see
            :func:`droid_rl.training.train_offline`); the target network's parameters are in the
            loss's state dict and the ``SoftUpdate`` state is checkpointed with them, so a resumed
            run ends bitwise equal to an uninterrupted one on CPU.
        device: where the networks train and the returned policy runs (default the CPU); the
            relabelled data stays in CPU memory and each batch is copied over.
    """
    tau, support = _check_tau(tau), _check_support(support)
    data, norm = _standardised(demos)
    actor, loss = _cql_loss(demos, norm, n_actions=n_actions, n_atoms=n_atoms, dueling=dueling,
                            double=double, gamma=gamma, cql_weight=cql_weight, hidden=hidden, seed=seed,
                            support=support)
    obs_loc, obs_scale, feature_loc, feature_scale = norm
    device = move_to_device(loss, device)
    updater = ForeachSoftUpdate(loss, tau=tau)  # TorchRL's SoftUpdate, bitwise, in one lerp
    buffer = make_replay_buffer(data, batch_size=min(batch_size, len(data)), seed=seed)
    # what a resumed run must share with the run that wrote the checkpoints
    run_config = {"n_actions": n_actions, "batch_size": batch_size, "n_atoms": n_atoms, "dueling": dueling,
                  "double": double, "gamma": gamma, "cql_weight": cql_weight, "tau": tau,
                  "hidden": list(hidden), "seed": seed, "n_transitions": len(data)}
    if support != "reward_bound":  # the checkpoints of earlier runs resume as they were written
        run_config["support"] = support
    training = TrainingConfig(iterations=iterations, lr=lr, batch_size=buffer.batch_size, seed=seed)
    train_offline(loss, buffer, training=training, progress=progress, logger=logger, desc=desc,
                  callback=lambda step, losses: updater.step(), checkpoint_dir=checkpoint_dir,
                  checkpoint_interval=checkpoint_interval, resume=resume, config=run_config,
                  state_objects={"target_updater": updater}, device=device)
    moved = [None if t is None else t.to(device)
             for t in (obs_loc, obs_scale, feature_loc, feature_scale)]
    return CQLPolicy(actor, *moved)


def train_cql_stacked(
    runs: Sequence[TensorDictBase],
    *,
    n_actions: int,
    iterations: int = 1000,
    lr: float = 1e-4,
    batch_size: int = 256,
    n_atoms: int = 51,
    gamma: float = 0.99,
    cql_weight: float = 1.0,
    tau: float = 0.005,
    hidden: tuple[int, ...] = (64, 64),
    seed: int = 0,
    support: Literal["reward_bound", "data_returns"] = "reward_bound",
    loggers: Sequence[Any | None] | None = None,
    desc: str = "cql",
    progress: bool = False,
) -> list[CQLPolicy]:
    """:func:`train_cql` of several relabellings of the same transitions at once (CPU, vector
    observations, distributional dueling double Q): one stacked computation per step
    (:class:`~droid_rl.objectives.stacked_cql.StackedCQL`; docs/speed.md "Stacked CartPole CQL
    runs").

    Run ``k``'s policy and logged curve are bitwise those of ``train_cql(runs[k], ...)`` with the
    same arguments: the runs share the seed, so their initial networks and sampled batches are the
    same, and each run's arithmetic is its own.

    Args:
        runs: ``K`` relabelled demonstrations, batch ``[T]``, equal in every entry but
            ``("next", "reward")``.
        loggers: one TorchRL logger (or ``None``) per run.
        progress: show a tqdm bar of the steps (labelled ``desc`` and the run count).
        the rest: as :func:`train_cql`.

    Raises:
        ConfigError: runs that differ in anything but their rewards, per-action features, a
            ``loggers`` of another length, or a bad setting.
        DemonstrationError: a run without ``("next", "reward")``.
    """
    runs = list(runs)
    if not runs or not all(isinstance(r, TensorDictBase) for r in runs):
        raise ConfigError("runs: expected a non-empty sequence of relabelled demonstrations (TensorDicts)")
    loggers = [None] * len(runs) if loggers is None else list(loggers)
    if len(loggers) != len(runs):
        raise ConfigError(f"loggers: expected one per run ({len(runs)}), got {len(loggers)}")
    settings = TrainingConfig(iterations=iterations, lr=lr)  # validated where train_cql's are
    iterations, lr = settings.iterations, settings.lr
    weight = 1 - (1 - _check_tau(tau))  # SoftUpdate's lerp weight, 1 - eps with eps = 1 - tau
    support = _check_support(support)
    first = runs[0]
    if "action_features" in first:
        raise ConfigError("runs: stacked CQL takes vector observations; train per-action features "
                          "(Mars) with train_cql, one run at a time")
    lo, hi = torch.aminmax(first.get("action"))  # once here: the step itself does not check
    if lo < 0 or hi >= n_actions:
        raise ConfigError(f"n_actions: {n_actions}, but the data holds actions {int(lo)}..{int(hi)}")
    rewards, reference = [], first.exclude(("next", "reward"))
    for k, run in enumerate(runs):
        if ("next", "reward") not in run.keys(include_nested=True):
            raise DemonstrationError(f"runs[{k}]: next/reward required; relabel the demonstrations first")
        shared = run.exclude(("next", "reward"))
        if k and not (set(shared.keys(True, True)) == set(reference.keys(True, True))
                      and bool((shared == reference).all())):
            raise ConfigError(f"runs[{k}]: differs from runs[0] in more than ('next', 'reward')")
        rewards.append(run.get(("next", "reward")).reshape(-1))
    data, norm = _standardised(first)
    built = [_cql_loss(run, norm, n_actions=n_actions, n_atoms=n_atoms, dueling=True, double=True,
                       gamma=gamma, cql_weight=cql_weight, hidden=hidden, seed=seed, support=support)
             for run in runs]
    model = StackedCQL([loss for _, loss in built])
    # every run's rewards in one entry [T, K]: the buffer draws the same rows for all of them
    data.set(("next", "reward"), torch.stack(rewards, -1))
    buffer = make_replay_buffer(data, batch_size=min(batch_size, len(data)), seed=seed)
    optimizer = torch.optim.Adam(list(model.parameters()), lr=lr)
    for step in tqdm(range(iterations), desc=f"{desc} ({len(runs)} runs)", disable=not progress,
                     leave=False):
        batch = buffer.sample()
        out = model(batch.get("observation"), batch.get("action").reshape(-1).long(),
                    batch.get(("next", "observation")), batch.get(("next", "reward")).T.contiguous(),
                    batch.get(("next", "terminated")).reshape(-1))
        total = 0 + out["loss_qvalue"] + out["loss_cql"]  # each run's total_loss, in its order
        optimizer.zero_grad(set_to_none=True)
        total.sum().backward()  # d(sum)/d(total_k) = 1: each run's own gradient
        optimizer.step()
        model.update_targets(weight)
        if step % 50 == 0 or step == iterations - 1:  # train_offline's log_interval
            values = {name: v.reshape(len(runs)).tolist() for name, v in {"loss": total, **out}.items()}
            for k, logger in enumerate(loggers):
                if logger is not None:
                    for name, column in values.items():
                        logger.log_scalar(f"{desc}/{name}", column[k], step=step)
    model.write_back([loss.q_network for _, loss in built])
    return [CQLPolicy(actor, *norm) for actor, _ in built]
