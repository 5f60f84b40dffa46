"""A long job shows its own steps on the local backend (droid_rl.protocol.progress): a bar per
method training and per CQL run (single and stacked), with the rate and time left tqdm gives; none
with --no-progress, none outside the local backend (a Ray worker runs the jobs without it), and the
numbers are the same either way."""

from __future__ import annotations

import re

import pytest
from test_benchmark import TINY

from droid_rl import protocol
from droid_rl.protocol import backends, jobs
from droid_rl.protocol.experiments import NEGATED_REWARD, TRUE_REWARD
from droid_rl.protocol.progress import showing_steps, steps_shown

# one CartPole unit, the tiny sizes but with bars on and enough steps that a bar is drawn
FLAGS = [f for f in TINY if f != "--no-progress"] + ["--domains", "cartpole",
                                                      "--cartpole-cql-iterations", "5"]
# a tqdm line as these jobs label it ("train", "cql", "cql (K runs)"), its count out of the total
STEP_BAR = {"train": r"train: +\d+%\|.*\| *\d+/3 \[",
            "cql": r"cql: +\d+%\|.*\| *\d+/5 \[",
            "stacked cql": r"cql \(\d+ runs\): +\d+%\|.*\| *\d+/5 \["}


def _unit_run(flags, capsys):
    config = protocol.parse_args(flags)
    (unit,) = jobs.build_graph(config)
    capsys.readouterr()
    (output,) = backends.run_local([unit], config)
    return output, capsys.readouterr().err


def test_the_setting_is_off_unless_turned_on_and_restored_after():
    assert not steps_shown()  # the default: a Ray worker's, and any caller's of the jobs
    with showing_steps():
        assert steps_shown()
        with showing_steps(False):
            assert not steps_shown()
        assert steps_shown()
    assert not steps_shown()


@pytest.mark.parametrize("stack, cql_bar", [("1", "cql"), ("4", "stacked cql")])
def test_the_local_backend_shows_each_jobs_steps_and_the_numbers_stay(stack, cql_bar, capsys):
    shown, err = _unit_run([*FLAGS, "--cql-stack", stack], capsys)
    assert re.search(STEP_BAR["train"], err), err[-2000:]
    assert re.search(STEP_BAR[cql_bar], err), err[-2000:]
    assert "s/it" in err or "it/s" in err  # the rate, from which tqdm gives the time left
    assert not steps_shown()  # only while the backend runs

    quiet, err = _unit_run([*FLAGS, "--cql-stack", stack, "--no-progress"], capsys)
    assert not any(re.search(bar, err) for bar in STEP_BAR.values()), err[-2000:]
    assert quiet.to_plain()["records"] == shown.to_plain()["records"]
    assert quiet.recovery == shown.recovery


def test_jobs_run_outside_the_local_backend_show_no_steps(capsys):
    """What a Ray task does (backends._ray_job / _ray_cql_group): the jobs, without run_local.
    The validity check's two CQL runs need no method: trained stacked, then one alone."""
    config = protocol.parse_args(FLAGS)
    (unit,) = jobs.build_graph(config)
    capsys.readouterr()
    data = jobs.run_job(jobs.JobSpec("prepare", unit.domain, unit.seed), config)
    jobs.run_job(unit.method_specs()[0], config, data)
    checks = [s for s in unit.cql_specs() if s.name in (TRUE_REWARD, NEGATED_REWARD)][:2]
    assert len(checks) == 2
    jobs.run_cql_group(checks, config, data, [None, None])
    jobs.run_cql_group(checks[:1], config, data, [None])
    err = capsys.readouterr().err
    assert not any(re.search(bar, err) for bar in STEP_BAR.values()), err[-2000:]
