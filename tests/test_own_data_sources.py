"""A user's data set for a benchmark (droid_rl.data.sources, droid_rl.stats.heterogeneity): loading
from every source kind, the bad inputs, the split, and the PERMANOVA of the demonstrators
(docs/own_data.md#benchmark-your-data-the-data-layer).

The operators here act on gymnasium's CartPole-v1; every Minari dataset is made in a scratch
``MINARI_DATASETS_PATH``, and nothing is downloaded.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from cartpole_recording import record_episode
from tensordict import TensorDict

from droid_rl.data import (
    check_env,
    load_demonstration_set,
    make_demonstrations,
    save_demonstrations,
    split_demonstration_set,
    to_minari,
)
from droid_rl.errors import ConfigError, DemonstrationError, DroidInputError
from droid_rl.methods import PAPER_METHODS, check_methods
from droid_rl.stats import (
    demonstrator_heterogeneity,
    episode_features,
    permanova_pairwise,
)

# ---- operators on CartPole-v1 ----------------------------------------------------------------


def drifting(x_pref: float):
    """Balance the pole and keep the cart near ``x_pref`` (metres)."""

    def act(obs, rng):
        x, x_dot, theta, theta_dot = obs
        return int(10 * theta + 2 * theta_dot + 0.5 * (x - x_pref) + x_dot > 0)

    return act


def by_angle(obs, rng):
    """Push the way the pole leans."""
    return int(obs[2] > 0)


def by_angular_velocity(obs, rng):
    """Push the way the pole is falling."""
    return int(obs[3] > 0)


def act_with_noise(policy, obs, rng, share_random: float):
    return int(rng.integers(2)) if rng.random() < share_random else policy(obs, rng)


def record(policies, n_episodes: int, seed: int, *, steps: int = 50, share_random: float = 0.2):
    """Schema arrays of ``n_episodes`` CartPole-v1 episodes per policy (policy ``k`` is demonstrator
    ``k``), and each episode's reset seed."""
    env = gym.make("CartPole-v1", max_episode_steps=steps)
    rng = np.random.default_rng(seed)
    parts, seeds = [], {}
    for d, policy in enumerate(policies):
        for _ in range(n_episodes):
            e = len(parts)
            seeds[e] = int(rng.integers(2**31))
            part = record_episode(
                env, seeds[e], lambda o, p=policy: act_with_noise(p, o, rng, share_random),
                demonstrator=d, episode=e,
            )
            del part["next/reward"]  # these operators' data carries no reward
            parts.append(part)
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return make_demonstrations(arrays, n_actions=2), seeds


def _equal(a: TensorDict, b: TensorDict) -> None:
    keys = sorted(a.keys(include_nested=True, leaves_only=True), key=str)
    assert keys == sorted(b.keys(include_nested=True, leaves_only=True), key=str)
    for k in keys:
        assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), k


@pytest.fixture(scope="module")
def two_operators():
    return record([drifting(-1.0), drifting(1.0)], 6, seed=0)


@pytest.fixture
def minari_root(tmp_path, monkeypatch):
    pytest.importorskip("minari")
    pytest.importorskip("h5py")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path / "minari"


def _quiet_to_minari(*args, **kwargs):
    with warnings.catch_warnings():  # Minari's advice to name an author, a permalink, ...
        warnings.simplefilter("ignore", UserWarning)
        return to_minari(*args, **kwargs)


# ---- heterogeneity -----------------------------------------------------------------------------


def test_permanova_separates_two_different_operators(two_operators):
    demos, _ = two_operators
    result = demonstrator_heterogeneity(demos, names=["left", "right"], permutations=999, seed=0)
    assert result.labels == ("left", "right")
    assert result.p_adjusted.loc["left", "right"] < 0.05
    assert bool(result.significant.loc["left", "right"])


def test_permanova_does_not_separate_two_copies_of_one_operator():
    # Under the null a permutation p-value is (super-)uniform, so each seed is significant at 0.05
    # with probability <= 0.05, and 2 or more of 5 independent seeds with probability
    # <= 1 - 0.95**5 - 5 * 0.05 * 0.95**4 = 0.023.
    significant = by_step = 0
    for seed in range(5):
        demos, _ = record([drifting(0.0), drifting(0.0)], 6, seed=100 + seed)
        result = demonstrator_heterogeneity(demos, permutations=199, seed=seed)
        significant += bool(result.significant.loc["0", "1"])
        # the same test with steps as units, counting an episode's correlated steps as independent
        # samples, calls the copies different: why an episode is the unit
        steps = permanova_pairwise(
            demos["observation"].numpy(), demos["demonstrator"].numpy(), permutations=199, seed=seed
        )
        by_step += bool(steps.significant.iloc[0, 1])
    assert significant <= 1
    assert by_step >= 4


