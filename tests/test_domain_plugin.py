"""A third domain, defined and registered from this file alone (docs/domains.md): a 3-state chain
with 2 actions and two deterministic demonstrators, one walking right, one walking left. The
protocol runs it end to end at tiny sizes through its public registration API; no module of the
package knows it."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest

from droid_rl import protocol
from droid_rl.data import make_demonstrations
from droid_rl.errors import ConfigError
from droid_rl.evaluation.metrics import reward_correlation
from droid_rl.evaluation.reference import UniformPolicy
from droid_rl.methods import PAPER_METHODS, network_inputs

N_STATES, N_ACTIONS, STEPS = 3, 2, 5
LEFT, RIGHT = 0, 1
PREFERRED = (RIGHT, LEFT)  # demonstrator i's action, wherever it is


def one_hot(states: np.ndarray) -> np.ndarray:
    return np.eye(N_STATES, dtype=np.float32)[states]


def step(state: int, action: int) -> int:
    return min(state + 1, N_STATES - 1) if action == RIGHT else max(state - 1, 0)


def chain_reward(observation: np.ndarray, i: int) -> np.ndarray:
    """``[T, 2]``: 1 for demonstrator ``i``'s own direction, 0 for the other, in every state."""
    reward = np.zeros((len(observation), N_ACTIONS), dtype=np.float32)
    reward[:, PREFERRED[i]] = 1.0
    return reward


def episodes(n: int, first: int, rng: np.random.Generator) -> tuple[dict, dict[int, int]]:
    """``n`` episodes (ids from ``first``), demonstrators alternating, each from a random start:
    arrays in the schema of :func:`droid_rl.data.make_demonstrations` and each start state."""
    cols: dict[str, list] = {k: [] for k in ("s", "a", "s2", "a2", "who", "episode", "step")}
    starts = {}
    for e in range(first, first + n):
        who, state = e % 2, int(rng.integers(N_STATES))
        starts[e] = state
        for t in range(STEPS):
            action = PREFERRED[who]
            nxt = step(state, action)
            for key, value in zip(cols, (state, action, nxt, PREFERRED[who], who, e, t)):
                cols[key].append(value)
            state = nxt
    done = np.array([t == STEPS - 1 for t in cols["step"]])[:, None]
    arrays = {
        "observation": one_hot(np.array(cols["s"])),
        "action": np.array(cols["a"]),
        "next/observation": one_hot(np.array(cols["s2"])),
        "next/action": np.array(cols["a2"]),
        "next/terminated": np.zeros_like(done),
        "next/done": done,
        "demonstrator": np.array(cols["who"]),
        "episode": np.array(cols["episode"]),
        "step": np.array(cols["step"]),
    }
    return arrays, starts


@dataclass(frozen=True)
class ChainSettings(protocol.DomainSettings):
    domain = "chain"

    train: int = protocol.setting(12, "training episodes", minimum=4)
    heldout: int = protocol.setting(8, "held-out episodes", minimum=4)
    iterations: int = protocol.setting(100, "training iterations", quick=50, minimum=1)
    batch_size: int = protocol.setting(32, "transitions per step", minimum=1)
    cql_iterations: int = protocol.setting(20, "downstream CQL iterations", minimum=1,
                                           experiment3=True)
    cql_lr: float = protocol.setting(1e-3, "CQL learning rate", section="cql", experiment3=True)
    cql_weight: float = protocol.setting(0.01, "CQL weight", section="cql", experiment3=True)
    cql_reward_scale: str = protocol.setting("none", "reward scale", section="cql",
                                             experiment3=True, choices=("none", "max"))


