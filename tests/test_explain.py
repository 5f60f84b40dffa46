"""Explain tools: exact Shapley values, top-k waypoints, reward-uncertainty maps (docs/explain.md)."""

from __future__ import annotations

import copy
import dataclasses
import itertools
from math import factorial

import numpy as np
import pytest
import torch

from droid_rl.data import make_demonstrations
from droid_rl.errors import DroidInputError
from droid_rl.evaluation.model import LearnedModel
from droid_rl.explain import (
    FEATURE_GROUPS,
    attribute_actions,
    attribute_path,
    candidate_baseline,
    ground_truth_check,
    group_importance,
    learned_value_fn,
    make_query,
    planner_summaries,
    render_top_k,
    render_uncertainty,
    shapley_matrix,
    shapley_values,
    top_k_waypoints,
    true_value_fn,
    uncertainty_from_query,
)
from droid_rl.explain.quick import normalisers
from droid_rl.explain.shapley import coalitions, group_masks
from droid_rl.methods import build_loss, get_method
from droid_rl.training import TrainingConfig, train_offline
from envs.mars import (
    FEATURE_NAMES,
    PLANNERS,
    Planner,
    TerrainParams,
    build_grid,
    demonstrate,
    generate_terrain,
    occlude,
)

F = len(FEATURE_NAMES)
START, GOAL = (8.5, 8.5), (55.5, 50.5)
# A Boltzmann-sharp planner (beta = 5) driving the same sol many times: its demonstrations are
# concentrated in a few waypoints, the rest of the map is never driven to.
TEST_PLANNERS = (Planner("pitch-averse", pitch=0.75, beta=5.0),)
EPISODES_PER_PLANNER = 12


def _arrays(demos, goal_action: int) -> dict[str, np.ndarray]:
    """Demonstrations ``[(planner, Demonstration)]`` in the schema of docs/schema.md."""
    rows = {k: [] for k in ("observation", "action", "next/observation", "next/action",
                            "next/terminated", "next/done", "demonstrator", "episode", "step",
                            "action_features", "next/action_features")}
    for e, (who, d) in enumerate(demos):
        for k in (0, 1):
            rows["observation"].append(d.states[k])
            rows["action"].append(d.actions[k])
            rows["next/observation"].append(d.states[k + 1])
            rows["next/action"].append(d.actions[1] if k == 0 else goal_action)
            rows["next/terminated"].append([k == 1])
            rows["next/done"].append([k == 1])
            rows["demonstrator"].append(who)
            rows["episode"].append(e)
            rows["step"].append(k)
            rows["action_features"].append(d.features[k])
            rows["next/action_features"].append(d.features[k + 1])
    return {k: np.asarray(v) for k, v in rows.items()}


def _train(method="droid"):
    terrain = occlude(generate_terrain(3, TerrainParams(shape=(64, 64), cell_size=1.0)), START)
    grid = build_grid(terrain)
    demos = [(i, demonstrate(terrain, START, GOAL, p, np.random.default_rng(100 * i + e), grid=grid))
             for i, p in enumerate(TEST_PLANNERS) for e in range(EPISODES_PER_PLANNER)]
    arrays = _arrays(demos, grid.nearest_action(GOAL))
    td = make_demonstrations(arrays, n_actions=4096)
    torch.manual_seed(0)
    loss = build_loss(method, n_demonstrators=len(TEST_PLANNERS), obs_dim=9, n_actions=4096, feature_dim=F,
                      **normalisers(arrays))
    train_offline(loss, td, training=TrainingConfig(iterations=100, lr=1e-2, batch_size=2, seed=0),
                  progress=False)
    return {"loss": loss, "model": LearnedModel(loss), "terrain": terrain, "grid": grid,
            "demos": demos}


@pytest.fixture(scope="module")
def trained():
    """DROID trained briefly (~10 s) on concentrated demonstrations of one sol."""
    return _train()


