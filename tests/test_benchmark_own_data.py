"""``droid-rl benchmark --data``: the protocol on a user's own demonstrations
(droid_rl.protocol.domains.dataset, droid_rl.protocol.data_benchmark;
docs/own_data.md#benchmark-your-data).

The operators act on gymnasium's CartPole-v1 and are saved as ``save_demonstrations`` folders, one
per operator; every run is tiny (a few training iterations, one or two seeds).
"""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
from cartpole_recording import record_episode

from droid_rl.data import make_demonstrations, save_demonstrations
from droid_rl.errors import DroidInputError
from droid_rl.protocol import domains
from droid_rl.protocol.data_benchmark import main as benchmark
from droid_rl.protocol.experiments import EXP1, EXP2, EXP3


def by_angle(obs):
    """Push the way the pole leans."""
    return int(obs[2] > 0)


def by_spin(obs):
    """Push the way the pole is falling."""
    return int(obs[3] > 0)


def record(policy, n_episodes: int, seed: int, *, steps: int = 60, share_random: float = 0.2):
    """Schema arrays of ``n_episodes`` CartPole-v1 episodes of one operator (20 % random actions),
    with the env's rewards, and each episode's reset seed."""
    env = gym.make("CartPole-v1", max_episode_steps=steps)
    rng = np.random.default_rng(seed)
    parts, seeds = [], {}
    for e in range(n_episodes):
        seeds[e] = int(rng.integers(2**31))

        def choose(obs):
            return int(rng.integers(2)) if rng.random() < share_random else policy(obs)

        parts.append(record_episode(env, seeds[e], choose, demonstrator=0, episode=e))
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}, seeds


def operator(folder, name: str, policy, *, episodes: int = 8, seed: int = 0, rewards: bool = True,
             reset_seeds: bool = False) -> str:
    """One operator's demonstration folder (named ``name``)."""
    arrays, seeds = record(policy, episodes, seed)
    if not rewards:
        del arrays["next/reward"]
    meta = {"demonstrators": [name], **({"reset_seeds": seeds} if reset_seeds else {})}
    return str(save_demonstrations(make_demonstrations(arrays, n_actions=2), folder / name,
                                   n_actions=2, metadata=meta, overwrite=True))


TINY = ["--batch-size", "64", "--lr", "1e-3", "--permutations", "199", "--no-progress"]


def run(out, data: list[str], *flags: str) -> dict:
    benchmark(["--data", *data, "--out", str(out), *TINY, *flags])
    return json.loads((out / "results.json").read_text())


def mean(results: dict, method: str, metric: str, experiment: str) -> float:
    records = results["records"] + results.get("anchors", {}).get("records", [])
    values = [r["value"] for r in records if r["method"] == method and r["metric"] == metric
              and r["experiment"] == experiment]
    assert values, (method, metric, experiment)
    return float(np.mean(values))


@pytest.fixture(autouse=True)
def _registry_left_as_it_was():
    before = domains.domain_names()
    yield
    assert domains.domain_names() == before == ("cartpole", "mars", "lunarlander")


def test_different_operators_are_told_apart_and_avril_single_beats_avril_batch(tmp_path):
    data = [operator(tmp_path, "angle", by_angle, episodes=10, seed=1),
            operator(tmp_path, "spin", by_spin, episodes=10, seed=2)]
    results = run(tmp_path / "out", data, "--methods", "avril_batch", "avril_single",
                  "--iterations", "150", "--seeds", "0", "1")
    het = results["heterogeneity"]["dataset"]
    assert het["labels"] == ["angle", "spin"] and het["p_adjusted"][0][1] < 0.05
    # the operators act differently in the same states: one model per operator predicts each
    # one's held-out actions better than one model of both
    single = mean(results, "avril_single", "log_likelihood", EXP2)
    batch = mean(results, "avril_batch", "log_likelihood", EXP2)
    assert single > batch + 0.02, (single, batch)
    report = (tmp_path / "out" / "report.md").read_text()
    assert "- angle vs spin: they differ" in report


def test_two_copies_of_one_operator_are_not_told_apart(tmp_path):
    # Under the null a permutation p-value is (super-)uniform: each seed is significant with
    # probability <= 0.05, two or more of four with probability <= 6 * 0.05**2 = 0.015.
    p = []
    for seed in range(4):
        root = tmp_path / f"seed{seed}"
        data = [operator(root, "a", by_angle, episodes=6, seed=10 + seed),
                operator(root, "b", by_angle, episodes=6, seed=20 + seed)]
        results = run(root / "out", data, "--methods", "bc", "--iterations", "1", "--seeds", "0")
        p.append(results["heterogeneity"]["dataset"]["p_adjusted"][0][1])
        verdict = "they differ" if p[-1] < 0.05 else "no evidence that they differ"
        assert f"- a vs b: {verdict} (" in (root / "out" / "report.md").read_text()
    assert sum(v < 0.05 for v in p) <= 1, p


