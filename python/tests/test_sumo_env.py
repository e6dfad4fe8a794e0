"""marvin.env(scenario=FILE, traffic="sumo"): a SUMO co-simulation in this process, stepped one
decision at a time (the run on a background thread, waiting at each decision)."""

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test

import marvin


def drive(env, policy):
    env.reset()
    total, info = 0.0, None
    for agent in env.agent_iter():
        obs, reward, term, trunc, info = env.last()
        total += reward
        env.step(None if term or trunc else policy.act(obs))
    return total, info


def test_pettingzoo_api_on_a_sumo_scenario(small, tmp_path):
    env = marvin.env(scenario=small, traffic="sumo", out=tmp_path / "aec")
    api_test(env, num_cycles=20)
    env.close()
    par = marvin.parallel_env(scenario=small, traffic="sumo", out=tmp_path / "par")
    parallel_api_test(par, num_cycles=20)
    par.close()


def test_greedy_on_the_sumo_env_costs_what_run_scenario_reports(small, tmp_path):
    greedy = marvin.policy("greedy")
    env = marvin.env(scenario=small, traffic="sumo", out=tmp_path / "env")
    total, info = drive(env, greedy)
    s = marvin.run_scenario(small, policy=greedy, traffic="sumo", out=tmp_path / "run")
    assert env.summary["status"] == "complete" and env.summary["coverage"] == 1.0
    assert env.summary["fleet_cost_h"] == s["fleet_cost_h"]
    assert env.summary["makespan_h"] == s["makespan_h"]
    assert [a["route"] for a in env.summary["agents"]] == [a["route"] for a in s["agents"]]
    # The rewards add up to minus the objective's cost (paper: the fleet hours).
    assert total == pytest.approx(-s["fleet_cost_h"], abs=1e-9)
    assert info["cost_h"] == pytest.approx(s["fleet_cost_h"]) and info["result"]["status"] == "complete"
    # Driven again after reset: the same run.
    drive(env, greedy)
    assert env.summary["fleet_cost_h"] == s["fleet_cost_h"]
    env.close()


def test_the_parallel_env_maps_the_region(small, tmp_path):
    env = marvin.parallel_env(scenario=small, traffic="sumo", out=tmp_path / "p")
    obs, _ = env.reset()
    greedy = marvin.policy("greedy")
    while env.agents:
        actions = {a: greedy.act(obs[a]) for a in env.deciding()}
        obs, *_ = env.step(actions)
    assert env.summary["status"] == "complete"
    env.close()


def test_reset_mid_run_stops_the_run_and_one_sumo_at_a_time(small, tmp_path):
    env = marvin.env(scenario=small, traffic="sumo", out=tmp_path / "a")
    env.reset()
    obs, *_ = env.last()
    assert obs["action_mask"].any()
    # A bad action is refused, and the run still waits for a good one.
    with pytest.raises(marvin.InvalidActionError):
        env.step(env.n + 5)
    for masked in np.where(obs["action_mask"] == 0)[0][:1]:
        with pytest.raises(marvin.InvalidActionError):
            env.step(int(masked))
    env.step(marvin.policy("greedy").act(obs))
    # libsumo holds one simulation per process: a second run is refused while this one goes.
    with pytest.raises(marvin.MarvinError, match="already going on"):
        marvin.run_scenario(small, policy="greedy", traffic="sumo", out=tmp_path / "b")
    with pytest.raises(marvin.MarvinError, match="already going on"):
        marvin.env(scenario=small, traffic="sumo", out=tmp_path / "c").reset()
    env.reset()  # stops the run part-way, starts a new one
    env.close()
    s = marvin.run_scenario(small, policy="greedy", traffic="sumo", out=tmp_path / "b")
    assert s["status"] == "complete"


def test_a_failing_run_raises_and_never_hangs(small, tmp_path):
    env = marvin.env(scenario=small, traffic="sumo", out=tmp_path / "x", venv=tmp_path / "nothing")
    with pytest.raises(marvin.MarvinError):
        env.reset()
    with pytest.raises(marvin.EpisodeFinishedError):
        env.observe(env.possible_agents[0])
    env.close()


def test_an_env_dropped_mid_run_lets_the_next_run_go(small, tmp_path):
    env = marvin.env(scenario=small, traffic="sumo", out=tmp_path / "a")
    env.reset()
    del env
    s = marvin.run_scenario(small, policy="greedy", traffic="sumo", out=tmp_path / "b")
    assert s["status"] == "complete"
