"""Explain and assist (docs/explain.md, supplement 3.2.6): what a rover planner actually uses.

- :mod:`~droid_rl.explain.topk`: the k highest-rated next waypoints under a planner's learned Q,
  and a 3D terrain figure (supplement Figure 3);
- :mod:`~droid_rl.explain.uncertainty`: heat map of the learned reward's log standard deviation
  over the terrain (Figure 4);
- :mod:`~droid_rl.explain.shapley`: exact Shapley attributions of a learned (or true) reward to
  feature groups, per-planner summaries and the ground-truth check;
- :mod:`~droid_rl.explain.recommend`: a recommended path with its alternatives and explanation;
- :mod:`~droid_rl.explain.report`: its files (what ``droid-rl recommend`` writes).

All of it works on a trained Mars method (``LearnedModel`` or the loss of ``build_loss`` /
``load_method``); a planner is a demonstrator id of the model or ``"task"`` for the shared task
part alone. See ``docs/explain.md``.
"""

from droid_rl.explain._common import (
    PARTS,
    Query,
    as_model,
    make_query,
    q_value_part,
    reward_part,
)
from droid_rl.explain.recommend import Recommendation, recommend_path
from droid_rl.explain.report import write_report
from droid_rl.explain.shapley import (
    FEATURE_GROUPS,
    Attribution,
    PathAttribution,
    attribute_actions,
    attribute_path,
    candidate_baseline,
    check_states,
    ground_truth_check,
    group_importance,
    learned_value_fn,
    planner_summaries,
    ranking,
    shapley_matrix,
    shapley_values,
    true_value_fn,
)
from droid_rl.explain.topk import (
    TopK,
    render_top_k,
    top_k_figure,
    top_k_from_query,
    top_k_waypoints,
)
from droid_rl.explain.uncertainty import (
    UncertaintyMap,
    render_uncertainty,
    uncertainty_figure,
    uncertainty_from_query,
    uncertainty_map,
)

__all__ = [
    "FEATURE_GROUPS", "PARTS", "Attribution", "PathAttribution", "Query", "Recommendation", "TopK",
    "UncertaintyMap", "as_model", "attribute_actions", "attribute_path", "candidate_baseline",
    "check_states", "ground_truth_check", "group_importance", "learned_value_fn", "make_query",
    "planner_summaries", "q_value_part", "ranking", "recommend_path", "render_top_k",
    "render_uncertainty", "reward_part", "shapley_matrix", "shapley_values", "top_k_figure",
    "top_k_from_query", "top_k_waypoints", "true_value_fn", "uncertainty_figure",
    "uncertainty_from_query", "uncertainty_map", "write_report",
]