def test_without_an_env_the_report_has_log_likelihood_only_and_names_the_rest(tmp_path):
    data = [operator(tmp_path, "angle", by_angle, rewards=False),
            operator(tmp_path, "spin", by_spin)]  # one source without rewards: refused below
    with pytest.raises(DroidInputError, match="next/reward"):
        run(tmp_path / "mixed", data)
    data[1] = operator(tmp_path, "spin", by_spin, rewards=False)
    out = tmp_path / "out"
    results = run(out, data, "--methods", "avril_batch", "droid", "bc", "--iterations", "5",
                  "--seeds", "0", "--feature-keys", "observation", "action")
    assert list(results["experiments"]) == [EXP1, EXP2]
    assert list(results["metrics"]["dataset"]) == ["log_likelihood"]
    records = results["records"] + results["anchors"]["records"]
    assert {r["metric"] for r in records} == {"log_likelihood"}
    assert {r["method"] for r in records} == {"avril_batch", "droid", "bc", "floor"}
    assert {r["experiment"] for r in records} == {EXP1, EXP2}
    assert results["reward_recovery"] == [] and results["experiment3_validity"] == {"dataset": {}}
    whats = [n["what"] for n in results["not_computable"]["dataset"]]
    assert [w.split(" ")[0] for w in whats] == ["reward", "the", "rollout", "Experiment"]
    reasons = " ".join(n["reason"] for n in results["not_computable"]["dataset"])
    assert "no environment" in reasons and "records no reward" in reasons
    report = (out / "report.md").read_text()
    assert "summarising `observation`, `action` over the episode" in report
    assert "Not computable here, and why:" in report
    assert all(f"- {w}: " in report for w in whats)
    assert "### Reward recovery" not in report and "### Headroom" not in report
    assert "Reward Generalisability" not in report
    assert (out / "figures" / "dataset_methods.png").is_file()
    assert (out / "figures" / "dataset_heterogeneity.png").is_file()


def test_without_droid_the_report_shows_means_and_names_the_tests_not_computable(tmp_path):
    data = [operator(tmp_path, "angle", by_angle), operator(tmp_path, "spin", by_spin)]
    results = run(tmp_path / "out", data, "--methods", "avril_single", "msrd", "bc",
                  "--iterations", "2", "--seeds", "0")
    report = (tmp_path / "out" / "report.md").read_text()
    # no claim about a method that was not trained, no empty DROID tables
    assert "DROID wins" not in report and "DROID does not beat" not in report
    assert "| DROID vs |" not in report and "| DROID |" not in report
    assert "No comparisons of DROID: it is not among the methods trained here." in report
    reasons = {n["what"]: n["reason"] for n in results["not_computable"]["dataset"]}
    assert any(w.startswith("the rank tests") and "DROID is not among --methods" in r
               for w, r in reasons.items())
    # every chosen method's held-out mean is in the report, BC's in the anchors' table too
    anchors = report.split("### Anchors (Your data)")[1]
    for label in ("AVRIL Single", "MSRD"):
        assert f"| {label} | -0." in report
    assert "| BC | -0." in anchors and "| BC | — |" not in anchors