@pytest.fixture(scope="module")
def trained_kl_sum():
    """The same, with Enhancement 1's KL summed over the 4096 actions instead of the presets'
    mean: a prior pull 4096 times as strong per action, which shows in a brief training."""
    return _train(dataclasses.replace(get_method("droid"), kl_action_reduction="sum"))


# ---- Shapley machinery ------------------------------------------------------------------------

def test_shapley_matrix_equals_permutation_definition():
    """W v equals the average marginal contribution over all G! orderings (a nonlinear game)."""
    G = 4
    rng = np.random.default_rng(0)
    v = rng.normal(size=2 ** G)  # an arbitrary game: one value per coalition bitmask
    phi = shapley_matrix(G) @ v
    brute = np.zeros(G)
    for order in itertools.permutations(range(G)):
        mask = 0
        for g in order:
            brute[g] += v[mask | (1 << g)] - v[mask]
            mask |= 1 << g
    brute /= factorial(G)
    np.testing.assert_allclose(phi, brute, atol=1e-12)
    assert coalitions(G)[-1].all() and not coalitions(G)[0].any()


def test_feature_groups_partition_features():
    m = group_masks()
    assert m.shape == (len(FEATURE_GROUPS), F) and (m.sum(0) == 1).all()
    with pytest.raises(DroidInputError):
        group_masks({"a": ("added_distance_pct",)})  # leaves features out
    with pytest.raises(DroidInputError):
        group_masks({"a": ("no_such_feature",)})


def test_shapley_on_true_reward_matches_closed_form(trained):
    """The true rewards are linear in the features: phi_g = r(b + (x - b) 1_g) - r(b) exactly."""
    q = make_query(trained["terrain"], START, GOAL, step=1, start=(4.5, 4.5))
    x = q.features[None, ::37]  # 111 candidates
    b = candidate_baseline(q.features[None])
    masks = group_masks()
    for p, part in ((1, "strategy"), (6, "strategy"), (6, "total"), (5, "total")):
        fn = true_value_fn(p, part)
        att = shapley_values(fn, q.state[None], x, b)
        obs = torch.as_tensor(q.state[None])
        bt = torch.as_tensor(b, dtype=torch.float32)[:, None, :].expand_as(torch.as_tensor(x))
        base = fn(obs, bt).numpy()
        for g, mask in enumerate(masks):
            xg = np.where(mask, x, bt.numpy()).astype(np.float32)
            closed = fn(obs, torch.as_tensor(xg)).numpy() - base
            np.testing.assert_allclose(att.values[..., g], closed, atol=2e-3, rtol=1e-4)


def test_true_importance_names_each_planners_concern(trained):
    """Ground truth of the check: each single-concern planner's top group is its concern."""
    q0 = make_query(trained["terrain"], START, GOAL, step=0)
    q1 = make_query(trained["terrain"], (30.5, 30.5), GOAL, step=1, start=START)
    obs, feats = np.stack([q0.state, q1.state]), np.stack([q0.features, q1.features])
    expect = {0: "unknown_data", 1: "roughness", 2: "pitch", 3: "roll", 4: "turning"}
    for p, group in expect.items():
        imp = group_importance(true_value_fn(p, "strategy"), obs, feats, n_candidates=512)
        assert max(imp, key=imp.get) == group, (PLANNERS[p].name, imp)
    imp = group_importance(true_value_fn(5, "strategy"), obs, feats)  # "direct": no strategy
    assert max(imp.values()) < 1e-9


