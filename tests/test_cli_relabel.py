"""``droid-rl relabel``: a trained model's learned reward written into demonstrations, the reward
posterior's mean by default and the Q-implied reward with ``--reward-source q``."""

from __future__ import annotations

import pytest
import torch

from conftest import raw_demos
from droid_rl.cli import main
from droid_rl.data import (
    LearnedRewardTransform,
    load_demonstrations,
    make_demonstrations,
    relabel_rewards,
    save_demonstrations,
)
from droid_rl.evaluation import LearnedModel
from droid_rl.methods import build_loss, load_method, save_method


@pytest.fixture
def files(tmp_path):
    """A demonstration folder (2 demonstrators, terminal last steps) and model files."""
    demos = make_demonstrations(raw_demos((2, 2), steps=5, obs_dim=3, n_actions=3, seed=0), n_actions=3)
    folder = save_demonstrations(demos, tmp_path / "demos", n_actions=3)
    models = {}
    for method in ("droid", "iq_learn"):
        torch.manual_seed(0)
        models[method] = save_method(tmp_path / f"{method}.pt",
                                     build_loss(method, n_demonstrators=2, obs_dim=3, n_actions=3))
    return demos, folder, models, tmp_path


@pytest.mark.parametrize("flags, source, who", [([], "posterior", "own"),
                                                (["--reward-source", "posterior"], "posterior", "own"),
                                                (["--reward-source", "q"], "q", "own"),
                                                (["--reward-source", "q", "--demonstrator", "task"], "q", "task"),
                                                (["--demonstrator", "1"], "posterior", 1)])
def test_relabel_writes_the_chosen_reward(files, flags, source, who, capsys):
    demos, folder, models, tmp = files
    out = tmp / "relabelled"
    assert main(["relabel", "--model", str(models["droid"]), "--data", str(folder),
                 "--out", str(out), *flags]) == 0
    assert str(out) in capsys.readouterr().out
    got, meta = load_demonstrations(out)
    model = LearnedModel(load_method(models["droid"]))
    want = relabel_rewards(demos, LearnedRewardTransform(model, who, source=source))["next", "reward"]
    assert torch.equal(got["next", "reward"], want)
    assert torch.equal(got["observation"], demos["observation"])  # the rest is the data as it was
    assert meta["metadata"]["reward_source"] == source
    other = "q" if source == "posterior" else "posterior"
    if who != "task":  # the two sources are different rewards
        assert not torch.allclose(want, relabel_rewards(
            demos, LearnedRewardTransform(model, who, source=other))["next", "reward"])


def test_iq_learn_relabels_with_its_q_implied_reward(files):
    demos, folder, models, tmp = files
    assert main(["relabel", "--model", str(models["iq_learn"]), "--data", str(folder),
                 "--out", str(tmp / "iq"), "--quiet"]) == 0
    got, meta = load_demonstrations(tmp / "iq")
    with torch.no_grad():
        want = load_method(models["iq_learn"]).reward(demos).reshape(-1, 1)
    torch.testing.assert_close(got["next", "reward"], want)
    assert meta["metadata"]["reward_source"] == "q"


@pytest.mark.parametrize("argv, needle", [
    (["--reward-source", "Q"], "--reward-source"),
    (["--reward-source", "head"], "--reward-source"),
    (["--demonstrator", "me"], "--demonstrator"),
    (["--model", "IQ", "--reward-source", "posterior"], "source: iq_learn has no reward posterior"),
    (["--demonstrator", "task", "--model", "IQ"], "demonstrator: 'task'"),
    (["--out", "EXISTING"], "--out"),
    (["--model", "/no/such/model.pt"], "--model"),
])
def test_bad_relabel_arguments_exit_2_with_one_line(files, argv, needle, capsys):
    _, folder, models, tmp = files
    base = {"--model": str(models["droid"]), "--data": str(folder), "--out": str(tmp / "new")}
    argv = [str(models["iq_learn"]) if a == "IQ" else str(folder) if a == "EXISTING" else a for a in argv]
    for flag, value in base.items():
        if flag not in argv:
            argv += [flag, value]
    assert main(["relabel", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err
    assert needle in err, err
    assert not (tmp / "new").exists()  # nothing written
