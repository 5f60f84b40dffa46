"""Bringing your own data (docs/own_data.md): Minari and TorchRL data in and out, policies as TorchRL
actors, the learned reward as a TorchRL transform.

Every Minari dataset is made here, in a scratch ``MINARI_DATASETS_PATH``; nothing is downloaded.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

import envs  # noqa: F401  (registers the droid/ envs)
from conftest import raw_demos
from droid_rl.data import (
    LearnedRewardTransform,
    from_minari,
    from_tensordict,
    learned_reward_fn,
    make_demonstrations,
    make_replay_buffer,
    relabel_rewards,
    to_minari,
)
from droid_rl.errors import DroidInputError
from droid_rl.evaluation import LearnedModel
from droid_rl.methods import build_loss
from envs.cartpole import generate_demonstrations


def _equal(a: TensorDict, b: TensorDict) -> None:
    keys = sorted(a.keys(include_nested=True, leaves_only=True), key=str)
    assert keys == sorted(b.keys(include_nested=True, leaves_only=True), key=str)
    for k in keys:
        assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), k


@pytest.fixture(scope="module")
def cartpole():
    data = generate_demonstrations(n_train=4, n_heldout=2, n_demonstrators=2, max_steps=25, seed=3)
    return make_demonstrations(data["train"], n_actions=2)


@pytest.fixture
def minari_root(tmp_path, monkeypatch):
    pytest.importorskip("minari")
    pytest.importorskip("h5py")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path / "minari"


# ---- Minari ----------------------------------------------------------------------------------

def test_to_minari_then_from_minari_gives_the_same_demonstrations(cartpole, minari_root):
    ds = to_minari(cartpole, "droid/cartpole-v0", n_actions=2, env="droid/HeteroCartPole-v0")
    assert ds.total_episodes == 4 and ds.total_steps == cartpole.shape[0]
    back, info = from_minari("droid/cartpole-v0", demonstrator_field="demonstrator")
    _equal(back, cartpole)
    assert info == {"n_actions": 2, "demonstrators": [0, 1], "datasets": ["droid/cartpole-v0"]}
    # the env is kept for Minari's recover_environment
    assert ds.spec.env_spec.id == "droid/HeteroCartPole-v0"


def _consistent(raw: dict) -> dict:
    """``raw_demos`` with next observation / action / features taken from the following step, as in
    logged episodes (``raw_demos`` draws them independently)."""
    nxt = raw["episode"][1:] == raw["episode"][:-1]
    for key in ("observation", "action", "action_features"):
        raw[f"next/{key}"][:-1][nxt] = raw[key][1:][nxt]
    return raw


def test_round_trip_with_names_features_rewards_and_sols(minari_root):
    raw = _consistent(raw_demos((2, 1, 2), steps=3, obs_dim=3, n_actions=4, features=2, seed=1))
    raw["next/reward"] = np.linspace(-1, 1, len(raw["step"])).astype(np.float32)
    raw["sol"] = raw["episode"] * 10
    demos = make_demonstrations(raw, n_actions=4)
    ds = to_minari(demos, "ops-v0", n_actions=4, demonstrators=["ann", "bob", "cy"], demonstrator_field="operator")
    assert set(ds.observation_space.spaces) == {"observation", "action_features"}
    back, info = from_minari(ds, demonstrator_field="operator", rewards=True)
    _equal(back, demos)
    assert info["demonstrators"] == ["ann", "bob", "cy"]
    # without rewards=True the dataset's rewards are not demonstrations' business
    assert ("next", "reward") not in from_minari(ds, demonstrator_field="operator")[0].keys(include_nested=True)


def test_one_dataset_per_demonstrator_and_the_last_action_rules(minari_root):
    from gymnasium import spaces
    from minari_data import episode, make_dataset

    box = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    obs = np.arange(8, dtype=np.float32).reshape(4, 2)
    a = make_dataset("a-v0", [episode(obs, [1, 0, 2], terminated=True)], observation_space=box,
                     action_space=spaces.Discrete(3))
    b = make_dataset("b-v0", [episode(obs[:3] + 100, [2, 2], terminated=False)], observation_space=box,
                     action_space=spaces.Discrete(3))
    demos, info = from_minari([a, "b-v0"])
    assert info["demonstrators"] == [0, 1] and info["datasets"] == ["a-v0", "b-v0"]
    assert demos["demonstrator"].tolist() == [0, 0, 0, 1, 1] and demos["episode"].tolist() == [0, 0, 0, 1, 1]
    assert demos["step"].tolist() == [0, 1, 2, 0, 1]
    assert torch.equal(demos["observation"][:3], torch.from_numpy(obs[:3]))
    assert torch.equal(demos["next", "observation"][:3], torch.from_numpy(obs[1:]))
    # "repeat": shift within the episode, the last action again at the end
    assert demos["next", "action"].tolist() == [0, 2, 2, 2, 2]
    # terminations -> terminated; terminations or truncations -> done, at the last step only
    assert demos["next", "terminated"][:, 0].tolist() == [False, False, True, False, False]
    assert demos["next", "done"][:, 0].tolist() == [False, False, True, False, True]
    # Discrete(n, start=s) actions are shifted to 0..n-1
    shifted = make_dataset("c-v0", [episode(obs, [3, 1, 2])], observation_space=box,
                           action_space=spaces.Discrete(3, start=1))
    assert from_minari(shifted)[0]["action"].tolist() == [2, 0, 1]
    # "drop": the last transition goes; the one before keeps its known next action, truncated
    dropped, _ = from_minari([a, b], last_action="drop")
    assert dropped["action"].tolist() == [1, 0, 2] and dropped["next", "action"].tolist() == [0, 2, 2]
    assert dropped["next", "terminated"][:, 0].tolist() == [False, False, False]
    assert dropped["next", "done"][:, 0].tolist() == [False, True, True]


def test_the_demonstrator_list_keeps_ids_equal_across_splits(minari_root):
    from gymnasium import spaces
    from minari_data import make_dataset, random_episodes

    box = spaces.Box(-np.inf, np.inf, (4,), np.float32)
    meta = [{"operator": name} for name in ("cy", "ann", "bob", "ann")]
    make_dataset("train-v0", random_episodes(4), observation_space=box, action_space=spaces.Discrete(2),
                 metadata=meta)
    make_dataset("held-v0", random_episodes(3, seed=1), observation_space=box, action_space=spaces.Discrete(2),
                 metadata=[{"operator": n} for n in ("bob", "cy", "ann")])
    train, info = from_minari("train-v0", demonstrator_field="operator")
    assert info["demonstrators"] == ["ann", "bob", "cy"]
    first = train["step"] == 0
    assert train["demonstrator"][first].tolist() == [2, 0, 1, 0]
    held, _ = from_minari("held-v0", demonstrator_field="operator", demonstrators=info["demonstrators"])
    assert held["demonstrator"][held["step"] == 0].tolist() == [1, 2, 0]


def test_minari_datasets_recorded_with_the_data_collector(minari_root):
    """CartPole-v1 (one dataset per demonstrator) and droid/HeteroCartPole-v0 (the demonstrator in
    the reset options), recorded with ``minari.DataCollector``."""
    pytest.importorskip("jax")  # DataCollector needs minari[create]
    import gymnasium as gym
    import minari

    def record(env_id, dataset_id, episodes, **make):
        env = minari.DataCollector(gym.make(env_id, **make))
        env.action_space.seed(0)
        for k, options in enumerate(episodes):
            env.reset(seed=k, options=options)
            while True:
                _, _, term, trunc, _ = env.step(env.action_space.sample())
                if term or trunc:
                    break
        with pytest.warns(UserWarning):  # Minari's advice to name an author, ...
            return env.create_dataset(dataset_id, algorithm_name="random")

    fast = record("CartPole-v1", "cp/fast-v0", [None] * 2, max_episode_steps=8)
    slow = record("CartPole-v1", "cp/slow-v0", [None] * 3, max_episode_steps=8)
    demos, info = from_minari([fast, slow])
    ep0 = fast[0]
    rows = demos["episode"] == 0
    assert torch.equal(demos["observation"][rows], torch.from_numpy(ep0.observations[:-1]))
    assert torch.equal(demos["action"][rows], torch.from_numpy(ep0.actions))
    assert bool(demos["next", "terminated"][rows][-1]) == bool(ep0.terminations[-1])
    counts = torch.bincount(demos["demonstrator"][demos["step"] == 0]).tolist()
    assert counts == [2, 3] and info["n_actions"] == 2

    hetero = record("droid/HeteroCartPole-v0", "hetero/random-v0",
                    [{"demonstrator": d} for d in (1, 0, 1)], max_episode_steps=8)
    demos, info = from_minari(hetero, demonstrator_field="options/demonstrator")
    assert info["demonstrators"] == [0, 1]
    assert demos["demonstrator"][demos["step"] == 0].tolist() == [1, 0, 1]
    assert int(demos["next", "done"].sum()) == 3


# ---- TorchRL data in -------------------------------------------------------------------------

def _rollout(seed: int, steps: int = 40):
    from torchrl.envs import GymEnv

    env = GymEnv("droid/HeteroCartPole-v0")
    env.set_seed(seed)
    torch.manual_seed(seed)
    return env.rollout(steps, break_when_any_done=False)  # resets after an episode ends


def test_from_tensordict_reads_a_rollout():
    td = _rollout(0)
    done = td["next", "done"][:, 0]
    assert done.any() and not done[-1]  # at least one finished episode and one cut off
    demos = from_tensordict(td, demonstrator=0)
    n_done = int(done.sum())
    assert demos["episode"].unique().tolist() == list(range(n_done + 1))
    assert torch.equal(demos["observation"], td["observation"])
    action = td["action"].argmax(-1)  # GymEnv's one-hot actions
    assert torch.equal(demos["action"], action)
    end = torch.cat([torch.nonzero(done).flatten(), torch.tensor([len(done) - 1])])
    expected_next = torch.cat([action[1:], action[-1:]])
    expected_next[end] = action[end]  # "repeat": no action was taken at an episode's final state
    assert torch.equal(demos["next", "action"], expected_next)
    assert torch.equal(demos["next", "terminated"][:, 0], td["next", "terminated"][:, 0])
    last = torch.zeros_like(done)
    last[-1] = True
    assert torch.equal(demos["next", "done"][:, 0], done | last)  # the cut-off episode is truncated
    assert (demos["demonstrator"] == 0).all()


def test_from_tensordict_rows_of_a_batch_and_one_tensordict_per_demonstrator():
    a, b = _rollout(1, 12), _rollout(2, 12)
    stacked = from_tensordict(torch.stack([a, b]), demonstrator=0)
    separate = from_tensordict([a, b])
    assert torch.equal(stacked["observation"], separate["observation"])
    assert torch.equal(stacked["next", "action"], separate["next", "action"])
    assert separate["demonstrator"][separate["step"] == 0].tolist()[-1] == 1
    index = a.clone()
    index["action"] = a["action"].argmax(-1)
    _equal(from_tensordict(index, demonstrator=0, n_actions=2), from_tensordict(a, demonstrator=0))
    offset = from_tensordict(a, demonstrator=0, first_episode=7)
    assert int(offset["episode"].min()) == 7


# ---- policies as TorchRL actors --------------------------------------------------------------

@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return LearnedModel(build_loss("droid", n_demonstrators=2, obs_dim=4, n_actions=2))


def test_policy_runs_in_a_torchrl_rollout_greedy(model):
    from tensordict.nn import TensorDictModule
    from torchrl.envs import GymEnv

    env = GymEnv("droid/HeteroCartPole-v0")
    for who in (0, 1, None):
        policy = model.policy(who, action_spec=env.action_spec)
        assert isinstance(policy, TensorDictModule)
        env.set_seed(0)
        td = env.rollout(30, policy=policy)
        obs = td["observation"].numpy()
        q = model.task_q_values(obs) if who is None else model.q_values(obs, who)
        assert torch.equal(td["action"].argmax(-1), torch.from_numpy(q.argmax(-1)))
    # index actions for a categorical env
    env = GymEnv("droid/HeteroCartPole-v0", categorical_action_encoding=True)
    td = env.rollout(10, policy=model.policy(0, action_spec=env.action_spec))
    assert td["action"].dtype == torch.int64 and td["action"].shape == (len(td),)
    assert torch.equal(td["action"], torch.from_numpy(model.act(td["observation"].numpy(), 0)))


def test_sampling_policy_draws_from_the_boltzmann_policy(model):
    obs = torch.tensor([[0.0, 0.3, -0.05, 0.2]]).expand(4000, 4)
    torch.manual_seed(0)
    out = model.policy(1, sample=True, action_spec="categorical")(TensorDict({"observation": obs}, [4000]))
    p = float(np.exp(model.log_probs(obs[:1].numpy(), 1))[0, 1])
    freq = out["action"].float().mean().item()
    assert abs(freq - p) < 4 * np.sqrt(p * (1 - p) / 4000), (freq, p)
    assert torch.allclose(out["logits"][0], model.inverse_temperature * torch.from_numpy(model.q_values(obs[:1].numpy(), 1))[0])


def test_policy_refuses_what_it_cannot_do(model):
    with pytest.raises(DroidInputError, match="demonstrator"):
        LearnedModel(build_loss("avril_single", n_demonstrators=2, obs_dim=4, n_actions=2)).policy()
    with pytest.raises(DroidInputError, match="demonstrator"):
        model.policy(2)
    with pytest.raises(DroidInputError, match="action_spec"):
        model.policy(0, action_spec="binary")
    from torchrl.data import OneHot

    with pytest.raises(DroidInputError, match="action_spec"):
        model.policy(0, action_spec=OneHot(3))


def test_mars_policy_through_torchrl_reads_the_schema_keys():
    from torchrl.envs import GymEnv

    from envs.mars import FEATURE_NAMES, N_ACTIONS, TerrainParams

    env = GymEnv("droid/MarsPathPlanning-v0", terrain_params=TerrainParams(shape=(32, 32), cell_size=1.0))
    torch.manual_seed(0)
    model = LearnedModel(build_loss("droid", n_demonstrators=2, obs_dim=9, n_actions=N_ACTIONS,
                                    feature_dim=len(FEATURE_NAMES)))
    env.set_seed(0)
    td = env.rollout(5, policy=model.policy(1, action_spec=env.action_spec))
    assert td.shape == (2,) and bool(td["next", "terminated"][-1])  # start -> midpoint -> end
    assert td["observation"].shape == (2, 9) and td["action_features"].shape == (2, N_ACTIONS, len(FEATURE_NAMES))
    greedy = model.act(td["observation"].numpy(), 1, td["action_features"].numpy())
    assert torch.equal(td["action"].argmax(-1), torch.from_numpy(greedy))


# ---- the learned reward as a TorchRL transform -----------------------------------------------

def test_reward_transform_relabels_a_replay_buffer(model, cartpole):
    buffer = make_replay_buffer(cartpole, batch_size=32, seed=0)
    buffer.append_transform(LearnedRewardTransform(model, "own"))
    batch = buffer.sample()
    mean = model.reward(batch["observation"].numpy(), batch["demonstrator"].numpy())[0]
    expected = mean[np.arange(32), batch["action"].numpy()]
    np.testing.assert_allclose(batch["next", "reward"][:, 0].numpy(), expected, rtol=1e-6, atol=1e-6)  # float32
    # relabel_rewards with the transform and with the reward function agree
    for who in (0, 1, "task"):
        a = relabel_rewards(cartpole, LearnedRewardTransform(model, who))["next", "reward"]
        b = relabel_rewards(cartpole, learned_reward_fn(model, who))["next", "reward"]
        torch.testing.assert_close(a, b)


def test_reward_transform_posterior_samples(model, cartpole):
    one = cartpole[:1].expand(20000).clone()
    gen = torch.Generator().manual_seed(0)
    r = LearnedRewardTransform(model, 1, sample=True, generator=gen)(one)["next", "reward"][:, 0]
    mean, log_std = (x[0, int(one["action"][0])] for x in model.reward(one["observation"][:1].numpy(), 1))
    std = float(np.exp(log_std))
    assert abs(r.mean().item() - mean) < 4 * std / np.sqrt(20000)
    assert abs(r.std().item() / std - 1) < 0.05
    again = LearnedRewardTransform(model, 1, sample=True, generator=torch.Generator().manual_seed(0))(one)
    assert torch.equal(again["next", "reward"][:, 0], r)  # the generator makes it reproducible


def test_reward_transform_in_a_transformed_env_with_a_collector(model):
    from torchrl.collectors import Collector
    from torchrl.envs import GymEnv, TransformedEnv
    from torchrl.envs.utils import check_env_specs

    base = GymEnv("droid/HeteroCartPole-v0", demonstrator=0)  # the env reports demonstrator 0's true reward
    env = TransformedEnv(base, LearnedRewardTransform(model, 1))
    check_env_specs(env, seed=0)
    collector = Collector(env, model.policy(1, sample=True, action_spec=env.action_spec),
                          frames_per_batch=16, total_frames=32)
    n = 0
    for batch in collector:
        obs, action = batch["observation"].numpy(), batch["action"].argmax(-1).numpy()
        expected = model.reward(obs, 1)[0][np.arange(len(obs)), action]
        np.testing.assert_allclose(batch["next", "reward"][:, 0].numpy(), expected, rtol=1e-6, atol=1e-6)  # float32
        n += len(batch)
    collector.shutdown()
    assert n == 32
    from envs.cartpole import true_reward

    truth = true_reward(obs.astype(np.float64), 0)[np.arange(len(obs)), action]
    assert not np.allclose(batch["next", "reward"][:, 0].numpy(), truth, atol=1e-3)  # really replaced
    with pytest.raises(DroidInputError, match="demonstrator"):
        TransformedEnv(GymEnv("droid/HeteroCartPole-v0"), LearnedRewardTransform(model, "own")).rollout(2)


# ---- droid-rl train --data -------------------------------------------------------------------

def test_train_data_folder_writes_a_model_the_library_loads(cartpole, tmp_path, capsys):
    from droid_rl.cli import main
    from droid_rl.data import save_demonstrations
    from droid_rl.methods import load_method
    from droid_rl.model_file import load_model

    folder = save_demonstrations(cartpole, tmp_path / "demos", n_actions=2,
                                 metadata={"demonstrators": ["left", "centre"]})
    out = tmp_path / "model.pt"
    assert main(["train", "--data", str(folder), "--method", "msrd", "--iterations", "2",
                 "--batch-size", "8", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "2 demonstrators ['left', 'centre']" in printed and str(out) in printed
    loss = load_method(out)
    assert loss.method.name == "msrd"
    config, _ = load_model(out)
    assert config["extra"]["demonstrators"] == ["left", "centre"]
    assert config["build"]["n_demonstrators"] == 2 and config["build"]["n_actions"] == 2
    assert LearnedModel(loss).policy(1) is not None


def test_train_data_minari_id(cartpole, minari_root, tmp_path):
    from droid_rl.cli import main
    from droid_rl.methods import load_method

    to_minari(cartpole, "ops/cartpole-v0", n_actions=2, demonstrators=["ann", "bob"])
    out = tmp_path / "m.pt"
    assert main(["train", "--data", "ops/cartpole-v0", "--demonstrator-field", "demonstrator",
                 "--iterations", "1", "--batch-size", "8", "--out", str(out), "--quiet"]) == 0
    assert load_method(out).build_config["build"]["n_demonstrators"] == 2


def test_train_data_model_is_one_recommend_uses(tmp_path):
    """Mars-shaped data in a folder -> train --data -> recommend --model."""
    from droid_rl.cli import main
    from droid_rl.data import save_demonstrations
    from envs.mars import N_ACTIONS, TerrainParams
    from envs.mars import generate_demonstrations as mars_demonstrations

    data = mars_demonstrations(n_sols=4, n_planners=2, seed=0,
                               terrain_params=TerrainParams(shape=(64, 64), cell_size=1.0))
    folder = save_demonstrations(data["train"], tmp_path / "mars", n_actions=N_ACTIONS)
    model = tmp_path / "mars.pt"
    assert main(["train", "--data", str(folder), "--iterations", "1", "--batch-size", "2",
                 "--out", str(model), "--quiet"]) == 0
    out = tmp_path / "rec"
    assert main(["recommend", "--sol", "1", "--n-sols", "4", "--n-planners", "2", "--terrain-cells", "64",
                 "--terrain-cell-size", "1", "--planner", "1", "--k", "3", "--model", str(model),
                 "--out", str(out), "--quiet"]) == 0
    assert (out / "recommendation.json").is_file()


def test_train_without_data_still_fronts_the_recipe(tmp_path, monkeypatch, capsys):
    import droid_rl.recipes
    from droid_rl.cli import main

    (tmp_path / "toy_data_recipe.py").write_text(
        "import json\ndef main(argv=None, prog=None):\n    print('got', json.dumps(argv))\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(droid_rl.recipes.RECIPES, "toy", "toy_data_recipe")
    # options shared with --data, given before the recipe name, reach the recipe unchanged
    assert main(["train", "--iterations", "3", "--quiet", "toy", "--out", "x"]) == 0
    assert 'got ["--iterations", "3", "--quiet", "--out", "x"]' in capsys.readouterr().out
    for argv, needle in ((["train"], "recipe name"), (["train", "--data", str(tmp_path / "none")], "Minari"),
                         (["train", "--data", str(tmp_path), "toy"], "unrecognized")):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and needle in err and err.count("\n") == 1, err


# ---- docs/own_data.md runs -------------------------------------------------------------------

def _blocks(text: str) -> list[tuple[str, str]]:
    """``(language, code)`` of every fenced code block, in order."""
    import re

    return [(m.group(1), m.group(2)) for m in re.finditer(r"^```(\w*)\n(.*?)^```", text, re.DOTALL | re.MULTILINE)]


@pytest.mark.slow
def test_every_code_block_of_docs_own_data_runs(minari_root, tmp_path, monkeypatch):
    """The page's python blocks run in order in one namespace; its shell blocks run the CLI's
    ``main`` (what the ``droid-rl`` console script calls) in the same process."""
    from pathlib import Path

    from droid_rl.cli import main

    pytest.importorskip("jax")  # the page records with minari.DataCollector (minari[create])
    root = Path(__file__).resolve().parents[1]
    blocks = _blocks((root / "docs" / "own_data.md").read_text(encoding="utf-8"))
    assert [lang for lang, _ in blocks].count("python") >= 8 and all(lang in ("python", "bash") for lang, _ in blocks)
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    namespace: dict = {"__name__": "own_data_md"}
    for k, (lang, code) in enumerate(blocks):
        if lang == "python":
            exec(compile(code, f"docs/own_data.md block {k}", "exec"), namespace)  # noqa: S102
        else:
            for line in code.strip().splitlines():
                assert line.startswith("droid-rl "), line
                assert main(line.split()[1:]) == 0, line
    assert (work / "operators_cli.pt").is_file() and (work / "operators_minari.pt").is_file()
    assert namespace["torchrl_demos"]["demonstrator"].unique().tolist() == [0, 1, 2]


def test_refused_to_minari_writes_nothing_and_leaves_the_old_dataset_intact(cartpole, minari_root):
    import hashlib

    from droid_rl.errors import DemonstrationError

    def snapshot():
        return {p.relative_to(minari_root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(minari_root.rglob("*")) if p.is_file()}

    to_minari(cartpole, "keep-v0", n_actions=2)
    before = snapshot()
    with pytest.raises(DemonstrationError, match="dataset_id"):
        to_minari(cartpole, "keep-v0", n_actions=2)
    bad = cartpole.clone()
    bad["next", "observation"][0] += 1.0  # no longer the next step's observation
    with pytest.raises(DemonstrationError, match="next/observation"):
        to_minari(bad, "other-v0", n_actions=2)
    assert snapshot() == before and not (minari_root / "other-v0").exists()
    _equal(from_minari("keep-v0", demonstrator_field="demonstrator")[0], cartpole)
