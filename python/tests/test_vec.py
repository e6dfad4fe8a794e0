"""VecEnv: padded batches stepped in Rust into arrays numpy reads in place, the parts asked for,
and the benchmark beside the Rust baseline."""

import gc

import numpy as np
import pytest

import marvin
from marvin import bench


def test_padded_batches_and_episode_costs(dataset):
    venv = marvin.VecEnv(4, dataset=dataset)
    obs = venv.reset()
    assert set(obs) == set(marvin.vec.PARTS) | {"reward", "done", "cost_h"}
    w, f = venv.width, venv.features
    assert obs["features"].shape == (4, w, f) and obs["action_mask"].shape == (4, w + 1)
    assert obs["believed_distance"].shape == (4, w)
    for i in range(4):
        n = obs["n"][i]
        assert (obs["action_mask"][i, n:w] == 0).all()
        assert (obs["features"][i, n:] == 0).all()
        assert np.isinf(obs["believed_distance"][i, n:]).all()
        assert np.isfinite(obs["believed_distance"][i, :n]).all()
    with pytest.raises(ValueError):
        obs["features"][0, 0, 0] = 1.0  # read-only views
    costs = []
    while len(costs) < 8:
        obs = venv.step(bench.python_greedy(obs))
        assert (obs["reward"] <= 0).all()
        costs += list(obs["cost_h"][obs["done"]])
        assert np.isnan(obs["cost_h"][~obs["done"]]).all()
    assert all(c > 0 for c in costs)
    with pytest.raises(marvin.InvalidActionError, match="shape"):
        venv.step([0])
    with pytest.raises(marvin.InvalidActionError, match="integers"):
        venv.step(np.zeros(4) + 0.5)
    bad = bench.python_greedy(obs)
    bad[0] = w + 3
    before = venv.decisions
    with pytest.raises(marvin.InvalidActionError, match="environment 0"):
        venv.step(bad)
    assert venv.decisions == before


def test_observations_match_the_aec_environment(dataset):
    """Slot i's first observation is episode i's, as marvin.env gives it."""
    venv = marvin.VecEnv(3, dataset=dataset, threads=2)
    obs = venv.reset()
    for i in range(3):
        env = marvin.env(dataset=dataset, episode=i)
        env.reset()
        o = env.observe(env.agent_selection)
        n = obs["n"][i]
        assert n == env.n
        assert obs["agent"][i] == env.possible_agents.index(env.agent_selection)
        assert obs["position"][i] == o["position"]
        np.testing.assert_array_equal(obs["features"][i, :n], o["features"])
        np.testing.assert_array_equal(obs["action_mask"][i, :n], o["action_mask"][:n])
        assert obs["action_mask"][i, -1] == o["action_mask"][n]


def test_parts_asked_for_and_the_views_keep_the_memory(dataset):
    venv = marvin.VecEnv(2, dataset=dataset, observe=("action_mask", "believed_distance"))
    obs = venv.reset()
    assert set(obs) == {"action_mask", "believed_distance", "reward", "done", "cost_h"}
    mask = obs["action_mask"]
    del venv, obs
    gc.collect()
    assert mask.sum() > 0  # the array still holds the Rust buffer
    with pytest.raises(marvin.MarvinError, match="unknown observation part"):
        marvin.VecEnv(2, dataset=dataset, observe=("mask",))
    with pytest.raises(marvin.MarvinError, match="threads"):
        marvin.VecEnv(2, dataset=dataset, threads=0)


def test_python_greedy_costs_what_the_rust_greedy_costs(dataset):
    """Same decisions on every episode: the same mean cost to the last bit, serial or on
    threads."""
    py_cost, rust_cost = bench.same_costs(dataset)
    assert py_cost == rust_cost
    py3, rust3 = bench.same_costs(dataset, passes="uniform:2", agents=3)
    assert py3 == rust3 and py3 != py_cost


def test_bench_runs(dataset):
    py_rate, rust_rate, _, _ = bench.run(dataset, 8, 20)
    assert py_rate > 0 and rust_rate > 0
