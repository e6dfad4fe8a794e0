"""The PettingZoo environments: PettingZoo's own checks, the spaces, rewards and infos."""

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test, seed_test

import marvin


def test_pettingzoo_api(dataset):
    api_test(marvin.env(dataset=dataset), num_cycles=200)


def test_pettingzoo_parallel_api(dataset):
    parallel_api_test(marvin.parallel_env(dataset=dataset), num_cycles=200)


def test_pettingzoo_seed(dataset):
    seed_test(lambda: marvin.env(dataset=dataset), num_cycles=200)


def test_observation_columns_and_spaces(dataset):
    env = marvin.env(dataset=dataset, agents=3)
    env.reset()
    agent = env.agent_selection
    obs = env.observe(agent)
    n = env.n
    assert 1 < n <= 25
    assert obs["features"].shape == (n, len(marvin.FEATURE_NAMES))
    assert marvin.FEATURE_NAMES[7] == "distance_from_agent"
    assert obs["features"].dtype == np.float32
    assert env.observation_space(agent).contains(obs)
    # The vehicle is on its position, and its start counts as a pass it made.
    col = {name: i for i, name in enumerate(marvin.FEATURE_NAMES)}
    pos = obs["position"]
    assert obs["features"][pos, col["agent_here"]] == 1.0
    assert obs["features"][:, col["agent_here"]].sum() == 1.0
    assert obs["features"][pos, col["home"]] == 1.0
    # Adjacency is the graph's, and "adjacent_to_agent" is its row at the position.
    np.testing.assert_array_equal(
        obs["features"][:, col["adjacent_to_agent"]], obs["adjacency"][pos].astype(np.float32)
    )
    # Distances are seconds, positive off the diagonal.
    d = obs["distance"]
    assert (d[~np.eye(n, dtype=bool)] > 0).all()
    # Under `paper` with 3 vehicles and many segments, retiring is masked.
    assert obs["action_mask"][n] == 0
    assert obs["action_mask"][:n].sum() >= n - 3
    assert env.action_space(agent).n == n + 1


def test_rewards_sum_to_minus_the_cost_and_infos_carry_coverage(dataset):
    env = marvin.env(dataset=dataset, traffic="macro")
    env.reset(seed=5)
    total, coverage = 0.0, []
    greedy = marvin.policy("greedy")
    for agent in env.agent_iter():
        obs, reward, term, trunc, info = env.last()
        total += reward
        coverage.append(info["coverage"])
        env.step(None if term or trunc else greedy.act(obs))
    result = env.episode.result()
    assert result is not None and result["decisions"] > 0
    assert total == pytest.approx(-result["cost_h"], rel=1e-12)
    assert coverage[0] < 1.0 and coverage[-1] == 1.0
    assert all(a <= b for a, b in zip(coverage, coverage[1:]))
    assert info["cost_h"] == result["cost_h"]


def test_fleet_hours_lets_a_vehicle_retire(dataset):
    env = marvin.env(dataset=dataset, objective="fleet-hours")
    agent = env.agent_selection
    obs = env.observe(agent)
    assert obs["action_mask"][env.n] == 1
    env.step(env.n)
    assert env.terminations[agent]
    # The other vehicle may not retire too: someone has to map the rest.
    other = env.agent_selection
    if other == agent:  # the dead agent's final step first
        env.step(None)
        other = env.agent_selection
    assert other != agent
    assert env.observe(other)["action_mask"][env.n] == 0


def test_parallel_env_steps_the_deciding_vehicle(dataset):
    env = marvin.parallel_env(dataset=dataset, agents=2)
    obs, infos = env.reset(seed=1)
    steps = 0
    while env.agents:
        deciding = env.deciding()
        assert len(deciding) == 1
        for a in env.agents:
            assert (obs[a]["action_mask"].sum() > 0) == (a in deciding)
        actions = {a: int(np.flatnonzero(obs[a]["action_mask"][:-1])[0]) if a in deciding else 0
                   for a in env.agents}
        obs, rewards, term, trunc, infos = env.step(actions)
        steps += 1
    assert steps > 0 and all(i["coverage"] == 1.0 for i in infos.values())
