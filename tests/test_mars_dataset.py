"""The sol dataset: split, uneven planners, schema arrays, reproducibility, save / load."""

import collections

import numpy as np
import pytest

from envs.errors import EnvInputError
from envs.mars import (
    N_ACTIONS,
    SolDataset,
    TerrainParams,
    generate_demonstrations,
    generate_sols,
    load_arrays,
    save_arrays,
)

SMALL = TerrainParams(shape=(64, 64), cell_size=1.0)


def test_default_sols_split_and_uneven_planners():
    sols = generate_sols()
    assert len(sols) == 163
    assert len(sols.split_ids("train")) == 114 and len(sols.split_ids("heldout")) == 49
    per = collections.Counter(s.planner for s in sols)
    held = collections.Counter(s.planner for s in sols if s.split == "heldout")
    train = collections.Counter(s.planner for s in sols if s.split == "train")
    assert set(per) == set(range(8)) and min(per.values()) >= 2
    assert all(held[k] >= 1 and train[k] >= 1 for k in range(8))
    assert max(per.values()) >= 2 * min(per.values())  # uneven, as in real operations
    # Seeded: the same seed gives the same sols, another seed other sols.
    assert [s for s in generate_sols()] == [s for s in sols]
    assert [s.start for s in generate_sols(seed=1)] != [s.start for s in sols]


def test_bad_dataset_arguments():
    with pytest.raises(EnvInputError):
        generate_sols(n_sols=5, n_planners=4)  # fewer than 2 sols per planner
    with pytest.raises(EnvInputError):
        generate_sols(n_sols=10, n_planners=4, n_heldout=2)  # < 1 held-out per planner
    sols = generate_sols(n_sols=6, n_planners=2, terrain_params=SMALL)
    with pytest.raises(EnvInputError):
        sols.sol(6)
    with pytest.raises(EnvInputError):
        sols.terrain(-3)


@pytest.fixture(scope="module")
def tiny():
    sols = generate_sols(n_sols=6, n_planners=2, seed=3, terrain_params=SMALL)
    return sols, generate_demonstrations(sols, top_k=4)


def test_demonstrations_follow_the_schema(tiny):
    sols, data = tiny
    assert data["sols"] is sols
    for split in ("train", "heldout"):
        a = data[split]
        ids = sols.split_ids(split)
        t = 2 * len(ids)
        assert a["observation"].shape == (t, 9) and a["observation"].dtype == np.float32
        assert a["next/observation"].shape == (t, 9)
        assert a["action"].dtype == np.int64 and a["action"].shape == (t,)
        assert ((a["action"] >= 0) & (a["action"] < N_ACTIONS)).all()
        assert ((a["next/action"] >= 0) & (a["next/action"] < N_ACTIONS)).all()
        assert a["next/terminated"].shape == (t, 1) and a["next/terminated"].dtype == bool
        assert a["action_features"].shape == (t, N_ACTIONS, 13)
        assert a["next/action_features"].dtype == np.float32
        assert np.isfinite(a["action_features"]).all()
        assert a["step"].tolist() == [0, 1] * len(ids)
        assert a["next/terminated"][:, 0].tolist() == [False, True] * len(ids)
        assert np.array_equal(a["next/done"], a["next/terminated"])
        assert sorted(set(a["episode"].tolist())) == ids.tolist()
        assert np.array_equal(a["sol"], a["episode"])
        # Each episode is consistent: s_1 of step 0 is the state of step 1, a' is the next action.
        assert np.array_equal(a["next/observation"][0::2], a["observation"][1::2])
        assert np.array_equal(a["next/action"][0::2], a["action"][1::2])
        assert np.array_equal(a["next/action_features"][0::2], a["action_features"][1::2])
        for j, sid in enumerate(ids):
            sol = sols.sol(int(sid))
            assert (a["demonstrator"][2 * j: 2 * j + 2] == sol.planner).all()
            assert np.allclose(a["observation"][2 * j, :2], sol.start)
    assert set(data["train"]["demonstrator"]) | set(data["heldout"]["demonstrator"]) == {0, 1}


def test_demonstrations_are_reproducible_and_save_load(tiny, tmp_path):
    sols, data = tiny
    path = sols.save(tmp_path / "sols.json")
    back = SolDataset.load(path)
    assert [s for s in back] == [s for s in sols]
    assert back.terrain(0).key == sols.terrain(0).key  # terrains regenerate from the seeds
    again = generate_demonstrations(back, top_k=4)
    for k, v in data["train"].items():
        assert np.array_equal(v, again["train"][k]), k
    f = save_arrays(data["heldout"], tmp_path / "heldout.npz")
    loaded = load_arrays(f)
    assert set(loaded) == set(data["heldout"])
    assert np.array_equal(loaded["next/action_features"], data["heldout"]["next/action_features"])
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(EnvInputError):
        SolDataset.load(tmp_path / "junk.json")