def test_episode_features_are_one_row_per_episode_in_storage_order(two_operators):
    demos, _ = two_operators
    feats = episode_features(demos, ["observation", "action"])
    assert feats.values.shape == (12, 4 + 4 + 2)
    assert feats.columns[:2] == ("mean observation[0]", "mean observation[1]")
    assert feats.columns[4] == "std observation[0]" and feats.columns[-1] == "share action=1"
    assert (
        feats.episodes.tolist() == list(range(12))
        and feats.demonstrators.tolist() == [0] * 6 + [1] * 6
    )
    rows = demos["episode"] == 7
    obs = demos["observation"][rows].double().numpy()
    np.testing.assert_allclose(feats.values[7, :4], obs.mean(0))
    np.testing.assert_allclose(feats.values[7, 4:8], obs.std(0))
    np.testing.assert_allclose(feats.values[7, 9], demos["action"][rows].double().mean().item())
    with pytest.raises(DroidInputError, match="keys: no field 'next/reward'"):
        episode_features(demos, ["next/reward"])
    with pytest.raises(DroidInputError, match="keys: 'step' is torch.int64"):
        episode_features(demos, ["step"])


# ---- loading -----------------------------------------------------------------------------------


def _by_demonstrator(demos: TensorDict) -> list[TensorDict]:
    return [demos[demos["demonstrator"] == d] for d in demos["demonstrator"].unique().tolist()]


def test_every_source_kind_gives_the_same_demonstrations(two_operators, tmp_path, minari_root):
    demos, seeds = two_operators
    names = ["left", "right"]
    save_demonstrations(
        demos,
        tmp_path / "folder",
        n_actions=2,
        metadata={"demonstrators": names, "reset_seeds": seeds},
    )
    demos.memmap(tmp_path / "saved_td")
    torchrl_layout = [
        td.select(
            "observation",
            "action",
            ("next", "observation"),
            ("next", "done"),
            ("next", "terminated"),
        )
        for td in _by_demonstrator(demos)
    ]
    for d, part in enumerate(_by_demonstrator(demos)):
        save_demonstrations(
            part.clone().set("demonstrator", torch.zeros_like(part["demonstrator"])),
            tmp_path / f"per_demo_{d}",
            n_actions=2,
            metadata={"demonstrators": [names[d]]},
        )
    _quiet_to_minari(
        demos,
        "ops/all-v0",
        n_actions=2,
        env="CartPole-v1",
        demonstrators=names,
        demonstrator_field="operator",
    )
    for d, part in enumerate(_by_demonstrator(demos)):  # to_minari keeps the episode ids
        _quiet_to_minari(
            part.clone().set("demonstrator", torch.zeros_like(part["demonstrator"])),
            f"one/{names[d]}-v0",
            n_actions=2,
            env="CartPole-v1",
        )

    loaded = {
        "memory": load_demonstration_set(demos, n_actions=2),
        "folder": load_demonstration_set(tmp_path / "folder"),
        "folders": load_demonstration_set([tmp_path / "per_demo_0", tmp_path / "per_demo_1"]),
        "saved tensordict": load_demonstration_set(str(tmp_path / "saved_td"), n_actions=2),
        "torchrl layout": load_demonstration_set(torchrl_layout, n_actions=2),
        "minari field": load_demonstration_set("ops/all-v0", demonstrator_field="operator"),
        "minari ids": load_demonstration_set(["one/left-v0", "one/right-v0"]),
        "minari folder": load_demonstration_set(minari_root / "one"),
    }
    for kind, dset in loaded.items():
        _equal(dset.demos, demos)
        assert (dset.n_actions, dset.obs_dim, dset.n_demonstrators) == (2, 4, 2), kind
        assert not dset.has_rewards, kind  # to_minari's zeros are no reward
    assert loaded["folder"].demonstrators == ("left", "right") == loaded["folders"].demonstrators
    assert loaded["minari field"].demonstrators == ("left", "right")
    assert loaded["minari ids"].demonstrators == ("one/left-v0", "one/right-v0")
    assert loaded["minari folder"].demonstrators == loaded["minari ids"].demonstrators
    assert loaded["memory"].demonstrators == ("0", "1")
    assert loaded["folder"].reset_seeds == seeds and loaded["memory"].reset_seeds is None
    assert loaded["minari field"].reset_seeds is None  # to_minari records no reset seeds
    assert loaded["minari field"].env_id == "CartPole-v1" and loaded["folder"].env_id is None
    # the content fingerprint: equal for equal content, whatever the source
    assert loaded["memory"].fingerprint() == loaded["saved tensordict"].fingerprint()
    assert loaded["folder"].fingerprint() != loaded["memory"].fingerprint()  # names and seeds
    changed = demos.clone()
    changed["observation"][5, 1] += 1e-3
    assert (
        load_demonstration_set(changed, n_actions=2).fingerprint() != loaded["memory"].fingerprint()
    )


