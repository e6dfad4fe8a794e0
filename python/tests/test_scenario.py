"""Scenario environments: the episode `marvin run SCEN --traffic macro|none` runs, driven from
Python, costs what the CLI's summary says; the PettingZoo API holds on it; SUMO is refused."""

import json
import subprocess

import pytest
from pettingzoo.test import api_test, parallel_api_test

import marvin

from conftest import ROOT

# The smallest shipped scenario: a ~400-segment region of Krems, 5 vehicles, fleet-hours.
KREMS = ROOT / "scenarios" / "krems.toml"


def _drive(env, policy):
    for agent in env.agent_iter():
        obs, _, term, trunc, info = env.last()
        env.step(None if term or trunc else policy.act(obs))
    return env.episode.result()


@pytest.mark.parametrize("traffic", ["macro", "none"])
def test_greedy_costs_what_marvin_run_writes(marvin_bin, tmp_path, traffic):
    out = tmp_path / "run"
    subprocess.run(
        [str(marvin_bin), "run", str(KREMS), "--traffic", traffic, "--policy", "greedy",
         "--out", str(out)],
        check=True, cwd=ROOT, capture_output=True,
    )
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "complete"
    env = marvin.env(scenario=KREMS, traffic=traffic)
    assert env.n == summary["segments"] and len(env.possible_agents) == 5
    r = _drive(env, marvin.policy("greedy"))
    assert r["objective"] == summary["objective"] == "fleet-hours"
    assert r["cost_h"] == summary["fleet_cost_h"]
    # The same again after reset: a scenario's episode is fixed by its file.
    env.reset(seed=7)
    assert _drive(env, marvin.policy("greedy"))["cost_h"] == summary["fleet_cost_h"]


def test_pettingzoo_api_on_a_scenario():
    api_test(marvin.env(scenario=KREMS), num_cycles=50)
    parallel_api_test(marvin.parallel_env(scenario=KREMS, traffic="none"), num_cycles=50)


def test_sumo_and_bad_arguments_are_refused():
    with pytest.raises(TypeError, match="traffic=, out= and venv= only"):
        marvin.env(scenario=KREMS, traffic="sumo", agents=3)
    with pytest.raises(marvin.MarvinError, match="marvin.env"):
        marvin._marvin.Episode.scenario(str(KREMS), "sumo")
    with pytest.raises(TypeError, match="traffic= only"):
        marvin.env(scenario=KREMS, agents=3)
    with pytest.raises(TypeError, match="not both"):
        marvin.env(dataset="x", scenario=KREMS)
    with pytest.raises(marvin.MarvinError, match="No such file"):
        marvin.env(scenario=ROOT / "scenarios" / "missing.toml")
