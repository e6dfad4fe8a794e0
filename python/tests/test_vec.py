"""VecEnv: padded batches stepped in Rust, and the benchmark beside the Rust baseline."""

import numpy as np
import pytest

import marvin
from marvin import bench


def test_padded_batches_and_episode_costs(dataset):
    venv = marvin.VecEnv(4, dataset=dataset)
    obs = venv.reset()
    w, f = venv.width, venv.features
    assert obs["features"].shape == (4, w, f) and obs["action_mask"].shape == (4, w + 1)
    for i in range(4):
        n = obs["n"][i]
        assert (obs["action_mask"][i, n:w] == 0).all()
        assert (obs["features"][i, n:] == 0).all()
    costs = []
    while len(costs) < 8:
        obs = venv.step(bench.python_greedy(obs))
        assert (obs["reward"] <= 0).all()
        costs += list(obs["cost_h"][obs["done"]])
        assert np.isnan(obs["cost_h"][~obs["done"]]).all()
    assert all(c > 0 for c in costs)
    with pytest.raises(marvin.InvalidActionError, match="shape"):
        venv.step([0])
    bad = bench.python_greedy(obs)
    bad[0] = w + 3
    with pytest.raises(marvin.InvalidActionError, match="environment 0"):
        venv.step(bad)


def test_bench_runs(dataset):
    py_rate, rust_rate = bench.run(dataset, 8, 20)
    assert py_rate > 0 and rust_rate > 0