def test_rewards_are_kept_where_the_data_has_them(two_operators):
    demos, _ = two_operators
    with_reward = demos.clone().set(("next", "reward"), torch.ones(demos.shape[0], 1))
    dset = load_demonstration_set(with_reward, n_actions=2)
    assert dset.has_rewards and torch.equal(
        dset.demos["next", "reward"], with_reward["next", "reward"]
    )


def test_stored_reset_seeds_must_cover_every_episode(two_operators, tmp_path):
    demos, seeds = two_operators
    partial = {e: s for e, s in seeds.items() if e != 3}
    save_demonstrations(demos, tmp_path / "f", n_actions=2, metadata={"reset_seeds": partial})
    with pytest.raises(DemonstrationError, match=r"reset_seeds: .* none for \[3\]"):
        load_demonstration_set(tmp_path / "f")


# ---- bad inputs --------------------------------------------------------------------------------


def _one_demonstrator(demos):
    return demos[demos["demonstrator"] == 0]


def test_one_demonstrator_only_is_refused(two_operators, tmp_path, minari_root):
    demos, _ = two_operators
    with pytest.raises(DemonstrationError, match="demonstrator: the data holds 1 demonstrator"):
        load_demonstration_set(_one_demonstrator(demos), n_actions=2)
    _quiet_to_minari(_one_demonstrator(demos), "solo-v0", n_actions=2)
    with pytest.raises(DemonstrationError, match="demonstrator: the data holds 1 demonstrator"):
        load_demonstration_set("solo-v0")


def test_a_demonstrator_with_one_episode_is_refused(two_operators):
    demos, _ = two_operators
    keep = (demos["demonstrator"] == 0) | (demos["episode"] == 6)  # demonstrator 1: episode 6 only
    with pytest.raises(
        DemonstrationError, match="demonstrator: '1' has 1 episode; expected at least 2"
    ):
        load_demonstration_set(demos[keep], n_actions=2)


def test_continuous_actions_are_refused(two_operators, minari_root):
    from gymnasium import spaces
    from minari_data import make_dataset, random_episodes

    demos, _ = two_operators
    td = demos.select(
        "observation", ("next", "observation"), ("next", "done"), ("next", "terminated")
    )
    td["action"] = torch.rand(demos.shape[0])
    with pytest.raises(DemonstrationError, match="action: expected discrete actions"):
        load_demonstration_set([td[:100], td[100:]])
    schema = demos.clone()
    schema["action"] = schema["action"].float() + 0.5
    with pytest.raises(DemonstrationError, match="action: expected an integer array"):
        load_demonstration_set(schema, n_actions=2)
    eps = [
        dict(
            e,
            actions=np.random.default_rng(0).normal(size=(len(e["actions"]), 1)).astype(np.float32),
        )
        for e in random_episodes(3)
    ]
    make_dataset(
        "cont-v0",
        eps,
        observation_space=spaces.Box(-np.inf, np.inf, (4,), np.float32),
        action_space=spaces.Box(-1, 1, (1,), np.float32),
    )
    with pytest.raises(DemonstrationError, match="action_space: dataset 'cont-v0' has Box"):
        load_demonstration_set(["cont-v0", "cont-v0"])


