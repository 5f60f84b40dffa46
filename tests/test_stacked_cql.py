"""Stacked CQL runs (droid_rl.objectives.stacked_cql, train_cql_stacked and the protocol's
--cql-stack): each run bitwise the run trained alone."""

from __future__ import annotations

import importlib.util
import random
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from test_benchmark import TINY

from conftest import raw_demos
from droid_rl import protocol
from droid_rl.data import make_demonstrations, make_replay_buffer, relabel_rewards
from droid_rl.downstream import _cql_loss, _standardised, train_cql, train_cql_stacked
from droid_rl.errors import ConfigError
from droid_rl.objectives.cql import categorical_projection
from droid_rl.objectives.stacked_cql import StackedCQL, stacked_projection
from droid_rl.protocol import backends, cache, jobs
from droid_rl.protocol.cache import JobSpec
from droid_rl.protocol.config import ProtocolConfig
from droid_rl.protocol.domains import CartPole
from droid_rl.protocol.experiments import NEGATED_REWARD, TRUE_REWARD
from droid_rl.training import total_loss

ROOT = Path(__file__).resolve().parents[1]


def cartpole_like(episodes=(5, 4), steps=30, seed=0):
    return make_demonstrations(raw_demos(episodes, steps=steps, obs_dim=4, n_actions=2, seed=seed),
                               n_actions=2)


def reward(j: int):
    """Run ``j``'s relabelling: a different reward (and so a different support) per run."""
    return lambda obs, who, feats: torch.as_tensor(obs[:, :2]).float() * (j + 1) - j


def runs_of(td, k=3):
    return [relabel_rewards(td, reward(j)) for j in range(k)]


def recorder():
    return jobs.CurveRecorder("run")


@pytest.mark.parametrize("hidden", [(64, 64), (24, 40)])
def test_each_stacked_run_trains_bitwise_its_own_run(hidden):
    # (64, 64): CartPole's networks, every block aligned but the two head biases; (24, 40):
    # unaligned hidden blocks too, so activations and parameters go run by run
    runs = runs_of(cartpole_like())
    kw = dict(n_actions=2, iterations=60, batch_size=64, seed=3, lr=1e-3, cql_weight=0.01, hidden=hidden)
    alone, alone_logs = [], []
    for run in runs:
        log = recorder()
        alone.append(train_cql(run, logger=log, **kw))
        alone_logs.append(log.rows)
    logs = [recorder() for _ in runs]
    stacked = train_cql_stacked(runs, loggers=logs, **kw)
    for k, (a, b) in enumerate(zip(alone, stacked)):
        sa, sb = a.actor.state_dict(), b.actor.state_dict()
        assert sa.keys() == sb.keys()
        assert all(torch.equal(sa[n], sb[n]) for n in sa), f"run {k}: parameters differ"
        assert torch.equal(a.obs_loc, b.obs_loc) and torch.equal(a.obs_scale, b.obs_scale)
        # steps 0, 50 and the last, each with the loss, its terms and the diagnostics
        assert len(logs[k].rows) == 3 * 6 and logs[k].rows == alone_logs[k], f"run {k}: curves differ"
    # the runs did learn different networks (the test would pass trivially otherwise)
    w = [p.actor.state_dict()["module.0.module.advantage_head.weight"] for p in stacked]
    assert not torch.equal(w[0], w[1])


def _batch(live: str, batch=48, seed=0):
    g = torch.Generator().manual_seed(seed)
    terminated = {"all": torch.zeros(batch, 1, dtype=torch.bool),
                  "some": torch.rand(batch, 1, generator=g) < 0.3,
                  "none": torch.ones(batch, 1, dtype=torch.bool)}[live]
    return TensorDict({
        "observation": torch.randn(batch, 4, generator=g),
        "action": torch.randint(0, 2, (batch,), generator=g),
        ("next", "observation"): torch.randn(batch, 4, generator=g),
        ("next", "reward"): torch.randn(batch, 3, generator=g),
        ("next", "terminated"): terminated,
        ("next", "done"): terminated.clone(),
    }, batch_size=[batch])


@pytest.mark.parametrize("live", ["all", "some", "none"])
def test_one_stacked_step_gives_each_runs_losses_and_gradients(live):
    runs = runs_of(cartpole_like(), 3)
    _, norm = _standardised(runs[0])
    built = [_cql_loss(r, norm, n_actions=2, n_atoms=51, dueling=True, double=True, gamma=0.99,
                       cql_weight=0.1, hidden=(64, 64), seed=1) for r in runs]
    model = StackedCQL([loss for _, loss in built])
    batch = _batch(live)
    out = model(batch["observation"], batch["action"], batch["next", "observation"],
                batch["next", "reward"].T.contiguous(), batch["next", "terminated"].reshape(-1))
    (0 + out["loss_qvalue"] + out["loss_cql"]).sum().backward()
    for k, (_, loss) in enumerate(built):
        own = batch.clone()
        own.set(("next", "reward"), batch["next", "reward"][:, k : k + 1].clone())
        with warnings.catch_warnings():  # TorchRL: no target updater attached (none is needed)
            warnings.simplefilter("ignore")
            losses = loss(own)
        total_loss(losses).backward()
        for name in ("loss_qvalue", "loss_cql", "td_error", "pred_value", "target_value"):
            assert torch.equal(losses[name].reshape(-1), out[name][k].reshape(-1)), (k, name)
        net = loss.q_network
        layers = [net.torso[0], net.torso[2], net.value_head, net.advantage_head]
        for i, (layer, slots) in enumerate(zip(layers, model._online)):
            for what, slot in zip(("weight", "bias"), slots):
                grad = slot.parts[0].grad[k] if slot.stacked else slot.parts[k].grad
                assert torch.equal(getattr(layer, what).grad, grad), (k, i, what)