@pytest.mark.parametrize("source", ["policy", "reward"])
def test_shapley_efficiency_and_ignored_group_on_learned_quantity(trained, source):
    """sum phi = score - baseline score; a group the network ignores gets exactly 0."""
    q = make_query(trained["terrain"], START, GOAL, step=0)
    actions = np.arange(0, 4096, 97)
    m = LearnedModel(trained["loss"])
    obs, x = q.state[None], q.features[None, actions]
    for planner, part in ((0, "strategy"), (0, "total"), ("task", "task")):
        att = attribute_actions(trained["loss"], q, actions, planner, part, source=source)
        np.testing.assert_allclose(att.values.sum(-1), att.score - att.baseline_score,
                                   atol=1e-4, rtol=1e-4)
        # the score really is the learned quantity of those waypoints, read from the model
        if source == "policy":
            direct = (m.task_q_values(obs, x) if part == "task" else
                      m.q_values(obs, [0], x) if part == "total" else
                      m.q_values(obs, [0], x) - m.task_q_values(obs, x))
        else:
            direct = (m.task_reward(obs, x)[0] if part == "task" else
                      m.reward(obs, [0], x)[0] if part == "total" else None)
        if direct is not None:
            np.testing.assert_allclose(att.score, direct, atol=1e-4)
        fn = learned_value_fn(trained["loss"], planner, part, source)
        np.testing.assert_allclose(att.score, fn(torch.as_tensor(obs), torch.as_tensor(x)).numpy(),
                                   atol=1e-5)
    roll = list(FEATURE_GROUPS).index("roll")
    before = attribute_actions(trained["loss"], q, actions, 0, "total", source=source)
    assert np.abs(before.values[..., roll]).max() > 1e-4  # the trained network does use roll...
    blind = copy.deepcopy(trained["loss"])
    cols = [9 + FEATURE_NAMES.index(n) for n in FEATURE_GROUPS["roll"]]  # input = [state, features]
    head = (blind.value_network if source == "policy" else blind.reward_network).module
    with torch.no_grad():
        for net in (head.members, head.task):
            net.mlp.layers[0].weight[:, cols, :] = 0.0
    att = attribute_actions(blind, q, actions, 0, "total", source=source)
    assert np.abs(att.values[..., roll]).max() == 0.0  # ...and once it cannot, it gets exactly 0
    np.testing.assert_allclose(att.values.sum(-1), att.score - att.baseline_score, atol=1e-4)
    # the other network is untouched, so the other source still sees roll
    other = "reward" if source == "policy" else "policy"
    np.testing.assert_allclose(attribute_actions(blind, q, actions, 0, "total", source=other).values,
                               attribute_actions(trained["loss"], q, actions, 0, "total",
                                                 source=other).values)