def test_mismatched_spaces_across_sources_are_refused(two_operators, tmp_path, minari_root):
    from gymnasium import spaces
    from minari_data import make_dataset, random_episodes

    demos, _ = two_operators
    a, b = _by_demonstrator(demos)
    b = b.clone().set("demonstrator", torch.zeros_like(b["demonstrator"]))
    wide = make_demonstrations(
        {
            **{k: b[k] for k in ("action", "demonstrator", "episode", "step")},
            "observation": torch.cat([b["observation"], b["observation"][:, :1]], 1),
            "next": {
                "observation": torch.cat(
                    [b["next", "observation"], b["next", "observation"][:, :1]], 1
                ),
                "action": b["next", "action"],
                "done": b["next", "done"],
                "terminated": b["next", "terminated"],
            },
        },
        n_actions=2,
    )
    with pytest.raises(
        DemonstrationError, match=r"observation_space: tensordict 1 has observation of shape \(5,\)"
    ):
        load_demonstration_set([a, wide], n_actions=2)
    save_demonstrations(a, tmp_path / "a", n_actions=2)
    save_demonstrations(b, tmp_path / "b3", n_actions=3)
    with pytest.raises(DemonstrationError, match="action_space: .*b3 has 3 actions"):
        load_demonstration_set([tmp_path / "a", tmp_path / "b3"])
    box = spaces.Box(-np.inf, np.inf, (4,), np.float32)
    make_dataset("a-v0", random_episodes(3), observation_space=box, action_space=spaces.Discrete(2))
    make_dataset(
        "b-v0",
        random_episodes(3, obs_dim=5),
        action_space=spaces.Discrete(2),
        observation_space=spaces.Box(-np.inf, np.inf, (5,), np.float32),
    )
    with pytest.raises(DemonstrationError, match="observation_space: dataset 'b-v0'"):
        load_demonstration_set(["a-v0", "b-v0"])
    with pytest.raises(DemonstrationError, match="sources: mix Minari datasets with other sources"):
        load_demonstration_set(["a-v0", tmp_path / "a"])


def test_sources_that_are_not_data_are_refused(tmp_path, minari_root):
    (tmp_path / "empty").mkdir()
    (tmp_path / "file.txt").write_text("x")
    with pytest.raises(
        DemonstrationError, match="sources: .*empty is neither a demonstration folder"
    ):
        load_demonstration_set(tmp_path / "empty")
    with pytest.raises(DemonstrationError, match="sources: .*file.txt is a file"):
        load_demonstration_set(tmp_path / "file.txt")
    with pytest.raises(DemonstrationError, match="sources: 'nowhere/none-v0' is neither a folder"):
        load_demonstration_set("nowhere/none-v0")
    with pytest.raises(DemonstrationError, match="sources: expected at least one"):
        load_demonstration_set([])


def test_an_env_whose_spaces_do_not_match_the_data_is_refused(two_operators):
    from gymnasium import spaces

    demos, _ = two_operators
    dset = load_demonstration_set(demos, n_actions=2)
    assert check_env(dset, "CartPole-v1").spec.id == "CartPole-v1"
    with pytest.raises(DemonstrationError, match=r"env: its action space is Discrete\(3\)"):
        check_env(dset, "MountainCar-v0")

    class FiveNumbers(gym.Env):
        observation_space = spaces.Box(-np.inf, np.inf, (5,), np.float32)
        action_space = spaces.Discrete(2)

    with pytest.raises(
        DemonstrationError, match=r"env: its observation space is Box.*\(5,\).*shape \(4,\)"
    ):
        check_env(dset, FiveNumbers())
    tilted = demos.clone()
    tilted["observation"][:, 2] += 1.0  # a pole angle CartPole-v1 never shows (bound ±0.42 rad)
    with pytest.raises(
        DemonstrationError, match="env: observation dimension 2 of the data reaches"
    ):
        check_env(load_demonstration_set(tilted, n_actions=2), "CartPole-v1")
    with pytest.raises(ConfigError, match="env: 'NoSuchEnv-v0' is not a Gymnasium environment"):
        check_env(dset, "NoSuchEnv-v0")


def test_an_unknown_method_is_refused():
    assert check_methods(list(PAPER_METHODS)) == PAPER_METHODS
    with pytest.raises(ConfigError, match=r"methods: \['avril', 'gail'\] are not methods"):
        check_methods(["droid", "avril", "gail"])
    with pytest.raises(ConfigError, match=r"methods: \['droid'\] are given more than once"):
        check_methods(["droid", "msrd", "droid"])
    with pytest.raises(ConfigError, match="methods: expected a non-empty list"):
        check_methods([])