def test_the_stacked_projection_is_each_runs_projection():
    g = torch.Generator().manual_seed(0)
    probs = torch.softmax(torch.randn(3, 40, 51, generator=g), -1)
    reward = torch.randn(3, 40, generator=g) * 3
    not_terminal = (torch.rand(40, generator=g) > 0.2).float()
    support = torch.stack([torch.linspace(-2.0 * (k + 1), 1.5 * (k + 1), 51) for k in range(3)])
    gamma = torch.tensor(0.99)
    got = stacked_projection(probs, reward, not_terminal, gamma, support)
    for k in range(3):
        assert torch.equal(got[k], categorical_projection(probs[k], reward[k], not_terminal, gamma, support[k]))


def test_stacked_runs_refuse_what_they_cannot_train():
    td = cartpole_like()
    runs = runs_of(td, 2)
    other = runs[1].clone()
    other.set("observation", other["observation"] + 1)
    with pytest.raises(ConfigError, match=r"runs\[1\]: differs from runs\[0\]"):
        train_cql_stacked([runs[0], other], n_actions=2, iterations=1)
    with pytest.raises(ConfigError, match="loggers: expected one per run"):
        train_cql_stacked(runs, n_actions=2, iterations=1, loggers=[None])
    with pytest.raises(ConfigError, match="n_actions: 1"):
        train_cql_stacked(runs, n_actions=1, iterations=1)
    mars = make_demonstrations(raw_demos((2, 2), steps=3, obs_dim=4, n_actions=3, features=5), n_actions=3)
    mars_runs = [relabel_rewards(mars, lambda obs, who, feats: obs[:, :3]) for _ in range(2)]
    with pytest.raises(ConfigError, match="vector observations"):
        train_cql_stacked(mars_runs, n_actions=3, iterations=1)
    _, norm = _standardised(runs[0])
    _, plain = _cql_loss(runs[0], norm, n_actions=2, n_atoms=51, dueling=False, double=True,
                         gamma=0.99, cql_weight=1.0, hidden=(64, 64), seed=0)
    with pytest.raises(ConfigError, match=r"losses\[0\]: stacked CQL needs dueling"):
        StackedCQL([plain])


def test_the_buffer_draws_the_rows_train_cql_draws():
    # the premise of stacking: the runs' buffers, seeded alike, draw the same transitions whatever
    # their rewards hold
    runs = runs_of(cartpole_like(), 2)
    a = make_replay_buffer(_standardised(runs[0])[0], batch_size=32, seed=5)
    b = make_replay_buffer(_standardised(runs[1])[0], batch_size=32, seed=5)
    for _ in range(3):
        assert torch.equal(a.sample()["index"], b.sample()["index"])


def _unit(tmp_path, stack: int):
    """A tiny CartPole unit's output, its jobs kept in ``tmp_path / f"cache-{stack}"``."""
    return backends.run_unit(*_unit_and_config(tmp_path, stack, f"cache-{stack}"))


@pytest.mark.slow
def test_a_stacked_unit_gives_the_one_at_a_time_records_curves_and_job_files(tmp_path):
    alone = _unit(tmp_path, 1)
    stacked = _unit(tmp_path, 5)  # groups of 5, 5, 5, 5, 5 and 3
    for key in ("records", "curves", "recovery", "jobs"):
        assert getattr(alone, key) == getattr(stacked, key), key
    assert stacked.cached_jobs == 0
    files = {p.name: p for p in (tmp_path / "cache-1").rglob("cql-*.pt")}
    assert len(files) == 28  # 24, and the Q-implied reward row's 4
    for path in (tmp_path / "cache-5").rglob("cql-*.pt"):
        a, b = cache.load_job(files[path.name]), cache.load_job(path)
        assert a.records == b.records and a.curves == b.curves, path.name
    # a cache written one run at a time is read back by a stacked sweep (and so the other way)
    again = backends.run_unit(*_unit_and_config(tmp_path, 5, "cache-1"))
    assert again.cached_jobs == again.jobs and again.records == alone.records


def _unit_and_config(tmp_path, stack: int, folder: str):
    # TINY's 2 CQL steps: the training itself is compared over 60 and 100 steps above
    config = protocol.parse_args([*TINY, "--domains", "cartpole", "--cql-stack", str(stack),
                                  "--cache", str(tmp_path / folder)])
    (unit,) = jobs.build_graph(config)
    return unit, config