def test_policy_attribution_is_that_of_the_implied_reward(trained):
    """Shapley values of Q(s, a) equal those of Q(s, a) - gamma V(s'_a): the candidate's own next
    value is the same in every coalition, so it cancels (docs/explain.md)."""
    q = make_query(trained["terrain"], START, GOAL, step=0)
    actions = np.arange(5, 4096, 211)
    b = q.features.astype(np.float64).mean(0)
    fn = learned_value_fn(trained["loss"], 0, "total", "policy")
    v_next = torch.linspace(-3.0, 2.0, len(actions))  # any per-candidate next value

    def implied(obs, feats):
        out = fn(obs, feats)  # [1, C * M]: coalition-major rows of the M candidates
        return out - 0.99 * v_next.repeat(out.shape[-1] // len(actions))

    a = shapley_values(fn, q.state[None], q.features[None, actions], b)
    r = shapley_values(implied, q.state[None], q.features[None, actions], b)
    np.testing.assert_allclose(a.values, r.values, atol=1e-5)
    assert np.abs(a.score - r.score).max() > 0.5  # the two games' values do differ


def test_unknown_source_is_our_error(trained):
    q = make_query(trained["terrain"], START, GOAL, step=0)
    with pytest.raises(DroidInputError, match="source"):
        attribute_actions(trained["loss"], q, [0, 1], 0, source="value")


def test_attribute_path_adds_up_over_steps(trained):
    path = np.array([START, (30.2, 27.9), GOAL])  # an off-grid midpoint: a human's path
    att = attribute_path(trained["loss"], trained["terrain"], path, 0)
    assert att.part == "strategy" and len(att.steps) == 2
    for s in att.steps:
        assert abs(sum(s["values"].values()) - (s["score"] - s["baseline_score"])) < 1e-4
    for g in FEATURE_GROUPS:
        assert abs(att.total[g] - sum(s["values"][g] for s in att.steps)) < 1e-9
    assert abs(sum(att.total.values()) - (att.score - att.baseline_score)) < 1e-4
    with pytest.raises(DroidInputError):
        attribute_path(trained["loss"], trained["terrain"], path[:2], 0)


def test_planner_summaries_and_ground_truth_check_shape(trained):
    q = make_query(trained["terrain"], START, GOAL, step=0)
    obs, feats = q.state[None], q.features[None]
    s = planner_summaries(trained["loss"], obs, feats, [0, "task"], n_candidates=64)
    assert set(s) == {0, "task"}
    for row in s.values():
        assert sorted(row["ranking"]) == sorted(FEATURE_GROUPS)
        imp = row["importance"]
        assert [imp[g] for g in row["ranking"]] == sorted(imp.values(), reverse=True)
    # the test model's demonstrator is pitch-averse (PLANNERS[2]'s weights)
    res = ground_truth_check(trained["loss"], obs, feats, true_planners=(PLANNERS[2],),
                             n_candidates=64)
    assert res["part"] == "strategy" and res["n_scored"] == 1 and res["source"] == "policy"
    by_reward = ground_truth_check(trained["loss"], obs, feats, true_planners=(PLANNERS[2],),
                                   n_candidates=64, source="reward")
    assert by_reward["source"] == "reward"
    assert by_reward["planners"][0]["true"] == res["planners"][0]["true"]  # same truth, same inputs
    assert by_reward["planners"][0]["learned"] != res["planners"][0]["learned"]
    assert [r["true_top"] for r in res["planners"].values()] == ["pitch"]
    assert res["hits"] == sum(r["learned_top"] == r["true_top"] for r in res["planners"].values())


# ---- top-k ------------------------------------------------------------------------------------

@pytest.mark.parametrize("planner,step", [(0, 0), (0, 1), ("task", 0), ("task", 1)])
def test_top_k_sorted_distinct_and_first_is_greedy(trained, planner, step):
    current = START if step == 0 else (30.5, 27.5)
    top = top_k_waypoints(trained["loss"], trained["terrain"], current, GOAL, planner, k=10,
                          step=step, start=START)
    assert top.k == 10 and len(set(top.actions.tolist())) == 10
    assert ((top.actions >= 0) & (top.actions < 4096)).all()
    assert (np.diff(top.scores) <= 0).all()
    # nothing outside the list scores higher than its last entry
    rest = np.delete(top.q, top.actions)
    assert rest.max() <= top.scores[-1]
    m = trained["model"]
    obs, feats = top.state[None], top.features[None]
    q = make_query(trained["terrain"], current, GOAL, step=step, start=START)
    if planner == "task":
        greedy = int(m.task_q_values(q.state[None], q.features[None]).argmax(-1)[0])
    else:
        greedy = int(m.act(q.state[None], planner, q.features[None])[0])
    assert top.actions[0] == greedy == top.greedy_action
    np.testing.assert_array_equal(top.xy, trained["grid"].xy[top.actions])
    np.testing.assert_array_equal(top.features, q.features[top.actions])
    assert obs.shape == (1, 9) and feats.shape == (1, 10, F)
    d = top.to_dict()
    assert [w["rank"] for w in d["waypoints"]] == list(range(1, 11))
    assert set(d["waypoints"][0]["features"]) == set(FEATURE_NAMES)


def test_top_k_bad_input(trained):
    for kw in ({"k": 0}, {"k": 5000}, {"step": 2}):
        with pytest.raises(DroidInputError):
            top_k_waypoints(trained["loss"], trained["terrain"], START, GOAL, 0, **kw)
    with pytest.raises(DroidInputError):
        top_k_waypoints(trained["loss"], trained["terrain"], START, GOAL, 1)  # 1 demonstrator
    with pytest.raises(ValueError):  # EnvInputError: outside the terrain
        top_k_waypoints(trained["loss"], trained["terrain"], (500.0, 1.0), GOAL, 0)


def test_top_k_figure_is_written(trained, tmp_path):
    top = top_k_waypoints(trained["loss"], trained["terrain"], START, GOAL, 0)
    path = render_top_k(trained["terrain"], trained["grid"], top, tmp_path / "topk.png",
                        chosen=[START, tuple(top.xy[0]), GOAL], expert=trained["demos"][0][1].waypoints)
    assert path.stat().st_size > 10_000 and path.read_bytes()[:4] == b"\x89PNG"


# ---- uncertainty ------------------------------------------------------------------------------

def test_uncertainty_higher_where_demonstrations_are_sparse(trained_kl_sum, tmp_path):
    """At the demonstrated midpoints, the log-std of the reward of moving to each waypoint is lower
    at the waypoints the demonstrator chose (its end waypoints) than far (> 10 cells) from any
    demonstrated waypoint: Enhancement 1 pulls undemonstrated actions to the N(0, 1) prior
    (log-std 0) while the Bellman likelihood sharpens the demonstrated ones. Checked for the
    strategy part (Figure 4) and the total reward, averaged over the demonstrated states. After a
    brief training the sharpening is local to the demonstrated actions (see docs/explain.md).

    With the presets' mean over actions the per-action pull is 1/4096 of this one, and after the
    same 100 steps the map shows no such gap (total: -0.04); so this test trains the summed
    variant, whose pull the brief training can show."""
    trained = trained_kl_sum
    rc = np.stack(np.divmod(np.arange(4096), 64), 1)  # [4096, (row, col)]
    terrain, grid = trained["terrain"], trained["grid"]
    demos = [d for _, d in trained["demos"]]
    chosen = np.unique(np.concatenate([d.actions for d in demos]))
    dense = np.unique([d.actions[1] for d in demos])
    sparse = np.abs(rc[:, None] - rc[chosen][None]).max(-1).min(1) > 10  # Chebyshev, cells
    assert sparse.sum() > 1000
    for part in ("strategy", "total"):
        gaps = []
        for d in demos:
            q = make_query(terrain, d.waypoints[1], GOAL, step=1, start=START, grid=grid)
            u = uncertainty_from_query(trained["loss"], q, 0, part)
            ls = u.log_std.reshape(-1)
            gaps.append(ls[sparse].mean() - ls[dense].mean())
        assert np.mean(gaps) > 0.03, (part, gaps)
    # the untrained network shows no such gap: the difference comes from the demonstrations
    fresh = build_loss("droid", n_demonstrators=1, obs_dim=9, n_actions=4096, feature_dim=F,
                       **normalisers({"observation": np.stack([d.states[0] for d in demos]),
                                      "action_features": np.stack([d.features[0] for d in demos])}))
    q = make_query(terrain, demos[0].waypoints[1], GOAL, step=1, start=START, grid=grid)
    ls = uncertainty_from_query(fresh, q, 0, "total").log_std.reshape(-1)
    assert ls[sparse].mean() - ls[dense].mean() < 0.03
    path = render_uncertainty(terrain, u, tmp_path / "u.png", demonstrated=grid.xy[chosen])
    assert path.stat().st_size > 10_000
    assert u.log_std.shape == (64, 64) and u.summary()["part"] == "total"


def test_check_trained_model_uses_the_split_a_model_is_checked_on():
    """check-attributions trains on the dataset's default split, the one ``--model`` regenerates,
    so a saved check model is checked again on sols it never trained on."""
    from droid_rl.explain.quick import QUICK_TERRAIN, train_mars_model
    from envs.mars import generate_sols

    _, data = train_mars_model(n_sols=16, n_planners=2, seed=3, iterations=0, n_heldout=None,
                               log=lambda *a: None)
    again = generate_sols(16, 2, 3, terrain_params=QUICK_TERRAIN)
    assert list(data["sols"].split_ids("heldout")) == list(again.split_ids("heldout"))
    trained_on = set(np.unique(data["train"]["sol"]).tolist())
    assert trained_on.isdisjoint(again.split_ids("heldout").tolist())
    _, quick = train_mars_model(n_sols=16, n_planners=2, seed=3, iterations=0,
                                log=lambda *a: None)
    assert len(quick["sols"].split_ids("heldout")) == 2  # the quick model: one per planner
