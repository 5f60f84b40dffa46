"""Demonstration data: validation (make_demonstrations), splitting, replay buffers, storage."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import raw_demos
from droid_rl.data import (
    BalancedSampler,
    load_demonstrations,
    make_demonstrations,
    make_replay_buffer,
    save_demonstrations,
    split_by_episode,
)
from droid_rl.errors import ConfigError, DemonstrationError, DroidInputError

A = 3  # actions of the default raw_demos


def _leaves(td):
    return {k: v for k, v in td.items(include_nested=True, leaves_only=True)}


def assert_td_equal(a, b):
    la, lb = _leaves(a), _leaves(b)
    assert set(la) == set(lb)
    for k in la:
        assert la[k].dtype == lb[k].dtype, k
        assert la[k].shape == lb[k].shape, k
        assert torch.equal(la[k], lb[k]), k


# --------------------------------------------------------------------------------------------------
# make_demonstrations: the valid case
# --------------------------------------------------------------------------------------------------


def test_valid_arrays_become_schema_tensordict():
    raw = raw_demos((2, 1), steps=3, obs_dim=4)
    td = make_demonstrations(raw, n_actions=A)
    t = 9
    assert td.batch_size == torch.Size([t])
    assert td["observation"].dtype == torch.float32 and td["observation"].shape == (t, 4)
    assert td["next", "observation"].dtype == torch.float32
    for key in ("action", ("next", "action"), "demonstrator", "episode", "step"):
        assert td[key].dtype == torch.int64 and td[key].shape == (t,), key
    for key in (("next", "terminated"), ("next", "done")):
        assert td[key].dtype == torch.bool and td[key].shape == (t, 1), key
    np.testing.assert_array_equal(td["observation"].numpy(), raw["observation"])
    np.testing.assert_array_equal(td["next", "action"].numpy(), raw["next/action"])
    np.testing.assert_array_equal(td["next", "terminated"].numpy()[:, 0], raw["next/terminated"])
    assert set(td["demonstrator"].tolist()) == {0, 1}


def test_valid_inputs_in_other_forms_give_the_same_tensordict():
    raw = raw_demos()
    ref = make_demonstrations(raw, n_actions=A)
    # nested dict, [T, 1] scalars, int32 ids, TensorDict input
    nested = {k: v for k, v in raw.items() if not k.startswith("next/")}
    nested["next"] = {k.split("/")[1]: v for k, v in raw.items() if k.startswith("next/")}
    nested["next"]["terminated"] = raw["next/terminated"][:, None]
    nested["demonstrator"] = raw["demonstrator"].astype(np.int32)
    assert_td_equal(make_demonstrations(nested, n_actions=A), ref)
    assert_td_equal(make_demonstrations(ref, n_actions=A), ref)


def test_optional_fields_are_kept():
    raw = raw_demos(features=2)
    t = raw["action"].shape[0]
    raw["next/reward"] = np.arange(t, dtype=np.float32)
    raw["sol"] = np.zeros(t, dtype=np.int64)
    td = make_demonstrations(raw, n_actions=A)
    assert td["action_features"].shape == (t, A, 2)
    assert td["next", "action_features"].shape == (t, A, 2)
    assert td["next", "reward"].shape == (t, 1)
    np.testing.assert_array_equal(td["next", "reward"].numpy()[:, 0], raw["next/reward"])
    assert td["sol"].dtype == torch.int64


# --------------------------------------------------------------------------------------------------
# make_demonstrations: every bad input, with the field named
# --------------------------------------------------------------------------------------------------


def _set(key, fn):
    def mutate(raw):
        raw[key] = fn(raw[key].copy())
        return raw

    return mutate


def _at(i, value):
    def fn(a):
        a[i] = value
        return a

    return fn


def _nan_obs(a):
    a[2, 1] = np.nan
    return a


def _inf(a):
    a.flat[5] = np.inf
    return a


def _ninf(a):
    a.flat[0] = -np.inf
    return a


def _with(key, value):
    def mutate(raw):
        raw[key] = value(raw)
        return raw

    return mutate


def _drop(key):
    def mutate(raw):
        del raw[key]
        return raw

    return mutate


def _skip_step(raw):  # episode 0: steps 0, 1, 3, 4 -> not consecutive
    raw["step"] = raw["step"].copy()
    raw["step"][2:4] = [3, 4]
    return raw


def _reversed_steps(raw):  # episode 0 stored as 3, 2, 1, 0
    raw["step"] = raw["step"].copy()
    raw["step"][0:4] = [3, 2, 1, 0]
    return raw


def _repeated_step(raw):
    raw["step"] = raw["step"].copy()
    raw["step"][1] = 0
    return raw


def _mixed_episode(raw):  # last transition of episode 0 given to demonstrator 1
    raw["demonstrator"] = raw["demonstrator"].copy()
    raw["demonstrator"][3] = 1
    return raw


def _ids_not_covering(raw):  # ids {0, 2}: demonstrator 1 has no transitions
    raw["demonstrator"] = np.where(raw["demonstrator"] == 1, 2, raw["demonstrator"])
    return raw


def _terminated_not_done(raw):
    raw["next/terminated"] = raw["next/terminated"].copy()
    raw["next/done"] = raw["next/done"].copy()
    raw["next/terminated"][1] = True
    raw["next/done"][1] = False
    return raw


def _empty(raw):
    return {k: v[:0] for k, v in raw.items()}


def _features_only(raw):
    t = raw["action"].shape[0]
    raw["action_features"] = np.zeros((t, A, 2), np.float32)
    return raw


def _next_features_only(raw):
    t = raw["action"].shape[0]
    raw["next/action_features"] = np.zeros((t, A, 2), np.float32)
    return raw


BAD_INPUTS = {
    # NaN / inf
    "nan observation": (_set("observation", _nan_obs), "observation"),
    "inf next observation": (_set("next/observation", _inf), "next/observation"),
    "inf action_features": (_set("action_features", _inf), "action_features"),
    "-inf next action_features": (_set("next/action_features", _ninf), "next/action_features"),
    "nan next reward": (_with("next/reward", lambda r: np.full(len(r["action"]), np.nan, np.float32)), "next/reward"),
    # rank and size
    "observation rank 1": (_set("observation", lambda a: a[:, 0]), "observation"),
    "observation rank 3": (_set("observation", lambda a: a[:, :, None]), "observation"),
    "next observation width": (_set("next/observation", lambda a: a[:, :2]), "next/observation"),
    "next observation length": (_set("next/observation", lambda a: a[:-1]), "next/observation"),
    "action length": (_set("action", lambda a: a[:-1]), "action"),
    "action rank 2": (_set("action", lambda a: np.stack([a, a], 1)), "action"),
    "next action length": (_set("next/action", lambda a: a[1:]), "next/action"),
    "terminated length": (_set("next/terminated", lambda a: a[:-2]), "next/terminated"),
    "done rank 3": (_set("next/done", lambda a: a[:, None, None]), "next/done"),
    "demonstrator length": (_set("demonstrator", lambda a: a[:-1]), "demonstrator"),
    "episode length": (_set("episode", lambda a: np.concatenate([a, a])), "episode"),
    "step length": (_set("step", lambda a: a[:-1]), "step"),
    "action_features wrong n_actions": (
        _set("action_features", lambda a: a[:, :2]), "action_features"),
    "action_features rank 2": (_set("action_features", lambda a: a[:, :, 0]), "action_features"),
    "next action_features differs": (
        _set("next/action_features", lambda a: a[:, :, :1]), "next/action_features"),
    # actions outside the action set
    "action too large": (_set("action", _at(0, A)), "action"),
    "action negative": (_set("action", _at(4, -1)), "action"),
    "next action too large": (_set("next/action", _at(2, A + 5)), "next/action"),
    "next action negative": (_set("next/action", _at(7, -2)), "next/action"),
    # demonstrator ids
    "negative demonstrator": (_set("demonstrator", lambda a: a - 1), "demonstrator"),
    "ids not covering 0..N-1": (_ids_not_covering, "demonstrator"),
    "episode mixes demonstrators": (_mixed_episode, "demonstrator"),
    # episodes
    "steps skip": (_skip_step, "step"),
    "steps reversed": (_reversed_steps, "step"),
    "step repeated": (_repeated_step, "step"),
    # missing keys (each listed separately below too)
    "terminated but not done": (_terminated_not_done, "next/done"),
    # dtypes
    "float action": (_set("action", lambda a: a.astype(np.float32)), "action"),
    "float next action": (_set("next/action", lambda a: a + 0.5), "next/action"),
    "float demonstrator": (_set("demonstrator", lambda a: a.astype(np.float64)), "demonstrator"),
    "float episode": (_set("episode", lambda a: a.astype(np.float32)), "episode"),
    "bool step": (_set("step", lambda a: a > 0), "step"),
    "bool action": (_set("action", lambda a: a > 0), "action"),
    "string observation": (_set("observation", lambda a: a.astype(str)), "observation"),
    "string action": (_set("action", lambda a: a.astype(str)), "action"),
    "object observation": (_set("observation", lambda a: a.astype(object)), "observation"),
    "bool observation": (_set("observation", lambda a: a > 0), "observation"),
    "complex observation": (_set("observation", lambda a: a.astype(np.complex64)), "observation"),
    "float terminated": (_set("next/terminated", lambda a: a.astype(np.float32)), "next/terminated"),
    "int done not 0/1": (_set("next/done", lambda a: a.astype(np.int64) * 2), "next/done"),
    "string done": (_set("next/done", lambda a: a.astype(str)), "next/done"),
    # features come in pairs
    "action_features without next": (_features_only, "next/action_features"),
    "next action_features without current": (_next_features_only, "action_features"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_raises_demonstration_error_naming_the_field(case):
    mutate, field = BAD_INPUTS[case]
    features = 2 if "action_features" in case and "without" not in case else None
    raw = mutate(raw_demos(features=features))
    with pytest.raises(DemonstrationError) as info:
        make_demonstrations(raw, n_actions=A)
    # the message starts with the field it is about ("action: ...", "next/action: ...")
    assert re.match(rf"{re.escape(field)}: ", str(info.value)), str(info.value)
    assert isinstance(info.value, DroidInputError) and isinstance(info.value, ValueError)


REQUIRED = [
    "observation", "action", "next/observation", "next/action", "next/terminated", "next/done",
    "demonstrator", "episode", "step",
]


@pytest.mark.parametrize("key", REQUIRED)
def test_missing_key_is_named(key):
    raw = _drop(key)(raw_demos())
    with pytest.raises(DemonstrationError, match=re.escape(f"'{key}'")):
        make_demonstrations(raw, n_actions=A)


def test_missing_keys_in_a_tensordict_are_named():
    td = make_demonstrations(raw_demos(), n_actions=A)
    del td["next", "terminated"]
    with pytest.raises(DemonstrationError, match=re.escape("'next/terminated'")):
        make_demonstrations(td, n_actions=A)


def test_empty_set_is_refused():
    with pytest.raises(DemonstrationError, match="empty") as info:
        make_demonstrations(_empty(raw_demos()), n_actions=A)
    assert "observation" in str(info.value)


def test_demonstrator_without_transitions_is_refused():
    raw = raw_demos((2, 1))  # ids 0 and 1 present
    with pytest.raises(DemonstrationError, match=r"^demonstrator: .*\[2\]"):
        make_demonstrations(raw, n_actions=A, n_demonstrators=3)
    # ids beyond the declared count
    with pytest.raises(DemonstrationError, match=r"^demonstrator: "):
        make_demonstrations(raw, n_actions=A, n_demonstrators=1)
    # and the declared count is accepted when every id is present
    assert make_demonstrations(raw, n_actions=A, n_demonstrators=2).batch_size == (12,)


def test_nan_in_a_tensordict_is_found():
    td = make_demonstrations(raw_demos(), n_actions=A)
    td["next", "observation"][3, 0] = float("nan")
    with pytest.raises(DemonstrationError, match=r"^next/observation: "):
        make_demonstrations(td, n_actions=A)


def test_actions_are_checked_against_n_actions():
    raw = raw_demos(n_actions=3)
    raw["action"][:] = 2
    raw["next/action"][:] = 1
    make_demonstrations(raw, n_actions=3)  # 2 is the largest allowed action
    with pytest.raises(DemonstrationError, match=r"^action: "):
        make_demonstrations(raw, n_actions=2)
    with pytest.raises(DemonstrationError, match=r"^n_actions: "):
        make_demonstrations(raw, n_actions=0)


def test_non_mapping_input_is_refused():
    with pytest.raises(DemonstrationError):
        make_demonstrations([1, 2, 3], n_actions=A)


def test_interleaved_episodes_with_consecutive_steps_are_valid():
    raw = raw_demos((2, 1), steps=3)
    order = np.array([0, 3, 1, 4, 2, 5, 6, 7, 8])  # episodes 0 and 1 interleaved, steps in order
    raw = {k: v[order] for k, v in raw.items()}
    td = make_demonstrations(raw, n_actions=A)
    assert td["episode"].tolist() == [0, 1, 0, 1, 0, 1, 2, 2, 2]


# --------------------------------------------------------------------------------------------------
# split_by_episode
# --------------------------------------------------------------------------------------------------


def _episodes_of(td):
    return set(td["episode"].tolist())


def test_split_by_episode_holds_out_whole_episodes_per_demonstrator():
    demos = make_demonstrations(raw_demos((10, 5, 2, 3), steps=3), n_actions=A)
    train, held = split_by_episode(demos, seed=3)
    assert train.batch_size[0] + held.batch_size[0] == demos.batch_size[0]
    assert not (_episodes_of(train) & _episodes_of(held))
    assert _episodes_of(train) | _episodes_of(held) == _episodes_of(demos)
    # 0.8 per demonstrator: round(0.2 * n) held out, at least one, one kept for training
    expected_held = {0: 2, 1: 1, 2: 1, 3: 1}
    for d, n_held in expected_held.items():
        held_eps = set(held["episode"][held["demonstrator"] == d].tolist())
        train_eps = set(train["episode"][train["demonstrator"] == d].tolist())
        assert len(held_eps) == n_held, d
        assert len(train_eps) == {0: 10, 1: 5, 2: 2, 3: 3}[d] - n_held, d
    # whole episodes: every held-out episode keeps all of its 3 transitions
    assert torch.equal(torch.bincount(held["episode"])[list(_episodes_of(held))],
                       torch.full((len(_episodes_of(held)),), 3))
    # each side is in the original storage order and carries the original rows
    held_mask = torch.isin(demos["episode"], held["episode"])
    assert_td_equal(held, demos[held_mask])
    assert_td_equal(train, demos[~held_mask])


def test_split_is_reproducible_by_seed_and_depends_on_it():
    demos = make_demonstrations(raw_demos((10, 10), steps=2), n_actions=A)
    a_train, a_held = split_by_episode(demos, seed=11)
    b_train, b_held = split_by_episode(demos, seed=11)
    assert_td_equal(a_train, b_train)
    assert_td_equal(a_held, b_held)
    splits = {tuple(sorted(_episodes_of(split_by_episode(demos, seed=s)[1]))) for s in range(8)}
    assert len(splits) > 1  # 45^2 possible splits; 8 seeds cannot all agree unless the seed is ignored


def test_split_refuses_a_demonstrator_with_one_episode():
    demos = make_demonstrations(raw_demos((3, 1)), n_actions=A)
    with pytest.raises(DemonstrationError, match=r"^demonstrator: demonstrator 1 "):
        split_by_episode(demos)


@pytest.mark.parametrize("fraction", [0.0, 1.0, 1.5, -0.2])
def test_split_refuses_bad_fraction(fraction):
    demos = make_demonstrations(raw_demos((3, 3)), n_actions=A)
    with pytest.raises(DemonstrationError, match="train_fraction"):
        split_by_episode(demos, train_fraction=fraction)


# --------------------------------------------------------------------------------------------------
# replay buffers
# --------------------------------------------------------------------------------------------------

UNBALANCED = (1, 4, 15)  # episodes of 4 transitions: 4, 16 and 60 transitions


def _proportions(buffer, n_batches):
    counts = torch.zeros(3)
    for _ in range(n_batches):
        counts += torch.bincount(buffer.sample()["demonstrator"], minlength=3)
    return counts / counts.sum()


def test_balanced_sampling_makes_demonstrators_equally_frequent():
    demos = make_demonstrations(raw_demos(UNBALANCED), n_actions=A)
    n = 24000
    buffer = make_replay_buffer(demos, batch_size=n // 2, sampling="balanced", seed=0)
    p = _proportions(buffer, 2)
    # binomial standard error sqrt(p(1-p)/n) = 0.003; 5 standard errors
    bound = 5 * (2 / 9 / n) ** 0.5
    assert torch.all((p - 1 / 3).abs() < bound), p
    # within a demonstrator, every transition is equally likely (demonstrator 0: 4 transitions)
    buffer = make_replay_buffer(demos, batch_size=n, sampling="balanced", seed=1)
    idx = buffer.sample()["index"]
    per_row = torch.bincount(idx, minlength=demos.batch_size[0]).double() / n
    rows0 = (demos["demonstrator"] == 0).nonzero().flatten()
    assert torch.all((per_row[rows0] - 1 / 12).abs() < 5 * ((1 / 12) * (11 / 12) / n) ** 0.5)


def test_uniform_sampling_follows_the_transition_counts():
    demos = make_demonstrations(raw_demos(UNBALANCED), n_actions=A)
    n = 24000
    buffer = make_replay_buffer(demos, batch_size=n // 2, sampling="uniform", seed=0)
    p = _proportions(buffer, 2)
    expected = torch.tensor([4, 16, 60]) / 80
    bound = 5 * (expected * (1 - expected) / n) ** 0.5
    assert torch.all((p - expected).abs() < bound), p


@pytest.mark.parametrize("sampling", ["uniform", "balanced"])
def test_samples_are_rows_of_the_demonstrations_and_reproducible(sampling):
    demos = make_demonstrations(raw_demos((2, 3)), n_actions=A)
    buffer = make_replay_buffer(demos, batch_size=7, sampling=sampling, seed=5)
    torch.manual_seed(0)
    first = [buffer.sample() for _ in range(3)]
    for batch in first:
        assert batch.batch_size == (7,)
        assert_td_equal(batch.exclude("index"), demos[batch["index"]])
    # same seed, different global RNG state: the same batches
    buffer = make_replay_buffer(demos, batch_size=7, sampling=sampling, seed=5)
    torch.manual_seed(123)
    torch.rand(10)
    for batch in first:
        assert torch.equal(buffer.sample()["index"], batch["index"])


def test_balanced_sampler_weights():
    sampler = BalancedSampler(torch.tensor([0, 1, 1, 1, 2, 2]))
    w = sampler._weights
    # probability of a transition of demonstrator i with n_i transitions is 1 / (N n_i)
    np.testing.assert_allclose((w / w.sum()).numpy(), [1 / 3, 1 / 9, 1 / 9, 1 / 9, 1 / 6, 1 / 6])


def test_replay_buffer_bad_config():
    demos = make_demonstrations(raw_demos(), n_actions=A)
    with pytest.raises(ConfigError, match="sampling"):
        make_replay_buffer(demos, sampling="x")
    for bad in (0, -3, 2.5):
        with pytest.raises(ConfigError, match="batch_size"):
            make_replay_buffer(demos, batch_size=bad)


# --------------------------------------------------------------------------------------------------
# save / load
# --------------------------------------------------------------------------------------------------


def _folder_digest(path: Path) -> dict[str, str]:
    return {
        str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(path.rglob("*")) if p.is_file()
    }


def test_save_load_round_trip_is_bitwise(tmp_path):
    raw = raw_demos(features=2)
    raw["next/reward"] = np.linspace(-1, 1, raw["action"].shape[0]).astype(np.float32)
    demos = make_demonstrations(raw, n_actions=A)
    path = save_demonstrations(demos, tmp_path / "set", n_actions=A, metadata={"seed": 7, "name": "x"})
    loaded, meta = load_demonstrations(path)
    assert_td_equal(loaded, demos)
    assert meta["n_actions"] == A
    assert meta["metadata"] == {"seed": 7, "name": "x"}
    assert not loaded.is_memmap()  # in memory, not tied to the folder
    # no pickle anywhere in the folder, and no temporary folder left beside it
    assert not [p for p in path.rglob("*") if p.suffix in (".pkl", ".pt", ".pickle")]
    assert [p.name for p in tmp_path.iterdir()] == ["set"]


def test_save_refuses_to_overwrite_and_leaves_the_folder_untouched(tmp_path):
    first = make_demonstrations(raw_demos(seed=1), n_actions=A)
    second = make_demonstrations(raw_demos((1, 1, 1), seed=2), n_actions=A)
    path = tmp_path / "set"
    save_demonstrations(first, path, n_actions=A, metadata={"v": 1})
    before = _folder_digest(path)
    with pytest.raises(DemonstrationError, match="overwrite"):
        save_demonstrations(second, path, n_actions=A, metadata={"v": 2})
    assert _folder_digest(path) == before
    assert_td_equal(load_demonstrations(path)[0], first)
    # with overwrite=True it is replaced, and nothing else is left in the parent
    save_demonstrations(second, path, n_actions=A, overwrite=True, metadata={"v": 2})
    loaded, meta = load_demonstrations(path)
    assert_td_equal(loaded, second)
    assert meta["metadata"] == {"v": 2}
    assert [p.name for p in tmp_path.iterdir()] == ["set"]


def test_save_validates_before_writing(tmp_path):
    raw = raw_demos()
    raw["action"][0] = 99
    with pytest.raises(DemonstrationError, match=r"^action: "):
        save_demonstrations(raw, tmp_path / "bad", n_actions=A)
    assert not (tmp_path / "bad").exists()
    assert list(tmp_path.iterdir()) == []


def _saved(tmp_path) -> Path:
    demos = make_demonstrations(raw_demos(), n_actions=A)
    return save_demonstrations(demos, tmp_path / "set", n_actions=A)


def _no_meta(path):
    (path / "droid_rl.json").unlink()


def _bad_json(path):
    (path / "droid_rl.json").write_text("{not json")


def _wrong_format(path):
    (path / "droid_rl.json").write_text(json.dumps({"format": "something-else/9", "n_actions": A}))


def _no_data(path):
    for p in sorted((path / "data").rglob("*"), reverse=True):
        p.unlink() if p.is_file() else p.rmdir()
    (path / "data").rmdir()


def _no_tensordict_meta(path):
    (path / "data" / "meta.json").unlink()


def _bad_tensordict_meta(path):
    (path / "data" / "meta.json").write_text("garbage")


def _missing_tensor(path):
    (path / "data" / "action.memmap").unlink()
    meta = json.loads((path / "data" / "meta.json").read_text())
    meta.pop("action", None)
    (path / "data" / "meta.json").write_text(json.dumps(meta))


def _action_out_of_range(path):
    f = path / "data" / "action.memmap"
    a = np.full(f.stat().st_size // 8, 50, dtype=np.int64)
    f.write_bytes(a.tobytes())


DAMAGES = {
    "no droid_rl.json": _no_meta,
    "invalid json": _bad_json,
    "wrong format": _wrong_format,
    "no data folder": _no_data,
    "no tensordict meta": _no_tensordict_meta,
    "bad tensordict meta": _bad_tensordict_meta,
    "a tensor missing": _missing_tensor,
    "values outside the schema": _action_out_of_range,
}


@pytest.mark.parametrize("damage", sorted(DAMAGES))
def test_load_of_a_damaged_folder_raises(tmp_path, damage):
    path = _saved(tmp_path)
    DAMAGES[damage](path)
    with pytest.raises(DemonstrationError):
        load_demonstrations(path)


def test_load_of_a_missing_folder_raises(tmp_path):
    with pytest.raises(DemonstrationError, match="not a droid-rl demonstration folder"):
        load_demonstrations(tmp_path / "nowhere")


def test_load_of_a_truncated_tensor_file_raises(tmp_path):
    path = _saved(tmp_path)
    f = path / "data" / "observation.memmap"
    f.write_bytes(f.read_bytes()[:10])  # truncated mid-value
    size = f.stat().st_size
    try:
        with pytest.raises(DemonstrationError):
            load_demonstrations(path)
    finally:
        assert f.stat().st_size == size  # and loading must not write to the folder


def test_episode_must_start_at_step_zero():
    raw = raw_demos((2, 2), steps=3)
    raw["step"] = raw["step"] + 5  # consecutive, but not 0, 1, 2, ...
    with pytest.raises(DemonstrationError, match=r"^step: episode 0 starts at step 5"):
        make_demonstrations(raw, n_actions=3)


def test_done_in_the_middle_of_an_episode_is_refused():
    raw = raw_demos((2, 2), steps=4)
    raw["next/done"][1] = True  # episode 0 goes on after step 1
    with pytest.raises(DemonstrationError, match=r"^next/done: episode 0 is done at step 1"):
        make_demonstrations(raw, n_actions=3)


def test_unknown_key_is_refused_not_dropped():
    raw = raw_demos((2, 2))
    raw["next/rewards"] = np.zeros(len(raw["action"]), dtype=np.float32)  # typo of next/reward
    with pytest.raises(DemonstrationError, match=r"unknown keys \['next/rewards'\]"):
        make_demonstrations(raw, n_actions=3)


def test_load_detects_a_changed_byte(tmp_path):
    td = make_demonstrations(raw_demos((2, 2)), n_actions=3)
    save_demonstrations(td, tmp_path / "d", n_actions=3)
    f = next((tmp_path / "d" / "data").glob("observation.memmap"))
    data = bytearray(f.read_bytes())
    data[0] ^= 0xFF  # same size, different content
    f.write_bytes(bytes(data))
    with pytest.raises(DemonstrationError, match=r"damaged: files \['observation.memmap'\]"):
        load_demonstrations(tmp_path / "d")


def test_episode_that_never_ends_is_refused():
    raw = raw_demos((2, 2), steps=3)
    last = np.flatnonzero(raw["episode"] == 1)[-1]
    raw["next/done"][last] = raw["next/terminated"][last] = False  # episode 1 is never done
    with pytest.raises(DemonstrationError, match=r"^next/done: episode 1 never ends"):
        make_demonstrations(raw, n_actions=3)
