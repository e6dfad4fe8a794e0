"""Episodes driven from Python cost exactly what `marvin eval` reports for the same setting."""

import json
import subprocess

import pytest

import marvin


def cli_eval(marvin_bin, dataset, tmp_path, methods, **extra):
    out = tmp_path / "eval.json"
    args = [str(marvin_bin), "eval", "--dataset", str(dataset), "--methods", ",".join(methods),
            "--json", str(out)]
    for k, v in extra.items():
        args += [f"--{k.replace('_', '-')}", str(v)]
    subprocess.run(args, check=True, capture_output=True)
    report = json.loads(out.read_text())
    return {row["name"]: row for row in report["methods"]}


@pytest.mark.parametrize("traffic", ["macro", "none"])
def test_greedy_and_replan_cost_what_marvin_eval_reports(marvin_bin, dataset, tmp_path, traffic):
    cli = cli_eval(marvin_bin, dataset, tmp_path, ["greedy", "replan"], traffic=traffic, seed=7)
    py = marvin.evaluate(
        [marvin.policy("greedy"), marvin.policy("replan")], dataset=dataset, traffic=traffic,
        seed=7,
    )
    for name in ("greedy", "replan"):
        assert len(py[name]["costs"]) == cli[name]["episodes"] >= 5
        assert py[name]["mean_cost_h"] == cli[name]["mean_cost_h"], name
    # The two methods differ somewhere, so the agreement is not an accident of the draws.
    assert py["greedy"]["costs"] != py["replan"]["costs"]


def test_one_episode_matches_exactly(marvin_bin, dataset, tmp_path):
    # With --episodes 1 the CLI runs episode 0 only: its mean is that episode's cost.
    cli = cli_eval(marvin_bin, dataset, tmp_path, ["greedy", "replan"], episodes=1, agents=3,
                   objective="fleet-hours")
    for name in ("greedy", "replan"):
        env = marvin.env(dataset=dataset, episode=0, episodes=1, agents=3,
                         objective="fleet-hours")
        p = marvin.policy(name)
        for agent in env.agent_iter():
            obs, _, term, trunc, _ = env.last()
            env.step(None if term or trunc else p.act(obs))
        assert env.episode.result()["cost_h"] == cli[name]["mean_cost_h"], name