def test_with_an_env_and_rewards_rollouts_and_experiment_3_run(tmp_path):
    data = [operator(tmp_path, "angle", by_angle, reset_seeds=True, episodes=6),
            operator(tmp_path, "spin", by_spin, reset_seeds=True, episodes=6)]
    results = run(tmp_path / "out", data, "--env", "CartPole-v1", "--methods", "avril_batch",
                  "droid", "bc", "--iterations", "5", "--cql-iterations", "5", "--seeds", "0")
    assert list(results["experiments"]) == [EXP1, EXP2, EXP3]
    assert list(results["metrics"]["dataset"]) == ["log_likelihood", "frechet", "hausdorff", "kl",
                                                   "env_return"]
    floor = [r for r in results["records"] if r["method"] == "floor" and r["metric"] == "length"]
    # paired: each held-out rollout starts from its demonstration's reset and is cut at the
    # longest episode of the data
    assert floor and all(1 <= r["value"] <= 60 for r in floor)
    check = results["experiment3_validity"]["dataset"]["0"]
    assert check["n"] == 2 and check["true_return_mean"] > 0
    assert check["criterion"] == "share of the held-out demonstrations' own recorded return"
    runs = {r["method"] for r in results["records"] if r["experiment"] == EXP3}
    assert runs == {"avril_batch", "droid", "true_reward", "negated_true_reward", "floor"}
    assert [n["what"].split(" ")[0] for n in results["not_computable"]["dataset"]] == [
        "reward", "the"]
    # the report's validity check names the data's own reward, not a built-in domain's
    report = (tmp_path / "out" / "report.md").read_text()
    validity = report.split("## Experiment 3's validity check")[1].split("\n## ")[0]
    assert "CQL on the recorded reward against CQL on the negated recorded reward" in validity
    assert "own recorded return (your data)" in validity
    assert "| Env return (recorded reward) | Env return (negated) |" in validity
    assert not any(w in validity for w in ("true reward", "true return", "CartPole", "Mars"))

    # without reset seeds the rollouts are compared by the env's return only, the rest named
    data = [operator(tmp_path / "b", "angle", by_angle, rewards=False),
            operator(tmp_path / "b", "spin", by_spin, rewards=False)]
    results = run(tmp_path / "out2", data, "--env", "CartPole-v1", "--methods", "bc",
                  "--iterations", "1", "--seeds", "0")
    assert list(results["metrics"]["dataset"]) == ["log_likelihood", "env_return"]
    reasons = {n["what"]: n["reason"] for n in results["not_computable"]["dataset"]}
    assert "reset seeds" in reasons["Fréchet, Hausdorff and KL distances to each held-out "
                                    "demonstration"]


def test_the_env_defaults_to_the_one_a_minari_dataset_was_recorded_in(tmp_path, monkeypatch):
    pytest.importorskip("minari")
    pytest.importorskip("h5py")
    from droid_rl.data import to_minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    parts = [record(policy, 4, seed=k)[0] for k, policy in enumerate((by_angle, by_spin))]
    parts[1]["demonstrator"][:] = 1
    parts[1]["episode"] += 10
    demos = make_demonstrations({k: np.concatenate([p[k] for p in parts]) for k in parts[0]},
                                n_actions=2)
    with pytest.warns(UserWarning):  # Minari's advice to name an author
        to_minari(demos, "pole/both-v0", n_actions=2, env="CartPole-v1",
                  demonstrators=["angle", "spin"], demonstrator_field="operator")
    results = run(tmp_path / "out", ["pole/both-v0"], "--demonstrator-field", "operator",
                  "--methods", "bc", "--iterations", "1", "--cql-iterations", "2", "--seeds", "0")
    assert results["config"]["dataset_env"] == "CartPole-v1"
    assert results["heterogeneity"]["dataset"]["labels"] == ["angle", "spin"]
    # to_minari keeps no reset seeds: the rollouts are compared by the env's return
    assert list(results["metrics"]["dataset"]) == ["log_likelihood", "env_return"]
    results = run(tmp_path / "none", ["pole/both-v0"], "--demonstrator-field", "operator",
                  "--env", "none", "--methods", "bc", "--iterations", "1", "--seeds", "0")
    assert results["config"]["dataset_env"] == ""
    assert list(results["metrics"]["dataset"]) == ["log_likelihood"]


def _continuous(tmp_path) -> list[str]:
    """Two saved TensorDicts (TorchRL's layout) with continuous actions."""
    import torch
    from tensordict import TensorDict

    out = []
    for k in range(2):
        td = TensorDict({"observation": torch.rand(6, 4), "action": torch.rand(6, 1),
                         "next": {"observation": torch.rand(6, 4),
                                  "done": torch.tensor([0, 0, 1, 0, 0, 1]).bool()[:, None],
                                  "terminated": torch.tensor([0, 0, 1, 0, 0, 1]).bool()[:, None]}},
                        batch_size=[6])
        td.memmap(tmp_path / f"cont{k}")
        out.append(str(tmp_path / f"cont{k}"))
    return out


def _five_dims(tmp_path) -> str:
    arrays, _ = record(by_angle, 3, 0)
    for key in ("observation", "next/observation"):
        arrays[key] = np.concatenate([arrays[key], np.zeros((len(arrays[key]), 1))], 1)
    return str(save_demonstrations(make_demonstrations(arrays, n_actions=2), tmp_path / "five",
                                   n_actions=2, metadata={"demonstrators": ["five"]}))