# ---- the split ---------------------------------------------------------------------------------


def test_the_split_holds_out_episodes_of_every_demonstrator_deterministically(tmp_path):
    demos, seeds = record([drifting(-1.0), drifting(1.0)], 10, seed=1, steps=20)
    demos = demos[(demos["demonstrator"] == 0) | (demos["episode"] < 12)]  # 10 and 2 episodes
    save_demonstrations(
        demos,
        tmp_path / "f",
        n_actions=2,
        metadata={"reset_seeds": {e: seeds[e] for e in range(12)}},
    )
    dset = load_demonstration_set(tmp_path / "f")
    split = split_demonstration_set(dset, seed=3)
    for d, (n_train, n_held) in enumerate([(8, 2), (1, 1)]):  # 0.8 of 10; one each of 2
        assert len(split.train.episodes(d)) == n_train and len(split.heldout.episodes(d)) == n_held
    train_eps, held_eps = set(split.train.episodes()), set(split.heldout.episodes())
    assert not train_eps & held_eps and train_eps | held_eps == set(range(12))
    assert split.heldout.reset_seeds == {e: seeds[e] for e in held_eps}
    assert split.heldout.demonstrators == dset.demonstrators and split.train.n_actions == 2
    again = split_demonstration_set(dset, seed=3)
    _equal(again.heldout.demos, split.heldout.demos)
    _equal(again.train.demos, split.train.demos)
    others = {tuple(split_demonstration_set(dset, seed=s).heldout.episodes(0)) for s in range(4, 9)}
    assert len(others | {tuple(split.heldout.episodes(0))}) > 1  # the seed chooses the episodes
    with pytest.raises(ConfigError, match="seed: expected an integer >= 0"):
        split_demonstration_set(dset, seed=-1)


# ---- recorded with minari.DataCollector --------------------------------------------------------


def test_two_cartpole_operators_recorded_with_minari_data_collector(minari_root):
    pytest.importorskip("jax")  # minari.DataCollector needs minari[create]
    import minari

    operators = {"angle": by_angle, "spin": by_angular_velocity}
    both = minari.DataCollector(gym.make("CartPole-v1", max_episode_steps=100))
    for name, policy in operators.items():
        alone = minari.DataCollector(gym.make("CartPole-v1", max_episode_steps=100))
        for k in range(6):
            for recorder in (alone, both):  # the same episode into both layouts
                obs, _ = recorder.reset(seed=1000 * len(name) + k, options={"operator": name})
                episode_rng = np.random.default_rng([k, len(name)])
                while True:
                    obs, _, terminated, truncated, _ = recorder.step(
                        act_with_noise(policy, obs, episode_rng, 0.2)
                    )
                    if terminated or truncated:
                        break
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            alone.create_dataset(f"cartpole/{name}-v0", algorithm_name=name)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        both.create_dataset("mixed/cartpole-v0", algorithm_name="both")

    per_operator = load_demonstration_set(minari_root / "cartpole")
    by_field = load_demonstration_set("mixed/cartpole-v0", demonstrator_field="options/operator")
    assert per_operator.demonstrators == ("cartpole/angle-v0", "cartpole/spin-v0")
    assert by_field.demonstrators == ("angle", "spin")
    _equal(per_operator.demos, by_field.demos)
    assert by_field.env_id == "CartPole-v1" and by_field.env_spec.max_episode_steps == 100
    assert by_field.has_rewards and bool((by_field.demos["next", "reward"] == 1).all())
    assert per_operator.reset_seeds == by_field.reset_seeds
    assert sorted(by_field.reset_seeds.values()) == sorted(
        1000 * len(n) + k for n in operators for k in range(6)
    )
    env = check_env(by_field, by_field.env_spec)
    for (
        e,
        seed,
    ) in by_field.reset_seeds.items():  # a reset seed gives back the episode's first state
        first = by_field.demos["observation"][
            (by_field.demos["episode"] == e) & (by_field.demos["step"] == 0)
        ]
        assert torch.equal(torch.as_tensor(env.reset(seed=seed)[0]), first[0])
    split = split_demonstration_set(by_field, seed=0)
    assert [len(split.heldout.episodes(d)) for d in range(2)] == [1, 1]
    result = demonstrator_heterogeneity(
        by_field.demos, names=by_field.demonstrators, permutations=999
    )
    assert result.p_adjusted.loc["angle", "spin"] < 0.05