def test_cql_groups_follow_the_domain_and_the_device():
    config = ProtocolConfig.quick(cql_stack=5)
    (cartpole,) = jobs.build_graph(config.replace(domains=("cartpole",)))
    (mars,) = jobs.build_graph(config.replace(domains=("mars",)))
    groups = jobs.cql_groups(cartpole, config)
    assert [len(g) for g in groups] == [5, 5, 5, 5, 5, 3]  # 28 runs, the Q-implied reward row's 4 too
    assert [s for g in groups for s in g] == cartpole.cql_specs()  # in order, each once
    assert all(len(g) == 1 for g in jobs.cql_groups(mars, config))  # per-action features
    assert all(len(g) == 1 for g in jobs.cql_groups(cartpole, config.replace(cql_stack=1)))
    with pytest.raises(ConfigError, match="--cql-stack: expected an integer >= 1"):
        config.replace(cql_stack=0)


@pytest.mark.slow
def test_the_benchmark_reports_a_bitwise_stacked_run():
    spec = importlib.util.spec_from_file_location("cql_stack", ROOT / "benchmarks" / "cql_stack.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    # CartPole's batch of 256 over 100-step episodes: most batches have 255 live next states, an
    # unaligned block per run; without aligned copies for its matrix-vector products run 3 parts
    # from its own run at step 83 (a tie between the two actions' values broken the other way)
    out = bench.main(["--runs", "4", "--iterations", "100", "--repeats", "1"])
    assert out["bitwise"] is True and out["runs"] == 4 and out["speedup_stacked"] > 0


def test_expected_values_are_each_runs_own_product_wherever_its_block_lies():
    runs = runs_of(cartpole_like(), 4)
    _, norm = _standardised(runs[0])
    losses = [_cql_loss(r, norm, n_actions=2, n_atoms=51, dueling=True, double=True, gamma=0.99,
                        cql_weight=0.1, hidden=(64, 64), seed=1)[1] for r in runs]
    model = StackedCQL(losses)
    g = torch.Generator().manual_seed(0)
    for rows in (255, 253, 250, 256):  # blocks of rows x 2 x 51 floats: most start unaligned
        probs = torch.softmax(torch.randn(4, rows, 2, 51, generator=g), -1)
        got = model._expected(probs)
        for k, loss in enumerate(losses):
            assert torch.equal(got[k], probs[k].clone() @ loss.support), (rows, k)


@pytest.mark.parametrize("rows", [255, 253, 64])
def test_stacked_linear_is_each_runs_linear_forward_and_backward(rows):
    # per-run blocks of rows x in / rows x out floats start unaligned inside the stack; each run's
    # own F.linear runs on fresh tensors, as the loss alone does
    g = torch.Generator().manual_seed(rows)
    for fan_in, fan_out in ((4, 64), (64, 64), (64, 51), (64, 102)):
        x = torch.randn(3, rows, fan_in, generator=g, requires_grad=True)
        w = torch.randn(3, fan_out, fan_in, generator=g, requires_grad=True)
        b = torch.randn(3, fan_out, generator=g, requires_grad=True)
        up = torch.randn(3, rows, fan_out, generator=g)
        out = StackedCQL._linear(x, w, b)
        out.backward(up)
        for k in range(3):
            xk, wk, bk = (t[k].detach().clone().requires_grad_() for t in (x, w, b))
            own = torch.nn.functional.linear(xk, wk, bk)
            own.backward(up[k].clone())
            assert torch.equal(own, out[k]), (fan_in, fan_out, k)
            for mine, theirs in ((x.grad[k], xk.grad), (w.grad[k], wk.grad), (b.grad[k], bk.grad)):
                assert torch.equal(mine, theirs), (fan_in, fan_out, k)


def test_a_stacked_run_is_scored_from_the_rng_states_of_its_own_job(monkeypatch):
    # a scoring that draws from every global RNG: each stacked run must see the draws its own job
    # sees (after its relabelling and its network's initialisation), not the previous run's
    real_score = CartPole.score

    def drawing_score(self, *a, **k):
        rows = real_score(self, *a, **k)
        for row in rows:
            row[self.metrics[0]] = float(torch.rand(())) + float(np.random.rand()) + random.random()
        return rows

    monkeypatch.setattr(CartPole, "score", drawing_score)
    config = protocol.parse_args([*TINY, "--domains", "cartpole"])
    data = CartPole().prepare(0, config)
    specs = [JobSpec("cql", "cartpole", 0, name, i) for name in (TRUE_REWARD, NEGATED_REWARD) for i in (0, 1)]
    alone = []
    for spec in specs:
        jobs.seed_unit(spec.seed)
        alone.append(jobs.cql_job(spec, data, None, config))
    stacked = jobs.cql_group_job(specs, data, [None] * len(specs), config)
    for a, b in zip(alone, stacked):
        assert a.records == b.records and a.curves == b.curves
    first = CartPole().metrics[0]
    assert len({r["value"] for out in stacked for r in out.records if r["metric"] == first}) > 1