BAD = {
    "one-demonstrator": (lambda t: [operator(t, "a", by_angle)], [], "demonstrator"),
    "one-episode": (lambda t: [operator(t, "a", by_angle),
                               operator(t, "b", by_spin, episodes=1)], [], "demonstrator"),
    "continuous-actions": (_continuous, [], "action"),
    "mismatched-spaces": (lambda t: [operator(t, "a", by_angle), _five_dims(t)], [],
                          "observation_space"),
    "env-does-not-fit": (lambda t: [operator(t, "a", by_angle), operator(t, "b", by_spin)],
                         ["--env", "MountainCar-v0"], "env"),
    "unknown-method": (lambda t: [operator(t, "a", by_angle), operator(t, "b", by_spin)],
                       ["--methods", "droid", "avril"], "methods"),
    "unknown-feature-key": (lambda t: [operator(t, "a", by_angle), operator(t, "b", by_spin)],
                            ["--feature-keys", "speed"], "keys"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_refused_before_anything_is_written(case, tmp_path):
    make, flags, field = BAD[case]
    data = make(tmp_path / "data")
    out, cache = tmp_path / "out", tmp_path / "cache"
    with pytest.raises(DroidInputError, match=field):
        benchmark(["--data", *data, "--out", str(out), "--cache", str(cache), *flags])
    assert not out.exists() and not cache.exists()


def test_the_command_line_prints_one_line_and_writes_nothing(tmp_path, capsys):
    from droid_rl.cli import main

    data = operator(tmp_path, "a", by_angle)
    assert main(["benchmark", "--data", data, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: demonstrator: ") and err.count("\n") == 1
    assert not (tmp_path / "out").exists()


def test_a_cached_rerun_trains_nothing_and_writes_the_same_results(tmp_path, monkeypatch, capsys):
    from droid_rl.protocol import jobs

    data = [operator(tmp_path, "angle", by_angle), operator(tmp_path, "spin", by_spin)]
    flags = ["--methods", "avril_single", "droid", "bc", "--iterations", "5", "--seeds", "0", "1",
             "--cache", str(tmp_path / "cache")]
    run(tmp_path / "a", data, *flags)
    capsys.readouterr()

    def no_training(*args, **kwargs):
        raise AssertionError("a cached rerun trained a method")

    with monkeypatch.context() as m:
        m.setattr(jobs, "train_method", no_training)
        run(tmp_path / "b", data, *flags)
    assert "--cache: 8 of 8 jobs read" in capsys.readouterr().err
    assert (tmp_path / "a" / "results.json").read_bytes() == \
        (tmp_path / "b" / "results.json").read_bytes()
    # the cache is keyed on the data's content, not on where it lies
    data[1] = operator(tmp_path, "spin", by_spin, seed=5)
    run(tmp_path / "c", data, *flags)
    assert "--cache: 0 of 8 jobs read" in capsys.readouterr().err


@pytest.mark.slow
def test_experiment_3_trains_stacked_and_each_run_is_bitwise_its_own(tmp_path, monkeypatch):
    from droid_rl.protocol import jobs

    data = [operator(tmp_path, "angle", by_angle, reset_seeds=True, episodes=4),
            operator(tmp_path, "spin", by_spin, reset_seeds=True, episodes=4)]
    flags = ["--env", "CartPole-v1", "--methods", "avril_batch", "droid", "iq_learn",
             "--iterations", "3", "--cql-iterations", "100", "--seeds", "0"]
    groups, group_job = [], jobs.cql_group_job

    def recording(specs, *args):
        groups.append(len(specs))
        return group_job(specs, *args)

    monkeypatch.setattr(jobs, "cql_group_job", recording)
    run(tmp_path / "alone", data, *flags, "--cql-stack", "1")
    assert groups == []
    stacked = run(tmp_path / "stacked", data, *flags, "--cql-stack", "4")
    # 3 methods, the two reference rewards and DROID's Q-implied reward per demonstrator: 12 runs,
    # in groups of 4
    assert groups == [4, 4, 4]
    assert (tmp_path / "stacked" / "results.json").read_bytes() == \
        (tmp_path / "alone" / "results.json").read_bytes()
    # the runs learned different policies (equal records would pass trivially otherwise)
    returns = {r["method"]: r["value"] for r in stacked["records"]
               if r["experiment"] == EXP3 and r["metric"] == "env_return"}
    assert len(set(returns.values())) > 1


def test_data_with_per_action_features_trains_its_cql_runs_one_at_a_time(tmp_path):
    from droid_rl.data import load_demonstration_set
    from droid_rl.protocol.domains.dataset import DataSet

    folders = [operator(tmp_path, "a", by_angle), operator(tmp_path, "b", by_spin)]
    assert DataSet(load_demonstration_set(folders)).cql_stackable
    featured = []
    for name, policy in (("fa", by_angle), ("fb", by_spin)):
        arrays, _ = record(policy, 3, 0)
        for key in ("action_features", "next/action_features"):
            arrays[key] = np.zeros((len(arrays["action"]), 2, 3), np.float32)
        featured.append(str(save_demonstrations(
            make_demonstrations(arrays, n_actions=2), tmp_path / name, n_actions=2,
            metadata={"demonstrators": [name]})))
    dataset = load_demonstration_set(featured)
    assert dataset.feature_shape == (2, 3) and not DataSet(dataset).cql_stackable


@pytest.mark.slow
@pytest.mark.xdist_group("ray")  # one Ray at a time (tests/conftest.py)
def test_ray_workers_rebuild_the_domain_and_give_identical_results(tmp_path):
    ray = pytest.importorskip("ray")
    data = [operator(tmp_path, "angle", by_angle, reset_seeds=True, episodes=4),
            operator(tmp_path, "spin", by_spin, reset_seeds=True, episodes=4)]
    flags = ["--env", "CartPole-v1", "--methods", "avril_single", "droid", "iq_learn",
             "--iterations", "3", "--cql-iterations", "3", "--seeds", "0"]
    run(tmp_path / "local", data, *flags)
    run(tmp_path / "ray", data, *flags, "--backend", "ray", "--ray-cpus", "2")
    assert not ray.is_initialized()
    local = (tmp_path / "local" / "results.json").read_bytes()
    assert (tmp_path / "ray" / "results.json").read_bytes() == local
    jobs = json.loads((tmp_path / "ray" / "ray_jobs.json").read_text())["jobs"]
    assert {j["kind"] for j in jobs} == {"prepare", "method", "cql", "reference"}


@pytest.mark.slow
def test_kept_own_data_run_rebuilds_from_its_unit_byte_for_byte(tmp_path, monkeypatch):
    """docs/runs/own_data_cartpole: the operators recorded again (same seeds, same data) and
    benchmarked with `--cache docs/runs/own_data_cartpole/units` run no job and write the kept
    results.json byte for byte."""
    import importlib.util
    import sys
    from pathlib import Path

    from test_benchmark import skip_unless_kept_libraries

    from droid_rl.protocol import backends

    root = Path(__file__).resolve().parents[1]
    kept = root / "docs" / "runs" / "own_data_cartpole"
    skip_unless_kept_libraries()
    spec = importlib.util.spec_from_file_location("own_data_cartpole",
                                                  root / "studies" / "own_data_cartpole.py")
    study = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = study
    spec.loader.exec_module(study)
    ids = study.record(tmp_path / "minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))

    def no_training(units, config):
        raise AssertionError("the kept unit does not cover this run")

    monkeypatch.setattr(backends, "run_local", no_training)
    monkeypatch.setattr(backends, "run_ray", no_training)
    # the run predates experiment 3's Q-implied reward row and Experiment 4
    benchmark(["--data", *ids, "--env", "CartPole-v1", "--seeds", "0", "--no-progress",
               "--no-q-reward-row", "--no-exp4", "--cache", str(kept / "units"), "--out", str(tmp_path / "out")])
    assert (tmp_path / "out" / "results.json").read_bytes() == (kept / "results.json").read_bytes()


def by_cart(obs):
    """Push back towards the centre."""
    return int(obs[0] < 0)


def test_experiment_4_runs_on_data_with_three_demonstrators_or_more(tmp_path):
    """droid-rl benchmark --data holds each demonstrator out in turn where there are three or
    more (a user asks the question of their own team), and none with two."""
    three = [operator(tmp_path, name, policy, episodes=6)
             for name, policy in (("angle", by_angle), ("spin", by_spin), ("cart", by_cart))]
    flags = ["--env", "none", "--methods", "avril_batch", "droid", "--iterations", "3",
             "--seeds", "0"]
    results = run(tmp_path / "three", three, *flags)
    e4 = results["experiment4"]["dataset"]
    assert e4["folds"] == {"0": [[0], [1], [2]]}
    assert e4["entrants"]["0"] == ["avril_batch", "droid"]  # both have a demonstrator-agnostic policy
    assert {r["demonstrator"] for r in e4["records"]} == {0, 1, 2}
    assert results["config"]["exp4"] is True
    off = run(tmp_path / "off", three, *flags, "--no-exp4")
    assert "experiment4" not in off and json.dumps(off["records"]) == json.dumps(results["records"])
    two = run(tmp_path / "two", three[:2], *flags)
    assert "experiment4" not in two