class Chain(protocol.Domain):
    name = "chain"
    label = "Toy Chain"
    settings_type = ChainSettings
    metrics = ("state_match", "log_likelihood", "true_return")
    extra_metrics = ("expert_true_return",)
    higher_is_better = {"state_match": True, "log_likelihood": True, "true_return": True}
    metric_labels = {"state_match": "State Match", "log_likelihood": "Log Likelihood",
                     "true_return": "True Return"}
    n_actions = N_ACTIONS
    cql_stackable = True
    demonstration_key = "episode"
    demonstrator_key = "demonstrator"
    feature_description = "per-episode state visits and share of right moves"
    validity_criterion = ("demonstrator_return", "expert_true_return")

    def n_demonstrators(self, config):
        return 2

    def training_sizes(self, config):
        s = self.settings(config)
        return s.iterations, s.batch_size

    def cql_sizes(self, config):
        s = self.settings(config)
        return s.cql_iterations, s.batch_size

    def prepare(self, seed, config):
        s, rng = self.settings(config), np.random.default_rng(seed)
        train, starts = episodes(s.train, 0, rng)
        heldout, more = episodes(s.heldout, s.train, rng)
        data = {"train": make_demonstrations(train, n_actions=N_ACTIONS),
                "heldout": make_demonstrations(heldout, n_actions=N_ACTIONS),
                "start": {**starts, **more}}
        data["downstream"] = data["train"]
        data["net"] = network_inputs(data["train"], n_actions=N_ACTIONS, n_demonstrators=2)
        x, groups = [], []
        for split in (train, heldout):
            for e in np.unique(split["episode"]):
                sel = split["episode"] == e
                x.append([*split["observation"][sel].mean(0), split["action"][sel].mean()])
                groups.append(int(split["demonstrator"][sel][0]))
        data["features"] = (np.asarray(x), np.asarray(groups))
        return data

    def score(self, policy, split, data, *, seed, config, demonstrators=None):
        act, log_probs = policy
        obs, actions = split["observation"].numpy(), split["action"].numpy()
        episode, who = split["episode"].numpy(), split["demonstrator"].numpy()
        rows = []
        for e in np.unique(episode):
            sel, i = episode == e, int(who[episode == e][0])
            if demonstrators is not None and i not in demonstrators:
                continue
            state, visited, ret = data["start"][int(e)], [], 0.0
            for _ in range(STEPS):
                visited.append(state)
                action = int(act(one_hot(np.array([state])), np.array([i]))[0])
                ret += float(action == PREFERRED[i])
                state = step(state, action)
            lp = log_probs(obs[sel], np.full(int(sel.sum()), i))
            rows.append({
                "episode": int(e), "demonstrator": i,
                "state_match": float(np.mean(np.array(visited) == obs[sel].argmax(1))),
                "log_likelihood": float(np.mean(lp[np.arange(len(lp)), actions[sel]])),
                "true_return": ret,
                "expert_true_return": float(np.sum(actions[sel] == PREFERRED[i])),
            })
        return rows

    def cql_policy(self, policy):
        return (lambda o, w: policy.act(o)), (lambda o, w: policy.log_probs(o))

    def reference_policies(self, data, seed):
        def act(o, w):
            return np.where(np.asarray(w) == 0, RIGHT, LEFT)

        def log_probs(o, w):  # the demonstrators, softened so that a wrong action is finite
            return np.log(np.where(np.eye(N_ACTIONS)[act(o, w)] == 1, 0.99, 0.01))

        floor = UniformPolicy(N_ACTIONS, seed=seed)
        return {"ceiling": (act, log_probs), "floor": (floor.act, floor.log_probs)}

    def true_reward(self, i):
        return lambda obs, who, feats: chain_reward(np.asarray(obs), i)

    def reward_recovery(self, model, heldout, config):
        obs = heldout["observation"].numpy()
        return {"per_demonstrator": {
            i: reward_correlation(model.reward(obs, i)[0].ravel(), chain_reward(obs, i).ravel())
            for i in range(2)}}


@pytest.fixture
def chain():
    domain = protocol.register_domain(Chain())
    yield domain
    protocol.unregister_domain("chain")


@pytest.mark.slow
def test_a_registered_domain_runs_the_protocol_end_to_end(chain, tmp_path):
    results = protocol.main(["--domains", "chain", "--seeds", "0", "--out", str(tmp_path),
                             "--no-progress", "--permutations", "99", "--chain-cql-iterations",
                             "10", "--lr", "1e-3"])
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["config"]["chain_cql_iterations"] == 10
    assert on_disk["config"]["chain_iterations"] == 100  # its own default, from its dataclass
    assert on_disk["metrics"]["chain"]["state_match"] == {"label": "State Match",
                                                          "higher_is_better": True}
    records = results["records"]
    assert {r["domain"] for r in records} == {"chain"}
    assert {r["metric"] for r in records} == {*Chain.metrics, *Chain.extra_metrics}

    def mean(method, metric, experiment):
        return np.mean([r["value"] for r in records if r["method"] == method
                        and r["metric"] == metric and r["experiment"] == experiment])

    floor = -np.log(N_ACTIONS)
    assert mean("floor", "log_likelihood", "policy_transferability") == pytest.approx(floor)
    # a deterministic demonstrator is easy to imitate: every method beats the uniform floor on
    # the held-out episodes' likelihood, and DROID walks its demonstrator's way
    for method in PAPER_METHODS:
        assert mean(method, "log_likelihood", "policy_transferability") > floor + 0.05, method
    assert mean("droid", "true_return", "policy_transferability") == STEPS
    report = (tmp_path / "report.md").read_text()
    assert "## Toy Chain" in report and "| Experiment | DROID vs | State Match |" in report
    assert (tmp_path / "figures" / "chain_methods.png").exists()


def test_a_domain_brings_its_flags_and_settings(chain):
    config = protocol.parse_args(["--quick", "--chain-train", "6", "--cql-weight", "0.5"])
    assert config.settings("chain") == ChainSettings(train=6, iterations=50, cql_weight=0.5)
    assert config.settings("cartpole").cql_weight == 0.5  # a shared flag sets every domain's
    assert protocol.ProtocolConfig.quick(chain_heldout=5).settings("chain").heldout == 5
    with pytest.raises(ConfigError, match="--chain-train"):
        protocol.parse_args(["--chain-train", "2"])
    with pytest.raises(ConfigError, match="--chain-cql-reward-scale"):
        protocol.ProtocolConfig.paper(chain_cql_reward_scale="log")
    with pytest.raises(ConfigError, match="registered already"):
        protocol.register_domain(Chain())


def test_an_unregistered_domain_leaves_no_trace(chain):
    assert "chain_train" in protocol.ProtocolConfig.paper().as_dict()
    protocol.unregister_domain("chain")
    try:
        assert not any(k.startswith("chain") for k in protocol.ProtocolConfig.paper().as_dict())
        with pytest.raises(ConfigError, match="--domains"):
            protocol.ProtocolConfig(domains=("chain",))
    finally:
        protocol.register_domain(Chain())


def test_a_malformed_domain_is_refused():
    class Nameless(Chain):
        name = "Chain!"

    class Unlabelled(Chain):
        metric_labels = {"state_match": "State Match"}

    with pytest.raises(ConfigError, match="name"):
        protocol.register_domain(Nameless())
    with pytest.raises(ConfigError, match="log_likelihood"):
        protocol.register_domain(Unlabelled())
    assert "chain" not in protocol.ProtocolConfig.paper().domains
